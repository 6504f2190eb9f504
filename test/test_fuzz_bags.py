# SPDX-License-Identifier: Apache-2.0
"""Property tests of grass_sim.io.bag_reader on damaged bags (issue 11), with hypothesis.

One bag of small chunks is written once; each example damages a copy of its bytes (a cut,
flipped bits, garbage records inserted at record boundaries or bytes appended) and reads it.
The expectations come from the undamaged file's own layout, read with mcap's seeking reader:

* nothing but a clear `BagError` escapes (and only for damage to the magic at the start);
* every message returned was written (same topic, log time, bytes), unless it came from a
  chunk read despite a failed CRC (`salvaged_messages`);
* nothing readable is lost: every message of a chunk that ends before the first damaged byte
  is returned (for inserted well-framed records: every message).
"""

from collections import Counter
import io
import os
from pathlib import Path
import struct

from bag_support import load_make_bags
from hypothesis import given, HealthCheck, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
import pytest

from grass_sim.errors import BagError
from grass_sim.io import qos
from grass_sim.io.bag_reader import open_bag
from grass_sim.io.mcap_writer import SessionWriter

T0 = 1_700_000_000 * 10**9
POSE = 'geometry_msgs/msg/PoseStamped'
FUZZ = settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "60")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow])
make_bags = load_make_bags()


@pytest.fixture(scope='module')
def base(tmp_path_factory):
    """(bytes, [(chunk start, chunk end, its messages)], written messages, record offsets)."""
    folder = tmp_path_factory.mktemp('fuzz')
    path = folder / 'base.mcap'
    encode = make_bags.encoder(POSE)
    with SessionWriter(path, chunk_interval_s=None, chunk_size=1500) as writer:
        writer.add_topic('/tank/pose', POSE, [qos.SENSOR_DATA])
        writer.add_topic('/chatter', 'std_msgs/msg/String', [qos.RELIABLE_VOLATILE(10)])
        for k in range(120):
            t = T0 + k * 1_000_000
            writer.write('/tank/pose', encode(
                make_bags.pose_stamped(t, 'map', (float(k), 0.0, 0.0), 0.0)), t)
            if k % 10 == 0:
                text = f'hello {k}'.encode() + b'\x00'
                writer.write('/chatter', b'\x00\x01\x00\x00' + struct.pack('<I', len(text))
                             + text, t + 1)
    data = path.read_bytes()
    with open(path, 'rb') as stream:
        summary = make_reader(stream).get_summary()
    topics = {i: c.topic for i, c in summary.channels.items()}
    chunks = []
    for index in summary.chunk_indexes:
        start, end = index.chunk_start_offset, index.chunk_start_offset + index.chunk_length
        chunk = Chunk.read(ReadDataStream(io.BytesIO(data[start + 9:end])))
        messages = [(topics[r.channel_id], r.log_time, bytes(r.data))
                    for r in breakup_chunk(chunk) if isinstance(r, Message)]
        chunks.append((start, end, messages))
    written = Counter(m for _, _, ms in chunks for m in ms)
    assert sum(written.values()) == 132
    boundaries, offset = [], 8
    while offset < len(data) - 8:
        boundaries.append(offset)
        offset += 9 + struct.unpack_from('<Q', data, offset + 1)[0]
    return data, chunks, written, boundaries, folder / 'damaged.mcap'


def read(path: Path, data: bytes):
    """open_bag of `data`; a BagError is allowed only when the start magic is damaged."""
    path.write_bytes(data)
    try:
        return open_bag(path)
    except BagError as exc:
        assert '\n' not in str(exc)
        assert data[:8] != b'\x89MCAP0\r\n', f'BagError on a file with good magic: {exc}'
        return None


def check(contents, chunks, written, intact_before: int | None) -> None:
    """Every message returned was written (or is salvaged); none of an intact chunk is lost."""
    if contents is None:
        return
    salvaged = Counter((m.topic, m.log_time_ns, m.data) for m in contents.salvaged_messages)
    got = Counter((m.topic, m.log_time_ns, m.data) for m in contents.messages)
    assert not (got - salvaged) - written, 'a message that was never written'
    needed = Counter(m for start, end, ms in chunks for m in ms
                     if intact_before is None or end <= intact_before)
    assert not needed - got, 'a message of an intact chunk was lost'


@FUZZ
@given(fraction=st.floats(0.0, 1.0))
def test_truncation(base, fraction):
    data, chunks, written, _, path = base
    cut = int(len(data) * fraction)
    check(read(path, data[:cut]), chunks, written, cut)


@FUZZ
@given(flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 7)), min_size=1,
                      max_size=8))
def test_bit_flips(base, flips):
    data, chunks, written, _, path = base
    damaged = bytearray(data)
    positions = [min(int(f * len(data)), len(data) - 1) for f, _ in flips]
    for at, (_, bit) in zip(positions, flips):
        damaged[at] ^= 1 << bit
    first = min(at for at in positions if damaged[at] != data[at]) \
        if bytes(damaged) != data else None
    check(read(path, bytes(damaged)), chunks, written, first)


# Top-level Schema/Channel/Message records are left out of the garbage: a well-formed one is
# indistinguishable from a real record, so no reader could refuse it.
GARBAGE_OPCODES = st.integers(0, 255).filter(
    lambda op: op not in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE))


@FUZZ
@given(inserts=st.lists(st.tuples(st.floats(0.0, 1.0), GARBAGE_OPCODES,
                                  st.binary(max_size=64)), min_size=1, max_size=4),
       tail=st.binary(max_size=32))
def test_garbage_records(base, inserts, tail):
    data, chunks, written, boundaries, path = base
    pieces = {}
    for where, opcode, body in inserts:
        at = boundaries[min(int(where * len(boundaries)), len(boundaries) - 1)]
        pieces.setdefault(at, b'')
        pieces[at] += struct.pack('<BQ', opcode, len(body)) + body
    out, last = bytearray(), 0
    for at in sorted(pieces):
        out += data[last:at] + pieces[at]
        last = at
    out += data[last:] + tail
    check(read(path, bytes(out)), chunks, written, None)
