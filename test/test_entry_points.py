"""Every entry point ends cleanly: bad arguments, files and paths give one line on stderr and a
non-zero exit before any long work; tracebacks only with `--debug` or GRASS_SIM_DEBUG=1."""

from __future__ import annotations

from pathlib import Path
import struct

import pytest

from grass_sim.apps import cli, replay
from grass_sim.errors import DEBUG_ENV, OutputError
from grass_sim.paths import check_writable
from grass_sim.ros import node
from grass_sim.ros.main import rcl_error_line

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / 'bags' / 'straight_tank.mcap'


@pytest.fixture(autouse=True)
def no_debug_env(monkeypatch):
    monkeypatch.delenv(DEBUG_ENV, raising=False)


def _one_line(text: str, *needles: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, text
    assert 'Traceback' not in text
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def no_replay(monkeypatch):
    """A replay that would start loading fails the test: the paths must be refused first."""
    def load(*_args, **_kwargs):
        raise AssertionError('the replay started before its outputs were checked')

    monkeypatch.setattr(replay, '_load', load)


# -- grass_node ---------------------------------------------------------------------------------

@pytest.mark.parametrize('content, needle', [
    (None, 'cannot read parameter file'),
    (b'{{{ not: yaml: [', 'not valid YAML (line 1)'),
    (b'- just\n- a list\n', 'must map node names'),
    (b'grass_sim:\n  ros__parameters: {precision: \x80}\n', 'not a text file'),
])
def test_grass_node_refuses_a_bad_params_file_in_one_line(tmp_path, capsys, content, needle):
    path = tmp_path / 'params.yaml'
    if content is not None:
        path.write_bytes(content)
    assert node.main(['grass_node', '--ros-args', '--params-file', str(path)]) == 2
    _one_line(capsys.readouterr().err, 'grass_node: error:', needle, str(path))


def test_grass_node_refuses_a_parameter_without_a_value_in_one_line(capsys):
    assert node.main(['grass_node', '--ros-args', '-p', 'precision']) == 2
    err = capsys.readouterr().err
    line = [x for x in err.splitlines() if x.startswith('grass_node: error:')]
    assert len(line) == 1 and "-p precision" in line[0] and '/project/src' not in line[0], err
    assert 'Traceback' not in err


def test_grass_node_debug_shows_the_traceback(tmp_path):
    path = tmp_path / 'missing.yaml'
    with pytest.raises(Exception, match='cannot read parameter file'):
        node.main(['grass_node', '--debug', '--ros-args', '--params-file', str(path)])


def test_grass_node_debug_from_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(DEBUG_ENV, '1')
    with pytest.raises(Exception, match='cannot read parameter file'):
        node.main(['grass_node', '--ros-args', '--params-file', str(tmp_path / 'x.yaml')])


def test_rcl_error_line_drops_the_c_source_locations():
    text = ("failed to initialize rcl: Couldn't parse params file: '--params-file x'. Error: "
            "Error opening YAML file, at /project/src/parser.c:271, at /project/src/rcl/a.c:415")
    assert rcl_error_line(RuntimeError(text)) == (
        "Couldn't parse params file: '--params-file x'. Error: Error opening YAML file")


# -- grass-sim ----------------------------------------------------------------------------------

def test_replay_refuses_an_unwritable_out_before_replaying(tmp_path, capsys, no_replay):
    blocker = tmp_path / 'a_file'
    blocker.write_text('')
    assert cli.main(['replay', str(BAG), '--out', str(blocker / 'x.mcap')]) == 2
    _one_line(capsys.readouterr().err, 'grass-sim: error: output MCAP', 'is a file')


def test_replay_refuses_an_unwritable_png_before_replaying(tmp_path, capsys, no_replay):
    assert cli.main(['replay', str(BAG), '--out', str(tmp_path / 'ok.mcap'),
                     '--png', '/proc/grass_sim_nope/x.png']) == 2
    _one_line(capsys.readouterr().err, 'grass-sim: error: map PNG', '/proc/grass_sim_nope')
    assert not (tmp_path / 'ok.mcap').exists()


def test_replay_of_a_missing_bag_is_one_line(tmp_path, capsys):
    assert cli.main(['replay', str(tmp_path / 'nothere.mcap'), '--out',
                     str(tmp_path / 'o.mcap'), '--png', str(tmp_path / 'o.png')]) == 2
    _one_line(capsys.readouterr().err, 'grass-sim: error:', 'nothere.mcap')


def test_an_unexpected_failure_is_one_line_and_debug_shows_it(monkeypatch, capsys):
    def broken(_args):
        raise RuntimeError('something broke')

    monkeypatch.setattr(cli, 'cmd_bench', broken)
    assert cli.main(['bench']) == 1
    _one_line(capsys.readouterr().err, 'RuntimeError: something broke', '--debug')
    with pytest.raises(RuntimeError, match='something broke'):
        cli.main(['bench', '--debug'])
    monkeypatch.setenv(DEBUG_ENV, '1')
    with pytest.raises(RuntimeError):
        cli.main(['bench'])


def test_check_writable_makes_missing_folders_and_leaves_no_file(tmp_path):
    target = tmp_path / 'new' / 'deeper' / 'map.png'
    assert check_writable(target, 'x') == target
    assert target.parent.is_dir() and not target.exists()
    with pytest.raises(OutputError, match='is a folder'):
        check_writable(tmp_path, '--png')


def _streamed_messages(path: Path) -> int:
    """Messages mcap's streaming reader gets from a (cut) file before it fails."""
    from mcap.exceptions import McapError
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    count = 0
    with open(path, 'rb') as stream:
        try:
            for record in StreamReader(stream).records:
                count += isinstance(record, Message)
        except (McapError, EOFError, ValueError, struct.error):
            pass
    return count


def test_recover_command_writes_a_complete_file_from_a_cut_one(tmp_path, capsys):
    import json

    from mcap.reader import make_reader

    data = (REPO / 'bags' / 'demo.mcap').read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:len(data) * 2 // 3])
    readable = _streamed_messages(cut)
    assert 0 < readable < 6000
    out = tmp_path / 'whole.mcap'
    assert cli.main(['recover', str(cut), '--out', str(out), '--json']) == 0
    report = json.loads(capsys.readouterr().out)
    with open(out, 'rb') as stream:                 # the seeking reader needs the summary
        reader = make_reader(stream)
        summary = reader.get_summary()
        count = sum(1 for _ in reader.iter_messages())
    assert summary is not None and summary.statistics.message_count == count == readable
    assert report['messages'] == readable
    assert cli.main(['recover', str(cut), '--out', str(cut)]) == 2
    _one_line(capsys.readouterr().err, 'grass-sim: error:', 'not the recording')


def test_recover_refuses_an_unwritable_out_before_reading(tmp_path, capsys, monkeypatch):
    from grass_sim.io import recover

    def read(*_args, **_kwargs):
        raise AssertionError('the recording was read before the output was checked')

    monkeypatch.setattr(recover, 'open_bag', read)
    blocker = tmp_path / 'a_file'
    blocker.write_text('')
    assert cli.main(['recover', str(BAG), '--out', str(blocker / 'x.mcap')]) == 2
    _one_line(capsys.readouterr().err, 'grass-sim: error: --out', 'is a file')
