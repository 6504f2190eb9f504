"""Fuzz the pose path (issue 11): random poses, velocities, angular rates, stamps and frames
through `PoseGate` into a small `Simulation`, and random poses straight into `step`.

Asserted: nothing raises, the grass state stays finite, and the gate's counters keep their
identity (`grass_sim.core.inputs`):

    received == applied + superseded + dropped_stale + dropped_frame + dropped_future
                + rejected + (1 if a pose waits else 0),   teleports <= accepted poses.
"""

from __future__ import annotations

import math

from hypothesis import given, HealthCheck, settings
from hypothesis import strategies as st
import numpy as np
import pytest

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.inputs import PoseGate
from grass_sim.core.simulation import Simulation

S = 1_000_000_000
SPECIALS = [math.nan, math.inf, -math.inf, 1e19, -1e19, 1.7e308, -1.7e308, 1e39, 5e-324, 0.0]

near = st.floats(-2.5, 2.5)
number = st.one_of(near, near, st.sampled_from(SPECIALS),
                   st.floats(allow_nan=True, allow_infinity=True))
speedy = st.one_of(st.floats(-60.0, 60.0), st.sampled_from(SPECIALS),
                   st.floats(allow_nan=True, allow_infinity=True))
triple = st.tuples(number, number, st.one_of(st.just(0.0), number))
quat = st.one_of(st.tuples(number, number, number, number),
                 st.floats(-math.pi, math.pi).map(
                     lambda a: (0.0, 0.0, math.sin(a / 2), math.cos(a / 2))))
velocity = st.one_of(st.none(), st.tuples(speedy, speedy, speedy))
angular = st.one_of(st.none(), st.tuples(speedy, speedy, speedy))
stamp_step = st.one_of(st.just(0), st.integers(-2 * S, 2 * S), st.just(S // 50),
                       st.sampled_from([3600 * S, -3600 * S, 2 * S, S + 1]))
event = st.tuples(triple, quat, velocity, angular, stamp_step, st.sampled_from(
    ['map', 'map', 'map', 'odom', '']), st.integers(0, 3), st.booleans())


@pytest.fixture(scope='module')
def sim(device):
    return Simulation(FieldConfig(size=(2.0, 2.0), blades_per_cell=64),
                      [VehicleSpec('tank', scale=(0.3, 0.3, 0.3))],
                      SolverConfig(precision=3), device=device, threads=1)


def _check_state(sim):
    state = sim.state
    for key in ('nodes', 'lodge', 'patch_flat'):
        assert np.all(np.isfinite(getattr(state, key).numpy())), key


def _check_counts(gate):
    c = gate.counts
    assert c['received'] == (c['applied'] + c['superseded'] + c['dropped_stale']
                             + c['dropped_frame'] + c['dropped_future'] + c['rejected']
                             + int(gate.fresh))
    assert c['teleports'] <= c['applied'] + c['superseded'] + int(gate.fresh)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(events=st.lists(event, min_size=1, max_size=10))
def test_random_poses_through_the_gate_into_the_simulation(sim, events):
    sim.reset()
    gate = PoseGate('map')
    now, stamp = 1000 * S, 1000 * S
    # A normal start, so that later jumps have something to jump from.
    gate.offer(VehiclePose.from_xy_yaw(-0.8, 0.0, 0.0, 2.0), stamp, 'map', now)
    for position, orientation, vel, ang, step, frame, steps, clock_known in events:
        stamp += step
        pose = VehiclePose(position, orientation, vel)
        gate.offer(pose, stamp, frame, now if clock_known else None, angular_velocity=ang)
        _check_counts(gate)
        for _ in range(steps):
            taken = gate.take()
            report = sim.step({'tank': taken} if taken is not None else {}, 0.02)
            assert report.repaired_patches == 0
            now += S // 50
        _check_state(sim)
    _check_counts(gate)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(poses=st.lists(st.tuples(triple, quat, velocity, st.booleans()), min_size=1, max_size=8))
def test_random_poses_straight_into_step(sim, poses):
    """API users get the same bounds: whatever the pose, the state stays finite (a bad one is
    skipped with a reason, a jump re-seeds)."""
    sim.reset()
    sim.step({'tank': VehiclePose.from_xy_yaw(-0.8, 0.0, 0.0, 2.0)}, 0.02)
    for position, orientation, vel, reseed in poses:
        pose = VehiclePose(position, orientation, vel, reseed)
        report = sim.step({'tank': pose}, 0.02)
        if pose.problem() is not None:
            assert [name for name, _ in report.skipped] == ['tank']
        assert report.repaired_patches == 0
        _check_state(sim)
