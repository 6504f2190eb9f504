"""The slow model's clock over long simulated times: kernels take float32 seconds since the
state's clock origin (`GrassState.clock_origin`, moved on by `core.state.rebase_clock`), so the
same drive and recovery give the same maps and pass counts at t = 0 and at t = 1e8 s, a rebase
in the middle of a pass does not split it, and the total simulated time is bounded
(`MAX_SIM_TIME_S`). Expectations are independent of the code: the t = 0 run (where the clock
is exact: the origin never moves below CLOCK_REBASE_S) and the pass rule of
`core.recovery` (contacts no more than `pass_gap_s` = 5 s apart are one pass).
"""

import functools
import logging

import numpy as np
import pytest

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.simulation import Simulation
from grass_sim.core.slow_time import scaled_step, snapshot_times
from grass_sim.core.state import CLOCK_REBASE_S, contact_times, MAX_SIM_TIME_S
from grass_sim.errors import ParameterError

FIELD = FieldConfig(size=(2.0, 2.0), center=(0.0, 1.45), blades_per_cell=256)
DT = 0.05
HOUR = 3600.0
LATE = 1.0e8 + 3.0
"""A start time where the float32 clock of absolute seconds steps by 8 s, 1 s before one of
its rounding boundaries (1e8 + 4): contacts 2 s apart there read 8 s apart (two passes)."""
CREEP = 0.5
"""Speed of the tank's short passes [m/s] (a standing vehicle pushes with no force: no pass)."""
POSE = VehiclePose.from_xy_yaw(0.0, 0.0, 0.0)
"""The tank with its left track on the field."""


@functools.lru_cache(maxsize=None)
def _shared() -> Simulation:
    sim = Simulation(FIELD, [VehicleSpec()], SolverConfig(), device='cpu')
    sim.time_step = DT          # one solver step per call of DT, as the drives are written
    return sim


@functools.lru_cache(maxsize=None)
def _shared_resident() -> Simulation:
    from grass_sim.solver.solver import SolverTrample

    sim = Simulation(FIELD, [VehicleSpec()], SolverConfig(), device='cpu', threads=1)
    sim.solver = SolverTrample(sim.model, sim.solver_config, threads=1, resident=True)
    sim.time_step = DT
    return sim


def fresh(start: float = 0.0, resident: bool = False) -> Simulation:
    """The shared simulation (host-culled or device-resident step, here on the CPU) reset,
    then `start` [s] of time passed on the untouched field."""
    sim = _shared_resident() if resident else _shared()
    sim.reset()
    if start:
        sim.advance(start)
    assert sim.time == start
    return sim


def drive(sim: Simulation, speed: float = 5.0) -> None:
    """One pass along y = 0 from x = -4.8 to 4.8, then 1 s for the spring-back."""
    step = speed * DT
    for i in range(int(round(9.6 / step)) + 1):
        sim.step({'tank': VehiclePose.from_xy_yaw(-4.8 + step * i, 0.0, 0.0, speed=speed)}, DT)
    for _ in range(20):
        sim.step({}, DT)


def creep(sim: Simulation, steps: int = 5) -> None:
    """The tank creeping over the grass at CREEP from x = 0 for `steps` steps of DT (a contact
    of the same blades every step)."""
    for i in range(steps):
        sim.step({'tank': VehiclePose.from_xy_yaw(CREEP * DT * i, 0.0, 0.0, speed=CREEP)}, DT)


def maps(sim: Simulation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(trampling map, damage map [%], track-age map [h]) of the whole field."""
    return (sim.trampling_map().data.astype(np.int32), sim.damage_map().data.astype(np.int32),
            sim.track_age_map().data.astype(np.float64))


def passes_after_two_creeps(start: float, gap: float, resident: bool = False
                            ) -> tuple[np.ndarray, np.ndarray]:
    """(blades hit by both creeps, pass count of every blade) after the tank creeps 0.25 s,
    leaves for `gap` [s] and creeps again, from simulation time `start`."""
    sim = fresh(start, resident)
    creep(sim)
    first = np.isfinite(contact_times(sim.state))
    sim.step({}, gap)
    before = contact_times(sim.state)
    creep(sim)
    again = contact_times(sim.state) > np.nan_to_num(before, nan=-np.inf)
    return first & again, sim.state.passes.numpy().copy()


def test_drive_and_recovery_are_the_same_at_1e8_s():
    """Translation invariance in time: the same drive, then 2 h and 30 h of recovery, from
    t = 0 and from t = 1e8 + 3 s give identical trampling maps, damage maps within 1 point and
    track ages within 1e-4 h (0.36 s; the old absolute float32 clock was off by up to 8 s)."""
    runs = []
    for start in (0.0, LATE):
        sim = fresh(start)
        drive(sim)
        got = [maps(sim)]
        assert sim.time - start == pytest.approx(2.95, abs=1e-6)    # 59 steps of DT
        for hours in (2.0, 30.0):
            sim.advance(start + 2.95 + hours * HOUR - sim.time)
            got.append(maps(sim))
        runs.append((got, sim.state.passes.numpy().copy(), sim.time - start))
    (early, p0, span0), (late, p1, span1) = runs
    assert span0 == pytest.approx(span1, abs=1e-6)
    assert np.array_equal(p0, p1) and p0.max() == 1, 'one pass each, the same blades'
    assert early[0][0].max() > 50, 'the drive tramples the field'
    assert early[1][2].max() > 1.9, 'the ages are hours'
    for (flat0, dmg0, age0), (flat1, dmg1, age1) in zip(early, late):
        assert np.array_equal(flat0, flat1)
        assert np.abs(dmg0 - dmg1).max() <= 1
        assert np.array_equal(age0 < 0, age1 < 0)
        assert np.abs(age0 - age1).max() <= 1e-4


@pytest.mark.parametrize('gap, want', [(2.0, 1), (10.0, 2)])
def test_passes_2_s_apart_are_one_and_10_s_apart_two_at_any_time(gap, want):
    """Two creeps of the tank `gap` seconds apart (the pass gap is 5 s): one pass at 2 s, two
    at 10 s, at t = 0 and at t = 1e8 + 3 s alike (the same blades, the same counts)."""
    hit0, passes0 = passes_after_two_creeps(0.0, gap)
    hit1, passes1 = passes_after_two_creeps(LATE, gap)
    assert hit0.sum() > 100 and np.array_equal(hit0, hit1)
    assert np.all(passes0[hit0] == want) and np.all(passes1[hit1] == want)
    assert np.array_equal(passes0, passes1)


def test_the_resident_step_takes_the_same_clock():
    """The device-resident step (its launches on the CPU here) at t = 1e8 + 3 s, and across
    a rebase: the pass counts of the host-culled step at t = 0."""
    for gap, want in ((2.0, 1), (10.0, 2)):
        hit0, passes0 = passes_after_two_creeps(0.0, gap)
        hit1, passes1 = passes_after_two_creeps(LATE, gap, resident=True)
        assert hit0.sum() > 100 and np.array_equal(hit0, hit1)
        assert np.all(passes1[hit1] == want) and np.array_equal(passes0, passes1)
    hit2, passes2 = passes_after_two_creeps(CLOCK_REBASE_S - 0.3, 0.2, resident=True)
    assert _shared_resident().state.clock_origin == CLOCK_REBASE_S
    hit0, passes0 = passes_after_two_creeps(0.0, 0.2)
    assert np.array_equal(hit0, hit2) and np.array_equal(passes0, passes2)
    assert passes0[hit0].max() == 1


def test_a_rebase_in_the_middle_of_a_pass_does_not_split_it():
    """The tank creeps from 0.1 s before the clock origin moves on (CLOCK_REBASE_S) to 0.15 s
    after it: one pass, as at t = 0, and every contact time still the step's end."""
    sim = fresh(CLOCK_REBASE_S - 0.1)
    assert sim.state.clock_origin == 0.0
    creep(sim, 5)
    assert sim.state.clock_origin == CLOCK_REBASE_S, 'the origin moved on within the pass'
    hit = np.isfinite(contact_times(sim.state))
    passes = sim.state.passes.numpy()
    ref = fresh()
    creep(ref, 5)
    assert hit.sum() > 100 and np.array_equal(hit, np.isfinite(contact_times(ref.state)))
    assert np.all(passes[hit] == 1) and np.array_equal(passes, ref.state.passes.numpy())
    late = contact_times(sim.state)[hit] - sim.time
    early = contact_times(ref.state)[hit] - ref.time
    assert np.abs(late - early).max() <= 2e-3      # float32 at 2^14 s: 1 ms spacing


def test_very_old_contacts_stay_converged_and_never_touched_stays_so():
    """3e11 s (~9,500 years) after a drive, beyond the clamp of contact times (2^38 s before
    the origin): every blade re-erected and regrown, the track ages beyond 7e7 h, untouched
    cells still -1, and the grass at rest again (its tiles releasable)."""
    sim = fresh()
    drive(sim)
    untouched = sim.track_age_map().data < 0
    assert untouched.any() and not untouched.all()
    sim.advance(3.0e11)
    assert sim.state.clock_origin > 2.9e11
    age = sim.track_age_map().data
    assert np.array_equal(age < 0, untouched)
    assert np.all(age[~untouched] > 7.0e7)
    assert sim.damage_map().data.max() <= 0
    assert not sim.state.recovering.numpy().any()
    lodge = sim.state.lodge.numpy()
    assert np.allclose(lodge, sim.model.rest_dir.numpy(), atol=1e-6), 're-erected'
    assert sim.solver.settled_patches(sim.state).all()


def test_reset_starts_the_clock_over():
    sim = fresh(LATE)
    assert sim.state.clock_origin > 0.0
    sim.reset()
    assert sim.time == 0.0 and sim.state.clock_origin == 0.0
    assert np.all(np.isnan(contact_times(sim.state)))


@pytest.mark.parametrize('seconds', [1e300, MAX_SIM_TIME_S + 1.0])
def test_time_beyond_the_maximum_is_refused(seconds):
    sim = fresh()
    with pytest.raises(ParameterError, match=r'past the maximum of 1e\+12 s') as err:
        sim.advance(seconds)
    assert '\n' not in str(err.value)
    with pytest.raises(ParameterError, match='maximum'):
        sim.step({}, seconds)
    assert sim.time == 0.0


def test_scaled_step_at_the_maximum_warns_and_goes_on(caplog):
    """The node's step rule (`scaled_step`, recovery.time_scale 600) 1 s before the maximum:
    the first idle step fast-forwards only to the bound and warns; later steps, idle or not,
    warn no more and leave the time at the bound; nothing raises."""
    sim = fresh(MAX_SIM_TIME_S - 1.0)
    with caplog.at_level(logging.WARNING, logger='grass_sim.core.slow_time'):
        scaled_step(sim, {}, 0.02, 600.0, True)
        assert sim.time == pytest.approx(MAX_SIM_TIME_S, abs=1e-3)
        assert sim.time <= MAX_SIM_TIME_S
        at = sim.time
        for idle in (True, False):
            report = scaled_step(sim, {'tank': POSE}, 0.02, 600.0, idle)
            assert report.active_blades == 0 and sim.time == at
    warned = [r for r in caplog.records if 'maximum' in r.getMessage()]
    assert len(warned) == 1


def test_recover_for_beyond_the_maximum_is_refused_before_the_replay():
    with pytest.raises(ParameterError, match=r'--recover-for must be at most 1e\+12 s'):
        snapshot_times('1e300')
    with pytest.raises(ParameterError, match=r'--snapshots must be at most 1e\+12 s'):
        snapshot_times(None, '1h,2e12')
    assert snapshot_times('1e12')[-1][0] == 1e12
