"""Results independent of the time step dt (issue 13): the same drive stepped at 0.01, 0.02
and 0.04 s (and 0.03 and 0.005 s) gives the same trampling map.

The built-in tank drives one continuous trajectory over an 8 m x 8 m field at 4 m/s: a straight
pass and an arc of 9 m radius (poses sampled from the analytic trajectory at t = k dt with its
analytic velocity and yaw rate, map frame; or, `bare`, positions and orientations only, the
velocities derived), for the same total time, then every run settles for the same 1 s with no
vehicle. The dt-0.01 run is the reference of the others. The solver steps on its fixed grid
(`Simulation.time_step`, 0.02 s, `grass_sim.core.time_steps`), the poses interpolated at its
points. Tolerance, stated: on the cells flattened by at least 5 points in either run, every cell
within 1 point, the same trampled area within 1 % (measured: every map equal to the reference
on every cell but one, 1 point off on the arc; before the fixed steps, with the old
`Simulation.max_step` splitting, the arc gave 88 % of the cells within 1 point, at most 5
apart). A map cell is a patch of 64 blades, so 1 point is less than one blade.

The steps themselves (`StepClock.plan`): how many, how long, the poses at their ends against
the analytic arc, a teleport that is not swept across the field, the real-time cap.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.inputs import InputLimits
from grass_sim.core.simulation import Simulation
from grass_sim.core.time_steps import interpolate_pose, MAX_SUBSTEPS, slerp, StepClock
from grass_sim.kernels.types import MAX_STEP

SIZE = 8.0
BARE = 'bare'      # a kind suffix: poses without their velocities (derived from the poses)
SPEED = 4.0
RADIUS = 9.0
SETTLE = 1.0
DTS = (0.01, 0.02, 0.04)


def pose_at(kind: str, t: float) -> VehiclePose:
    """The tank's pose at time t [s] (map frame): its front starts just off the field."""
    if kind.endswith(BARE):
        pose = pose_at(kind[:-len(BARE) - 1], t)
        return VehiclePose(pose.position, pose.orientation)
    start = -0.5 * SIZE - 4.0
    if kind == 'straight':
        return VehiclePose((start + SPEED * t, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0),
                           (SPEED, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0))
    w = SPEED / RADIUS
    phi = start / RADIUS + w * t          # on the circle about (0, RADIUS), heading phi
    return VehiclePose((RADIUS * math.sin(phi), RADIUS - RADIUS * math.cos(phi), 0.0),
                       (0.0, 0.0, math.sin(0.5 * phi), math.cos(0.5 * phi)),
                       (SPEED * math.cos(phi), SPEED * math.sin(phi), 0.0),
                       angular_velocity=(0.0, 0.0, w))


@functools.lru_cache(maxsize=None)
def _sim() -> Simulation:
    sim = Simulation(FieldConfig(size=(SIZE, SIZE)), [VehicleSpec(name='tank')],
                     SolverConfig(), device='cpu')
    return sim


@functools.lru_cache(maxsize=None)
def drive(kind: str, dt: float) -> np.ndarray:
    """The map (0..100, int) after the drive stepped at dt [s] and the settling."""
    sim = _sim()
    sim.reset()
    n = int(round((SIZE + 8.0) / SPEED / dt))
    for k in range(1, n + 1):
        sim.step({'tank': pose_at(kind, k * dt)}, dt)
    for _ in range(int(round(SETTLE / dt))):
        sim.step({}, dt)
    return np.asarray(sim.trampling_map().data, dtype=np.int32)


@pytest.mark.parametrize('kind,dt', [('straight', 0.02), ('straight', 0.04), ('arc', 0.02),
                                     ('arc', 0.04), ('arc', 0.03), ('arc', 0.005),
                                     ('arc_bare', 0.04), ('arc_bare', 0.03)])
def test_maps_agree_across_dt(kind, dt):
    ref, got = drive(kind, DTS[0]), drive(kind, dt)
    assert ref.shape == got.shape and np.array_equal(ref < 0, got < 0)
    trampled = (ref >= 5) | (got >= 5)
    assert trampled.sum() > 150, 'the tank flattens a band across the field'
    diff = np.abs(ref - got)[trampled]
    assert diff.max() <= 1, f'{np.count_nonzero(diff > 1)} cells up to {diff.max()} points ' \
        f'off the dt-{DTS[0]} map'
    area_ref, area = int((ref >= 5).sum()), int((got >= 5).sum())
    assert abs(area - area_ref) <= 0.01 * area_ref


def test_a_caller_step_of_the_time_step_is_the_step_itself():
    """At dt = time_step the fixed steps are the calls themselves: the state equals that of
    one solver step per call (`time_step` None), bit for bit."""
    states = []
    for time_step in (MAX_STEP, None):
        sim = Simulation(FieldConfig(size=(4.0, 4.0)), [VehicleSpec(name='tank')],
                         SolverConfig(), device='cpu', threads=1)
        sim.time_step = time_step
        for k in range(1, 40):
            sim.step({'tank': pose_at('arc', k * MAX_STEP)}, MAX_STEP)
        states.append(sim.state.nodes.numpy())
        assert sim.time == pytest.approx(39 * MAX_STEP, abs=1e-12)
    assert np.array_equal(*states)


def _clock_plan(calls, step=0.02, most=MAX_SUBSTEPS, nearest=False):
    """(number of steps, their lengths) of each call (dt, x [m]) of a vehicle moving along x
    at 1 m/s (its velocity given) through a `StepClock`."""
    clock, out = StepClock(), []
    for dt, x in calls:
        plan = clock.plan({'v': VehiclePose((x, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0),
                                            (1.0, 0.0, 0.0))}, dt, step, InputLimits(),
                          most=most, nearest=nearest)
        out.append([(round(p['v'].position[0], 9), round(length, 9)) for p, length in plan])
    return out


def test_the_clock_carries_short_calls_and_splits_long_ones():
    # First call: the vehicle is new (not moving): one step of its dt, the grid from there.
    plans = _clock_plan([(0.01, 0.01), (0.01, 0.02), (0.01, 0.03), (0.01, 0.04)])
    assert plans == [[(0.01, 0.01)], [(0.02, 0.01)], [], [(0.04, 0.02)]]
    # A long call: its whole steps, the position interpolated at each one's end; the rest
    # carried to the next call (which ends a step where the grid has its next point).
    plans = _clock_plan([(0.02, 0.0), (0.05, 0.05), (0.05, 0.10)])
    assert plans == [[(0.0, 0.02)], [(0.02, 0.02), (0.04, 0.02)],
                     [(0.06, 0.02), (0.08, 0.02), (0.10, 0.02)]]
    # More steps due than `most`: that many equal, longer ones.
    assert _clock_plan([(0.02, 0.0), (1.0, 1.0)], most=4)[1] == \
        [(0.25, 0.25), (0.5, 0.25), (0.75, 0.25), (1.0, 0.25)]
    assert _clock_plan([(0.02, 0.0), (0.04, 0.04)], step=None)[1] == [(0.04, 0.04)]


def test_a_real_time_caller_steps_about_the_time_step_ending_at_each_call():
    """`nearest` (the node): a dt jittering about the step is one step each, not none then
    two; less than half a step is carried; a long dt is the nearest number of equal steps."""
    plans = _clock_plan([(0.02, 0.0), (0.0199, 0.0199), (0.0201, 0.04), (0.009, 0.049),
                         (0.011, 0.06), (0.05, 0.11)], nearest=True)
    assert plans == [[(0.0, 0.02)], [(0.0199, 0.0199)], [(0.04, 0.0201)], [],
                     [(0.06, 0.02)], [(0.076666667, 0.016666667), (0.093333333, 0.016666667),
                                      (0.11, 0.016666667)]]


def test_a_pose_given_between_steps_is_not_lost():
    """A vehicle given a pose in a call that runs no step, and none in the next, takes part in
    the next step at that pose (then sits out, as without fixed steps)."""
    clock, limits = StepClock(), InputLimits()
    at = [VehiclePose((x, 0.0, 0.0)) for x in (0.0, 0.01, 0.02)]
    other = VehiclePose((5.0, 0.0, 0.0))
    assert [n for p, _ in clock.plan({'a': at[0], 'b': other}, 0.02, 0.02, limits) for n in p] \
        == ['a', 'b']
    assert clock.plan({'a': at[1], 'b': other}, 0.01, 0.02, limits) == []
    plan = clock.plan({'b': other}, 0.01, 0.02, limits)          # 'a' sits this one out
    assert len(plan) == 1 and plan[0][0]['a'] is at[1] and plan[0][1] == pytest.approx(0.02)
    assert 'a' not in clock.plan({'b': other}, 0.02, 0.02, limits)[0][0]


def test_a_real_time_caller_gets_fewer_longer_steps_when_behind():
    sim = _sim()
    sim.reset()
    sim.real_time = True
    sim.step({'tank': pose_at('arc', 0.02)}, 0.02)
    sim.step({'tank': pose_at('arc', 0.04)}, 0.02)
    sim._fixed_ms = 60.0        # the last step took 60 ms of wall time: 3 steps of 20 ms due
    assert sim._most_steps(0.06) == 1 and sim._most_steps(0.2) == 3
    sim.real_time = False
    assert sim._most_steps(0.06) == MAX_SUBSTEPS


def test_interpolated_pose_follows_the_arc():
    a, b = pose_at('arc', 1.0), pose_at('arc', 1.04)
    exact = pose_at('arc', 1.02)
    sagitta = RADIUS * (1.0 - math.cos(0.5 * SPEED * 0.04 / RADIUS))      # 0.36 mm
    # Without velocities: the chord's midpoint lies the sagitta inside the arc.
    chord = interpolate_pose(a, b, 0.5)
    assert math.dist(chord.position, exact.position) == pytest.approx(sagitta, rel=1e-6)
    # With both velocities: the Hermite curve, on the arc to a few nm; its velocity the arc's.
    mid = interpolate_pose(a, b, 0.5, 0.04)
    assert math.dist(mid.position, exact.position) < 1e-3 * sagitta
    assert np.allclose(mid.velocity, exact.velocity, rtol=0, atol=1e-4 * SPEED)
    # Slerp halves the yaw exactly.
    yaw = 2.0 * math.atan2(mid.orientation[2], mid.orientation[3])
    assert yaw == pytest.approx(2.0 * math.atan2(exact.orientation[2], exact.orientation[3]),
                                abs=1e-12)
    assert interpolate_pose(a, b, 1.0, 0.04).position == pytest.approx(b.position)
    q = slerp((0.0, 0.0, 0.0, 1.0), (0.0, 0.0, -1.0, 0.0), 0.25)   # -q: the shorter way
    assert 2.0 * math.atan2(q[2], q[3]) == pytest.approx(-math.pi / 4)


def test_bare_poses_follow_the_arc_through_three():
    """Poses without velocities: the clock's step ends lie on the parabola through the last
    three given positions, within a tenth of the chord's sagitta of the analytic arc."""
    clock, limits = StepClock(), InputLimits()
    sagitta = RADIUS * (1.0 - math.cos(0.5 * SPEED * 0.04 / RADIUS))
    for k in range(3):
        plan = clock.plan({'v': pose_at('arc_bare', 1.0 + 0.04 * k)}, 0.04, 0.02, limits)
    (mid, _), (end, _) = plan
    assert math.dist(mid['v'].position, pose_at('arc', 1.06).position) < 0.1 * sagitta
    assert end['v'].position == pose_at('arc', 1.08).position


@pytest.mark.parametrize('velocity', [(0.0, -5.0, 0.0), None])
def test_after_a_long_gap_the_steps_follow_the_line_between_the_poses(velocity):
    """A vehicle driving along -y sits out 10 s and comes back 1 m along +x: its steps' poses
    lie on the segment between its last two poses (a curve through them, with v * span
    tangents or through the pose before, would swing about 0.15 m off it at these steps)."""
    clock, limits = StepClock(), InputLimits()
    pose = lambda x, y: VehiclePose((x, y, 0.0), (0.0, 0.0, 0.0, 1.0), velocity)  # noqa: E731
    clock.plan({'v': pose(0.0, 0.0)}, 0.02, 0.02, limits)
    clock.plan({'v': pose(0.0, -0.1)}, 0.02, 0.02, limits)
    clock.plan({}, 10.0, 0.02, limits)
    plan = clock.plan({'v': pose(1.0, 0.0)}, 0.05, 0.02, limits)
    assert len(plan) == 2
    for at, _ in plan:
        x, y, _z = at['v'].position
        assert 0.0 <= x <= 1.0 and y == pytest.approx(-0.1 + 0.1 * x, abs=1e-9)


def test_a_jump_is_not_swept_across_the_field():
    sim = _sim()
    sim.reset()
    sim.step({'tank': VehiclePose.from_xy_yaw(-20.0, 0.0, 0.0)}, 0.02)
    # 40 m in 0.1 s: faster than `InputLimits.max_speed`, a teleport, held for every substep.
    report = sim.step({'tank': VehiclePose.from_xy_yaw(20.0, 0.0, 0.0)}, 0.1)
    assert report.teleported == ['tank']
    assert sim.vehicle_pose('tank').position == (20.0, 0.0, 0.0)
    assert np.all(np.asarray(sim.trampling_map().data) <= 0), 'nothing between was trampled'
