"""Results independent of the time step dt (issue 13): the same drive stepped at 0.01, 0.02
and 0.04 s gives the same trampling map.

The built-in tank drives one continuous trajectory over an 8 m x 8 m field at 4 m/s: a straight
pass and an arc of 9 m radius (poses sampled from the analytic trajectory at t = k dt with its
analytic velocity and yaw rate, map frame), for the same total time, then every run settles for
the same 1 s with no vehicle. The dt-0.01 run is the reference of the others (the shortest
step is the closest to the continuous drive). Steps above `MAX_STEP` are split
(`Simulation.max_step = MAX_STEP`; off by default). Tolerances, stated: on the cells
flattened by at least 5 points in either run, at most 5 points apart per cell, at least 85 %
of them within 1 point, the same trampled area within 3 % (measured: straight max 2, 98 %;
arc max 5, 88 %; before the fix the arc gave 5 points / 82 % at dt 0.02 and 6 / 72 % at 0.04,
the straight pass 4 / 86 % at 0.04). A map cell is a patch of 64 blades, so 1 point is less
than one blade's worth of difference.

The substeps themselves (`Simulation.step` above `MAX_STEP`): their count, the interpolated
pose against the analytic arc, and a teleport that is not swept across the field.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.simulation import interpolate_pose, MAX_STEP, Simulation, slerp, substeps

SIZE = 8.0
SPEED = 4.0
RADIUS = 9.0
SETTLE = 1.0
DTS = (0.01, 0.02, 0.04)


def pose_at(kind: str, t: float) -> VehiclePose:
    """The tank's pose at time t [s] (map frame): its front starts just off the field."""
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
    sim.max_step = MAX_STEP                     # substeps above it (off by default)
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


@pytest.mark.parametrize('kind', ['straight', 'arc'])
@pytest.mark.parametrize('dt', DTS[1:])
def test_maps_agree_across_dt(kind, dt):
    ref, got = drive(kind, DTS[0]), drive(kind, dt)
    assert ref.shape == got.shape and np.array_equal(ref < 0, got < 0)
    trampled = (ref >= 5) | (got >= 5)
    assert trampled.sum() > 40, 'the tank flattens a band across the field'
    diff = np.abs(ref - got)[trampled]
    share = float(np.mean(diff <= 1))
    assert diff.max() <= 5, f'a cell {diff.max()} points off the dt-{DTS[0]} map'
    assert share >= 0.85, f'only {100 * share:.0f} % of the trampled cells within 1 point'
    area_ref, area = int((ref >= 5).sum()), int((got >= 5).sum())
    assert abs(area - area_ref) <= 0.03 * area_ref


def test_substep_count():
    assert MAX_STEP == pytest.approx(0.02)
    assert substeps(1.0, math.inf) == 1 and substeps(3600.0) == 100    # capped
    assert [substeps(dt) for dt in (0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.1)] == \
        [1, 1, 1, 2, 2, 3, 5]
    assert substeps(0.04 * (1 + 1e-12)) == 2       # a rounding error takes no extra substep


def test_interpolated_pose_follows_the_arc():
    a, b = pose_at('arc', 1.0), pose_at('arc', 1.04)
    mid = interpolate_pose(a, b, 0.5)
    exact = pose_at('arc', 1.02)
    # Slerp halves the yaw exactly; the chord's midpoint lies the sagitta inside the arc.
    yaw = 2.0 * math.atan2(mid.orientation[2], mid.orientation[3])
    assert yaw == pytest.approx(2.0 * math.atan2(exact.orientation[2], exact.orientation[3]),
                                abs=1e-12)
    sagitta = RADIUS * (1.0 - math.cos(0.5 * SPEED * 0.04 / RADIUS))
    assert math.dist(mid.position, exact.position) == pytest.approx(sagitta, rel=1e-6)
    assert np.allclose(mid.velocity, 0.5 * (np.array(a.velocity) + b.velocity))
    assert interpolate_pose(a, b, 1.0).position == pytest.approx(b.position)
    q = slerp((0.0, 0.0, 0.0, 1.0), (0.0, 0.0, -1.0, 0.0), 0.25)   # -q: the shorter way
    assert 2.0 * math.atan2(q[2], q[3]) == pytest.approx(-math.pi / 4)


def test_a_jump_is_not_swept_across_the_field():
    sim = _sim()
    sim.reset()
    sim.step({'tank': VehiclePose.from_xy_yaw(-20.0, 0.0, 0.0)}, 0.02)
    # 40 m in 0.1 s: faster than `InputLimits.max_speed`, a teleport, held for every substep.
    report = sim.step({'tank': VehiclePose.from_xy_yaw(20.0, 0.0, 0.0)}, 0.1)
    assert report.teleported == ['tank']
    assert sim.vehicle_pose('tank').position == (20.0, 0.0, 0.0)
    assert np.all(np.asarray(sim.trampling_map().data) <= 0), 'nothing between was trampled'
