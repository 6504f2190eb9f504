# SPDX-License-Identifier: Apache-2.0
"""grass_sim.io.recorder: SessionRecorder files read back with two independent readers.

The `mcap` reader with the `mcap_ros2` decoder and `rosbags` check what rosbag2 needs (profile,
schemas, encodings, QoS metadata, type hashes, Statistics); rclpy's deserializer checks the
CDR of the small messages the recorder encodes itself.
"""

import json
from pathlib import Path
import textwrap

from mcap.reader import make_reader
import numpy as np
import pytest
import yaml

rclpy_serialization = pytest.importorskip('rclpy.serialization')
pytest.importorskip('rosbags')

from bag_support import kill_when_ready, read_mcap  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402, I100, I202
from nav_msgs.msg import OccupancyGrid  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.interfaces import QosDurability, QosReliability  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from grass_sim.core.trampling_map import TramplingMap  # noqa: E402
from grass_sim.errors import GrassSimError  # noqa: E402
from grass_sim.io import (  # noqa: E402
    bag_reader,
    cdr,  # noqa: E402
    qos,
    ros_types,
)
from grass_sim.io.recorder import (  # noqa: E402
    clock_bytes,
    PARAMETERS_METADATA,
    RecorderTopics,
    SessionRecorder,
    string_bytes,
)

serialize_message = rclpy_serialization.serialize_message
deserialize_message = rclpy_serialization.deserialize_message
REPO = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000 * 10**9
POSE = 'geometry_msgs/msg/PoseStamped'
PARAMS_YAML = 'grass_sim:\n  ros__parameters:\n    field.size: [12.0, 12.0]\n'


def _pose(k: int) -> bytes:
    msg = PoseStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(T0 + k * 20_000_000, 10**9)
    msg.header.frame_id = 'map'
    msg.pose.position.x = 0.5 * k
    msg.pose.orientation.w = 1.0
    return serialize_message(msg)


def _grid(k: int) -> TramplingMap:
    data = np.zeros((6, 8), np.int8)
    data[0, :] = -1
    data[2, :k + 1] = 100
    return TramplingMap(data, (-1.0, -0.75), 0.25, k + 1)


def _markers() -> bytes:
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64)
    return cdr.encode_marker_array([
        cdr.MarkerSpec(header=cdr.HeaderSpec(1, 2, 'map'), action=cdr.DELETEALL),
        cdr.MarkerSpec(header=cdr.HeaderSpec(1, 2, 'map'), ns='ground', type=cdr.TRIANGLE_LIST,
                       points=points)])


def _record(path: Path, steps: int = 10) -> dict:
    """A small session under sim time; returns what was written."""
    written = {'inputs': [], 'maps': []}
    with SessionRecorder(path) as rec:
        rec.add_input('/tank/pose', POSE, [qos.SENSOR_DATA])
        rec.record_parameters(PARAMS_YAML, T0)
        for k in range(steps):
            t = T0 + k * 20_000_000
            rec.record_clock(t)
            data = _pose(k)
            rec.record_input('/tank/pose', data, t + 1000, publish_time_ns=t)
            written['inputs'].append((data, t + 1000, t))
            if k % 5 == 0:
                rec.record_map(_grid(k), t, map_load_time_ns=T0)
                written['maps'].append(_grid(k))
            rec.record_markers(_markers(), t)
        rec.record_stats({'steps': steps, 'step_ms': 1.5}, T0 + steps * 20_000_000)
    return written


def test_file_follows_rosbag2_rules(tmp_path):
    path = tmp_path / 'session.mcap'
    _record(path)
    header, summary, metadata, _ = read_mcap(path)
    assert header.profile == 'ros2'
    assert summary.statistics is not None
    assert summary.statistics.message_count == 10 + 10 + 2 + 10 + 1 + 1  # 34
    assert summary.chunk_indexes and all(c.compression == 'zstd' for c in summary.chunk_indexes)
    types = {}
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]  # every channel has a schema
        assert schema.encoding == 'ros2msg'
        assert schema.data.decode() == ros_types.message_definition(schema.name)
        assert channel.message_encoding == 'cdr'
        assert channel.metadata['topic_type_hash'] == ros_types.type_hash(schema.name)
        types[channel.topic] = (schema.name, qos.parse_offered_qos(
            channel.metadata['offered_qos_profiles']))
    assert {t: n for t, (n, _) in types.items()} == {
        '/tank/pose': POSE, '/grass_sim/trampling_map': 'nav_msgs/msg/OccupancyGrid',
        '/grass_sim/markers': 'visualization_msgs/msg/MarkerArray',
        '/grass_sim/stats': 'std_msgs/msg/String', '/grass_sim/parameters': 'std_msgs/msg/String',
        '/clock': 'rosgraph_msgs/msg/Clock'}
    assert types['/grass_sim/trampling_map'][1] == [qos.MAP_LATCHED]
    assert types['/grass_sim/parameters'][1][0]['durability'] == 'transient_local'
    assert types['/clock'][1][0]['reliability'] == 'best_effort'
    assert types['/tank/pose'][1] == [qos.SENSOR_DATA]
    bag_meta = yaml.safe_load(metadata['rosbag2']['serialized_metadata'])
    assert bag_meta['version'] == 9 and bag_meta['message_count'] == 34
    assert metadata[PARAMETERS_METADATA] == {'yaml': PARAMS_YAML}


def test_messages_round_trip_with_mcap_ros2(tmp_path):
    path = tmp_path / 'session.mcap'
    written = _record(path)
    _, _, _, decoded = read_mcap(path)
    by_topic: dict[str, list] = {}
    for _, channel, message, msg in decoded:
        by_topic.setdefault(channel.topic, []).append((message, msg))
    inputs = by_topic['/tank/pose']
    assert [(m.data, m.log_time, m.publish_time) for m, _ in inputs] == written['inputs']
    maps = by_topic['/grass_sim/trampling_map']
    assert len(maps) == len(written['maps'])
    for (message, msg), grid in zip(maps, written['maps']):
        assert (msg.info.width, msg.info.height) == (grid.width, grid.height)
        assert msg.info.resolution == pytest.approx(grid.resolution)
        assert (msg.info.origin.position.x, msg.info.origin.position.y) == grid.origin
        assert msg.header.frame_id == 'map'
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == message.log_time
        assert (msg.info.map_load_time.sec, msg.info.map_load_time.nanosec) == divmod(T0, 10**9)
        assert np.array_equal(np.asarray(msg.data, np.int8).reshape(grid.height, grid.width),
                              grid.data)
    clocks = [msg.clock.sec * 10**9 + msg.clock.nanosec for _, msg in by_topic['/clock']]
    assert clocks == [m.log_time for m, _ in by_topic['/clock']]
    assert clocks == [T0 + k * 20_000_000 for k in range(10)]
    assert json.loads(by_topic['/grass_sim/stats'][0][1].data) == {'step_ms': 1.5, 'steps': 10}
    assert by_topic['/grass_sim/parameters'][0][1].data == PARAMS_YAML
    assert len(by_topic['/grass_sim/markers']) == 10
    assert by_topic['/grass_sim/markers'][0][1].markers[1].ns == 'ground'


def test_rosbags_reads_the_session(tmp_path):
    path = tmp_path / 'session.mcap'
    written = _record(path)
    with AnyReader([path]) as reader:
        assert reader.message_count == 34
        conns = {c.topic: c for c in reader.connections}
        grid_conn = conns['/grass_sim/trampling_map']
        profile = grid_conn.ext.offered_qos_profiles[0]
        assert profile.durability == QosDurability.TRANSIENT_LOCAL
        assert profile.reliability == QosReliability.RELIABLE
        grids = [reader.deserialize(raw, c.msgtype)
                 for c, _, raw in reader.messages([grid_conn])]
        clocks = [reader.deserialize(raw, c.msgtype).clock
                  for c, _, raw in reader.messages([conns['/clock']])]
        params = [reader.deserialize(raw, c.msgtype).data
                  for c, _, raw in reader.messages([conns['/grass_sim/parameters']])]
        raws = [raw for _, _, raw in reader.messages([conns['/tank/pose']])]
    assert [g.info.width for g in grids] == [8, 8]
    assert np.array_equal(grids[-1].data.reshape(6, 8), written['maps'][-1].data)
    assert (clocks[3].sec * 10**9 + clocks[3].nanosec) == T0 + 3 * 20_000_000
    assert params == [PARAMS_YAML]
    assert raws == [d for d, _, _ in written['inputs']]


def test_small_messages_match_rclpy():
    assert string_bytes('héllo {"a": 1}') == serialize_message(String(data='héllo {"a": 1}'))
    msg = Clock()
    msg.clock.sec, msg.clock.nanosec = 1_700_000_123, 456_789
    assert clock_bytes(1_700_000_123 * 10**9 + 456_789) == serialize_message(msg)
    from grass_sim.io.recorder import occupancy_grid_bytes

    grid = _grid(3)
    decoded = deserialize_message(occupancy_grid_bytes(grid, T0 + 5, 'field', T0),
                                  OccupancyGrid)
    assert decoded.header.frame_id == 'field' and decoded.header.stamp.nanosec == 5
    assert list(decoded.data) == grid.data.ravel().tolist()


def test_marker_rate_limit_and_off(tmp_path):
    with SessionRecorder(tmp_path / 'a.mcap', marker_period_s=0.5) as rec:
        written = [rec.record_markers(_markers(), T0 + k * 100_000_000) for k in range(20)]
        assert written == [k % 5 == 0 for k in range(20)]
        assert rec.record_markers(_markers(), T0)  # time went back (a loop): restart
        assert rec.counts['markers'] == 5
    with SessionRecorder(tmp_path / 'b.mcap', marker_period_s=None,
                         topics=RecorderTopics.for_node('/ns/sim')) as rec:
        assert not rec.record_markers(_markers(), T0)
        rec.record_map(_grid(0), T0)
    with open(tmp_path / 'b.mcap', 'rb') as stream:
        topics = {c.topic for c in make_reader(stream).get_summary().channels.values()}
    assert topics == {'/ns/sim/trampling_map'}  # outputs appear when first written


def test_errors_are_clear(tmp_path):
    with pytest.raises(GrassSimError, match='cannot create the recording'):
        SessionRecorder(tmp_path / 'no' / 'such' / 'dir.mcap')
    with pytest.raises(GrassSimError, match='marker_period_s'):
        SessionRecorder(tmp_path / 'x.mcap', marker_period_s=-1.0)
    rec = SessionRecorder(tmp_path / 'y.mcap')
    with pytest.raises(GrassSimError, match='was not added'):
        rec.record_input('/nope', b'', T0)
    with pytest.raises(GrassSimError, match='unknown ROS type'):
        rec.add_input('/bar', 'nope_msgs/msg/Nope')
    rec.finish()
    rec.finish()
    with pytest.raises(GrassSimError, match='after finish'):
        rec.record_map(_grid(0), T0)


def test_kill_9_leaves_a_readable_file(tmp_path):
    path = tmp_path / 'killed.mcap'
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(REPO)!r})
        import numpy as np
        from grass_sim.io.recorder import SessionRecorder
        from grass_sim.core.trampling_map import TramplingMap
        rec = SessionRecorder({str(path)!r}, chunk_interval_s=0.3)
        rec.record_parameters('a: 1', {T0})
        for k in range(50):
            rec.record_map(TramplingMap(np.full((4, 4), k, np.int8), (0.0, 0.0), 0.5),
                           {T0} + k)
        time.sleep(1.0)
        print('ready', flush=True)
        time.sleep(60)
    """)
    kill_when_ready(script, REPO)
    contents = bag_reader.open_bag(path)
    assert not contents.complete
    maps = [m for m in contents.messages if m.topic == '/grass_sim/trampling_map']
    assert len(maps) == 50
    last = deserialize_message(maps[-1].data, OccupancyGrid)
    assert list(last.data) == [49] * 16
