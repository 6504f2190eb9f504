# SPDX-License-Identifier: Apache-2.0
"""grass_sim.io.recover: cut and damaged recordings become complete MCAP files (issue 11).

The expectation is independent of grass_sim's reader: mcap's `StreamReader` over the cut
bytes (what a streaming reader can get), decoded with `mcap_ros2`'s decoder. The recovered
file must open in mcap's seeking reader (through its summary), rosbags' `AnyReader` and
grass_sim's reader, with exactly those messages.
"""

import io
import os
from pathlib import Path
import signal
import textwrap

from bag_support import kill_when_ready, load_make_bags
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
import pytest
from rosbags.highlevel import AnyReader

from grass_sim.errors import BagError
from grass_sim.io import qos
from grass_sim.io.bag_reader import open_bag
from grass_sim.io.mcap_writer import SessionWriter
from grass_sim.io.recover import recover_bag

REPO = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000 * 10**9
POSE, ODOM, STRING = 'geometry_msgs/msg/PoseStamped', 'nav_msgs/msg/Odometry', \
    'std_msgs/msg/String'
make_bags = load_make_bags()


def _string(text: str) -> bytes:
    data = text.encode() + b'\x00'
    return b'\x00\x01\x00\x00' + len(data).to_bytes(4, 'little') + data


def write_session(path: Path, n: int = 300) -> Path:
    """Three topics, many small chunks, a metadata record, messages in log-time order."""
    encode_pose, encode_odom = make_bags.encoder(POSE), make_bags.encoder(ODOM)
    with SessionWriter(path, chunk_interval_s=None, chunk_size=3000) as writer:
        writer.add_topic('/tank/pose', POSE, [qos.SENSOR_DATA])
        writer.add_topic('/rover/odom', ODOM, [qos.RELIABLE_VOLATILE(10)])
        writer.add_topic('/grass_sim/stats', STRING, [qos.MAP_LATCHED])
        writer.add_metadata('grass_sim.parameters', {'yaml': 'a: 1\n'})
        for k in range(n):
            t = T0 + k * 10_000_000
            writer.write('/tank/pose', encode_pose(
                make_bags.pose_stamped(t, 'map', (0.1 * k, 0.0, 0.0), 0.0)), t, t - 7)
            if k % 3 == 0:
                writer.write('/rover/odom', encode_odom(make_bags.odometry(
                    t, 'map', 'rover', (0.0, 0.2 * k, 0.0), 0.5, (1.0, 0.0, 0.0), 0.1)), t + 1)
            if k % 50 == 0:
                writer.write('/grass_sim/stats', _string(f'{{"k": {k}}}'), t + 2)
    return path


def streamed(data: bytes) -> list[tuple[str, int, int, bytes, dict]]:
    """(topic, log time, publish time, bytes, decoded fields) a streaming reader finds."""
    schemas, channels, out = {}, {}, []
    factory = DecoderFactory()
    try:
        for record in StreamReader(io.BytesIO(data)).records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels[record.channel_id]
                decode = factory.decoder_for('cdr', schemas[channel.schema_id])
                out.append((channel.topic, record.log_time, record.publish_time,
                            bytes(record.data), fields(decode(record.data))))
    except Exception:  # noqa: BLE001, S110 - the streaming reader stops at the cut
        pass
    return sorted(out, key=lambda m: m[1])


def fields(msg) -> dict:
    if hasattr(msg, '__slots__'):
        return {k: fields(getattr(msg, k)) for k in msg.__slots__}
    if isinstance(msg, (list, tuple)):
        return [fields(x) for x in msg]
    return msg


def check_recovered(path: Path, expected: list) -> None:
    """`path` opens in the seeking reader, rosbags and grass_sim with exactly `expected`."""
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        header, summary = reader.get_header(), reader.get_summary()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        seek = [(c.topic, m.log_time, m.publish_time, bytes(m.data), fields(d))
                for _, c, m, d in reader.iter_decoded_messages(log_time_order=True)]
    assert header.profile == 'ros2'
    assert summary.statistics.message_count == len(expected)
    assert summary.chunk_indexes and all(c.message_index_offsets for c in summary.chunk_indexes)
    for channel in summary.channels.values():
        assert channel.message_encoding == 'cdr'
        assert 'offered_qos_profiles' in channel.metadata
        assert channel.metadata['topic_type_hash'].startswith('RIHS01_')
        assert summary.schemas[channel.schema_id].encoding == 'ros2msg'
    assert metadata['grass_sim.parameters'] == {'yaml': 'a: 1\n'}
    assert 'rosbag2' in metadata
    assert seek == expected
    with AnyReader([path]) as bag:
        assert bag.message_count == len(expected)
        got = sorted(((c.topic, t, bytes(raw)) for c, t, raw in bag.messages()),
                     key=lambda m: m[1])
    assert got == [(m[0], m[1], m[3]) for m in expected]
    contents = open_bag(path)
    assert contents.complete and contents.warnings == []
    assert [(m.topic, m.log_time_ns, m.publish_time_ns, m.data)
            for m in contents.messages] == [m[:4] for m in expected]


@pytest.mark.parametrize('fraction', [0.15, 0.4, 0.77, 0.95, 0.999])
def test_a_cut_recording_is_recovered_with_every_streamable_message(tmp_path, fraction):
    data = write_session(tmp_path / 'full.mcap').read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:int(len(data) * fraction)])
    expected = streamed(cut.read_bytes())
    assert expected, 'the cut keeps at least one chunk'
    with pytest.raises(Exception), open(cut, 'rb') as stream:  # noqa: B017 - the issue:
        list(make_reader(stream).iter_messages())              # the seeking reader refuses
    out = tmp_path / 'out.mcap'
    warnings = []
    report = recover_bag(cut, out, warnings=warnings)
    assert report.messages == len(expected) and report.topics >= 1
    assert not report.input_complete and warnings
    assert report.summary_line().startswith(f'{cut} -> {out}: {len(expected)} messages')
    check_recovered(out, expected)


def test_a_complete_recording_is_copied_unchanged_in_content(tmp_path):
    path = write_session(tmp_path / 'full.mcap')
    report = recover_bag(path, tmp_path / 'copy.mcap')
    assert report.input_complete and report.messages == report.expected_messages
    check_recovered(tmp_path / 'copy.mcap', streamed(path.read_bytes()))


def test_refusals_are_one_line_bag_errors(tmp_path):
    path = write_session(tmp_path / 'full.mcap')
    for dst in (path, tmp_path / '.' / 'full.mcap'):
        with pytest.raises(BagError, match='must be a new file'):
            recover_bag(path, dst)
    os.link(path, tmp_path / 'hard.mcap')
    with pytest.raises(BagError, match='must be a new file'):
        recover_bag(path, tmp_path / 'hard.mcap')
    head = tmp_path / 'head.mcap'
    head.write_bytes(path.read_bytes()[:40])
    with pytest.raises(BagError, match='nothing readable') as err:
        recover_bag(head, tmp_path / 'x.mcap')
    assert '\n' not in str(err.value)
    (tmp_path / 'junk.mcap').write_bytes(b'not a bag at all')
    with pytest.raises(BagError, match='not an MCAP'):
        recover_bag(tmp_path / 'junk.mcap', tmp_path / 'x.mcap')
    with pytest.raises(BagError, match='no such file'):
        recover_bag(tmp_path / 'missing.mcap', tmp_path / 'x.mcap')
    with pytest.raises(BagError, match='directory'):
        recover_bag(tmp_path, tmp_path / 'x.mcap')
    assert not (tmp_path / 'x.mcap').exists() and not (tmp_path / 'x.mcap.partial').exists()


def test_a_recording_killed_with_kill_9_is_recovered(tmp_path):
    path = tmp_path / 'killed.mcap'
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(REPO)!r})
        from grass_sim.io.mcap_writer import SessionWriter
        from grass_sim.io.qos import SENSOR_DATA
        w = SessionWriter({str(path)!r}, chunk_interval_s=0.2)
        w.add_topic('/grass_sim/stats', 'std_msgs/msg/String', [SENSOR_DATA])
        w.add_metadata('grass_sim.parameters', {{'yaml': 'a: 1\\n'}})
        def s(k):
            d = ('{{"k": %d}}' % k).encode() + b'\\x00'
            return b'\\x00\\x01\\x00\\x00' + len(d).to_bytes(4, 'little') + d
        for k in range(80):
            w.write('/grass_sim/stats', s(k), {T0} + k)
        time.sleep(0.6)
        for k in range(80, 120):
            w.write('/grass_sim/stats', s(k), {T0} + k)
        print('ready', flush=True)
        time.sleep(60)
    """)
    assert kill_when_ready(script, REPO) == -signal.SIGKILL
    expected = streamed(path.read_bytes())
    assert len(expected) in (80, 120)
    out = tmp_path / 'recovered.mcap'
    assert recover_bag(path, out).messages == len(expected)
    check_recovered(out, expected)
