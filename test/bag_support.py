"""Shared helpers for the tests that build or read bags: the `bags/make_bags.py` script as a
module, and an MCAP file read back with the `mcap` reader and the `mcap_ros2` decoder."""

import importlib.util
from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

MAKE_BAGS = Path(__file__).resolve().parent.parent / 'bags' / 'make_bags.py'


def load_make_bags():
    """Import `bags/make_bags.py` (a script, not a package module) and return it."""
    spec = importlib.util.spec_from_file_location('make_bags', MAKE_BAGS)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def read_mcap(path: Path):
    """(header, summary, metadata records by name, [(schema, channel, message, decoded)]) of an
    MCAP file, messages in log-time order."""
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        header, summary = reader.get_header(), reader.get_summary()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        decoded = list(reader.iter_decoded_messages(log_time_order=True))
    return header, summary, metadata, decoded


def kill_when_ready(script: str, cwd: Path) -> int:
    """Run a Python `script` that prints 'ready' once its writes are done, SIGKILL it then
    (a crash at a known point), and return its exit status (-SIGKILL)."""
    import os
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, '-c', script], stdout=subprocess.PIPE, cwd=cwd)
    try:
        assert proc.stdout.readline().strip() == b'ready'
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    return proc.returncode
