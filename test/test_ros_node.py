# SPDX-License-Identifier: Apache-2.0
"""GrassSimNode with in-process publishers and subscribers (one executor, bounded spins).

The field is small (12 m x 12 m, 256 blades per cell, CPU) so the module runs in well under
two minutes. Each module uses its own ROS domain and localhost-only discovery.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
import time
from typing import Any, Callable

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import OccupancyGrid, Odometry
import numpy as np
import pytest
import rclpy
from rclpy.duration import Duration
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from ros_support import spin_for, spin_until
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String
from visualization_msgs.msg import Marker, MarkerArray

from grass_sim.config import EXACT_DEPTH, FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.lod import LodConfig
from grass_sim.errors import ParameterError
from grass_sim.ros import markers, params
from grass_sim.ros.node import GrassSimNode, LOCAL_MAP_QOS, main, MAP_QOS

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = str(1 + os.getpid() % 100)
SPEED = 4.0                      # [m/s]
TANK_Y = 2.0                     # tank drives along +x at this y [m]
ROVER_X = -2.0                   # rover drives along +y at this x [m]
START, END = -4.5, 4.5           # along-track start and end of both paths [m]
MARGIN = 0.5                     # allowed trampling beyond the swept footprint [m]
TRAMPLED = 10                    # map value counted as trampled [%]
CLEARLY = 25                     # every cross-section of a path reaches this somewhere [%]
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def P(name: str, value: Any) -> Parameter:
    """Shorthand for a parameter override."""
    return Parameter(name, value=value)


BLADE_FAR, BILLBOARD_FAR = 2.0, 3.0  # small bands, so that every layer shows [m]
BASE = [P('field.size', [12.0, 12.0]), P('field.blades_per_cell', 256), P('device', 'cpu'),
        P('map_rate_hz', 5.0), P('marker_rate_hz', 5.0), P('lod.blade_far', BLADE_FAR),
        P('lod.billboard_far', BILLBOARD_FAR), P('lod.ground_near', 4.0),
        P('lod.ground_far', 6.0)]
DRAWN = BILLBOARD_FAR + 0.2          # blades are drawn within d2 of the viewpoint [m]
TWO_VEHICLES = BASE + [
    P('vehicles', ['tank', 'rover']), P('vehicles.tank.scale', [0.5, 0.5, 0.5]),
    P('vehicles.rover.type', 'Odometry'), P('vehicles.rover.scale', [0.3, 0.3, 0.3])]


@pytest.fixture(scope='module')
def context():
    """An rclpy context in this module's own domain, localhost only."""
    saved = {k: os.environ.get(k) for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')}
    os.environ['ROS_DOMAIN_ID'] = DOMAIN_ID
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


class Harness:
    """The node under test, a probe node for test publishers/subscribers, one executor."""

    count = 0

    def __init__(self, context, overrides: list[Parameter], namespace: str = '') -> None:
        Harness.count += 1
        self.ns = namespace              # topic prefix, e.g. '/simtime'
        self.node = GrassSimNode(context=context, parameter_overrides=overrides,
                                 namespace=namespace or None)
        self.probe = rclpy.create_node(f'probe{Harness.count}', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)
        self.stats: list[dict] = []
        self.probe.create_subscription(
            String, f'{namespace}/grass_sim/stats',
            lambda m: self.stats.append(json.loads(m.data)),
            RELIABLE)

    def spin_for(self, seconds: float) -> None:
        spin_for(self.executor, seconds)

    def spin_until(self, done: Callable[[], bool], timeout: float = 5.0) -> bool:
        return spin_until(self.executor, done, timeout)

    def receive(self, msg_type, topic: str, qos, done=lambda m: True, timeout: float = 5.0):
        """Subscribe (now), spin until a message satisfying `done` arrives, return it."""
        got: list = []
        sub = self.probe.create_subscription(msg_type, topic, got.append, qos)
        try:
            assert self.spin_until(lambda: any(done(m) for m in got), timeout), \
                f'no suitable message on {topic}'
            return [m for m in got if done(m)][-1]
        finally:
            self.probe.destroy_subscription(sub)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.probe.destroy_node()


def pose_msg(x: float, y: float, yaw: float, stamp: Time, frame: str = 'map') -> PoseStamped:
    msg = PoseStamped()
    msg.header.frame_id, msg.header.stamp = frame, stamp
    msg.pose.position.x, msg.pose.position.y = x, y
    msg.pose.orientation.z, msg.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
    return msg


def odom_msg(x: float, y: float, yaw: float, speed: float, stamp: Time) -> Odometry:
    msg = Odometry()
    msg.header = pose_msg(x, y, yaw, stamp).header
    msg.child_frame_id = 'rover'
    msg.pose.pose = pose_msg(x, y, yaw, stamp).pose
    msg.twist.twist.linear.x = speed          # body frame: forward
    return msg


def drive_two_vehicles(h: Harness) -> float:
    """Tank along +x at y = TANK_Y (PoseStamped), rover along +y at x = ROVER_X (Odometry).

    Returns the along-track position of the last poses [m].
    """
    tank = h.probe.create_publisher(PoseStamped, '/tank/pose', 10)
    rover = h.probe.create_publisher(Odometry, '/rover/pose', 10)
    h.spin_until(lambda: tank.get_subscription_count() and rover.get_subscription_count())
    t0, last, s = time.monotonic(), -1.0, START
    while s < END:
        t = time.monotonic() - t0
        if t - last >= 0.02:
            last, s = t, min(START + SPEED * t, END)
            stamp = h.node.get_clock().now().to_msg()
            tank.publish(pose_msg(s, TANK_Y, 0.0, stamp))
            rover.publish(odom_msg(ROVER_X, s, math.pi / 2, SPEED, stamp))
        h.executor.spin_once(timeout_sec=0.002)
    h.spin_for(0.3)
    return s


@pytest.fixture(scope='module')
def driven(context):
    """A node whose two vehicles have driven their crossing paths once."""
    h = Harness(context, TWO_VEHICLES)
    h.end = drive_two_vehicles(h)
    yield h
    h.close()


def footprint(h: Harness, name: str) -> tuple[float, float, float, float]:
    """(min x, max x, min y, max y) of a vehicle's triangles in its own frame [m]."""
    v = h.node.simulation.vehicle_triangles(name).reshape(-1, 3)
    return float(v[:, 0].min()), float(v[:, 0].max()), float(v[:, 1].min()), float(v[:, 1].max())


def grid_array(msg: OccupancyGrid) -> np.ndarray:
    return np.array(msg.data, dtype=np.int8).reshape(msg.info.height, msg.info.width)


def cell_centers(msg: OccupancyGrid) -> tuple[np.ndarray, np.ndarray]:
    res, o = msg.info.resolution, msg.info.origin.position
    xs = o.x + (np.arange(msg.info.width) + 0.5) * res
    ys = o.y + (np.arange(msg.info.height) + 0.5) * res
    return np.meshgrid(xs, ys)


# ---- parameters and defaults ---------------------------------------------------------------

def test_defaults_equal_config_dataclasses() -> None:
    values = {p.name: p.default for p in params.all_params(['tank'])}
    settings = params.settings_from_values(values)
    assert settings.field == FieldConfig()
    assert settings.solver == SolverConfig()
    assert settings.vehicles[0] == VehicleSpec()
    assert settings.vehicles[0].extra == {'topic': 'tank/pose', 'type': 'PoseStamped',
                                          'qos': 'sensor_data'}
    assert settings.rates == params.Rates(50.0, 2.0, 10.0)
    assert (settings.map_resolution, settings.frame_id, settings.device) == (0.25, 'map', 'auto')
    assert settings.viewpoint.vehicle == 'tank'
    assert settings.lod == LodConfig() and settings.lod_enabled
    assert settings.record == params.Recording('', True, 2.0)


def test_parameter_file_lists_every_parameter_at_its_default() -> None:
    yaml = pytest.importorskip('yaml')
    data = yaml.safe_load((REPO / 'config' / 'grass_sim.yaml').read_text())
    values = data['grass_sim']['ros__parameters']
    assert values.pop('use_sim_time') is False
    expected = {p.name: p.default for p in params.all_params(['tank'])}
    assert set(values) == set(expected)
    for name, default in expected.items():
        assert values[name] == default, name
        assert type(values[name]) is type(default), f'{name}: write floats with a decimal point'
        if isinstance(default, list):
            assert [type(v) for v in values[name]] == [type(v) for v in default], name


def test_descriptors_mark_structural_parameters_read_only() -> None:
    read_only = {p.name for p in params.all_params(['tank']) if p.read_only}
    assert {'field.size', 'field.seed', 'vehicles', 'vehicles.tank.mesh', 'map.resolution',
            'frame_id', 'device'} <= read_only
    assert not read_only & {'precision', 'sim_rate_hz', 'map_rate_hz', 'marker_rate_hz',
                            'propagation.attenuation', 'bending.gain', 'bending.weights'}
    for p in params.all_params(['tank']):
        assert params.descriptor(p).description


def test_default_params_file_falls_back_to_sys_prefix(monkeypatch) -> None:
    import sys

    monkeypatch.delenv('AMENT_PREFIX_PATH', raising=False)
    assert params.package_share_directory() == Path(sys.prefix) / 'share' / 'grass_sim'


@pytest.mark.parametrize('override,error,needle', [
    (P('sim_rate_hz', -5.0), InvalidParameterValueException, 'sim_rate_hz'),
    (P('sim_rate_hz', 50), InvalidParameterTypeException, 'sim_rate_hz'),
    (P('field.blades_per_cell', 100), ParameterError, 'field.blades_per_cell'),
    (P('precision', 'banana'), ParameterError, 'precision'),
    (P('vehicles.tank.type', 'Twist'), ParameterError, 'vehicles.tank.type'),
    (P('vehicles', ['tank', 'bad name']), ParameterError, 'vehicles'),
    (P('device', 'tpu'), ParameterError, 'device'),
    (P('lod.billboard_far', 1.0), ParameterError, 'lod.billboard_far'),
    (P('lod.fov', 0.0), ParameterError, 'lod.fov'),
    (P('lod.ground_far', -1.0), InvalidParameterValueException, 'lod.ground_far'),
    (P('record.marker_rate_hz', -1.0), InvalidParameterValueException, 'record.marker_rate_hz'),
])
def test_invalid_parameters_rejected_at_startup(context, override, error, needle) -> None:
    with pytest.raises(error, match=needle.replace('.', r'\.')):
        GrassSimNode('bad_params', context=context, parameter_overrides=BASE + [override])


def test_main_exits_1_with_a_clear_message(capfd) -> None:
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    code = main(['grass_node', '--ros-args', '-p', 'sim_rate_hz:=-1.0'])
    assert code == 1
    assert 'sim_rate_hz' in capfd.readouterr().err


def test_help_lists_parameters(capsys) -> None:
    assert main(['grass_node', '--help']) == 0
    out = capsys.readouterr().out
    for name in ('field.size', 'vehicles.tank.topic', 'precision', 'lod.blade_far',
                 'record.path', 'markers.max_blades'):
        assert name in out


# ---- the two-vehicle run --------------------------------------------------------------------

def test_late_subscriber_gets_map_trampled_along_both_paths_only(driven: Harness) -> None:
    msg = driven.receive(OccupancyGrid, '/grass_sim/trampling_map', MAP_QOS)
    assert msg.header.frame_id == 'map'
    assert msg.info.resolution == pytest.approx(0.25)
    assert (msg.info.origin.position.x, msg.info.origin.position.y) == (-6.0, -6.0)
    data, (xs, ys) = grid_array(msg), cell_centers(msg)
    assert data.min() >= 0 and data.max() <= 100      # the whole map holds grass

    tx0, tx1, ty0, ty1 = footprint(driven, 'tank')
    rx0, rx1, ry0, ry1 = footprint(driven, 'rover')  # rover frame; it heads +y (yaw 90 deg)
    tank = ((xs >= START + tx0) & (xs <= driven.end + tx1)
            & (ys >= TANK_Y + ty0) & (ys <= TANK_Y + ty1))
    rover = ((xs >= ROVER_X - ry1) & (xs <= ROVER_X - ry0)
             & (ys >= START + rx0) & (ys <= driven.end + rx1))

    def grown(x0, x1, y0, y1):
        return ((xs >= x0 - MARGIN) & (xs <= x1 + MARGIN)
                & (ys >= y0 - MARGIN) & (ys <= y1 + MARGIN))

    allowed = (grown(START + tx0, driven.end + tx1, TANK_Y + ty0, TANK_Y + ty1)
               | grown(ROVER_X - ry1, ROVER_X - ry0, START + rx0, driven.end + rx1))
    outside = (data >= TRAMPLED) & ~allowed
    assert not outside.any(), f'trampled outside the paths at {np.argwhere(outside)[:10]}'
    assert (data[~allowed] == 0).mean() > 0.95

    # Along each path (past the first metre, where the vehicles start from rest), every
    # cross-section is trampled somewhere under the footprint.
    columns = (xs[0] > START + 1.0) & (xs[0] < driven.end)
    assert np.all(np.where(tank, data, 0).max(axis=0)[columns] >= CLEARLY)
    rows = (ys[:, 0] > START + 1.0) & (ys[:, 0] < driven.end)
    assert np.all(np.where(rover, data, 0).max(axis=1)[rows] >= CLEARLY)
    assert (data[tank] >= TRAMPLED).mean() > 0.5
    assert (data[rover] >= TRAMPLED).mean() > 0.5


def _check_marker_array(msg: MarkerArray) -> dict[str, list[Marker]]:
    assert msg.markers[0].action == Marker.DELETEALL
    layers: dict[str, list[Marker]] = {}
    for m in msg.markers[1:]:
        assert m.action == Marker.ADD
        assert m.header.frame_id == 'map'
        layers.setdefault(m.ns, []).append(m)
        n = len(m.points)
        if m.ns == 'vehicles':
            assert m.type == Marker.MESH_RESOURCE and n == 0
            assert m.mesh_resource.startswith('file://')
            continue
        assert n > 0
        if m.type == Marker.LINE_LIST:
            assert n % 2 == 0
        else:
            assert m.type == Marker.TRIANGLE_LIST and n % 3 == 0
        assert len(m.colors) in (0, n)
        xyz = np.array([(p.x, p.y, p.z) for p in m.points])
        rgba = np.array([(c.r, c.g, c.b, c.a) for c in m.colors]).reshape(-1, 4)
        assert np.all(np.isfinite(xyz)) and np.all(np.isfinite(rgba))
        assert np.all((rgba >= 0.0) & (rgba <= 1.0))
        q = m.pose.orientation
        assert math.isclose(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w, 1.0, rel_tol=1e-6)
        if m.ns != 'vehicles':
            assert q.w == 1.0
    return layers


def _full(msg: MarkerArray) -> bool:
    return bool(msg.markers) and msg.markers[0].action == Marker.DELETEALL


def test_marker_array_layers(driven: Harness) -> None:
    # A late joiner gets a full refresh (DELETEALL, then every tile) within markers.refresh_s.
    first = driven.receive(MarkerArray, '/grass_sim/markers', RELIABLE, done=_full, timeout=8.0)
    layers = _check_marker_array(first)
    assert set(layers) == {'blades', 'billboards', 'ground', 'vehicles'}
    tiles = driven.node._markers.tiles    # noqa: SLF001
    ids = [m.id for m in layers['blades']]
    per_tile = markers.BLADE_MARKERS_PER_TILE        # (tile, colour band, alpha step) each
    assert len(ids) == len(set(ids)) and all(0 <= i // per_tile < tiles.count for i in ids)
    # One uniform colour per blade marker, no per-vertex colours; 2 segments per blade.
    assert all(len(m.colors) == 0 for m in layers['blades'])
    assert sorted(m.id for m in layers['vehicles']) == [0, 1]
    assert all(m.type == Marker.LINE_LIST and len(m.points) % 4 == 0 for m in layers['blades'])
    tank = next(m for m in layers['vehicles'] if m.id == 0)
    assert tank.pose.position.x == pytest.approx(driven.end)
    assert tank.pose.position.y == pytest.approx(TANK_Y)
    stamp = first.markers[0].header.stamp
    second = driven.receive(MarkerArray, '/grass_sim/markers', RELIABLE, timeout=8.0,
                            done=lambda m: _full(m) and m.markers[0].header.stamp != stamp)
    again = _check_marker_array(second)
    assert {(ns, m.id) for ns, ms in again.items() for m in ms} == \
        {(ns, m.id) for ns, ms in layers.items() for m in ms}


def test_blades_are_drawn_around_the_followed_vehicle(driven: Harness) -> None:
    specs = driven.node.marker_specs()
    blades = next(s for s in specs if s.ns == 'blades')
    roots = blades.points[0::8]
    distance = np.hypot(roots[:, 0] - driven.end, roots[:, 1] - TANK_Y)
    assert distance.max() <= DRAWN


@pytest.mark.parametrize('mode', ['point', 'topic'])
def test_viewpoint_point_and_topic(driven: Harness, mode: str) -> None:
    node = driven.node
    target = (-3.0, -3.5) if mode == 'point' else (3.5, -3.0)
    assert _set(node, 'viewpoint.point', [-target[0], -target[1], 0.0]).successful
    if mode == 'point':
        assert _set(node, 'viewpoint.point', [target[0], target[1], 0.0]).successful
    else:                                      # viewpoint.topic 'viewpoint' is relative
        pub = driven.probe.create_publisher(PoseStamped, '/viewpoint', 10)
        assert driven.spin_until(lambda: pub.get_subscription_count() > 0)
        pub.publish(pose_msg(target[0], target[1], 0.0, node.get_clock().now().to_msg()))
        driven.spin_for(0.2)
    assert _set(node, 'viewpoint.mode', mode).successful
    try:
        if mode == 'topic':                    # a viewpoint that moves reaches the simulation
            pub.publish(pose_msg(target[0], target[1] + 0.5, 0.0,
                                 node.get_clock().now().to_msg()))
            assert driven.spin_until(lambda: tuple(node.simulation.lod.viewpoint[:2])
                                     == pytest.approx((target[0], target[1] + 0.5)))
            pub.publish(pose_msg(target[0], target[1], 0.0, node.get_clock().now().to_msg()))
            assert driven.spin_until(lambda: tuple(node.simulation.lod.viewpoint[:2])
                                     == pytest.approx(target))
        blades = next(s for s in node.marker_specs() if s.ns == 'blades')
        roots = blades.points[0::8]
        distance = np.hypot(roots[:, 0] - target[0], roots[:, 1] - target[1])
        assert distance.max() <= DRAWN
    finally:
        assert _set(node, 'viewpoint.mode', 'vehicle').successful


def test_map_is_published_after_steps_that_change_it(driven: Harness) -> None:
    node = driven.node
    assert _set(node, 'map_rate_hz', 0.0).successful        # no periodic publishing
    try:
        tank = driven.probe.create_publisher(PoseStamped, '/tank/pose', 10)
        assert driven.spin_until(lambda: tank.get_subscription_count() > 0)
        before = node.stats()['maps_published']
        for k in range(10):                                   # drive back a little
            stamp = node.get_clock().now().to_msg()
            tank.publish(pose_msg(driven.end - 0.08 * k, TANK_Y, 0.0, stamp))
            driven.spin_for(0.02)
        assert node.stats()['maps_published'] >= before + 3
    finally:
        assert _set(node, 'map_rate_hz', 5.0).successful


def test_stats_topic_reports_steps_and_counters(driven: Harness) -> None:
    assert driven.spin_until(lambda: len(driven.stats) >= 1, 3.0)
    stats = driven.stats[-1]
    assert stats['steps'] > 50
    assert stats['step_ms'] > 0.0 and stats['active_blades'] >= 0
    assert stats['device'] == 'cpu' and stats['precision'] == 'auto'  # the default
    for name in ('tank', 'rover'):
        counts = stats['vehicles'][name]
        assert counts['received'] > 50
        assert counts['rejected'] == counts['dropped'] == 0
        # Every pose received was applied or superseded by a newer one before a step took it,
        # but for at most one still waiting (`core.inputs`' invariant); how many steps took
        # one depends on the machine's load, so only that some did.
        waiting = counts['received'] - counts['applied'] - counts['superseded']
        assert waiting in (0, 1) and counts['applied'] > 0


# ---- the maps against the Nav2 StaticLayer rules (after the tests of the map content: the
# grass springs back while these wait) ------------------------------------------------------

NAV2_STATIC_LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
"""What Nav2's StaticLayer subscribes with `map_subscribe_transient_local: true`."""
NAV2_STATIC_DEFAULT = QoSProfile(depth=10)
"""What it subscribes with `map_subscribe_transient_local: false`: rclcpp::QoS(10), reliable,
volatile."""


def check_occupancy_grid(msg: OccupancyGrid) -> np.ndarray:
    """The rules every map message keeps; returns its (height, width) data."""
    assert msg.header.frame_id == 'map'
    assert msg.info.width > 0 and msg.info.height > 0
    assert len(msg.data) == msg.info.width * msg.info.height
    assert msg.info.origin.orientation.w == 1.0 and msg.info.origin.position.z == 0.0
    data = grid_array(msg)
    assert data.min() >= -1 and data.max() <= 100
    return data


def publisher_qos(h: Harness, topic: str) -> list[tuple]:
    """(reliability, durability) of each publisher (discovery does not report the depth)."""
    return [(i.qos_profile.reliability, i.qos_profile.durability)
            for i in h.probe.get_publishers_info_by_topic(topic)]


def test_global_map_follows_the_nav2_static_layer_rules(driven: Harness) -> None:
    topic = '/grass_sim/trampling_map'
    assert publisher_qos(driven, topic) == [
        (ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)]
    msg = driven.receive(OccupancyGrid, topic, NAV2_STATIC_LATCHED)   # a late subscriber
    check_occupancy_grid(msg)
    # Whole 8 m tiles from the field's corner (-6, -6): the origin is on the tile grid and
    # the extent holds both paths (tank along y = 2, rover along x = -2, from -4.5 to 4.5).
    o, res = msg.info.origin.position, msg.info.resolution
    assert res == pytest.approx(0.25)
    for corner in (o.x, o.y):
        assert (corner + 6.0) / 8.0 == pytest.approx(round((corner + 6.0) / 8.0))
    x1, y1 = o.x + msg.info.width * res, o.y + msg.info.height * res
    assert o.x <= START and x1 >= driven.end and o.y <= TANK_Y <= y1
    assert o.y <= START and y1 >= driven.end and o.x <= ROVER_X <= x1


def test_local_map_is_a_rolling_window_on_the_first_vehicle(driven: Harness) -> None:
    topic = '/grass_sim/local_trampling_map'
    assert publisher_qos(driven, topic) == [
        (ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)]
    assert LOCAL_MAP_QOS.depth == 1 and MAP_QOS.depth == 1

    # The tank backs up from where the tests above left it (0.72 m short of the end) to x0.
    tank = driven.probe.create_publisher(PoseStamped, '/tank/pose', 10)
    assert driven.spin_until(lambda: tank.get_subscription_count() > 0)
    x0 = driven.end - 1.0
    for x in np.linspace(driven.end - 0.76, x0, 5):
        tank.publish(pose_msg(float(x), TANK_Y, 0.0, driven.node.get_clock().now().to_msg()))
        driven.spin_for(0.02)

    def centred_on_tank(m: OccupancyGrid) -> bool:
        res, o = m.info.resolution, m.info.origin.position
        return (abs(o.x + 0.5 * m.info.width * res - x0) <= 0.5 * res + 1e-6
                and abs(o.y + 0.5 * m.info.height * res - TANK_Y) <= 0.5 * res + 1e-6)

    msg = driven.receive(OccupancyGrid, topic, NAV2_STATIC_DEFAULT, centred_on_tank)
    data = check_occupancy_grid(msg)
    assert (msg.info.width, msg.info.height) == (160, 160)      # map.local_size 40 m at 0.25 m
    assert msg.info.resolution == pytest.approx(0.25)
    xs, ys = cell_centers(msg)
    inside = (np.abs(xs) < 6.0) & (np.abs(ys) < 6.0)            # the 12 m field
    assert np.all(data[~inside] == -1) and np.all(data[inside] >= 0)
    assert data.max() >= 50                                     # the tank's tracks



# ---- bad inputs ----------------------------------------------------------------------------

def test_bad_poses_are_counted_and_the_node_stays_alive(driven: Harness) -> None:
    h, node = driven, driven.node
    tank = h.probe.create_publisher(PoseStamped, '/tank/pose', 10)
    rover = h.probe.create_publisher(Odometry, '/rover/pose', 10)
    h.spin_until(lambda: tank.get_subscription_count() and rover.get_subscription_count())
    before = node.stats()['vehicles']

    def send(pub, msg, vehicle: str) -> None:
        count = node.stats()['vehicles'][vehicle]['received']
        pub.publish(msg)
        assert h.spin_until(
            lambda: node.stats()['vehicles'][vehicle]['received'] > count, 2.0)

    now = node.get_clock().now()
    stamp = now.to_msg()
    x = driven.end
    send(tank, pose_msg(float('nan'), TANK_Y, 0.0, stamp), 'tank')
    inf = pose_msg(x, TANK_Y, 0.0, stamp)
    inf.pose.orientation.z = float('inf')
    send(tank, inf, 'tank')
    zero = pose_msg(x, TANK_Y, 0.0, stamp)
    zero.pose.orientation.w = 0.0
    send(tank, zero, 'tank')
    send(tank, pose_msg(x, TANK_Y, 0.0, stamp, frame='odom'), 'tank')
    send(tank, pose_msg(x, TANK_Y, 0.0, stamp), 'tank')              # good
    older = (now - Duration(seconds=1.0)).to_msg()
    send(tank, pose_msg(x, TANK_Y, 0.0, older), 'tank')              # out of order
    bad_twist = odom_msg(ROVER_X, driven.end, math.pi / 2, SPEED, stamp)
    bad_twist.twist.twist.linear.y = float('-inf')
    send(rover, bad_twist, 'rover')
    steps = node.stats()['steps']
    h.spin_for(0.3)

    after = driven.stats[-1] if driven.stats else None
    assert h.spin_until(lambda: driven.stats and driven.stats[-1] is not after
                        and driven.stats[-1]['steps'] > steps, 3.0)
    counts = driven.stats[-1]['vehicles']
    delta = {k: counts['tank'][k] - before['tank'][k] for k in counts['tank']}
    assert delta['received'] == 6
    assert delta['rejected'] == 3
    assert delta['dropped_frame'] == 1 and delta['dropped_stale'] == 1 and delta['dropped'] == 2
    assert delta['applied'] == 1
    assert counts['rover']['rejected'] - before['rover']['rejected'] == 1
    assert counts['tank']['skipped_by_core'] == counts['rover']['skipped_by_core'] == 0
    assert np.all(np.isfinite(node.simulation.vehicle_pose('tank').position))


def test_bounds_teleports_and_future_stamps(driven: Harness) -> None:
    """Issue 11: a 1e20 m/s twist is rejected, a jump to 1e19 m and back re-seeds the vehicle
    (two teleports), one pose stamped an hour ahead is dropped and does not lock the vehicle
    out; the grass stays finite and the map keeps its tracks."""
    h, node = driven, driven.node
    tank = h.probe.create_publisher(PoseStamped, '/tank/pose', 10)
    rover = h.probe.create_publisher(Odometry, '/rover/pose', 10)
    h.spin_until(lambda: tank.get_subscription_count() and rover.get_subscription_count())
    before = node.stats()['vehicles']
    trampled = node.simulation.trampling_map().trampled_area(TRAMPLED)

    def send(pub, msg, vehicle: str) -> None:
        count = node.stats()['vehicles'][vehicle]['received']
        pub.publish(msg)
        assert h.spin_until(
            lambda: node.stats()['vehicles'][vehicle]['received'] > count, 2.0)
        h.spin_for(0.05)

    x = driven.end

    def now() -> Time:
        return node.get_clock().now().to_msg()

    send(rover, odom_msg(ROVER_X, x, math.pi / 2, 1e20, now()), 'rover')
    spin = odom_msg(ROVER_X, x, math.pi / 2, 0.0, now())
    spin.twist.twist.angular.z = 50.0
    send(rover, spin, 'rover')
    send(tank, pose_msg(1e19, TANK_Y, 0.0, now()), 'tank')
    send(tank, pose_msg(x, TANK_Y, 0.0, now()), 'tank')
    future = (node.get_clock().now() + Duration(seconds=3600.0)).to_msg()
    send(tank, pose_msg(x, TANK_Y, 0.0, future), 'tank')
    for _ in range(5):
        send(tank, pose_msg(x, TANK_Y, 0.0, now()), 'tank')
    h.spin_for(0.2)
    stats = node.stats()
    counts = stats['vehicles']
    delta = {k: counts['tank'][k] - before['tank'][k] for k in counts['tank']}
    assert delta['received'] == 8
    assert delta['teleports'] == 2 and delta['dropped_future'] == 1
    assert delta['dropped_stale'] == 0 and delta['rejected'] == 0
    assert delta['dropped'] == 1
    assert delta['applied'] + delta['superseded'] == 7
    assert counts['rover']['rejected'] - before['rover']['rejected'] == 2
    assert counts['tank']['skipped_by_core'] == counts['rover']['skipped_by_core'] == 0
    for name, c in counts.items():
        assert c['received'] == (c['applied'] + c['superseded'] + c['dropped_stale']
                                 + c['dropped_frame'] + c['dropped_future'] + c['rejected']
                                 + int(node._inputs[name].fresh)), name
    assert stats['repaired_patches'] == 0
    sim = node.simulation
    assert np.all(np.isfinite(sim.state.nodes.numpy()))
    assert sim.vehicle_pose('tank').position[0] == pytest.approx(x)
    assert sim.trampling_map().trampled_area(TRAMPLED) >= 0.9 * trampled
    node.marker_specs()                  # builds on this state


# ---- run-time parameter changes ------------------------------------------------------------

def _set(node: GrassSimNode, name: str, value: Any):
    return node.set_parameters([P(name, value)])[0]


@pytest.mark.parametrize('name,value,needle', [
    ('propagation.attenuation', 1.5, 'out of range'),
    ('sim_rate_hz', 0.0, 'out of range'),
    ('bending.gain', 0.0, 'bending.gain'),
    ('bending.weights', [1.0, 2.0], 'bending.weights'),
    ('bending.weights', [1.0, 2.0, float('nan'), 0.0], 'bending.weights'),
    ('precision', 'banana', 'precision'),
    ('precision', 9, 'precision'),
    ('precision', 2.0, 'precision'),
    ('viewpoint.mode', 'above', 'viewpoint.mode'),
    ('viewpoint.vehicle', 'boat', 'viewpoint.vehicle'),
    ('field.size', [20.0, 20.0], 'read-only'),
    ('device', 'cuda', 'read-only'),
    ('vehicles.tank.topic', 'other', 'read-only'),
    ('markers.max_blades', -1, 'out of range'),
    ('lod.blade_far', 1.0, 'read-only'),
    ('lod.enabled', False, 'read-only'),
    ('record.path', 'x.mcap', 'read-only'),
    ('record.marker_rate_hz', -2.0, 'out of range'),
    ('viewpoint.yaw', 10.0, 'out of range'),
])
def test_invalid_runtime_change_is_rejected_unchanged(driven: Harness, name, value,
                                                      needle) -> None:
    node = driven.node
    before_value = node.get_parameter(name).value
    before_solver = node.simulation.solver_config
    result = _set(node, name, value)
    assert not result.successful
    assert needle in result.reason
    assert node.get_parameter(name).value == before_value
    assert node.simulation.solver_config == before_solver


def test_atomic_change_is_all_or_nothing(driven: Harness) -> None:
    node = driven.node
    before = node.simulation.solver_config
    result = node.set_parameters_atomically(
        [P('bending.plasticity', 0.5), P('propagation.attenuation', -1.0)])
    assert not result.successful
    assert node.get_parameter('bending.plasticity').value == before.plasticity
    assert node.simulation.solver_config == before


def test_runtime_precision_and_constants_take_effect(driven: Harness) -> None:
    node = driven.node
    assert _set(node, 'precision', 'exact').successful
    assert node.simulation.solver_config.precision == EXACT_DEPTH
    assert _set(node, 'bending.plasticity', 0.7).successful
    assert node.simulation.solver_config.plasticity == 0.7
    assert node.simulation.solver_config.precision == EXACT_DEPTH
    steps = node.stats()['steps']
    driven.spin_for(0.2)
    assert node.stats()['steps'] > steps
    assert node.stats()['precision'] == 'exact'
    assert _set(node, 'precision', 'auto').successful
    assert _set(node, 'bending.plasticity', SolverConfig().plasticity).successful
    assert node.simulation.solver_config == SolverConfig()


def test_runtime_rate_change_recreates_timers(driven: Harness) -> None:
    node = driven.node
    assert _set(node, 'marker_rate_hz', 4.0).successful
    assert node.timer_period_s('markers') == pytest.approx(0.25)
    assert _set(node, 'map_rate_hz', 0.0).successful
    assert node.timer_period_s('map') is None
    assert _set(node, 'map_rate_hz', 5.0).successful
    assert node.timer_period_s('map') == pytest.approx(0.2)
    assert _set(node, 'sim_rate_hz', 100.0).successful
    assert node.timer_period_s('sim') == pytest.approx(0.01)
    assert _set(node, 'sim_rate_hz', 50.0).successful
    assert _set(node, 'marker_rate_hz', 5.0).successful


def test_parameter_service_rejects_with_reason(driven: Harness) -> None:
    client = AsyncParameterClient(driven.probe, 'grass_sim')
    assert driven.spin_until(lambda: client.services_are_ready(), 5.0)
    future = client.set_parameters([P('sim_rate_hz', 5000.0), P('bending.spring_tau', 0.5)])
    assert driven.spin_until(future.done, 5.0)
    bad, good = future.result().results
    assert not bad.successful and 'sim_rate_hz' in bad.reason
    assert good.successful
    assert driven.node.simulation.solver_config.spring_tau == 0.5
    assert _set(driven.node, 'bending.spring_tau', SolverConfig().spring_tau).successful


# ---- stepping on poses ---------------------------------------------------------------------

def test_a_fresh_pose_steps_without_waiting_for_the_tick(context) -> None:
    # 1 Hz ticks on a sim clock this test holds: a pose 0.8 s after a step is stepped at once,
    # while the clock stands where no tick may step (a tick needs 0.9 s since the last step).
    h = Harness(context, BASE + [P('sim_rate_hz', 1.0), P('use_sim_time', True)], '/posestep')
    try:
        clock = h.probe.create_publisher(Clock, '/clock', 10)
        tank = h.probe.create_publisher(PoseStamped, '/posestep/tank/pose', 10)
        assert h.spin_until(lambda: tank.get_subscription_count() > 0)
        t = 100.0
        while h.node.stats()['steps'] < 1 and t < 110.0:      # ticks step with no pose
            clock.publish(Clock(clock=Time(sec=int(t), nanosec=0)))
            h.spin_for(0.05)
            t += 0.5
        steps, last = h.node.stats()['steps'], h.node._scheduler.last_step_ns
        assert steps >= 1 and last is not None
        held = last + 800_000_000
        stamp = Time(sec=held // 10**9, nanosec=held % 10**9)
        clock.publish(Clock(clock=stamp))
        assert h.spin_until(lambda: h.node.get_clock().now().nanoseconds == held)
        assert h.node.stats()['steps'] == steps
        tank.publish(pose_msg(0.0, 0.0, 0.0, stamp))
        # The step counter moves after the step has published its map: wait for both.
        assert h.spin_until(lambda: h.node.simulation.vehicle_pose('tank') is not None
                            and h.node.stats()['steps'] == steps + 1), \
            'the pose waited for the tick'
        assert h.node.get_clock().now().nanoseconds == held       # no tick could have come
    finally:
        h.close()


# ---- load: the achieved rate and the behind flag -------------------------------------------

def test_stats_report_the_achieved_step_rate_and_not_behind(context) -> None:
    h = Harness(context, BASE + [P('sim_rate_hz', 10.0)], '/ratenormal')
    try:
        assert h.spin_until(lambda: h.node.stats()['steps'] >= 1)
        h.spin_for(2.5)                                   # a whole rate window of ticks
        stats = h.node.stats()
        assert 9.0 <= stats['step_rate_hz'] <= 11.5, stats['step_rate_hz']
        assert stats['behind'] is False and stats['worker_errors'] == 0
    finally:
        h.close()


def test_stats_say_behind_when_steps_cannot_keep_up(context, monkeypatch) -> None:
    """Each step takes 60 ms (a stand-in for an overloaded machine): at most ~16 of the
    50 steps a second happen, the rate says so and `behind` is set; steps go on."""
    h = Harness(context, BASE + [P('sim_rate_hz', 50.0)], '/ratebehind')
    try:
        step = h.node.simulation.step

        def slow_step(*args, **kwargs):
            time.sleep(0.06)
            return step(*args, **kwargs)

        monkeypatch.setattr(h.node.simulation, 'step', slow_step)
        assert h.spin_until(lambda: h.node.stats()['steps'] >= 1)
        h.spin_for(2.5)
        first = h.node.stats()
        assert first['behind'] is True and 3.0 <= first['step_rate_hz'] <= 17.0, first
        h.spin_for(0.5)
        assert h.node.stats()['steps'] > first['steps']          # degraded, not stalled
    finally:
        h.close()


def test_repeated_worker_errors_are_logged_with_a_count() -> None:
    from grass_sim.ros.workers import RepeatedErrors

    now, logged = [0.0], []
    errors = RepeatedErrors(logged.append, interval_s=5.0, clock=lambda: now[0])
    for k in range(7):
        now[0] = k * 1.0
        errors.report('ValueError: bad')
    errors.report('KeyError: other')
    assert logged == ['ValueError: bad', 'ValueError: bad (and 4 more times in the last 5 s)',
                      'KeyError: other']
    assert errors.total == 8


# ---- simulated time ------------------------------------------------------------------------

def test_sim_time_clock_and_backward_jump_reset(context) -> None:
    # Its own namespace, so the module's other node (also /grass_sim) does not interfere.
    h = Harness(context, BASE + [P('use_sim_time', True),
                                 P('vehicles.tank.scale', [0.5, 0.5, 0.5])], '/simtime')
    try:
        clock = h.probe.create_publisher(Clock, '/clock', 10)
        tank = h.probe.create_publisher(PoseStamped, '/simtime/tank/pose', 10)
        h.spin_for(0.3)
        assert h.node.get_clock().now().nanoseconds == 0
        assert h.node.stats()['steps'] == 0          # nothing happens before /clock

        def publish_clock(t: float) -> Time:
            sec = int(math.floor(t))
            stamp = Time(sec=sec, nanosec=int(round((t - sec) * 1e9)))
            clock.publish(Clock(clock=stamp))
            return stamp

        # Sim time runs twice as fast as wall time: 20 ms of /clock every ~10 ms.
        t, t_first = 100.0, None
        while t < 102.0:
            stamp = publish_clock(t)
            if h.node.get_clock().now().nanoseconds > 0 and t_first is None:
                t_first = t
            tank.publish(pose_msg(-4.0 + SPEED * (t - 100.0), 0.0, 0.0, stamp))
            h.spin_for(0.01)
            t += 0.02
        h.spin_for(0.1)
        sim = h.node.simulation
        assert t_first is not None and h.node.stats()['steps'] > 20
        assert sim.time == pytest.approx(t - t_first, abs=0.15)     # dt from /clock, not wall
        assert sim.trampling_map().data.max() >= CLEARLY
        maps = h.node.stats()['maps_published']

        # A bag loop, arriving while the simulation is busy (held here, as by a running
        # step): the reset waits for it, then happens although no further /clock comes.
        with h.node._sim_lock:
            publish_clock(50.0)
            assert h.spin_until(lambda: h.node._reset_pending, 3.0)
            assert h.node.stats()['resets'] == 0
        assert h.spin_until(lambda: h.node.stats()['resets'] == 1, 3.0)
        msg = h.receive(OccupancyGrid, '/simtime/grass_sim/trampling_map', MAP_QOS)
        assert grid_array(msg).max() == 0
        assert h.node.stats()['maps_published'] > maps
        assert sim.trampling_map().data.max() == 0

        # A pose left over from before the jump is dropped; poses stamped in the new
        # (earlier) time are accepted.
        h.spin_for(0.2)
        leftover = pose_msg(4.0, 0.0, 0.0, Time(sec=101, nanosec=990_000_000))
        stale = h.node.stats()['vehicles']['tank']['dropped_stale']
        tank.publish(leftover)
        assert h.spin_until(
            lambda: h.node.stats()['vehicles']['tank']['dropped_stale'] == stale + 1, 2.0)
        stale += 1
        for k in range(10):
            stamp = publish_clock(50.02 + 0.02 * k)
            tank.publish(pose_msg(0.0, -3.0, 0.0, stamp))
            h.spin_for(0.02)
        assert h.node.stats()['vehicles']['tank']['dropped_stale'] == stale
        assert sim.vehicle_pose('tank').position[1] == pytest.approx(-3.0)
    finally:
        h.close()


def test_a_pose_that_comes_early_steps_when_the_rate_allows(driven: Harness, monkeypatch) -> None:
    """A fresh pose within 3/4 of a period of the last step is not left for the next sim tick:
    the step worker sleeps until 3/4 of a period has passed, then steps it."""
    import grass_sim.ros.node as node_module

    node = driven.node
    period_ns = 1e9 / node.settings.rates.sim_hz
    slept, woken = [], []
    monkeypatch.setattr(node_module.time, 'sleep', slept.append)
    monkeypatch.setattr(node._sim_worker, 'wake', lambda: woken.append(1))
    now = node.get_clock().now().nanoseconds
    saved = node._scheduler.last_step_ns, node._sim_tick
    state = node._inputs['tank']
    was_fresh = state.fresh
    try:
        with node._input_lock:
            state.fresh = True
        node._scheduler.last_step_ns = now - int(0.05 * period_ns)     # just now
        node._sim_tick = False
        steps = node.stats()['steps']
        node._sim_job()
        assert node.stats()['steps'] == steps                 # not yet ...
        assert woken == [1] and len(slept) == 1               # ... but it will step soon
        assert 0.3 * period_ns * 1e-9 <= slept[0] <= 0.7 * period_ns * 1e-9   # 3/4 - 1/20
        with node._input_lock:
            state.fresh = False
        slept.clear(), woken.clear()
        node._sim_job()                                       # no fresh pose: nothing to wait for
        assert not slept and not woken
    finally:
        node._scheduler.last_step_ns, node._sim_tick = saved
        with node._input_lock:
            state.fresh = was_fresh


def test_async_publication_is_the_default_but_a_chosen_mode_is_kept(monkeypatch) -> None:
    from grass_sim.ros.main import PUBLICATION_MODE_ENV, use_async_publication

    monkeypatch.delenv(PUBLICATION_MODE_ENV, raising=False)
    use_async_publication()
    assert os.environ[PUBLICATION_MODE_ENV] == 'ASYNCHRONOUS'
    monkeypatch.setenv(PUBLICATION_MODE_ENV, 'SYNCHRONOUS')
    use_async_publication()
    assert os.environ[PUBLICATION_MODE_ENV] == 'SYNCHRONOUS'
