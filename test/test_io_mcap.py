# SPDX-License-Identifier: Apache-2.0
"""grass_sim.io writing side: message definitions, type hashes, QoS YAML and SessionWriter.

rclpy (`rclpy.serialization`, the message classes) and rosbags serve as independent decoders
and hashers; grass_sim.io itself uses neither.
"""

from pathlib import Path
import signal
import sys
import textwrap
import threading
import time

from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from mcap.writer import Writer
from mcap_ros2._dynamic import generate_dynamic
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
import yaml

rclpy_serialization = pytest.importorskip('rclpy.serialization')
rosbags_typesys = pytest.importorskip('rosbags.typesys')

from bag_support import kill_when_ready, load_make_bags  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402, I100, I202
from nav_msgs.msg import Odometry  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.interfaces import QosDurability, QosHistory, QosReliability  # noqa: E402
from rosbags.rosbag2 import Reader as RosbagsReader  # noqa: E402
from rosbags.rosbag2.metadata import parse_qos as rosbags_parse_qos  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from grass_sim.errors import GrassSimError  # noqa: E402
from grass_sim.io import bag_reader, qos, ros_types  # noqa: E402
from grass_sim.io.mcap_writer import LIBRARY, SessionWriter, write_metadata_yaml  # noqa: E402

serialize_message = rclpy_serialization.serialize_message
deserialize_message = rclpy_serialization.deserialize_message
REPO = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000 * 10**9
DELIM = '\n' + '=' * 80 + '\n'
POSE = 'geometry_msgs/msg/PoseStamped'
ODOM = 'nav_msgs/msg/Odometry'


def _share_text(type_name: str) -> str:
    package, _, name = ros_types.split_type_name(type_name)
    return (Path(sys.prefix) / 'share' / package / 'msg' / f'{name}.msg').read_text()


def _pose(k: int) -> PoseStamped:
    msg = PoseStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(T0 + k * 20_000_000, 10**9)
    msg.header.frame_id = 'map'
    msg.pose.position.x, msg.pose.position.y = 0.5 * k, -0.25 * k
    msg.pose.orientation.z, msg.pose.orientation.w = 0.6, 0.8
    return msg


def _odom(k: int) -> Odometry:
    msg = Odometry()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(T0 + k * 20_000_000, 10**9)
    msg.header.frame_id, msg.child_frame_id = 'map', 'rover/base_link'
    msg.pose.pose.position.x = float(k)
    msg.pose.pose.orientation.w = 1.0
    msg.pose.covariance = [float(i) for i in range(36)]
    msg.twist.twist.linear.x = 2.0
    msg.twist.twist.angular.z = 0.1 * k
    return msg


def as_dict(msg):
    """Nested plain values of an rclpy, mcap_ros2 or rosbags message, for comparison."""
    if hasattr(msg, 'get_fields_and_field_types'):
        return {k: as_dict(getattr(msg, k)) for k in msg.get_fields_and_field_types()}
    if isinstance(msg, (list, tuple, np.ndarray)) or type(msg).__name__ == 'array':
        return [as_dict(x) for x in msg]
    if hasattr(msg, '__slots__') and hasattr(msg, '_type'):  # mcap_ros2 dynamic classes
        return {k: as_dict(getattr(msg, k)) for k in msg.__slots__}
    if hasattr(msg, '__msgtype__'):  # rosbags dataclasses
        return {k: as_dict(getattr(msg, k)) for k in msg.__dataclass_fields__
                if k != '__msgtype__'}
    if isinstance(msg, (float, np.floating)):
        return float(msg)
    if isinstance(msg, (int, np.integer)):
        return int(msg)
    return msg


def _write_session(path: Path, n: int = 20, **kwargs) -> dict[str, list[bytes]]:
    written: dict[str, list[bytes]] = {'/tank/pose': [], '/rover/odom': [], '/chatter': []}
    with SessionWriter(path, **kwargs) as writer:
        writer.add_topic('/tank/pose', POSE, [qos.SENSOR_DATA])
        writer.add_topic('/rover/odom', ODOM, [qos.RELIABLE_VOLATILE(10)])
        writer.add_topic('/chatter', 'std_msgs/msg/String', [qos.MAP_LATCHED])
        for k in range(n):
            t = T0 + k * 20_000_000
            for topic, msg in (('/tank/pose', _pose(k)), ('/rover/odom', _odom(k))):
                data = serialize_message(msg)
                writer.write(topic, data, t, publish_time_ns=t - 1000)
                written[topic].append(data)
        data = serialize_message(String(data='hello'))
        writer.write('/chatter', data, T0)
        written['/chatter'].append(data)
    return written


def _stream_messages(data: bytes) -> list[Message]:
    """Messages a streaming reader finds in possibly unfinished MCAP bytes."""
    import io
    found = []
    try:
        for record in StreamReader(io.BytesIO(data)).records:
            if isinstance(record, Message):
                found.append(record)
    except EndOfFile:
        pass
    return found


# -- message definitions and type hashes ----------------------------------------------------


def test_message_definition_is_rosbag2_concatenation():
    text = ros_types.message_definition(POSE)
    blocks = text.split(DELIM)
    assert blocks[0] == _share_text(POSE)
    names = [b.split('\n', 1)[0] for b in blocks[1:]]
    # sorted dependencies, depth first, spelled as the field types are (rosbag2, rosbags)
    assert names == ['MSG: geometry_msgs/Pose', 'MSG: geometry_msgs/Point',
                     'MSG: geometry_msgs/Quaternion', 'MSG: std_msgs/Header',
                     'MSG: builtin_interfaces/Time']
    for block in blocks[1:]:
        head, body = block.split('\n', 1)
        assert body == _share_text(head[len('MSG: '):])
    assert ros_types.message_definition('geometry_msgs/PoseStamped') == text


def test_message_definition_dedups_dependencies():
    text = ros_types.message_definition(ODOM)
    names = [b.split('\n', 1)[0][len('MSG: '):] for b in text.split(DELIM)[1:]]
    assert names == [
        'geometry_msgs/PoseWithCovariance', 'geometry_msgs/Pose', 'geometry_msgs/Point',
        'geometry_msgs/Quaternion', 'geometry_msgs/TwistWithCovariance', 'geometry_msgs/Twist',
        'geometry_msgs/Vector3', 'std_msgs/Header', 'builtin_interfaces/Time']


@pytest.mark.parametrize('type_name', [
    POSE, ODOM, 'nav_msgs/msg/OccupancyGrid', 'visualization_msgs/msg/MarkerArray',
    'sensor_msgs/msg/PointCloud2', 'rosgraph_msgs/msg/Clock'])
def test_message_definition_parses_in_mcap_ros2_and_rosbags(type_name):
    text = ros_types.message_definition(type_name)
    assert type_name in generate_dynamic(type_name, text)
    types = rosbags_typesys.get_types_from_msg(text.split(DELIM)[0], type_name)
    for block in text.split(DELIM)[1:]:
        head, body = block.split('\n', 1)
        types.update(rosbags_typesys.get_types_from_msg(body, head[len('MSG: '):]))
    store = rosbags_typesys.get_typestore(rosbags_typesys.Stores.EMPTY)
    store.register(types)
    # rosbags hashes the definition we built; it must equal the installed RIHS01 hash.
    assert store.hash_rihs01(type_name) == ros_types.type_hash(type_name)


def test_definition_decodes_rclpy_bytes():
    data = serialize_message(_odom(7))
    decoded = generate_dynamic(ODOM, ros_types.message_definition(ODOM))[ODOM](data)
    assert as_dict(decoded) == as_dict(deserialize_message(data, Odometry))


def test_type_hash_matches_rosbags_jazzy_store():
    store = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_JAZZY)
    for type_name in (POSE, ODOM, 'std_msgs/msg/String'):
        assert ros_types.type_hash(type_name) == store.hash_rihs01(type_name)
    assert ros_types.type_hash('geometry_msgs/PoseStamped').startswith('RIHS01_')


@pytest.mark.parametrize('call', [ros_types.message_definition, ros_types.type_hash])
def test_unknown_types_raise_grass_sim_error(call):
    with pytest.raises(GrassSimError, match='nope_msgs'):
        call('nope_msgs/msg/Nope')
    with pytest.raises(GrassSimError, match='not a ROS 2 type name'):
        call('PoseStamped')


def test_ament_prefix_path_is_searched_first(tmp_path, monkeypatch):
    msg_dir = tmp_path / 'share' / 'zz_test_msgs' / 'msg'
    msg_dir.mkdir(parents=True)
    (msg_dir / 'Thing.msg').write_text('std_msgs/Header header\nThingPart part\n')
    (msg_dir / 'ThingPart.msg').write_text('float64 x\n')
    (msg_dir / 'Thing.json').write_text(
        '{"type_hashes": [{"type_name": "zz_test_msgs/msg/Thing", "hash_string": "RIHS01_ab"}]}')
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    assert ros_types.share_dirs()[0] == tmp_path / 'share'
    text = ros_types.message_definition('zz_test_msgs/msg/Thing')
    assert '\nMSG: zz_test_msgs/ThingPart\nfloat64 x\n' in text
    assert '\nMSG: std_msgs/Header\n' in text  # found under sys.prefix
    assert ros_types.type_hash('zz_test_msgs/msg/Thing') == 'RIHS01_ab'


# -- QoS ------------------------------------------------------------------------------------


def test_offered_qos_yaml_is_rosbag2_v9():
    assert qos.offered_qos_yaml([qos.SENSOR_DATA]) == textwrap.dedent("""\
        - history: keep_last
          depth: 5
          reliability: best_effort
          durability: volatile
          deadline:
            sec: 9223372036
            nsec: 854775807
          lifespan:
            sec: 9223372036
            nsec: 854775807
          liveliness: automatic
          liveliness_lease_duration:
            sec: 9223372036
            nsec: 854775807
          avoid_ros_namespace_conventions: false""")
    assert qos.offered_qos_yaml([]) == '[]'


def test_presets():
    assert (qos.MAP_LATCHED['history'], qos.MAP_LATCHED['depth'],
            qos.MAP_LATCHED['reliability'], qos.MAP_LATCHED['durability']) == (
        'keep_last', 1, 'reliable', 'transient_local')
    assert qos.RELIABLE_VOLATILE(7)['depth'] == 7
    assert list(qos.RELIABLE_VOLATILE(7)) == list(qos.KEYS)


def test_rosbags_reads_our_qos_yaml():
    text = qos.offered_qos_yaml([qos.MAP_LATCHED, qos.SENSOR_DATA])
    latched, sensor = rosbags_parse_qos(text)
    assert latched.history == QosHistory.KEEP_LAST and latched.depth == 1
    assert latched.reliability == QosReliability.RELIABLE
    assert latched.durability == QosDurability.TRANSIENT_LOCAL
    assert sensor.reliability == QosReliability.BEST_EFFORT
    assert qos.parse_offered_qos(text) == [qos.MAP_LATCHED, qos.SENSOR_DATA]


def test_parse_offered_qos_reads_v8_integers_and_foxy_infinity():
    v8 = ('- history: 1\n  depth: 3\n  reliability: 2\n  durability: 1\n'
          '  deadline: {sec: 2147483647, nsec: 4294967295}\n  lifespan: {sec: 0, nsec: 0}\n'
          '  liveliness: 1\n  liveliness_lease_duration: {sec: 1, nsec: 5}\n'
          '  avoid_ros_namespace_conventions: false\n')
    (profile,) = qos.parse_offered_qos(v8)
    assert profile['history'] == 'keep_last' and profile['depth'] == 3
    assert profile['reliability'] == 'best_effort'
    assert profile['durability'] == 'transient_local'
    assert profile['deadline'] == qos.duration(qos.INFINITE_NS)
    assert profile['lifespan'] == {'sec': 0, 'nsec': 0}
    assert profile['liveliness_lease_duration'] == {'sec': 1, 'nsec': 5}


@pytest.mark.parametrize('text', [None, '', 'history: [unclosed', '42', '- 1\n- two', '[]',
                                  '- {depth: not_a_number}'])
def test_parse_offered_qos_is_tolerant(text):
    assert qos.parse_offered_qos(text) == []


def test_parse_offered_qos_fills_missing_keys():
    (profile,) = qos.parse_offered_qos('- {reliability: RELIABLE, history: weird}')
    assert profile['reliability'] == 'reliable' and profile['history'] == 'unknown'
    assert list(profile) == list(qos.KEYS)


# -- SessionWriter --------------------------------------------------------------------------


def test_round_trip_mcap_and_rclpy(tmp_path):
    path = tmp_path / 'session.mcap'
    written = _write_session(path)
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        decoded = list(reader.iter_decoded_messages(log_time_order=True))
    assert header.profile == 'ros2'
    assert header.library == LIBRARY
    assert LIBRARY.startswith('grass_sim/0.') and ' mcap/1.' in LIBRARY
    assert summary.statistics.message_count == 41
    assert summary.statistics.chunk_count >= 1
    assert {s.name for s in summary.schemas.values()} == {POSE, ODOM, 'std_msgs/msg/String'}
    assert all(s.encoding == 'ros2msg' for s in summary.schemas.values())
    for schema in summary.schemas.values():
        assert schema.data.decode() == ros_types.message_definition(schema.name)
    for channel in summary.channels.values():
        assert channel.message_encoding == 'cdr'
        assert channel.schema_id in summary.schemas  # every channel has a schema
        assert set(channel.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
        schema = summary.schemas[channel.schema_id]
        assert channel.metadata['topic_type_hash'] == ros_types.type_hash(schema.name)
        assert summary.statistics.channel_message_counts[channel.id] == len(
            written[channel.topic])
    by_topic = {c.topic: c for c in summary.channels.values()}
    assert qos.parse_offered_qos(by_topic['/chatter'].metadata['offered_qos_profiles']) == [
        qos.MAP_LATCHED]
    classes = {POSE: PoseStamped, ODOM: Odometry, 'std_msgs/msg/String': String}
    seen: dict[str, int] = {}
    for schema, channel, message, ros_msg in decoded:
        index = seen.get(channel.topic, 0)
        seen[channel.topic] = index + 1
        assert message.data == written[channel.topic][index]
        reference = deserialize_message(message.data, classes[schema.name])
        assert as_dict(ros_msg) == as_dict(reference)
        if channel.topic != '/chatter':
            assert message.publish_time == message.log_time - 1000


def test_rosbag2_metadata_record(tmp_path):
    path = tmp_path / 'session.mcap'
    _write_session(path, n=5)
    with open(path, 'rb') as stream:
        records = {m.name: m.metadata for m in make_reader(stream).iter_metadata()}
    meta = yaml.safe_load(records['rosbag2']['serialized_metadata'])
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    assert meta['message_count'] == 11 and meta['relative_file_paths'] == ['session.mcap']
    assert meta['starting_time']['nanoseconds_since_epoch'] == T0
    assert meta['duration']['nanoseconds'] == 4 * 20_000_000
    topics = {t['topic_metadata']['name']: t for t in meta['topics_with_message_count']}
    pose = topics['/tank/pose']
    assert pose['message_count'] == 5
    assert pose['topic_metadata']['offered_qos_profiles'] == [qos.SENSOR_DATA]
    assert pose['topic_metadata']['type_description_hash'] == ros_types.type_hash(POSE)


def test_rosbags_reads_single_file(tmp_path):
    path = tmp_path / 'session.mcap'
    written = _write_session(path)
    with AnyReader([path]) as reader:
        assert reader.message_count == 41
        odom = [c for c in reader.connections if c.topic == '/rover/odom']
        assert odom[0].msgtype == ODOM
        assert odom[0].ext.offered_qos_profiles[0].reliability == QosReliability.RELIABLE
        decoded = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(odom)]
    expected = [as_dict(deserialize_message(d, Odometry)) for d in written['/rover/odom']]
    assert [as_dict(m) for m in decoded] == expected


def test_rosbags_reads_directory_with_metadata_yaml(tmp_path):
    bag_dir = tmp_path / 'session'
    bag_dir.mkdir()
    _write_session(bag_dir / 'session_0.mcap', n=10)
    _write_session(bag_dir / 'session_1.mcap', n=4)
    meta = yaml.safe_load(write_metadata_yaml(bag_dir).read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['ros_distro'] == 'jazzy'
    assert meta['relative_file_paths'] == ['session_0.mcap', 'session_1.mcap']
    assert isinstance(
        meta['topics_with_message_count'][0]['topic_metadata']['offered_qos_profiles'], list)
    with RosbagsReader(bag_dir) as reader:
        assert reader.message_count == 21 + 9
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts == {'/tank/pose': 14, '/rover/odom': 14, '/chatter': 2}
        pose = next(c for c in reader.connections if c.topic == '/tank/pose')
        assert pose.ext.offered_qos_profiles[0].reliability == QosReliability.BEST_EFFORT
        assert sum(1 for _ in reader.messages([pose])) == 14
    assert len(bag_reader.open_bag(bag_dir).messages) == 30


def test_add_topic_is_idempotent_and_errors_are_clear(tmp_path):
    writer = SessionWriter(tmp_path / 'x.mcap', chunk_interval_s=None)
    first = writer.add_topic('/a', POSE, [qos.SENSOR_DATA])
    assert writer.add_topic('/a', 'geometry_msgs/PoseStamped', []) == first
    second = writer.add_topic('/b', POSE, [])
    assert second != first
    with pytest.raises(GrassSimError, match='already has type'):
        writer.add_topic('/a', ODOM, [])
    with pytest.raises(GrassSimError, match='unregistered topic /nope'):
        writer.write('/nope', b'', T0)
    with pytest.raises(GrassSimError, match='unknown ROS type'):
        writer.add_topic('/c', 'nope_msgs/msg/Nope', [])
    with pytest.raises(GrassSimError, match='bad QoS profile for /c'):
        writer.add_topic('/c', POSE, [{'depth': -1}])
    writer.write('/a', serialize_message(_pose(0)), T0)
    writer.finish()
    writer.finish()  # idempotent
    with pytest.raises(GrassSimError, match='after finish'):
        writer.write('/a', serialize_message(_pose(1)), T0)
    with pytest.raises(GrassSimError, match='after finish'):
        writer.add_topic('/d', POSE, [])
    with open(tmp_path / 'x.mcap', 'rb') as stream:
        summary = make_reader(stream).get_summary()
    assert len(summary.schemas) == 1 and len(summary.channels) == 2  # one schema per type


def test_mcap_writer_flush_closes_the_chunk(tmp_path):
    """Pins the mcap API SessionWriter relies on: `Writer.flush()` ends the chunk."""
    path = tmp_path / 'raw.mcap'
    with open(path, 'wb') as stream:
        writer = Writer(stream)
        writer.start(profile='ros2')
        schema = writer.register_schema(POSE, 'ros2msg', b'')
        channel = writer.register_channel('/a', 'cdr', schema)
        writer.add_message(channel, T0, b'\x00' * 8, T0)
        assert len(_stream_messages(path.read_bytes())) == 0  # still in the open chunk
        writer.flush()
        assert len(_stream_messages(path.read_bytes())) == 1
        writer.finish()


def test_chunk_is_closed_after_interval_without_finish(tmp_path):
    path = tmp_path / 'live.mcap'
    writer = SessionWriter(path, chunk_interval_s=0.2)
    writer.add_topic('/tank/pose', POSE, [qos.SENSOR_DATA])
    for k in range(20):
        writer.write('/tank/pose', serialize_message(_pose(k)), T0 + k)
    deadline = time.monotonic() + 5.0
    found = []
    while time.monotonic() < deadline and len(found) < 20:
        time.sleep(0.1)
        found = _stream_messages(path.read_bytes())
    assert len(found) == 20, 'the closer thread did not write the chunk in time'
    assert deserialize_message(found[7].data, PoseStamped).pose.position.x == 3.5
    contents = bag_reader.open_bag(path)  # unfinished file: no summary, still readable
    assert len(contents.messages) == 20 and not contents.complete
    writer.finish()
    assert bag_reader.open_bag(path).complete


def test_kill_9_leaves_file_readable_to_last_chunk(tmp_path):
    path = tmp_path / 'killed.mcap'
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(REPO)!r})
        from rclpy.serialization import serialize_message
        from geometry_msgs.msg import PoseStamped
        from grass_sim.io.mcap_writer import SessionWriter
        from grass_sim.io.qos import SENSOR_DATA
        def pose(k):
            m = PoseStamped()
            m.header.frame_id = 'map'
            m.pose.position.x = float(k)
            return serialize_message(m)
        w = SessionWriter({str(path)!r}, chunk_interval_s=0.3)
        w.add_topic('/tank/pose', 'geometry_msgs/msg/PoseStamped', [SENSOR_DATA])
        for k in range(100):
            w.write('/tank/pose', pose(k), {T0} + k)
        time.sleep(1.0)
        for k in range(100, 150):
            w.write('/tank/pose', pose(k), {T0} + k)
        print('ready', flush=True)
        time.sleep(60)
    """)
    assert kill_when_ready(script, REPO) == -signal.SIGKILL
    contents = bag_reader.open_bag(path)
    assert len(contents.messages) in (100, 150)  # the open chunk dies with the process
    assert any('truncated' in w for w in contents.warnings)
    xs = [deserialize_message(m.data, PoseStamped).pose.position.x for m in contents.messages]
    assert xs == [float(k) for k in range(len(xs))]


def test_concurrent_writers_are_serialised(tmp_path):
    path = tmp_path / 'threads.mcap'
    data = serialize_message(_pose(1))
    with SessionWriter(path, chunk_interval_s=0.05, chunk_size=2048) as writer:
        writer.add_topic('/tank/pose', POSE, [qos.SENSOR_DATA])

        def work(base: int) -> None:
            for k in range(300):
                writer.write('/tank/pose', data, T0 + base + k)

        threads = [threading.Thread(target=work, args=(i * 1000,)) for i in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert writer.message_count == 1200
    contents = bag_reader.open_bag(path)
    assert len(contents.messages) == 1200 and contents.complete and not contents.warnings


def test_make_bags_encoder_matches_rclpy():
    make_bags = load_make_bags()
    data = make_bags.encoder(ODOM)(make_bags.odometry(
        T0 + 5, 'map', 'rover/base_link', (1.0, 2.0, 0.0), 0.3, (1.5, 0.0, 0.0), 0.2))
    msg = deserialize_message(data, Odometry)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (T0 // 10**9, 5)
    assert msg.child_frame_id == 'rover/base_link'
    assert msg.pose.pose.position.y == 2.0
    assert msg.pose.pose.orientation.z == pytest.approx(np.sin(0.15))
    assert msg.twist.twist.linear.x == 1.5 and msg.twist.twist.angular.z == 0.2
    assert msg.pose.covariance[0] == 0.01
