# SPDX-License-Identifier: Apache-2.0
"""grass_sim.io.bag_reader: pose tracks from good bags, and every kind of bad bag."""

import io
import math
from pathlib import Path
import struct

from bag_support import load_make_bags, read_mcap
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import Writer
import numpy as np
import pytest
import zstandard

from grass_sim.errors import BagError
from grass_sim.io import bag_reader, qos
from grass_sim.io.bag_reader import iter_messages, open_bag, read_pose_tracks
from grass_sim.io.mcap_writer import SessionWriter
from grass_sim.io.ros_types import message_definition

REPO = Path(__file__).resolve().parents[1]
BAGS = REPO / 'bags'
T0 = 1_700_000_000 * 10**9
POSE = 'geometry_msgs/msg/PoseStamped'
ODOM = 'nav_msgs/msg/Odometry'


make_bags = load_make_bags()
encode_pose = make_bags.encoder(POSE)
encode_odom = make_bags.encoder(ODOM)


def _pose_bag(path: Path, n: int = 400, chunk_size: int = 4096) -> Path:
    """A PoseStamped bag with many small chunks: x = k, log time T0 + k ms."""
    with SessionWriter(path, chunk_interval_s=None, chunk_size=chunk_size) as writer:
        writer.add_topic('/tank/pose', POSE, [qos.SENSOR_DATA])
        for k in range(n):
            stamp = T0 + k * 1_000_000
            writer.write('/tank/pose', encode_pose(
                make_bags.pose_stamped(stamp, 'map', (float(k), 0.0, 0.0), 0.0)), stamp)
    return path


def _chunks(path: Path) -> list[tuple[int, int, int]]:
    """(start offset, length, message count) of each chunk, from the summary."""
    data = path.read_bytes()
    with open(path, 'rb') as stream:
        indexes = make_reader(stream).get_summary().chunk_indexes
    out = []
    for index in indexes:
        body = data[index.chunk_start_offset + 9:index.chunk_start_offset + index.chunk_length]
        chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
        count = sum(isinstance(r, Message) for r in breakup_chunk(chunk))
        out.append((index.chunk_start_offset, index.chunk_length, count))
    return out


def _xs(contents) -> list[float]:
    tracks = bag_reader.pose_tracks(contents)
    return tracks['/tank/pose'].position[:, 0].tolist()


# -- good bags ------------------------------------------------------------------------------


def test_straight_tank_matches_analytic_line():
    path = BAGS / 'straight_tank.mcap'
    if not path.exists():
        pytest.skip('bags/straight_tank.mcap not generated')
    warnings: list[str] = []
    tracks = read_pose_tracks(path, warnings=warnings)
    assert warnings == [] and list(tracks) == ['/tank/pose']
    track = tracks['/tank/pose']
    assert len(track) == 251 and track.frame_id == 'map' and track.velocity is None
    t = (track.t_ns - T0) / 1e9
    assert track.t_ns[0] == T0 and np.all(np.diff(track.t_ns) == 20_000_000)
    np.testing.assert_array_equal(track.t_ns, track.log_time_ns)
    np.testing.assert_allclose(track.position[:, 0], -12.5 + 5.0 * t, atol=1e-9)
    np.testing.assert_allclose(track.position[:, 1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(track.orientation, [[0, 0, 0, 1]] * 251, atol=1e-12)


FLOAT_TOLERANCE = 1e-9
"""Largest difference [m, or unit quaternion components] allowed between a float of a committed
bag and the same float made again here: NumPy's sin/cos differ by an ulp between CPUs (AMD and
Intel), so a bag made on one machine is compared with one made on another by value."""


def _assert_same_value(kept, fresh, where: str) -> None:
    """Compare two decoded ROS values: floats within FLOAT_TOLERANCE, all else exactly."""
    if isinstance(kept, float) or isinstance(fresh, float):
        assert math.isfinite(kept) and math.isfinite(fresh), where
        assert abs(kept - fresh) <= FLOAT_TOLERANCE, f'{where}: {kept!r} != {fresh!r}'
    elif isinstance(kept, (list, tuple)):
        assert len(kept) == len(fresh), where
        for i, (a, b) in enumerate(zip(kept, fresh)):
            _assert_same_value(a, b, f'{where}[{i}]')
    elif hasattr(type(kept), '__slots__'):
        assert type(kept).__name__ == type(fresh).__name__, where
        for name in type(kept).__slots__:
            _assert_same_value(getattr(kept, name), getattr(fresh, name), f'{where}.{name}')
    else:
        assert kept == fresh, f'{where}: {kept!r} != {fresh!r}'


def test_committed_bags_are_what_the_script_makes(tmp_path):
    """Same topics, times, schemas and decoded values (floats within FLOAT_TOLERANCE; the
    compressed bytes may differ between zstd builds and CPUs)."""
    made = make_bags.make_all(tmp_path)
    for path in made:
        committed = BAGS / path.name
        if not committed.exists():
            pytest.skip(f'{committed} not generated')
        fresh, kept = open_bag(path), open_bag(committed)
        assert kept.schemas == fresh.schemas and kept.complete and not kept.warnings
        assert committed.stat().st_size < 2 * 1024 * 1024
        assert ([(m.topic, m.type_name, m.log_time_ns, m.publish_time_ns) for m in kept.messages]
                == [(m.topic, m.type_name, m.log_time_ns, m.publish_time_ns)
                    for m in fresh.messages]), f'regenerate {committed.name}'
        kept_decoded = [d for *_, d in read_mcap(committed)[3]]
        fresh_decoded = [d for *_, d in read_mcap(path)[3]]
        assert len(kept_decoded) == len(fresh_decoded) == len(kept.messages)
        for k, (a, b) in enumerate(zip(kept_decoded, fresh_decoded)):
            _assert_same_value(a, b, f'{committed.name} message {k}')


def test_value_comparison_catches_a_moved_pose():
    """The comparison above is not blind: a 1 um move or a renamed frame fails it."""
    path = BAGS / 'straight_tank.mcap'
    if not path.exists():
        pytest.skip('bags/straight_tank.mcap not generated')
    decoded = read_mcap(path)[3][5][3]
    _assert_same_value(decoded, decoded, 'same')
    moved = read_mcap(path)[3][5][3]
    moved.pose.position.x += 1e-6
    with pytest.raises(AssertionError):
        _assert_same_value(decoded, moved, 'moved')
    renamed = read_mcap(path)[3][5][3]
    renamed.header.frame_id = 'odom'
    with pytest.raises(AssertionError):
        _assert_same_value(decoded, renamed, 'renamed')


def test_demo_bag_tracks():
    path = BAGS / 'demo.mcap'
    if not path.exists():
        pytest.skip('bags/demo.mcap not generated')
    tracks = read_pose_tracks(path)
    tank, rover = tracks['/tank/pose'], tracks['/rover/odom']
    assert len(tank) == len(rover) == 3000
    t = (tank.t_ns - T0) / 1e9
    assert np.all(np.abs(tank.position[:, :2]) <= 16.0)  # inside the 32 m field
    assert np.ptp(tank.position[:, 0]) == pytest.approx(24.0, abs=0.1)
    assert np.ptp(tank.position[:, 1]) == pytest.approx(12.0, abs=0.1)
    step = np.diff(tank.position[:, :2], axis=0)
    speed = np.linalg.norm(step, axis=1) / 0.02
    moving = (t[1:] > 1.5) & (t[1:] < 43.5)
    assert np.all((speed[moving] > 4.0) & (speed[moving] < 5.05))
    assert np.all(speed[t[1:] > 45.0] < 1e-9)  # waits after 45 s
    yaw = 2.0 * np.arctan2(tank.orientation[:, 2], tank.orientation[:, 3])
    heading = np.arctan2(step[:, 1], step[:, 0])
    error = np.angle(np.exp(1j * (yaw[1:] - heading)))
    assert np.all(np.abs(error[moving]) < 0.05)  # yaw tangent to the path
    # rover: still outside the field until 40 s, then crosses it
    assert rover.child_frame_id == 'rover/base_link'
    before = (rover.t_ns - T0) < 40 * 10**9
    assert np.all(np.abs(rover.position[before, 0]) > 16.0)
    np.testing.assert_allclose(rover.velocity[before], 0.0, atol=1e-12)
    assert rover.position[-1, 0] > 16.0 and rover.position[-1, 1] > 10.0
    finite_diff = np.gradient(rover.position, (rover.t_ns - T0) / 1e9, axis=0)
    np.testing.assert_allclose(rover.velocity[2100:2900], finite_diff[2100:2900], atol=1e-3)


def test_odometry_twist_is_rotated_into_the_parent_frame(tmp_path):
    path = tmp_path / 'odom.mcap'
    with SessionWriter(path, chunk_interval_s=None) as writer:
        writer.add_topic('/odom', ODOM, [])
        for k, yaw in enumerate((math.pi / 2, 0.0, math.pi)):
            stamp = T0 + k
            writer.write('/odom', encode_odom(make_bags.odometry(
                stamp, 'odom', 'base_link', (1.0, 2.0, 0.0), yaw, (2.0, 0.5, 0.0), 0.0)), stamp)
    track = read_pose_tracks(path)['/odom']
    np.testing.assert_allclose(track.velocity[0], [-0.5, 2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(track.velocity[1], [2.0, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(track.velocity[2], [-2.0, -0.5, 0.0], atol=1e-12)
    assert track.frame_id == 'odom' and track.type_name == ODOM


def test_bag_from_rosbags_writer_reads(tmp_path):
    rosbags2 = pytest.importorskip('rosbags.rosbag2')
    typesys = pytest.importorskip('rosbags.typesys')
    from rosbags.rosbag2.enums import StoragePlugin
    store = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
    odometry_class = store.types[ODOM]
    bag_dir = tmp_path / 'third_party'
    with rosbags2.Writer(bag_dir, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection('/odom', ODOM, typestore=store)
        for k in range(10):
            msg = store.deserialize_cdr(
                encode_odom(make_bags.odometry(
                    T0 + k * 10**8, 'map', 'base_link', (0.1 * k, 0.0, 0.0), math.pi / 2,
                    (1.0, 0.0, 0.0), 0.0)), ODOM)
            assert isinstance(msg, odometry_class)
            writer.write(conn, T0 + k * 10**8, store.serialize_cdr(msg, ODOM))
    for target in (bag_dir, next(bag_dir.glob('*.mcap'))):
        contents = open_bag(target)
        assert contents.complete and len(contents.messages) == 10, contents.warnings
        track = bag_reader.pose_tracks(contents)['/odom']
        np.testing.assert_allclose(track.position[:, 0], 0.1 * np.arange(10), atol=1e-12)
        np.testing.assert_allclose(track.velocity, [[0.0, 1.0, 0.0]] * 10, atol=1e-12)


def test_iter_messages_is_log_time_ordered_and_filtered(tmp_path):
    path = tmp_path / 'unordered.mcap'
    with SessionWriter(path, chunk_interval_s=None, chunk_size=512) as writer:
        writer.add_topic('/a', POSE, [])
        writer.add_topic('/b', POSE, [])
        for k in (5, 1, 4, 2, 3, 0):
            data = encode_pose(make_bags.pose_stamped(0, 'map', (k, 0, 0), 0.0))
            writer.write('/a' if k % 2 else '/b', data, T0 + k, publish_time_ns=T0 + 100 + k)
    messages = list(iter_messages(path))
    assert [m.log_time_ns - T0 for m in messages] == [0, 1, 2, 3, 4, 5]
    assert [m.publish_time_ns - T0 for m in messages] == [100, 101, 102, 103, 104, 105]
    assert {m.type_name for m in messages} == {POSE}
    assert [m.log_time_ns - T0 for m in iter_messages(path, topics='/a')] == [1, 3, 5]
    track = read_pose_tracks(path, topics=['/b'])['/b']
    np.testing.assert_array_equal(track.t_ns - T0, [0, 2, 4])  # zero stamps -> log time
    np.testing.assert_array_equal(track.position[:, 0], [0, 2, 4])


# -- bad bags -------------------------------------------------------------------------------


def test_missing_empty_and_non_mcap_files(tmp_path):
    with pytest.raises(BagError, match='no such file') as err:
        open_bag(tmp_path / 'nope.mcap')
    assert str(tmp_path / 'nope.mcap') in str(err.value) and '\n' not in str(err.value)
    (tmp_path / 'empty.mcap').write_bytes(b'')
    with pytest.raises(BagError, match='empty file'):
        read_pose_tracks(tmp_path / 'empty.mcap')
    (tmp_path / 'text.mcap').write_text('not a bag at all, just some text\n')
    with pytest.raises(BagError, match='not an MCAP file'):
        open_bag(tmp_path / 'text.mcap')
    (tmp_path / 'short.mcap').write_bytes(b'\x89MC')
    with pytest.raises(BagError, match='not an MCAP file'):
        open_bag(tmp_path / 'short.mcap')
    (tmp_path / 'dir').mkdir()
    with pytest.raises(BagError, match='without .mcap files'):
        open_bag(tmp_path / 'dir')


def test_truncated_file_keeps_every_complete_chunk(tmp_path):
    path = _pose_bag(tmp_path / 'full.mcap')
    data = path.read_bytes()
    cut = int(len(data) * 0.6)
    truncated = tmp_path / 'cut.mcap'
    truncated.write_bytes(data[:cut])
    expected = sum(n for start, length, n in _chunks(path) if start + length <= cut)
    contents = open_bag(truncated)
    assert 0 < len(contents.messages) == expected < 400
    assert not contents.complete
    assert len(contents.warnings) == 1 and 'truncated' in contents.warnings[0]
    assert contents.warnings[0].startswith(str(truncated))
    assert _xs(contents) == [float(k) for k in range(expected)]


def test_truncated_before_any_chunk_is_a_bag_error_for_tracks(tmp_path):
    path = _pose_bag(tmp_path / 'full.mcap')
    first_chunk = _chunks(path)[0][0]
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(path.read_bytes()[:first_chunk + 20])
    assert open_bag(cut).messages == []
    with pytest.raises(BagError, match='no usable .*truncated'):
        read_pose_tracks(cut)


def test_bit_flip_in_a_chunk_skips_only_that_chunk(tmp_path):
    path = _pose_bag(tmp_path / 'good.mcap')
    chunks = _chunks(path)
    start, length, lost = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    data[start + length - 12] ^= 0x5A  # inside the compressed records
    bad = tmp_path / 'flipped.mcap'
    bad.write_bytes(bytes(data))
    contents = open_bag(bad)
    assert len(contents.messages) == 400 - lost
    assert any('corrupt' in w for w in contents.warnings)
    assert any('Statistics' in w for w in contents.warnings)
    xs = _xs(contents)
    assert xs[:10] == [float(k) for k in range(10)] and xs[-1] == 399.0


def test_corrupt_record_length_recovers_later_chunks_through_index(tmp_path):
    path = _pose_bag(tmp_path / 'good.mcap')
    chunks = _chunks(path)
    start, _, lost = chunks[3]
    data = bytearray(path.read_bytes())
    data[start + 1:start + 9] = (2**60).to_bytes(8, 'little')  # absurd record length
    bad = tmp_path / 'bad_length.mcap'
    bad.write_bytes(bytes(data))
    contents = open_bag(bad)
    assert len(contents.messages) == 400 - lost
    assert any('chunk index' in w for w in contents.warnings)


@pytest.mark.parametrize('fraction', [0.1, 0.3, 0.5, 0.7, 0.9, 0.97])
def test_random_damage_never_raises_unexpectedly(tmp_path, fraction):
    path = _pose_bag(tmp_path / 'good.mcap')
    data = bytearray(path.read_bytes())
    at = int(len(data) * fraction)
    data[at:at + 3] = bytes(b ^ 0xFF for b in data[at:at + 3])
    bad = tmp_path / 'damaged.mcap'
    bad.write_bytes(bytes(data))
    contents = open_bag(bad)
    assert len(contents.messages) > 0
    assert contents.warnings or len(contents.messages) == 400


def test_no_pose_topics_is_a_bag_error(tmp_path):
    path = tmp_path / 'chatter.mcap'
    with SessionWriter(path) as writer:
        writer.add_topic('/chatter', 'std_msgs/msg/String', [])
        writer.write('/chatter', make_bags.encoder('std_msgs/msg/String')({'data': 'hi'}), T0)
    assert len(open_bag(path).messages) == 1
    expected = r'chatter.mcap: no usable .*/chatter \(std_msgs/msg/String\)'
    with pytest.raises(BagError, match=expected):
        read_pose_tracks(path)


def test_unknown_types_are_skipped_with_a_warning(tmp_path):
    path = tmp_path / 'mixed.mcap'
    with open(path, 'wb') as stream:
        writer = Writer(stream)
        writer.start(profile='ros2', library='test')
        custom = writer.register_schema('foo_msgs/msg/Bar', 'ros2msg', b'int32 x\n')
        broken = writer.register_schema(POSE, 'ros2msg', b'this is not a msg definition')
        topics = {
            '/bar': writer.register_channel('/bar', 'cdr', custom),
            '/raw': writer.register_channel('/raw', 'cdr', 0),
            '/pose': writer.register_channel('/pose', 'cdr', broken),
        }
        for k in range(5):
            writer.add_message(topics['/bar'], T0 + k, b'\x00\x01\x00\x00\x07\x00\x00\x00', T0)
            writer.add_message(topics['/raw'], T0 + k, b'\x01\x02', T0)
            writer.add_message(topics['/pose'], T0 + k, encode_pose(
                make_bags.pose_stamped(T0 + k, 'map', (k, 1.0, 0.0), 0.0)), T0)
        writer.finish()
    warnings: list[str] = []
    tracks = read_pose_tracks(path, warnings=warnings)
    assert list(tracks) == ['/pose']
    np.testing.assert_allclose(tracks['/pose'].position[:, 0], np.arange(5.0))
    assert any('/raw has no schema' in w for w in warnings)
    assert any('non-pose topics' in w and 'foo_msgs/msg/Bar' in w for w in warnings)
    assert any('installed definition' in w for w in warnings)  # broken schema text


def test_undecodable_payloads_are_skipped(tmp_path):
    path = tmp_path / 'garbage.mcap'
    with SessionWriter(path) as writer:
        writer.add_topic('/tank/pose', POSE, [])
        good = encode_pose(make_bags.pose_stamped(T0, 'map', (1.0, 2.0, 3.0), 0.0))
        writer.write('/tank/pose', good, T0)
        writer.write('/tank/pose', b'\x00\x01\x00\x00\xff\xff', T0 + 1)
        writer.write('/tank/pose', encode_pose(make_bags.pose_stamped(
            T0, 'map', (float('nan'), 0.0, 0.0), 0.0)), T0 + 2)
    warnings: list[str] = []
    track = read_pose_tracks(path, warnings=warnings)['/tank/pose']
    assert len(track) == 1 and track.position.tolist() == [[1.0, 2.0, 3.0]]
    assert any('do not decode' in w for w in warnings)
    assert any('not finite' in w for w in warnings)


def test_schema_text_of_the_bag_is_what_decodes(tmp_path):
    """The decoder uses the bag's own schema (here: the installed one, byte for byte)."""
    path = _pose_bag(tmp_path / 'p.mcap', n=3)
    contents = open_bag(path)
    assert contents.schemas[POSE] == ('ros2msg', message_definition(POSE))
    assert contents.topics['/tank/pose'].qos_profiles == [qos.SENSOR_DATA]
    assert contents.expected_message_count == 3 and contents.metadata['rosbag2']


# -- salvage of damaged chunks (issue 11, item 8) --------------------------------------------


def _record_offsets(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of each record in uncompressed chunk bytes."""
    out, offset = [], 0
    while offset < len(data):
        opcode, length = struct.unpack_from('<BQ', data, offset)
        out.append((offset, opcode, length))
        offset += 9 + length
    return out


def _rewrite_chunk(path: Path, which: int, mutate) -> tuple[bytes, int]:
    """The file with chunk `which` decompressed, changed by `mutate(bytearray)` and
    recompressed under its original CRC; also the chunk's first message index (in log order)."""
    data = path.read_bytes()
    chunks = _chunks(path)
    start, length, _ = chunks[which]
    first = sum(n for _, _, n in chunks[:which])
    chunk = Chunk.read(ReadDataStream(io.BytesIO(data[start + 9:start + length])))
    records = bytearray(zstandard.decompress(chunk.data, chunk.uncompressed_size))
    mutate(records)
    damaged = Chunk(compression='zstd', data=zstandard.compress(bytes(records)),
                    message_start_time=chunk.message_start_time,
                    message_end_time=chunk.message_end_time,
                    uncompressed_crc=chunk.uncompressed_crc, uncompressed_size=len(records))
    builder = RecordBuilder()
    damaged.write(builder)
    return data[:start] + builder.end() + data[start + length:], first


def _messages_of(path: Path) -> list[tuple[int, bytes]]:
    """(log time, bytes) of every message, read independently by mcap's seeking reader."""
    with open(path, 'rb') as stream:
        return [(m.log_time, bytes(m.data))
                for _, _, m in make_reader(stream).iter_messages(log_time_order=True)]


def test_flipped_payload_bytes_fail_the_crc_but_every_message_is_kept(tmp_path):
    path = _pose_bag(tmp_path / 'good.mcap')
    original = _messages_of(path)
    target = 5  # the 6th message record of the chunk

    def flip_payload(records: bytearray) -> None:
        messages = [r for r in _record_offsets(bytes(records)) if r[1] == Opcode.MESSAGE]
        offset, _, length = messages[target]
        for k in (9 + length - 30, 9 + length - 20, 9 + length - 10):
            records[offset + k] ^= 0xA5                        # inside the pose's doubles

    damaged, first = _rewrite_chunk(path, 4, flip_payload)
    bad = tmp_path / 'payload.mcap'
    bad.write_bytes(damaged)
    contents = open_bag(bad)
    assert contents.salvaged_chunks == 1 and contents.skipped_records == 0
    assert any('CRC' in w and 'salvaged' in w for w in contents.warnings)
    got = [(m.log_time_ns, m.data) for m in contents.messages]
    assert len(got) == len(original) == 400
    changed = [k for k, (a, b) in enumerate(zip(got, original)) if a != b]
    assert changed == [first + target]
    assert got[first + target][0] == original[first + target][0]   # same time, other bytes
    assert len(contents.salvaged_messages) == _chunks(path)[4][2]
    assert contents.messages[first + target] in contents.salvaged_messages


def test_a_damaged_record_header_costs_only_the_records_around_it(tmp_path):
    path = _pose_bag(tmp_path / 'good.mcap')
    original = _messages_of(path)
    target = 7

    def grow_length(records: bytearray) -> None:
        messages = [r for r in _record_offsets(bytes(records)) if r[1] == Opcode.MESSAGE]
        offset, _, length = messages[target]
        struct.pack_into('<Q', records, offset + 1, length + 5)

    damaged, first = _rewrite_chunk(path, 2, grow_length)
    bad = tmp_path / 'header.mcap'
    bad.write_bytes(damaged)
    contents = open_bag(bad)
    assert contents.skipped_records >= 1
    got = {(m.log_time_ns, m.data) for m in contents.messages}
    lost = [k for k, m in enumerate(original) if m not in got]
    assert lost == [first + target]
    assert len(contents.messages) == 399
    assert any('damaged stretches' in w for w in contents.warnings)
