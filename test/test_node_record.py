# SPDX-License-Identifier: Apache-2.0
"""Session recording by GrassSimNode (`record.path`).

In-process: the node records while test publishers drive two vehicles; the file is read back
with the `mcap` reader and `mcap_ros2` decoder (profile, schemas, encodings, QoS and type-hash
metadata, Statistics, the inputs byte for byte, maps, markers, stats, parameters) and opened by
`rosbags`; under `use_sim_time` the log times are sim time, `/clock` is recorded and nothing
is written before the first `/clock`. Subprocess: a node stopped with SIGINT or SIGTERM leaves
a complete file, one killed with `kill -9` a file readable up to its last complete chunk.

Small field (12 m x 12 m, 256 blades per cell, CPU); own ROS domain, localhost only.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import time
from typing import Any, Callable

from bag_support import read_mcap
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import OccupancyGrid, Odometry
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from ros_support import ros_context, spin_for, spin_until
from rosgraph_msgs.msg import Clock
import yaml

from grass_sim.io import qos, ros_types
from grass_sim.io.bag_reader import open_bag
from grass_sim.io.recorder import PARAMETERS_METADATA
from grass_sim.ros.node import GrassSimNode, MAP_QOS

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = 101 + os.getpid() % 49
SMALL = {'field.size': [12.0, 12.0], 'field.blades_per_cell': 256, 'device': 'cpu',
         'map_rate_hz': 5.0, 'marker_rate_hz': 5.0, 'lod.blade_far': 2.0,
         'lod.billboard_far': 3.0, 'lod.ground_near': 4.0, 'lod.ground_far': 6.0,
         'markers.max_blades': 2000}
POSE = 'geometry_msgs/msg/PoseStamped'
ODOM = 'nav_msgs/msg/Odometry'


def overrides(**extra: Any) -> list[Parameter]:
    return [Parameter(k, value=v) for k, v in {**SMALL, **extra}.items()]


@pytest.fixture(scope='module')
def context():
    yield from ros_context(DOMAIN_ID)


class Spinner:
    """A probe node and an executor (with the node under test, if any); bounded spins."""

    count = 0

    def __init__(self, context, node: rclpy.node.Node | None = None) -> None:
        Spinner.count += 1
        self.probe = rclpy.create_node(f'record_probe{Spinner.count}', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.probe)
        if node is not None:
            self.executor.add_node(node)

    def spin_for(self, seconds: float) -> None:
        spin_for(self.executor, seconds)

    def spin_until(self, done: Callable[[], bool], timeout: float) -> bool:
        return spin_until(self.executor, done, timeout)

    def close(self) -> None:
        self.executor.shutdown()
        self.probe.destroy_node()


def pose_msg(x: float, y: float, yaw: float, stamp: Time) -> PoseStamped:
    msg = PoseStamped()
    msg.header.frame_id, msg.header.stamp = 'map', stamp
    msg.pose.position.x, msg.pose.position.y = x, y
    msg.pose.orientation.z, msg.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
    return msg


def odom_msg(x: float, y: float, stamp: Time) -> Odometry:
    msg = Odometry()
    msg.header.frame_id, msg.header.stamp, msg.child_frame_id = 'map', stamp, 'rover'
    msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
    msg.pose.pose.orientation.z = msg.pose.pose.orientation.w = math.sqrt(0.5)
    msg.twist.twist.linear.x = 4.0
    return msg


def by_topic(decoded) -> dict[str, list]:
    topics: dict[str, list] = {}
    for _, channel, message, msg in decoded:
        topics.setdefault(channel.topic, []).append((message, msg))
    return topics


# ---- in process, wall time ------------------------------------------------------------------

@pytest.fixture(scope='module')
def session(context, tmp_path_factory):
    """A recorded session: the tank (PoseStamped) and the rover (Odometry) for 1.5 s."""
    path = tmp_path_factory.mktemp('record') / 'out' / 'session.mcap'   # folder made too
    t_start = time.time_ns()
    node = GrassSimNode(context=context, parameter_overrides=overrides(
        **{'record.path': str(path), 'record.marker_rate_hz': 2.0, 'vehicles': ['tank', 'rover'],
           'vehicles.tank.scale': [0.5, 0.5, 0.5], 'vehicles.rover.type': 'Odometry',
           'vehicles.rover.qos': 'reliable', 'vehicles.rover.scale': [0.3, 0.3, 0.3]}))
    h = Spinner(context, node)
    tank = h.probe.create_publisher(PoseStamped, '/tank/pose', 10)
    rover = h.probe.create_publisher(Odometry, '/rover/pose', 10)
    assert h.spin_until(lambda: tank.get_subscription_count() and
                        rover.get_subscription_count(), 5.0)
    sent: dict[str, list[bytes]] = {'/tank/pose': [], '/rover/pose': []}
    for k in range(75):                                   # 1.5 s at 50 Hz
        stamp = node.get_clock().now().to_msg()
        for topic, pub, msg in (('/tank/pose', tank, pose_msg(-4.0 + 0.08 * k, 2.0, 0.0, stamp)),
                                ('/rover/pose', rover, odom_msg(-2.0, -4.0 + 0.08 * k, stamp))):
            data = serialize_message(msg)
            pub.publish(data)                 # these exact bytes go on the wire
            sent[topic].append(data)
        h.spin_for(0.02)
    h.spin_for(1.2)                                       # stats at 1 Hz, the last map
    stats = node.stats()
    h.close()
    node.destroy_node()
    # The end of the session is when the node is gone: a step queued for the last pose may
    # still publish (and record) a map while it shuts down.
    t_end = time.time_ns()
    assert node.recording.recorder.finished
    return path, sent, (t_start, t_end), stats


def test_file_follows_the_rosbag2_rules(session) -> None:
    path, _, _, _ = session
    header, summary, metadata, _ = read_mcap(path)
    assert header.profile == 'ros2'
    assert summary.statistics is not None and summary.statistics.message_count > 100
    assert summary.chunk_indexes and all(c.compression == 'zstd'
                                         for c in summary.chunk_indexes)
    types = {}
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        assert schema.encoding == 'ros2msg'
        assert schema.data.decode() == ros_types.message_definition(schema.name)
        assert channel.message_encoding == 'cdr'
        assert channel.metadata['topic_type_hash'] == ros_types.type_hash(schema.name)
        profiles = qos.parse_offered_qos(channel.metadata['offered_qos_profiles'])
        assert profiles, channel.topic
        types[channel.topic] = (schema.name, profiles)
    assert {t: n for t, (n, _) in types.items()} == {
        '/tank/pose': POSE, '/rover/pose': ODOM,
        '/grass_sim/trampling_map': 'nav_msgs/msg/OccupancyGrid',
        '/grass_sim/local_trampling_map': 'nav_msgs/msg/OccupancyGrid',
        '/grass_sim/damage_map': 'nav_msgs/msg/OccupancyGrid',
        '/grass_sim/track_age_map': 'nav_msgs/msg/OccupancyGrid',
        '/grass_sim/markers': 'visualization_msgs/msg/MarkerArray',
        '/grass_sim/stats': 'std_msgs/msg/String',
        '/grass_sim/parameters': 'std_msgs/msg/String'}        # no /clock on wall time
    assert types['/tank/pose'][1][0]['reliability'] == 'reliable'    # the test publisher's
    assert types['/grass_sim/trampling_map'][1] == [qos.MAP_LATCHED]
    assert types['/grass_sim/damage_map'][1] == types['/grass_sim/track_age_map'][1] == [
        qos.MAP_LATCHED]
    local = types['/grass_sim/local_trampling_map'][1]
    assert [(p['reliability'], p['durability'], p['depth']) for p in local] == [
        ('reliable', 'volatile', 1)]
    assert PARAMETERS_METADATA in metadata and 'rosbag2' in metadata


def test_inputs_are_recorded_as_received(session) -> None:
    path, sent, (t_start, t_end), stats = session
    topics = by_topic(read_mcap(path)[3])
    for topic, kind in (('/tank/pose', PoseStamped), ('/rover/pose', Odometry)):
        recorded = topics[topic]
        data = [m.data for m, _ in recorded]
        assert len(data) >= 0.8 * len(sent[topic]), (topic, len(data))
        positions = [sent[topic].index(d) for d in data]      # each byte-identical to one sent
        assert positions == sorted(positions)                  # in order
        name = topic.split('/')[1]
        assert len(data) == stats['vehicles'][name]['received']
        for message, msg in recorded:
            original = rclpy.serialization.deserialize_message(message.data, kind)
            assert msg.header.stamp.sec == original.header.stamp.sec
            assert msg.header.stamp.nanosec == original.header.stamp.nanosec
            pose = msg.pose.pose if kind is Odometry else msg.pose
            assert math.isfinite(pose.position.x) and msg.header.frame_id == 'map'
            assert t_start <= message.publish_time <= message.log_time <= t_end
    rover = topics['/rover/pose'][-1][1]
    assert rover.twist.twist.linear.x == 4.0 and rover.child_frame_id == 'rover'


def test_outputs_and_parameters_are_recorded(session) -> None:
    path, _, (t_start, t_end), _ = session
    _, _, metadata, decoded = read_mcap(path)
    topics = by_topic(decoded)
    maps = topics['/grass_sim/trampling_map']
    assert len(maps) >= 5
    for message, grid in maps:
        stamp = grid.header.stamp.sec * 10**9 + grid.header.stamp.nanosec
        assert stamp == message.log_time and t_start <= stamp <= t_end
    last = np.asarray(maps[-1][1].data, np.int8)
    assert last.max() >= 25                                   # trampled
    # The damage and track age maps, recorded as published: on the trampling map's grid,
    # the track touched within the 1.5 s session (0 whole hours old), the rest never (-1).
    damage, age = topics['/grass_sim/damage_map'], topics['/grass_sim/track_age_map']
    assert len(damage) == len(age) >= 2
    for message, grid in damage + age:
        stamp = grid.header.stamp.sec * 10**9 + grid.header.stamp.nanosec
        assert stamp == message.log_time and t_start <= stamp <= t_end
    _, final = maps[-1]
    for _, grid in (damage[-1], age[-1]):
        assert (grid.info.width, grid.info.height) == (final.info.width, final.info.height)
        assert grid.info.origin.position.x == final.info.origin.position.x
    ages = np.asarray(age[-1][1].data, np.int8)
    assert set(np.unique(ages)) == {-1, 0} and (ages == 0).sum() > 50
    stats = [json.loads(msg.data) for _, msg in topics['/grass_sim/stats']]
    assert len(stats) >= 2 and stats[-1]['steps'] > 10    # it steps (a speed is no test)
    times = [m.log_time for m, _ in topics['/grass_sim/markers']]
    assert len(times) >= 2 and min(np.diff(times)) >= 0.45e9          # record.marker_rate_hz
    # The recording's own update stream: a full refresh first; replayed in order as RViz
    # applies it (per (ns, id)), it draws every layer.
    recorded = [msg for _, msg in topics['/grass_sim/markers']]
    assert recorded[0].markers[0].action == 3                         # DELETEALL
    scene: dict = {}
    for msg in recorded:
        for m in msg.markers:
            if m.action == 3:
                scene.clear()
            elif m.action == 2:
                scene.pop((m.ns, m.id), None)
            else:
                scene[(m.ns, m.id)] = m
    assert {ns for ns, _ in scene} >= {'blades', 'ground', 'vehicles'}
    (message, params), = topics['/grass_sim/parameters']
    assert message.log_time <= min(m.log_time for m, _ in maps)    # written first
    values = yaml.safe_load(params.data)['/grass_sim']['ros__parameters']
    assert values['field.size'] == [12.0, 12.0] and values['use_sim_time'] is False
    assert values['record.path'] == str(path) and values['vehicles'] == ['tank', 'rover']
    assert metadata[PARAMETERS_METADATA]['yaml'] == params.data


def test_rosbags_opens_the_recording(session) -> None:
    rosbags = pytest.importorskip('rosbags.highlevel')
    path, sent, _, _ = session
    with rosbags.AnyReader([path]) as reader:
        conns = {c.topic: c for c in reader.connections}
        raws = [raw for _, _, raw in reader.messages([conns['/tank/pose']])]
        grids = [reader.deserialize(raw, c.msgtype)
                 for c, _, raw in reader.messages([conns['/grass_sim/trampling_map']])]
        assert reader.message_count == sum(1 for _ in reader.messages())
    assert raws and all(r in sent['/tank/pose'] for r in raws)
    assert grids[-1].info.width == 48 and grids[-1].data.max() >= 25


# ---- in process, sim time -------------------------------------------------------------------

def test_write_errors_and_a_full_backlog_are_counted_and_the_file_stays_readable(
        context, tmp_path, monkeypatch) -> None:
    """A failing write (disk full) and a writer too far behind drop those messages only: they
    are counted in the stats' `record_errors`, the node goes on, the file closes readable."""
    import grass_sim.ros.recording as recording_module

    path = tmp_path / 'errors.mcap'
    node = GrassSimNode(context=context, namespace='/recerr', parameter_overrides=overrides(
        **{'record.path': str(path), 'record.markers': False}))
    h = Spinner(context, node)
    rec = node.recording

    full = [True]
    record_map = rec.recorder.record_map

    def disk_full(*args, **kwargs):
        # Map writes still queued when the disk is "freed" go through: the writer thread may
        # run them after the patch is gone, and they must not count as failures then.
        if full[0]:
            raise OSError(28, 'No space left on device')
        return record_map(*args, **kwargs)

    try:
        tank = h.probe.create_publisher(PoseStamped, '/recerr/tank/pose', 10)
        assert h.spin_until(lambda: tank.get_subscription_count() > 0, 5.0)
        with monkeypatch.context() as patch:
            patch.setattr(rec.recorder, 'record_map', disk_full)
            for k in range(25):
                tank.publish(pose_msg(-4.0 + 0.1 * k, 0.0, 0.0,
                                      node.get_clock().now().to_msg()))
                h.spin_for(0.02)
            assert h.spin_until(lambda: rec.errors >= 1, 5.0)
            full[0] = False
            h.spin_for(0.2)                  # a failing write in progress finishes
        failed = rec.errors
        with monkeypatch.context() as patch:
            patch.setattr(recording_module, 'RECORD_BACKLOG_BYTES', 0)
            rec.stats('{"backlog_probe": 1}')
        assert rec.errors == failed + 1
        for k in range(25):
            tank.publish(pose_msg(-1.5 + 0.1 * k, 0.0, 0.0, node.get_clock().now().to_msg()))
            h.spin_for(0.02)
        assert h.spin_until(lambda: node.stats()['record_errors'] >= failed + 1, 5.0)
    finally:
        h.close()
        node.destroy_node()
    _, summary, _, decoded = read_mcap(path)
    topics = by_topic(decoded)
    assert summary.statistics is not None
    assert len(topics['/recerr/tank/pose']) >= 40                 # inputs kept all along
    assert topics.get('/recerr/grass_sim/trampling_map'), 'maps after the disk came back'
    assert not any(b'backlog_probe' in bytes(m.data) for m, _ in topics.get(
        '/recerr/grass_sim/stats', []))


def test_disk_full_stops_the_recording_cleanly_and_counts_the_lost_messages(
        context, tmp_path, monkeypatch) -> None:
    """The file system fills up under the node's SessionWriter: no exception from any thread,
    the lost messages are in `record_errors`, and the file closes with summary and footer
    holding every message of the chunks written before."""
    import threading

    from mcap.reader import make_reader

    caught = []
    monkeypatch.setattr(threading, 'excepthook', lambda args: caught.append(args.exc_value))
    path = tmp_path / 'full.mcap'
    node = GrassSimNode(context=context, namespace='/recfull', parameter_overrides=overrides(
        **{'record.path': str(path), 'record.markers': False}))
    h = Spinner(context, node)
    writer = node.recording.recorder.writer
    try:
        tank = h.probe.create_publisher(PoseStamped, '/recfull/tank/pose', 10)
        assert h.spin_until(lambda: tank.get_subscription_count() > 0, 5.0)
        for k in range(15):
            tank.publish(pose_msg(-4.0 + 0.1 * k, 0.0, 0.0, node.get_clock().now().to_msg()))
            h.spin_for(0.02)
        assert h.spin_until(lambda: writer.message_count >= 15, 5.0)
        writer.close_chunk()
        guarded = writer._file
        real = guarded._raw

        class Full:
            def write(self, data):
                raise OSError(28, 'No space left on device')

            def __getattr__(self, name):
                return getattr(real, name)

        guarded._raw = Full()
        for k in range(15):
            tank.publish(pose_msg(-2.0 + 0.1 * k, 0.0, 0.0, node.get_clock().now().to_msg()))
            h.spin_for(0.05)
        assert h.spin_until(lambda: writer.write_error is not None, 10.0)
        guarded._raw = real                                       # space freed before close
        assert h.spin_until(lambda: node.stats()['record_errors'] >= 1, 5.0)
        kept = writer.message_count
    finally:
        h.close()
        node.destroy_node()
    assert caught == []
    assert writer.lost_messages >= 1
    with open(path, 'rb') as stream:
        reader = make_reader(stream)
        assert reader.get_summary().statistics.message_count == kept
        poses = [m for _, c, m in reader.iter_messages() if c.topic == '/recfull/tank/pose']
    assert len(poses) >= 15


def test_sim_time_recording_logs_sim_time_and_clock(context, tmp_path) -> None:
    path = tmp_path / 'sim.mcap'
    node = GrassSimNode(context=context, namespace='/simrec', parameter_overrides=overrides(
        **{'record.path': str(path), 'use_sim_time': True, 'record.marker_rate_hz': 0.0}))
    h = Spinner(context, node)
    try:
        clock = h.probe.create_publisher(Clock, '/clock', 10)
        tank = h.probe.create_publisher(PoseStamped, '/simrec/tank/pose', 10)
        assert h.spin_until(lambda: tank.get_subscription_count() > 0, 5.0)
        tank.publish(pose_msg(-4.0, 0.0, 0.0, Time(sec=99)))   # clock still 0: not recorded
        h.spin_for(0.2)
        t0 = 100 * 10**9
        for k in range(60):
            t = t0 + k * 20_000_000
            clock.publish(Clock(clock=Time(sec=t // 10**9, nanosec=t % 10**9)))
            h.spin_for(0.005)
            tank.publish(pose_msg(-4.0 + 0.1 * k, 0.0, 0.0,
                                  Time(sec=t // 10**9, nanosec=t % 10**9)))
            h.spin_for(0.015)
    finally:
        h.close()
        node.destroy_node()
    _, summary, _, decoded = read_mcap(path)
    topics = by_topic(decoded)
    assert summary.statistics is not None
    assert all(m.log_time >= t0 for _, _, m, _ in decoded)        # nothing at clock 0
    clocks = [msg.clock.sec * 10**9 + msg.clock.nanosec for _, msg in topics['/clock']]
    assert len(clocks) >= 30 and clocks == [m.log_time for m, _ in topics['/clock']]
    inputs = topics['/simrec/tank/pose']
    assert 30 <= len(inputs) <= 60
    for message, msg in inputs:                  # logged at the node clock: sim time
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        assert t0 <= message.log_time <= t0 + 1_300_000_000
        assert abs(message.log_time - stamp) <= 100_000_000
    assert '/simrec/grass_sim/trampling_map' in topics
    assert len(topics['/simrec/grass_sim/markers']) >= 1      # 0 Hz: every published one


# ---- a node process, stopped and killed -----------------------------------------------------

def start_node(tmp_path: Path, namespace: str) -> tuple[subprocess.Popen, Path]:
    path = tmp_path / f'{namespace}.mcap'
    args = [sys.executable, '-m', 'grass_sim.ros.node', '--ros-args', '-r',
            f'__ns:=/{namespace}']
    values = {**SMALL, 'record.path': str(path), 'map_rate_hz': 10.0,
              'vehicles.tank.qos': 'reliable'}
    for name, value in values.items():
        text = json.dumps(value) if not isinstance(value, str) else value
        args += ['-p', f'{name}:={text}']
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get('PYTHONPATH', ''))
    proc = subprocess.Popen(args, env=env, cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    return proc, path


def drive_node(context, namespace: str, proc: subprocess.Popen) -> int:
    """Wait for the node's map, send 1 s of tank poses, wait 1.5 s; the poses sent."""
    h = Spinner(context)
    try:
        got: list = []
        h.probe.create_subscription(OccupancyGrid, f'/{namespace}/grass_sim/trampling_map',
                                    got.append, MAP_QOS)
        tank = h.probe.create_publisher(PoseStamped, f'/{namespace}/tank/pose', 10)
        ready = h.spin_until(lambda: got and tank.get_subscription_count() > 0
                             or proc.poll() is not None, 60.0)
        assert ready and proc.poll() is None, proc.stderr.read() if proc.poll() else 'no map'
        for k in range(50):
            stamp = h.probe.get_clock().now().to_msg()
            tank.publish(pose_msg(-4.0 + 0.1 * k, 0.0, 0.0, stamp))
            h.spin_for(0.02)
        h.spin_for(1.5)                          # > 1 s: the chunk holding the poses closed
        return 50
    finally:
        h.close()


@pytest.fixture
def stopped(request, context, tmp_path):
    procs = []

    def start(namespace: str):
        proc, path = start_node(tmp_path, namespace)
        procs.append(proc)
        return proc, path
    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['int', 'term'])
def test_sigint_and_sigterm_leave_a_complete_file(context, stopped, signum) -> None:
    namespace = f'sig{signum}'
    proc, path = stopped(namespace)
    drive_node(context, namespace, proc)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert 'Traceback' not in err and 'recorded' in err
    _, summary, _, decoded = read_mcap(path)
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(decoded)
    topics = by_topic(decoded)
    assert len(topics[f'/{namespace}/tank/pose']) >= 35            # of 50 sent
    outputs = ('trampling_map', 'stats', 'parameters')
    assert {f'/{namespace}/grass_sim/{name}' for name in outputs} <= set(topics)
    contents = open_bag(path)
    assert contents.complete and not contents.warnings


def test_kill_9_leaves_a_file_readable_to_its_last_chunk(context, stopped) -> None:
    proc, path = stopped('killed')
    drive_node(context, 'killed', proc)
    killed_at = time.time_ns()
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=10)
    contents = open_bag(path)
    assert not contents.complete and contents.warnings          # no summary, no footer
    topics: dict[str, list] = {}
    for m in contents.messages:
        topics.setdefault(m.topic, []).append(m)
    assert len(topics['/killed/tank/pose']) >= 35    # of 50, sent before the last chunk
    assert '/killed/grass_sim/parameters' in topics and '/killed/grass_sim/trampling_map' in topics
    for m in topics['/killed/tank/pose']:
        rclpy.serialization.deserialize_message(m.data, PoseStamped)   # intact
    assert killed_at - max(m.log_time_ns for m in contents.messages) < 2.5e9
