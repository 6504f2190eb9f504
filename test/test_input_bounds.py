"""Issue 11: physical bounds on vehicle inputs, teleports, future stamps, the state guard, and
markers and maps that survive any state (core and gate, no ROS)."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.inputs import COUNTERS, InputLimits, PoseGate
from grass_sim.core.lod import LodConfig
from grass_sim.core.simulation import Simulation
from grass_sim.io import cdr
from grass_sim.ros import markers

FIELD = FieldConfig(size=(6.0, 4.0), blades_per_cell=256)
S = 1_000_000_000                    # ns per s


@pytest.fixture(scope='module')
def sim(device):
    return Simulation(FIELD, [VehicleSpec('tank', scale=(0.5, 0.5, 0.5))],
                      SolverConfig(precision=3), device=device, threads=1)


def _drive(sim, steps=12, x0=-2.0, speed=4.0, dt=0.02, given=True):
    x = x0
    for _ in range(steps):
        sim.step({'tank': VehiclePose.from_xy_yaw(x, 0.0, 0.0, speed if given else None)}, dt)
        x += speed * dt
    return x


def _finite(sim):
    s = sim.state
    return all(np.all(np.isfinite(getattr(s, k).numpy()))
               for k in ('nodes', 'lodge', 'force', 'normal', 'travel_dir', 'patch_flat'))


# ---- the core ----------------------------------------------------------------------------

def test_a_huge_given_velocity_is_skipped_and_the_state_stays_finite(sim):
    sim.reset()
    x = _drive(sim)
    trampled = sim.trampling_map().trampled_area(10)
    assert trampled > 0.0
    report = sim.step({'tank': VehiclePose.from_xy_yaw(x, 0.0, 0.0, speed=1e20)}, 0.02)
    assert [name for name, _ in report.skipped] == ['tank']
    assert 'max_speed' in report.skipped[0][1]
    _drive(sim, 3, x0=x)
    assert _finite(sim)
    assert sim.trampling_map().trampled_area(10) >= 0.9 * trampled


@pytest.mark.parametrize('far', [1e19, -3e19, 1.7e308])
def test_a_jump_back_from_far_away_reseeds_without_a_velocity(sim, far):
    sim.reset()
    x = _drive(sim, given=False)
    sim.step({'tank': VehiclePose((far, 0.0, 0.0))}, 0.02)
    report = sim.step({'tank': VehiclePose((x, 0.0, 0.0))}, 0.02)
    assert report.teleported == ['tank'] and report.skipped == []
    assert np.all(sim.state.force.numpy()[sim.state.num.numpy() > 0] == 0.0)
    for k in range(5):                                  # it drives on from there
        report = sim.step({'tank': VehiclePose((x + 0.08 * (k + 1), 0.0, 0.0))}, 0.02)
        assert report.teleported == []
    assert _finite(sim)


def test_a_derived_speed_within_the_bound_is_no_teleport(sim):
    sim.reset()
    sim.step({'tank': VehiclePose((-2.0, 0.0, 0.0))}, 0.02)
    report = sim.step({'tank': VehiclePose((-1.1, 0.0, 0.0))}, 0.02)    # 45 m/s
    assert report.teleported == []
    report = sim.step({'tank': VehiclePose((-0.05, 0.0, 0.0))}, 0.02)   # 52.5 m/s
    assert report.teleported == ['tank']


def test_a_reseed_pose_has_no_velocity(sim):
    sim.reset()
    sim.step({'tank': VehiclePose((-2.0, 0.0, 0.0))}, 0.02)
    pose = VehiclePose((-1.0, 0.0, 0.0), velocity=(5.0, 0.0, 0.0), reseed=True)
    report = sim.step({'tank': pose}, 0.02)
    assert report.teleported == ['tank']
    assert np.all(sim.state.force.numpy() == 0.0)


def test_the_guard_restores_injected_nan(sim, caplog):
    sim.reset()
    x = _drive(sim)
    state = sim.state
    bpp = sim.model.layout.blades_per_patch
    patch = int(np.flatnonzero(state.unsettled)[0])
    blades = np.arange(patch * bpp, patch * bpp + 5)
    nodes, lodge = state.nodes.numpy(), state.lodge.numpy()
    nodes[2, blades] = np.nan
    lodge[blades[0]] = np.inf                        # no finite lodged pose: back to rest
    expected_dir = lodge[blades[1:]].copy()
    with caplog.at_level(logging.WARNING, logger='grass_sim'):
        report = sim.step({'tank': VehiclePose.from_xy_yaw(x, 0.0, 0.0, 4.0)}, 0.02)
    assert report.repaired_patches >= 1 and sim.repaired_patches >= 1
    assert sum('state guard' in r.getMessage() for r in caplog.records) == 1
    assert _finite(sim)
    model = sim.model
    root, length = model.root.numpy(), model.length.numpy()
    tip = sim.state.nodes.numpy()[-1]
    rest = model.rest_dir.numpy()
    assert np.allclose(tip[blades[0]], root[blades[0]] + length[blades[0]] * rest[blades[0]],
                       atol=1e-5)
    unit = expected_dir / np.linalg.norm(expected_dir, axis=1, keepdims=True)
    lodged = root[blades[1:]] + length[blades[1:], None] * unit
    moved = np.linalg.norm(tip[blades[1:]] - lodged, axis=1)
    assert moved.max() < 0.05        # restored onto the lodged pose, then one step of spring
    report = sim.step({'tank': VehiclePose.from_xy_yaw(x, 0.0, 0.0, 4.0)}, 0.02)
    assert report.repaired_patches == 0


def test_markers_and_map_cope_with_a_nan_state():
    lod = LodConfig(blade_far=2.0, billboard_far=3.0, ground_near=4.0, ground_far=6.0)
    s = Simulation(FIELD, [VehicleSpec('tank', scale=(0.5, 0.5, 0.5))], device='cpu',
                   threads=1, lod=lod)
    _drive(s, 6)
    state = s.state
    nodes = state.nodes.numpy()
    nodes[:, ::7] = np.nan
    nodes[-1, 3::11] = np.inf
    state.patch_flat.numpy()[::3] = np.nan
    state.patch_flat.numpy()[1::5] = np.inf
    builder = markers.GrassMarkers(s, 0.006)
    for view in ((0.0, 0.0, 0.0), (2.5, 0.0, 1.0)):
        scene = builder.capture(s, lod, view, 25_000)
        specs = builder.specs(scene, cdr.HeaderSpec.from_nanoseconds(1, 'map'))
        assert {'blades', 'billboards'} <= {spec.ns for spec in specs}
        for spec in specs:
            points = np.asarray(spec.points) if spec.points is not None else np.zeros((0, 3))
            assert np.all(np.isfinite(points)), spec.ns
            if spec.ns == 'blades':
                assert len(points) % 2 == 0 and len(points) > 0
            if spec.ns in ('billboards', 'ground', 'vehicles'):
                assert len(points) % 3 == 0
            if spec.colors is not None and len(spec.colors):
                assert len(spec.colors) == len(points)
        assert cdr.encode_marker_array(specs)
    grid = s.trampling_map()
    assert grid.data.min() >= -1 and grid.data.max() <= 100
    coarse = markers.ground(grid.data, grid.origin, grid.resolution)
    assert np.all(np.isfinite(coarse[0]))


def test_the_map_skips_non_finite_patches():
    from grass_sim.core.trampling_map import MapSampler
    for resolution in (None, 0.5, 0.3):
        sampler = MapSampler(FIELD, resolution)
        flat = np.full(FIELD.cells[0] * FIELD.cells[1] * 16, 0.5)
        flat[::4] = np.nan
        flat[1::9] = -np.inf
        data = sampler.sample(flat)
        assert data.min() >= -1 and data.max() <= 100
        assert (data == 50).sum() > 0


# ---- the gate ----------------------------------------------------------------------------

def _pose(x, speed=None):
    return VehiclePose.from_xy_yaw(x, 0.0, 0.0, speed)


def _identity(gate):
    c = gate.counts
    return c['received'] == (c['applied'] + c['superseded'] + c['dropped_stale']
                             + c['dropped_frame'] + c['dropped_future'] + c['rejected']
                             + int(gate.fresh))


def test_one_future_stamp_does_not_lock_the_vehicle_out():
    gate = PoseGate('map')
    now = 1000 * S
    assert gate.offer(_pose(0.0), now, 'map', now).accepted
    decision = gate.offer(_pose(0.1), now + 3600 * S, 'map', now)
    assert decision.reason == 'future' and gate.counts['dropped_future'] == 1
    for k in range(1, 6):
        assert gate.offer(_pose(0.02 * k), now + k * S // 50, 'map', now + k * S // 50).accepted
    assert gate.counts['dropped_stale'] == 0
    # Within the tolerance is fine; the clock not started (None) judges nothing as future.
    assert gate.offer(_pose(0.2), now + S, 'map', now + S // 5).accepted
    assert gate.offer(_pose(0.2), now + 10 * S, 'map', None).accepted
    assert _identity(gate)


def test_bounds_are_rejected_and_teleports_counted():
    gate = PoseGate('map', InputLimits(max_speed=50.0, max_yaw_rate=10.0))
    now = 10 * S
    assert gate.offer(_pose(0.0, 5.0), now, 'map', now).accepted
    assert 'max_speed' in gate.offer(_pose(0.0, 1e20), now, 'map', now).reason
    assert 'max_speed' in gate.offer(_pose(0.0, 50.5), now, 'map', now).reason
    assert gate.offer(_pose(0.0, 49.0), now, 'map', now).accepted
    assert 'max_yaw_rate' in gate.offer(_pose(0.0), now, 'map', now,
                                        angular_velocity=(0.0, 0.0, 11.0)).reason
    assert 'non-finite' in gate.offer(_pose(0.0), now, 'map', now,
                                      angular_velocity=(0.0, math.nan, 0.0)).reason
    assert gate.counts['rejected'] == 4
    gate.take()
    # 0.5 m in 0 s is within the 1 m slack; 1e19 m is a teleport, and so is the way back.
    assert not gate.offer(_pose(0.5), now, 'map', now).teleport
    decision = gate.offer(_pose(1e19, 5.0), now + S // 50, 'map', now + S // 50)
    assert decision.accepted and decision.teleport
    assert gate.pose.reseed and gate.pose.velocity is None
    assert gate.offer(_pose(0.0), now + S // 25, 'map', now).teleport
    assert gate.counts['teleports'] == 2
    # A pose replacing a teleport no step has seen yet still re-seeds.
    assert gate.offer(_pose(0.05), now + S // 20, 'map', now).accepted
    assert gate.pose.reseed
    assert gate.take().reseed and gate.counts['applied'] == 2
    assert gate.offer(_pose(0.1), now + S // 10, 'map', now).accepted
    assert not gate.pose.reseed
    assert gate.offer(_pose(0.1), now, 'odom', now).reason == 'frame'
    assert gate.offer(_pose(0.1), now - S, 'map', now).reason == 'stale'
    assert gate.offer(_pose(0.1), now + S, 'map', now, leftover=True).reason == 'leftover'
    assert set(gate.counts) == set(COUNTERS)
    assert _identity(gate)


def test_limits_are_validated():
    from grass_sim.errors import ParameterError
    for bad in ({'max_speed': 0.0}, {'max_speed': math.inf}, {'max_yaw_rate': -1.0},
                {'future_tolerance_s': math.nan}, {'teleport_slack': -0.1}):
        with pytest.raises(ParameterError):
            InputLimits(**bad)
