# SPDX-License-Identifier: Apache-2.0
"""Levels of detail in GrassSimNode: the simulation and the markers follow `lod.*`.

* marker blade counts follow eq. 3: per patch, the LINE_LIST holds exactly floor(n Kp(d))
  blades (each attributed to its patch by its root), its first K in the patch's draw order,
  with vertex alpha Kp (eq. 2); with `lod.enabled` false the markers follow the same bands;
* nothing is drawn in cells culled by `lod.fov` (blades, billboards, ground), cells well
  inside the field of view are drawn;
* billboards carry the weights and the slope: alpha Kb / 1 / Kb' (eqs. 1, 5), top edge at
  bottom + height * slope, tilted after a far drive with `lod.blades_near_vehicles` false;
* the ground's alpha is Kt (eq. 4) at each vertex; `markers.max_blades` keeps the nearest
  patches' blades and draws the others as opaque billboards;
* the expected namespaces still arrive over ROS; invalid `lod.*` values are rejected;
* the viewpoint is an input: the parameters set the simulation's, drawing markers never does;
* the default `lod.*` (with `blades_near_vehicles`) gives the same map as no levels at all.

Small field (12 m x 12 m, 4 x 4 patches of 16 blades per cell, CPU); own ROS domain.
"""

from __future__ import annotations

import math
import os
import time

from geometry_msgs.msg import PoseStamped
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_support import ros_context
from visualization_msgs.msg import Marker, MarkerArray

from grass_sim.config import FieldConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.lod import billboard_weight, LodConfig, texture_weight
from grass_sim.core.simulation import Simulation
from grass_sim.errors import ParameterError
from grass_sim.ros import params
from grass_sim.ros.node import GrassSimNode

DOMAIN_ID = 1 + (os.getpid() + 50) % 100      # never test_ros_node's in the same process
D1, D2, D1P, D2P = 1.0, 3.0, 4.0, 6.0        # bands [m]
VIEW = (0.3, -0.2, 0.4)                       # viewpoint x [m], y [m], yaw [rad]
FOV = 0.5 * math.pi
N = 16                                        # blades per patch
PATCH = 0.25                                  # patch edge [m]
ORIGIN = -6.0                                 # field origin x and y [m]
SEGMENT_POINTS = 8                            # LINE_LIST points per blade (4 segments)


def overrides(**extra) -> list[Parameter]:
    values = {'field.size': [12.0, 12.0], 'field.blades_per_cell': 256, 'device': 'cpu',
              'lod.blade_far': D1, 'lod.billboard_far': D2, 'lod.ground_near': D1P,
              'lod.ground_far': D2P, 'lod.fov': FOV, 'viewpoint.mode': 'point',
              'viewpoint.point': [VIEW[0], VIEW[1], 0.0], 'viewpoint.yaw': VIEW[2],
              'markers.max_blades': 1_000_000, 'marker_rate_hz': 5.0, **extra}
    return [Parameter(k, value=v) for k, v in values.items()]


@pytest.fixture(scope='module')
def context():
    yield from ros_context(DOMAIN_ID)


@pytest.fixture(scope='module', params=[True, False], ids=['lod_on', 'lod_off'])
def node(request, context):
    """A node looking from VIEW with a 90 degree field of view (simulation LOD on or off)."""
    n = GrassSimNode(f'lod_{request.param}', context=context,
                     parameter_overrides=overrides(**{'lod.enabled': request.param}))
    assert (n.simulation.lod is not None) == request.param
    yield n
    n.destroy_node()


def layers(node: GrassSimNode) -> dict[str, list]:
    specs = node.marker_specs()
    assert specs[0].action == 3                              # DELETEALL
    out: dict[str, list] = {}
    for spec in specs[1:]:
        out.setdefault(spec.ns, []).append(spec)
    return out


def patch_distance(view=VIEW) -> np.ndarray:
    """(48, 48) distance from the viewpoint to each patch centre [m], row = y."""
    c = ORIGIN + (np.arange(48) + 0.5) * PATCH
    gx, gy = np.meshgrid(c, c)
    return np.hypot(gx - view[0], gy - view[1])


def kp(d: np.ndarray) -> np.ndarray:
    """Eq. 2, written out here: 1 up to d1, 0 from d2, linear between."""
    return np.clip((D2 - d) / (D2 - D1), 0.0, 1.0)


def cell_of(x, y) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of the culling cell (1 m) holding map-frame points."""
    return (np.floor(np.asarray(y) - ORIGIN).astype(int),
            np.floor(np.asarray(x) - ORIGIN).astype(int))


def blade_ids(node: GrassSimNode, blades) -> np.ndarray:
    """Blade of each LINE_LIST blade, found by its root (the blade's first point), as grid
    patch * N + local index (storage is tile-major: `grass_sim.core.residency`)."""
    model = node.simulation.model
    roots = model.host_root
    index = {(float(x), float(y)): i for i, (x, y, _) in enumerate(roots)}
    first = blades.points[0::SEGMENT_POINTS]
    stored = np.array([index[(float(np.float32(x)), float(np.float32(y)))]
                       for x, y, _ in first], dtype=np.int64)
    return model.pool.grid_index()[stored // N] * N + stored % N


# ---- blades: eq. 3 -------------------------------------------------------------------------

def test_blade_counts_follow_eq_3(node: GrassSimNode) -> None:
    (blades,) = layers(node)['blades']
    assert blades.type == Marker.LINE_LIST and len(blades.points) % SEGMENT_POINTS == 0
    ids = blade_ids(node, blades)
    counts = np.bincount(ids // N, minlength=48 * 48).reshape(48, 48)
    levels = node.simulation.patch_levels() or node._markers.levels(   # noqa: SLF001
        node.simulation, node.settings.lod, VIEW)[0]
    visible = levels.visible
    d = patch_distance()
    expected = np.where(visible, np.floor(N * kp(d) + 1e-9), 0).astype(int)
    band = visible & (d > D1) & (d < D2)
    thinned = (expected[band] > 0) & (expected[band] < N)
    assert thinned.sum() > 20 and len(np.unique(expected[band])) > 8
    np.testing.assert_array_equal(counts, expected)
    # the first K of the patch's draw order, every one once
    order = node._markers.draw_order                                 # noqa: SLF001
    for patch in np.flatnonzero(counts.ravel())[::7]:
        drawn = np.sort(ids[ids // N == patch] % N)
        assert np.array_equal(drawn, np.sort(order[:counts.ravel()[patch]]))
    # vertex alpha = Kp of the blade's patch (eq. 2)
    alpha = blades.colors[0::SEGMENT_POINTS, 3]
    np.testing.assert_allclose(alpha, kp(d).ravel()[ids // N], atol=1e-6)


def test_max_blades_keeps_the_nearest_patches(context) -> None:
    n = GrassSimNode('lod_budget', context=context,
                     parameter_overrides=overrides(**{'markers.max_blades': 500}))
    try:
        found = layers(n)
        ids = blade_ids(n, found['blades'][0])
        assert len(ids) == 500
        d = patch_distance().ravel()
        drawn = np.unique(ids // N)
        levels = n.simulation.patch_levels()
        level0 = (levels.level.ravel() == 0) & (levels.blade_count.ravel() > 0)
        cut = np.setdiff1d(np.flatnonzero(level0), drawn)
        # Nearest marker tiles first (whole tiles, so that tiles stay stable as the
        # viewpoint moves): a tile's distance is that of its nearest blade-level patch.
        tile = n._markers.patch_tile                                 # noqa: SLF001
        nearest = {t: d[level0 & (tile == t)].min() for t in np.unique(tile[level0])}
        cut_tiles = set(tile[cut].tolist()) - set(tile[drawn].tolist())
        assert cut.size and cut_tiles
        assert max(nearest[t] for t in set(tile[drawn].tolist())) \
            <= min(nearest[t] for t in cut_tiles) + 1e-6
        # Every patch within the drawn tiles' nearest reach is drawn.
        reach = min(nearest[t] for t in cut_tiles)
        assert np.all(np.isin(np.flatnonzero(level0 & (d < reach - 1.5)), drawn))
        bb = found['billboards'][0]
        centers = 0.5 * (bb.points[0::6, :2] + bb.points[1::6, :2])  # bottom-edge midpoints
        patch = (np.floor((centers[:, 1] - ORIGIN) / PATCH) * 48
                 + np.floor((centers[:, 0] - ORIGIN) / PATCH)).astype(int)
        alpha = dict(zip(patch, bb.colors[0::6, 3]))
        assert all(alpha[p] == 1.0 for p in cut)                    # opaque stand-ins
    finally:
        n.destroy_node()


# ---- field of view -------------------------------------------------------------------------

def test_nothing_is_drawn_outside_the_field_of_view(node: GrassSimNode) -> None:
    found = layers(node)
    visible = node.simulation.patch_levels()
    cells = (visible.cell_visible if visible is not None else node._markers.levels(  # noqa
        node.simulation, node.settings.lod, VIEW)[0].cell_visible)
    # cells well behind the viewpoint are culled, cells well inside the wedge are not
    c = ORIGIN + np.arange(12) + 0.5
    gx, gy = np.meshgrid(c, c)
    dx, dy = gx - VIEW[0], gy - VIEW[1]
    off = np.abs((np.arctan2(dy, dx) - VIEW[2] + math.pi) % (2 * math.pi) - math.pi)
    far = np.hypot(dx, dy) > 1.5
    assert not cells[far & (off > 0.5 * FOV + 0.8)].any()
    assert cells[far & (off < 0.5 * FOV - 0.2)].all()
    anchors = {
        'blades': found['blades'][0].points[0::SEGMENT_POINTS, :2],        # roots
        'billboards': 0.5 * (found['billboards'][0].points[0::6, :2]
                             + found['billboards'][0].points[1::6, :2]),   # patch centres
        'ground': found['ground'][0].points.reshape(-1, 6, 3)[:, [0, 2], :2].mean(axis=1),
    }
    for ns, xy in anchors.items():
        assert len(xy), ns
        row, col = cell_of(xy[:, 0], xy[:, 1])
        assert cells[row, col].all(), f'{ns} drawn in a culled cell'


# ---- billboards and ground -----------------------------------------------------------------

def billboard_quads(spec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(bottom-left, top-left, alpha) per quad of a billboard TRIANGLE_LIST."""
    p = spec.points.reshape(-1, 6, 3)
    return p[:, 0], p[:, 5], spec.colors[0::6, 3]


def test_billboard_alpha_follows_eqs_1_and_5(node: GrassSimNode) -> None:
    bottom, _, alpha = billboard_quads(layers(node)['billboards'][0])
    spec = layers(node)['billboards'][0]
    centre = 0.5 * (spec.points[0::6] + spec.points[1::6])[:, :2]
    d = np.hypot(centre[:, 0] - VIEW[0], centre[:, 1] - VIEW[1])
    weight = np.minimum(billboard_weight(d, D1, D2), 1.0 - texture_weight(d, D1P, D2P))
    np.testing.assert_allclose(alpha, weight, atol=1e-5)
    assert (alpha > 0).all() and (d > D1).all() and (d < D2P).all()
    assert ((alpha > 0.05) & (alpha < 0.95) & (d < D2)).any()         # fading in
    assert ((alpha > 0.05) & (alpha < 0.95) & (d > D1P)).any()        # fading out


def test_ground_alpha_follows_eq_4(node: GrassSimNode) -> None:
    ground = layers(node)['ground'][0]
    d = np.hypot(ground.points[:, 0] - VIEW[0], ground.points[:, 1] - VIEW[1])
    np.testing.assert_allclose(ground.colors[:, 3], texture_weight(d, D1P, D2P), atol=1e-5)
    quads = ground.colors[:, 3].reshape(-1, 6)
    assert (quads.max(axis=1) > 0).all() and (quads == 1.0).any()


def test_billboards_tilt_after_a_far_drive(context) -> None:
    far = (-5.5, -5.5, 0.8)
    n = GrassSimNode('lod_tilt', context=context, parameter_overrides=overrides(**{
        'lod.blades_near_vehicles': False, 'lod.fov': 2 * math.pi,
        'viewpoint.point': [far[0], far[1], 0.0], 'viewpoint.yaw': far[2]}))
    try:
        sim = n.simulation
        sim.set_viewpoint(*far)
        for k in range(81):                                  # x from -4 to 4 m at 5 m/s
            sim.step({'tank': VehiclePose.from_xy_yaw(-4.0 + 0.1 * k, 1.0, 0.0, speed=5.0)},
                     0.02)
        levels = sim.patch_levels()
        spec = layers(n)['billboards'][0]
        bottom_left, top_left, _ = billboard_quads(spec)
        centre = 0.5 * (spec.points[0::6] + spec.points[1::6])[:, :2]
        patch = (np.floor((centre[:, 1] - ORIGIN) / PATCH) * 48
                 + np.floor((centre[:, 0] - ORIGIN) / PATCH)).astype(int)
        _, _, _, heights = sim.patch_state()
        slope = levels.slope.reshape(-1, 3)[patch]
        np.testing.assert_allclose(top_left - bottom_left, heights[patch, None] * slope,
                                   atol=1e-5)
        tilted = np.hypot(slope[:, 0], slope[:, 1]) > 0.3
        assert tilted.sum() > 10                              # eq. 14 laid tussocks down
        assert (np.abs(centre[tilted, 1] - 1.0) < 3.0).all()  # along the track
    finally:
        n.destroy_node()


# ---- over ROS, parameters, the map ---------------------------------------------------------

def test_expected_namespaces_arrive(context) -> None:
    n = GrassSimNode('lod_ros', context=context, parameter_overrides=overrides(**{
        'viewpoint.mode': 'vehicle', 'vehicles.tank.scale': [0.5, 0.5, 0.5]}))
    probe = rclpy.create_node('lod_probe', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(n)
    executor.add_node(probe)
    got: list[MarkerArray] = []
    probe.create_subscription(MarkerArray, '/lod_ros/markers', got.append,
                              QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    tank = probe.create_publisher(PoseStamped, '/tank/pose', 10)
    want = {'blades', 'billboards', 'ground', 'vehicles'}
    try:
        end = time.monotonic() + 30.0   # bounded; discovery can be slow on a loaded machine
        while time.monotonic() < end and tank.get_subscription_count() == 0:
            executor.spin_once(timeout_sec=0.02)
        # Until a full refresh (DELETEALL, then every tile: at most markers.refresh_s apart)
        # with every layer arrives (the vehicle's after the first step that had its pose).
        while time.monotonic() < end and not (
                got and got[-1].markers[0].action == Marker.DELETEALL
                and {m.ns for m in got[-1].markers[1:]} >= want):
            msg = PoseStamped()
            msg.header.frame_id, msg.header.stamp = 'map', n.get_clock().now().to_msg()
            msg.pose.position.x, msg.pose.orientation.w = 0.5, 1.0
            tank.publish(msg)
            executor.spin_once(timeout_sec=0.02)
        assert got, 'no MarkerArray'
        markers = got[-1].markers
        assert markers[0].action == Marker.DELETEALL
        assert {m.ns for m in markers[1:]} == want
        for m in markers[1:]:
            if m.type == Marker.LINE_LIST:
                assert len(m.points) % 2 == 0
            elif m.ns == 'vehicles':
                assert m.type == Marker.MESH_RESOURCE and m.mesh_resource.startswith('file://')
            else:
                assert m.type == Marker.TRIANGLE_LIST and len(m.points) % 3 == 0
            assert len(m.colors) in (0, len(m.points)) and m.id >= 0
    finally:
        executor.shutdown()
        probe.destroy_node()
        n.destroy_node()


@pytest.mark.parametrize('name,value,needle', [
    ('lod.billboard_far', 0.5, 'lod.billboard_far must be >'),
    ('lod.ground_near', 2.0, 'lod.ground_near must be >='),
    ('lod.ground_far', 4.0, 'lod.ground_far must be >'),
    ('lod.fov', 0.0, 'lod.fov'),
])
def test_invalid_bands_are_rejected_with_a_reason(context, name, value, needle) -> None:
    with pytest.raises(ParameterError, match=needle.replace('.', r'\.')):
        GrassSimNode('lod_bad', context=context, parameter_overrides=overrides(**{name: value}))


def test_the_viewpoint_is_set_by_the_parameters_and_only_read_by_the_markers(
        context, monkeypatch) -> None:
    n = GrassSimNode('lod_view', context=context, parameter_overrides=overrides())
    try:
        sim = n.simulation
        assert sim.lod.viewpoint == pytest.approx(VIEW)          # before any step
        far = (-4.0, 4.0, -1.0)
        results = n.set_parameters([Parameter('viewpoint.point', value=[far[0], far[1], 0.0]),
                                    Parameter('viewpoint.yaw', value=far[2])])
        assert all(r.successful for r in results)
        assert sim.lod.viewpoint == pytest.approx(far)
        calls: list[tuple] = []
        monkeypatch.setattr(sim, 'set_viewpoint', lambda *args: calls.append(args))
        ground = layers(n)['ground'][0]
        assert calls == []
        d = np.hypot(ground.points[:, 0] - far[0], ground.points[:, 1] - far[1])
        np.testing.assert_allclose(ground.colors[:, 3], texture_weight(d, D1P, D2P), atol=1e-5)
    finally:
        n.destroy_node()


def test_lod_parameters_are_read_only_at_run_time(node: GrassSimNode) -> None:
    for name in ('lod.blade_far', 'lod.fov', 'lod.enabled', 'lod.blades_near_vehicles'):
        result = node.set_parameters([Parameter(name, value=node.get_parameter(name).value)])[0]
        assert not result.successful and 'read-only' in result.reason
        assert 'Read-only' in node.describe_parameter(name).description


def test_default_levels_give_the_same_map_as_none() -> None:
    defaults = params.lod_from_values({p.name: p.default for p in params.STATIC_PARAMS})
    assert defaults == LodConfig() and defaults.blades_near_vehicles
    field = FieldConfig(size=(12.0, 12.0), blades_per_cell=256)
    maps = []
    for lod, view in ((None, None), (defaults, (-30.0, -30.0, 0.0)), (defaults, 'tank')):
        sim = Simulation(field, [VehicleSpec()], device='cpu', lod=lod)
        for k in range(121):
            x, y = -6.0 + 0.1 * k, 0.8 * math.sin(0.05 * k)
            sim.set_viewpoint(*((x, y, 0.0) if view == 'tank' else view or (0.0, 0.0, 0.0)))
            sim.step({'tank': VehiclePose.from_xy_yaw(x, y, 0.04 * math.cos(0.05 * k))}, 0.02)
        maps.append(sim.trampling_map().data)
    assert maps[0].max() > 50
    np.testing.assert_array_equal(maps[0], maps[1])
    np.testing.assert_array_equal(maps[0], maps[2])
