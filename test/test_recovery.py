"""Grass that remembers (issue 14): yield, lodging, re-erection, damage, multipass, time warp.

Expectations come from the literature the model is calibrated to, not from the code: oat pulvini
re-erect after 30-60 min at 50-60 degrees per ~60 h per joint (2 joints in the default profile);
Kane et al. 2010/2013 give the M1A1 (60 t, tracked) a multipass coefficient of 2 on straight
runs and wheeled vehicles 1, all within 0.98-4.44; Cole 1995: relative cover after X passes is
Y = A - B X + C X^2 with C > 0. Small field, one shared simulation (one tank tree build).
"""

import functools
import math

import numpy as np
import pytest

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.parameters import all_params
from grass_sim.core.recovery import PROFILES
from grass_sim.core.settings import recovery_from_values, settings_from_values
from grass_sim.core.simulation import Simulation
from grass_sim.core.state import contact_times, new_state
from grass_sim.errors import ParameterError

FIELD = FieldConfig(size=(2.0, 2.0), center=(0.0, 1.45), blades_per_cell=256)
SPEED, DT = 5.0, 0.05
HOUR = 3600.0
RATE_DEG_PER_H = 2 * 55.0 / 60.0
"""Two joints at 55 degrees per 60 h each (oat pulvini), bending at once [deg/h]."""
ONSET_H = 0.75
"""Onset of re-erection: 30-60 min (the default profile takes the middle) [h]."""


@functools.lru_cache(maxsize=None)
def _shared() -> Simulation:
    vehicles = [VehicleSpec(),                                          # 60 t, tracked
                VehicleSpec(name='feather', mass_kg=1.0, running_gear='wheeled'),
                VehicleSpec(name='truck', mass_kg=10_000.0, running_gear='wheeled')]
    return Simulation(FIELD, vehicles, SolverConfig(), device='cpu')


def fresh(solver: SolverConfig | None = None) -> Simulation:
    sim = _shared()
    sim.reset()
    sim.set_solver_config(solver or SolverConfig())
    return sim


def drive(sim: Simulation, name: str = 'tank', speed: float = SPEED) -> None:
    """One pass along y = 0 from x = -4.8 to 4.8 (the left track runs over the field)."""
    step = speed * DT
    for i in range(int(round(9.6 / step)) + 1):
        sim.step({name: VehiclePose.from_xy_yaw(-4.8 + step * i, 0.0, 0.0, speed=speed)}, DT)
    for _ in range(20):                      # the elastic part springs back (4 tau)
        sim.step({}, DT)


def lodged_deg(sim: Simulation) -> np.ndarray:
    """Angle of each blade's lodged rest direction from its rest direction [deg] (float64)."""
    lodge = sim.state.lodge.numpy().astype(np.float64)
    rest = sim.model.rest_dir.numpy().astype(np.float64)
    cos = (lodge * rest).sum(1) / np.linalg.norm(lodge, axis=1) / np.linalg.norm(rest, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def tip_angle_deg(sim: Simulation) -> np.ndarray:
    """Angle of each blade's root-tip axis from its rest direction [deg]."""
    v = sim.blade_vertices().astype(np.float64)
    axis = v[:, -1] - v[:, 0]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    rest = sim.model.rest_dir.numpy().astype(np.float64)
    return np.degrees(np.arccos(np.clip((axis * rest).sum(1), -1.0, 1.0)))


def test_reerection_follows_the_closed_form_curve():
    sim = fresh()
    drive(sim)
    theta0 = lodged_deg(sim)
    contact = contact_times(sim.state)
    lodged = theta0 > 5.0
    assert lodged.sum() > 200, 'the tank lodges the blades under its track'
    assert np.all(contact[lodged] > 0.0) and np.all(contact[lodged] <= sim.time)
    assert np.all(sim.state.damage.numpy()[lodged] < 0.6), 'none broken in one pass'
    start = sim.time
    for hours in (0.5, 1.0, 6.0, 20.0, 40.0, 60.0):
        sim.advance(start + hours * HOUR - sim.time)
        elapsed_h = (sim.time - contact[lodged]) / HOUR
        want = np.maximum(0.0, theta0[lodged]
                          - RATE_DEG_PER_H * np.maximum(elapsed_h - ONSET_H, 0.0))
        got = lodged_deg(sim)[lodged]
        assert np.allclose(got, want, atol=0.05), (hours, np.abs(got - want).max())
        # The blades stand on their lodged pose (the spring-back target moved with them).
        assert np.allclose(tip_angle_deg(sim)[lodged], got, atol=0.05), hours
    assert np.all(lodged_deg(sim)[lodged] < 1e-3), 'upright again after 60 h'
    assert np.array_equal(sim.state.lodge.numpy()[lodged], sim.model.rest_dir.numpy()[lodged])


def _maps(sim: Simulation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (sim.trampling_map().data.astype(int), sim.damage_map().data.astype(int),
            sim.track_age_map().data)


def test_one_long_advance_equals_many_short_ones_and_small_steps():
    runs = {}
    for how in ('one', 'hours', 'steps'):
        sim = fresh()
        drive(sim)
        before = _maps(sim)
        if how == 'one':
            sim.advance(72 * HOUR)
        elif how == 'hours':
            for _ in range(72):
                sim.advance(HOUR)
        else:
            for _ in range(4320):
                sim.step({}, 60.0)
        runs[how] = _maps(sim) + (sim.time,)
    assert np.abs(before[0] - runs['one'][0]).max() > 20, 'the track recovers over 72 h'
    for how in ('hours', 'steps'):
        flat, damage, age, t = runs[how]
        assert t == pytest.approx(runs['one'][3], abs=1e-6)
        assert np.abs(flat - runs['one'][0]).max() <= 1, how
        assert np.abs(damage - runs['one'][1]).max() <= 1, how
        assert np.allclose(age, runs['one'][2], atol=1e-3), how
    age = runs['one'][2]
    touched = age >= 0
    assert touched.any() and (~touched).any()
    assert np.allclose(age[touched], 72.0, atol=0.01), 'hours since the pass'


def test_a_touch_below_the_yield_returns_to_rest_exactly():
    sim = fresh()
    drive(sim, 'feather')                     # 1 kg on the tank's footprint: ~2 Pa
    sim.advance(10.0)                         # 40 spring time constants
    touched = sim.state.contact_time.numpy() >= 0.0
    assert touched.sum() > 200, 'the light vehicle touched the grass'
    # The spring-back target is the rest pose itself, bit for bit; the blades stand on it
    # (to float32 rounding of the walk's last step: the settle check reads the tip).
    assert np.array_equal(sim.state.lodge.numpy(), sim.model.rest_dir.numpy())
    rest = new_state(sim.model)
    assert np.abs(sim.state.nodes.numpy() - rest.nodes.numpy()).max() < 1e-6
    assert not sim.state.lodged.numpy().any() and not sim.state.damage.numpy().any()
    assert not sim.state.recovering.numpy().any()
    assert sim.damage_map().data.max() == 0
    # The same pass of the 60 t tank does lodge them (the test can fail).
    sim = fresh()
    drive(sim)
    assert lodged_deg(sim)[touched].mean() > 20.0


def _damage_after_passes(name: str, passes: int) -> list[float]:
    sim = fresh()
    means = []
    hit_every = None
    for _ in range(passes):
        drive(sim, name)
        sim.advance(60.0)                    # > pass gap, well before the re-erection onset
        hit = contact_times(sim.state) > sim.time - 120.0
        hit_every = hit if hit_every is None else hit_every & hit
        means.append(sim.state.damage.numpy().astype(np.float64))
    return [float(m[hit_every].mean()) for m in means]


def test_multipass_coefficients_are_inside_kanes_range():
    tank = _damage_after_passes('tank', 8)
    truck = _damage_after_passes('truck', 8)
    mpc_tank, mpc_truck = tank[-1] / tank[0], truck[-1] / truck[0]
    for mpc in (mpc_tank, mpc_truck):
        assert 0.98 <= mpc <= 4.44
    assert mpc_tank > mpc_truck, 'tracked and heavier: higher coefficient'
    assert abs(mpc_tank - 2.0) < 0.3, 'Kane 2010: M1A1 straight runs, MPC 2'
    assert abs(mpc_truck - 1.0) < 0.1, 'Kane 2010: wheeled straight runs, MPC 1'
    assert all(b >= a for a, b in zip(tank, tank[1:])), 'damage never falls between passes'


def test_cover_after_passes_follows_coles_quadratic():
    sim = fresh()
    pose = VehiclePose.from_xy_yaw(0.3, 0.0, 0.0, speed=SPEED)
    counts, cover = [], []
    under = None
    for x in range(1, 501):
        sim.step({'tank': pose}, DT)             # a pass: the track over the field
        sim.step({}, 10.0)                       # the next pass comes 10 s later
        if under is None:
            under = sim.state.damage.numpy() > 0.0
            assert under.sum() > 200
        if x in (1, 2, 3, 5, 8, 12, 20, 30, 50, 80, 120, 170, 230, 300, 400, 500):
            counts.append(x)
            cover.append(1.0 - float(sim.state.damage.numpy()[under].mean()))
    c, b, a = np.polyfit(np.asarray(counts, float), np.asarray(cover), 2)
    assert b < 0.0, 'cover falls with passes (Y = A - B X + C X^2, B > 0)'
    assert c > 0.0, 'positive curvature (Cole 1995)'
    fit = np.polyval((c, b, a), counts)
    r2 = 1.0 - np.sum((cover - fit) ** 2) / np.sum((cover - np.mean(cover)) ** 2)
    assert r2 > 0.9, r2
    assert 0.0 < cover[-1] < cover[0] < 1.0


def test_broken_blades_stay_down_until_regrown():
    # Damage past the break threshold (0.6) in one pass; regrowth with a 1-day time constant.
    profile = PROFILES['temperate_meadow'].replace(damage_rate=50.0, regrowth_days=1.0)
    sim = fresh(SolverConfig(recovery=profile))
    drive(sim)
    theta0 = lodged_deg(sim)
    d0 = sim.state.damage.numpy().astype(np.float64)
    broken = (d0 > 0.9) & (theta0 > 5.0)
    assert broken.sum() > 200
    # Regrown below 0.6 after ln(D / 0.6) days: no rise before that (onset added).
    delay_h = 24.0 * np.log(d0[broken] / 0.6) + ONSET_H
    sim.advance(float(delay_h.min()) * HOUR - 60.0)
    assert np.allclose(lodged_deg(sim)[broken], theta0[broken], atol=1e-3), 'broken: down'
    sim.advance(float(delay_h.max()) * HOUR + 10 * HOUR - sim.time)
    contact = contact_times(sim.state)[broken]          # (the clock origin moved on)
    elapsed_h = (sim.time - contact) / HOUR
    want = np.maximum(0.0, theta0[broken] - RATE_DEG_PER_H * (elapsed_h - delay_h))
    got = lodged_deg(sim)[broken]
    assert np.allclose(got, want, atol=0.05)
    assert np.all((theta0[broken] - got > 15.0) | (got < 1e-3)), 'then they re-erect'


def test_a_damaged_blade_bends_more():
    """Stiffness x (1 - 0.5 D): the same push bends a damaged blade further."""
    sim = fresh()
    pose = VehiclePose.from_xy_yaw(0.3, 0.0, 0.0, speed=SPEED)
    sim.step({'tank': pose}, DT)
    first = tip_angle_deg(sim)
    sim.reset()
    sim.state.damage.fill_(1.0)                   # as if broken by earlier passes, now
    sim.state.contact_time.fill_(0.0)
    sim.step({'tank': pose}, DT)
    hit = sim.state.num.numpy() > 0
    assert hit.sum() > 200
    assert np.mean(tip_angle_deg(sim)[hit] > first[hit] + 1e-3) > 0.5


def test_reset_resets_the_slow_state():
    sim = fresh()
    drive(sim)
    sim.advance(HOUR)
    assert sim.state.recovering.numpy().any() and sim.damage_map().data.max() > 0
    sim.reset()
    st = sim.state
    assert not st.lodged.numpy().any() and not st.damage.numpy().any()
    assert not st.passes.numpy().any() and not st.pass_peak.numpy().any()
    assert np.all(np.isnan(contact_times(st))) and st.clock_origin == 0.0
    assert not st.recovering.numpy().any()
    assert sim.time == 0.0
    damage, age = sim.damage_map(), sim.track_age_map()
    flat = sim.trampling_map()
    assert damage.data.shape == flat.data.shape and age.data.shape == flat.data.shape
    assert np.array_equal(damage.data == -1, flat.data == -1)
    assert damage.data.max() == 0 and np.all(age.data == -1.0)


def test_damage_map_is_the_mean_damage_per_cell():
    sim = fresh()
    drive(sim)
    d = sim.state.damage.numpy().astype(np.float64)
    bpp = sim.model.layout.blades_per_patch
    px, py = sim.model.layout.patches
    per_patch = d.reshape(-1, bpp).mean(axis=1).reshape(py, px)       # regrowth: seconds
    data = sim.damage_map().data
    assert data.shape == (py, px) == sim.trampling_map().data.shape   # map cell = patch
    assert np.abs(data - np.rint(100 * per_patch)).max() <= 1
    assert data.max() > 2


def test_profiles_and_parameters():
    values = {p.name: p.default for p in all_params(['tank'])}
    assert recovery_from_values(values) == PROFILES['temperate_meadow']
    values.update({'grass.profile': 'sports_turf', 'grass.onset_h': 1.0})
    turf = recovery_from_values(values)
    assert turf.name == 'sports_turf' and turf.onset_h == 1.0
    assert turf.yield_severity > PROFILES['temperate_meadow'].yield_severity
    assert settings_from_values(values).solver.recovery == turf
    for key, bad, word in (('grass.profile', 'lawn', 'grass.profile'),
                           ('grass.onset_h', -2.0, 'grass.onset_h'),
                           ('grass.joints', 0, 'grass.joints'),
                           ('vehicles.tank.mass_kg', 0.0, 'mass_kg'),
                           ('vehicles.tank.running_gear', 'legs', 'running_gear')):
        with pytest.raises(ParameterError, match=word):
            settings_from_values({**values, key: bad})
    vals = {**values, 'vehicles.tank.mass_kg': 50.0, 'vehicles.tank.running_gear': 'wheeled'}
    spec = settings_from_values(vals).vehicles[0]
    assert spec.resolved_mass_kg == 50.0 and not spec.tracked
    assert VehicleSpec().resolved_mass_kg == 60_000.0 and VehicleSpec().tracked


def test_sports_turf_resists_more_than_meadow():
    out = {}
    for name in ('temperate_meadow', 'sports_turf'):
        sim = fresh(SolverConfig(recovery=PROFILES[name]))
        drive(sim, 'truck')
        hit = np.isfinite(contact_times(sim.state))
        out[name] = float(sim.state.damage.numpy()[hit].mean())
    assert 0.0 < out['sports_turf'] < out['temperate_meadow']
    assert math.isfinite(out['temperate_meadow'])
