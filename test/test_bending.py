"""Bending (paper §3.3.2, eqs. 10-13), spring-back and lodging under the built-in tank.

A 2 m x 2 m field (256 blades per cell) lies under the tank's left track (y = 1.45 m); the tank
drives straight across it at 5 m/s, then leaves. Invariants are checked after every step, at
every precision; the elastic time constant is checked on blades tilted by hand.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from grass_sim.config import EXACT_DEPTH, FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.simulation import Simulation
from grass_sim.core.state import new_state

FIELD = FieldConfig(size=(2.0, 2.0), center=(0.0, 1.45), blades_per_cell=256)
DEPTHS = list(range(9)) + [EXACT_DEPTH]
SPEED, DT = 5.0, 0.05


@functools.lru_cache(maxsize=None)
def _shared() -> Simulation:
    sim = Simulation(FIELD, [VehicleSpec()], SolverConfig(), device='cpu', threads=1)
    # One solver step per call of DT: the contact buffers read after each call (`drive_across`)
    # are then every step's, and the bending is checked step by step.
    sim.time_step = DT
    return sim


def fresh(solver: SolverConfig) -> Simulation:
    """The module's simulation, reset to rest with `solver` (one tank build for the file)."""
    sim = _shared()
    sim.reset()
    sim.set_solver_config(solver)
    return sim


def check_invariants(sim: Simulation, where: str) -> None:
    """Length preservation, ground, fixed roots: after any step."""
    model = sim.model
    nodes = sim.state.nodes.numpy().astype(np.float64)           # (S + 1, N, 3)
    assert np.all(np.isfinite(nodes)), where
    assert np.array_equal(sim.state.nodes.numpy()[0], model.host_root), f'{where}: root moved'
    seg = model.length.numpy().astype(np.float64) / model.segments
    lengths = np.linalg.norm(np.diff(nodes, axis=0), axis=2)      # (S, N)
    rel = np.abs(lengths / seg[None, :] - 1.0)
    assert rel.max() <= 1e-4, f'{where}: a segment changed length by {rel.max():.2e} relative'
    assert nodes[..., 2].min() >= 0.0, f'{where}: a vertex below the ground'
    clearance = sim.solver_config.ground_clearance
    # float32: a vertex set to exactly `clearance` may round one ulp (1e-10 m) below it.
    low = nodes[1:, :, 2].min()
    assert low >= clearance - 1e-7, f'{where}: a vertex at z = {low} below the clearance'


def drive_across(sim: Simulation, check: bool = True) -> np.ndarray:
    """Drive the tank along y = 0 from x = -4.8 to x = 4.8; return the blades it hit."""
    hit = np.zeros(sim.model.blade_count, bool)
    steps = int(round(9.6 / (SPEED * DT))) + 1
    for i in range(steps):
        x = -4.8 + SPEED * DT * i
        sim.step({'tank': VehiclePose.from_xy_yaw(x, 0.0, 0.0, speed=SPEED)}, DT)
        hit |= sim.state.num.numpy() > 0
        if check:
            check_invariants(sim, f'step {i} (x = {x:.2f})')
    return hit


def lodged_pose(sim: Simulation) -> np.ndarray:
    """Each blade straight along its lodged direction, (S + 1, N, 3) float64."""
    model = sim.model
    seg = model.length.numpy().astype(np.float64) / model.segments
    k = np.arange(model.segments + 1, dtype=np.float64)
    lodge = sim.state.lodge.numpy().astype(np.float64)
    return (model.host_root[None].astype(np.float64)
            + k[:, None, None] * seg[None, :, None] * lodge[None])


def under_track(sim: Simulation) -> np.ndarray:
    """Blades rooted under the left track's ground run (5 cm in from its sides)."""
    return np.abs(sim.model.host_root[:, 1] - 1.45) < 0.25


@functools.lru_cache(maxsize=None)
def pass_and_recover(depth: int) -> dict:
    """Drive the tank across, then 50 steps without it; invariants checked after every step.

    Returns the arrays both tests below need (computed once per precision).
    """
    sim = fresh(SolverConfig(precision=depth))
    out = {'rest_tip': sim.model.rest_tip_z.numpy(), 'under': under_track(sim),
           'rest_z': sim.model.rest_dir.numpy()[:, 2]}
    out['hit'] = drive_across(sim)
    # The tank has left (its rear, x = -3.25 in its frame, is past the field's far edge).
    out['tip_leave'] = sim.blade_vertices()[:, -1, 2].copy()
    # Spring back with no vehicle: toward the lodged pose, never away from it, then settle.
    target = lodged_pose(sim)[-1]
    dist = np.linalg.norm(sim.blade_vertices()[:, -1].astype(np.float64) - target, axis=1)
    out['away'] = 0.0
    for i in range(50):
        sim.step({}, DT)
        check_invariants(sim, f'recovery step {i}')
        new_dist = np.linalg.norm(sim.blade_vertices()[:, -1].astype(np.float64) - target,
                                  axis=1)
        out['away'] = max(out['away'], float((new_dist - dist).max()))
        dist = new_dist
    out['tip_end'] = sim.blade_vertices()[:, -1, 2].copy()
    out['unsettled'] = bool(sim.state.unsettled.any())
    out['off_lodged'] = float(np.abs(sim.state.nodes.numpy() - lodged_pose(sim)).max())
    before = sim.state.nodes.numpy().copy()
    for _ in range(3):
        sim.step({}, DT)
    out['still'] = bool(np.array_equal(before, sim.state.nodes.numpy()))
    out['lodge_z'] = sim.state.lodge.numpy()[:, 2]
    return out


@pytest.mark.parametrize('depth', DEPTHS)
def test_bending_invariants_flattening_and_spring_back(depth):
    r = pass_and_recover(depth)               # length, ground and root checks run inside
    under, hit, rest_tip = r['under'], r['hit'], r['rest_tip']
    assert under.sum() > 200 and np.all(hit[under]), 'the track runs over these blades'
    assert np.all(r['tip_leave'][under] < rest_tip[under] - 1e-3), 'a run-over blade is not lower'
    # A blade pressed out of the tank (`kernels.penetration`) lies kinked on the ground; the
    # walk of eq. 13 from the root may carry its tip up to about a millimetre away at first
    # (measured 1.2 mm at precision 1; none at the other precisions).
    assert r['away'] <= 2e-3, 'springing back, a tip moved away from its lodged pose'
    rise = r['tip_end'] - r['tip_leave']
    # Pressed blades rise a little toward their lodged pose (a few may sink a little: lodging
    # never leans back, so a blade that bounced up under the track settles lower again).
    assert rise[under].mean() > 1e-3, 'pressed blades should rise a little on average'
    assert np.mean(rise[under] > 0.0) > 0.75, 'most pressed blades should rise'
    assert np.all(r['tip_end'][under] < rest_tip[under] - 1e-3), 'lodging keeps them lower'
    # Settled: every blade lies exactly on its lodged pose and no longer moves.
    assert not r['unsettled']
    assert r['off_lodged'] < 1e-5
    assert r['still']
    # Lodging leans blades further from upright, never back beyond their rest lean.
    assert np.all(r['lodge_z'] <= r['rest_z'] + 1e-7)
    assert np.all(r['lodge_z'][under] < r['rest_z'][under] - 1e-3)


FLAT_ENOUGH = 0.85
"""Fraction of run-over blades that must end at least 50% flattened. With the default tree
96-100% do at every precision; with split='sah' only 81% at precision 8 (median split: 71%),
where blades dither inside deep nodes whose normals change direction from step to step."""


def _flattening(depth: int) -> tuple[float, float]:
    """Fractions of run-over blades >= 50% flat right after the pass and once settled."""
    r = pass_and_recover(depth)
    under = r['under']
    flat_leave = 1.0 - r['tip_leave'][under] / r['rest_tip'][under]
    flat_end = 1.0 - r['tip_end'][under] / r['rest_tip'][under]
    return float(np.mean(flat_leave >= 0.5)), float(np.mean(flat_end >= 0.5))


@pytest.mark.parametrize('depth', DEPTHS)
def test_track_flattens_the_grass_it_runs_over(depth):
    """The track's ground run is 1 cm above the ground: blades it ran over end >= 50% flat.

    (Before EqN was normalised, precisions 6-8 left 26-71% of them standing: a blade inside
    deep nodes was bent back and forth by weak normals whose horizontal part flips sign.)
    """
    leave, end = _flattening(depth)
    assert leave >= FLAT_ENOUGH and end >= FLAT_ENOUGH, (leave, end)


def _tilt(sim: Simulation, theta0: float) -> np.ndarray:
    """Put every blade straight, tilted by theta0 from its rest direction toward +x."""
    model = sim.model
    r = model.rest_dir.numpy().astype(np.float64)
    ex = np.array([1.0, 0.0, 0.0])
    w = ex - (r @ ex)[:, None] * r
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    u = math.cos(theta0) * r + math.sin(theta0) * w
    seg = model.length.numpy().astype(np.float64) / model.segments
    k = np.arange(model.segments + 1, dtype=np.float64)
    nodes = model.host_root[None] + k[:, None, None] * seg[None, :, None] * u[None]
    nodes[0] = model.host_root
    sim.state.nodes.assign(nodes.astype(np.float32))
    sim.state.unsettled[:] = True
    return r


def _angles(sim: Simulation, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(angle of root-tip from the rest direction [rad], worst off-line distance [m])."""
    v = sim.blade_vertices().astype(np.float64)
    axis = v[:, -1] - v[:, 0]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    cos = np.clip((axis * r).sum(1), -1.0, 1.0)
    rel = v - v[:, :1]
    off = np.linalg.norm(rel - (rel * axis[:, None]).sum(-1, keepdims=True) * axis[:, None],
                         axis=-1)
    return np.arccos(cos), off.max()


@pytest.mark.parametrize('tau, dt', [(0.25, 0.01), (0.25, 0.05), (0.1, 0.02)])
def test_elastic_return_decays_with_the_spring_time_constant(tau, dt):
    """A deflected blade (plasticity 0: no lodging) returns like exp(-t / tau), straight."""
    solver = SolverConfig(precision=3, spring_tau=tau, plasticity=0.0)
    sim = fresh(solver)
    theta0 = 0.12
    r = _tilt(sim, theta0)
    theta, _ = _angles(sim, r)
    assert np.allclose(theta, theta0, atol=1e-4)
    t = 0.0
    checked = 0
    while t < 2.5 * tau:
        sim.step({}, dt)
        t += dt
        theta, off = _angles(sim, r)
        check_invariants(sim, f't = {t:.2f}')
        assert off < 1e-5, 'an elastic return of a straight blade keeps it straight'
        want = theta0 * math.exp(-t / tau)
        if want > 0.02:                    # before the 1 mm snap onto the rest pose
            assert np.allclose(theta, want, rtol=0.03), (t, theta.min(), theta.max(), want)
            checked += 1
    assert checked >= 3
    # Well after 10 tau every blade is back on its rest pose and settled (no plastic memory).
    for _ in range(int(round(10 * tau / dt))):
        sim.step({}, dt)
    rest = new_state(sim.model).nodes.numpy()
    assert np.abs(sim.state.nodes.numpy() - rest).max() < 1e-6
    assert np.array_equal(sim.state.lodge.numpy(), sim.model.rest_dir.numpy())
    assert not sim.state.unsettled.any()


@pytest.mark.parametrize('depth', [3, EXACT_DEPTH])
def test_without_plasticity_the_grass_returns_to_rest_after_the_tank(depth):
    solver = SolverConfig(precision=depth, plasticity=0.0)
    sim = fresh(solver)
    hit = drive_across(sim, check=False)
    assert hit.sum() > 250
    assert np.abs(sim.state.nodes.numpy() - new_state(sim.model).nodes.numpy()).max() > 0.01
    for _ in range(int(round(4.0 / DT))):        # 16 tau
        sim.step({}, DT)
    assert np.array_equal(sim.state.lodge.numpy(), sim.model.rest_dir.numpy())
    rest = new_state(sim.model).nodes.numpy()
    assert np.abs(sim.state.nodes.numpy() - rest).max() < 1e-6
    assert np.abs(sim.patch_flattened()).max() < 0.01


# Threads 1 vs 2 for whole steps (bending included): test_determinism.py.
