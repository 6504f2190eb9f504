"""Determinism (same seed and inputs, bit-identical CPU state) and the planting of the field."""

from __future__ import annotations

import math

import numpy as np
import pytest

from grass_sim.config import EXACT_DEPTH, FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.field import FieldLayout, plant_blades
from grass_sim.core.simulation import Simulation
from grass_sim.core.state import new_state

FIELD = FieldConfig(size=(6.0, 4.0), blades_per_cell=256)


def drive(sim: Simulation, steps: int = 24) -> int:
    """The tank crosses diagonally at 5 m/s (given velocity); a second tank with velocity
    derived from its poses crosses the other way. Returns the most blades a step deformed."""
    most = 0
    for i in range(steps):
        t = 0.05 * i
        report = sim.step({'tank': VehiclePose.from_xy_yaw(-5.0 + 5.0 * t, -1.0 + 0.5 * t, 0.1,
                                                           speed=5.0),
                           'other': VehiclePose.from_xy_yaw(3.0 - 4.0 * t, 4.5 - 3.0 * t, -2.5)},
                          0.05)
        most = max(most, report.active_blades)
    return most


def snapshot(sim: Simulation) -> dict:
    s = sim.state
    return {'nodes': s.nodes.numpy().copy(), 'lodge': s.lodge.numpy().copy(),
            'patch_flat': s.patch_flat.numpy().copy(), 'map': sim.trampling_map().data.copy()}


def make(seed=7, precision=3, threads=1, device: str = 'cpu'):
    return Simulation(FIELD.replace(seed=seed),
                      [VehicleSpec(name='tank'), VehicleSpec(name='other')],
                      SolverConfig(precision=precision), device=device, threads=threads)


@pytest.fixture(scope='module')
def sims(device):
    """Three independent Simulations of the same field: two on one thread, one on two."""
    return [make(threads=t, device=device) for t in (1, 1, 2)]


@pytest.mark.parametrize('precision', [3, EXACT_DEPTH])
def test_same_seed_same_inputs_bit_identical(sims, precision):
    runs = []
    for sim in sims:
        sim.reset()
        sim.set_solver_config(SolverConfig(precision=precision))
        most = drive(sim)
        runs.append(snapshot(sim))
    moved = np.abs(runs[0]['nodes'] - new_state(sims[0].model).nodes.numpy()).max()
    assert moved > 0.1, 'the drive should bend grass'
    # Shares hold at least SHARE_MIN (1,024) blades: 2,048 already split over two threads (at
    # exact, blades pressed out of the tank settle on the ground: about 4,000 deform at most).
    assert most >= 2048, 'launches this large are split over the two threads'
    for other in runs[1:]:
        for key in runs[0]:
            assert np.array_equal(runs[0][key], other[key]), key


def test_reset_gives_back_the_initial_state(sims):
    sim = sims[0]
    sim.reset()
    sim.set_solver_config(SolverConfig(precision=3))
    fresh = snapshot(sim)
    drive(sim, steps=10)
    assert not np.array_equal(fresh['nodes'], sim.state.nodes.numpy())
    sim.reset()
    assert sim.time == 0.0
    for key, value in snapshot(sim).items():
        assert np.array_equal(fresh[key], value), key
    assert np.array_equal(fresh['nodes'], new_state(sim.model).nodes.numpy())


def test_different_seed_different_field(sims, device):
    a, b = plant_blades(FIELD), plant_blades(FIELD.replace(seed=8))
    same = plant_blades(FIELD.replace(seed=7))
    for name in ('root', 'length', 'rest_dir', 'stiffness', 'width'):
        assert np.array_equal(getattr(a, name), getattr(same, name)), name
    for name, x, y in (('root', a.root[:, :2], b.root[:, :2]), ('length', a.length, b.length),
                       ('rest_dir', a.rest_dir, b.rest_dir), ('width', a.width, b.width),
                       ('stiffness', a.stiffness, b.stiffness)):
        assert (x != y).mean() > 0.99, name
    other = make(seed=8, device=device)
    assert np.array_equal(sims[0].model.host_root, a.root)
    assert np.array_equal(other.model.host_root, b.root)
    for sim in (sims[0], other):
        sim.reset()
        sim.set_solver_config(SolverConfig(precision=3))
        drive(sim)
    assert not np.array_equal(sims[0].state.nodes.numpy(), other.state.nodes.numpy())


@pytest.mark.parametrize('config', [
    FIELD,
    FieldConfig(size=(5.5, 3.2), center=(10.0, -4.0), blades_per_cell=64, seed=3),
    FieldConfig(size=(2.0, 2.0), cell_size=0.5, patches_per_cell=2, blades_per_cell=36,
                height_range=(0.2, 0.2), lean_max=0.0, seed=0),
])
def test_planting(config):
    blades = plant_blades(config)
    layout = FieldLayout(config)
    cx, cy = math.ceil(config.size[0] / config.cell_size - 1e-9), \
        math.ceil(config.size[1] / config.cell_size - 1e-9)
    n = cx * cy * config.blades_per_cell
    assert config.blade_count == n
    for name in ('root', 'length', 'rest_dir', 'stiffness', 'width'):
        assert len(getattr(blades, name)) == n, name
    # Every root inside its own patch (storage is patch-major: patch = index // per patch).
    per_patch = config.blades_per_cell // config.patches_per_cell ** 2
    patch = np.arange(n) // per_patch
    ppx = cx * config.patches_per_cell
    ps = config.cell_size / config.patches_per_cell
    ox = config.center[0] - 0.5 * cx * config.cell_size
    oy = config.center[1] - 0.5 * cy * config.cell_size
    x0 = ox + (patch % ppx) * ps
    y0 = oy + (patch // ppx) * ps
    root = blades.root.astype(np.float64)
    eps = 1e-5
    assert np.all((root[:, 0] > x0 - eps) & (root[:, 0] < x0 + ps + eps))
    assert np.all((root[:, 1] > y0 - eps) & (root[:, 1] < y0 + ps + eps))
    assert np.all(root[:, 2] == 0.0)
    # Each patch holds its share of blades, spread over it (no two in the same spot).
    assert np.all(np.bincount(patch) == per_patch)
    assert len(np.unique(np.round(root[:, :2], 6), axis=0)) == n
    # Heights, widths, stiffnesses within their ranges; rest directions unit, lean bounded.
    d = blades.rest_dir.astype(np.float64)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    height = blades.length.astype(np.float64) * d[:, 2]
    lo, hi = config.height_range
    assert np.all((height >= lo - 1e-6) & (height <= hi + 1e-6))
    assert np.all(np.arccos(np.clip(d[:, 2], -1, 1)) <= config.lean_max + 1e-3)
    assert np.all((blades.width >= config.width_range[0] - 1e-7)
                  & (blades.width <= config.width_range[1] + 1e-7))
    assert np.all((blades.stiffness >= config.stiffness_range[0] - 1e-6)
                  & (blades.stiffness <= config.stiffness_range[1] + 1e-6))
    if hi > lo:
        # Uniform in the range: both ends are approached.
        assert height.min() < lo + 0.05 * (hi - lo) and height.max() > hi - 0.05 * (hi - lo)
    assert layout.blade_grid[0] * layout.blade_grid[1] == n


@pytest.mark.parametrize('precision', [3, EXACT_DEPTH])
def test_device_resident_step_equals_host_culled_step(precision, device):
    """The GPU's step (patch lists built on the device, launches over their capacity) run on
    the CPU gives bit-for-bit the host-culled step's state: two vehicles, their paths crossing
    (accumulated forces), then both gone while the grass springs back."""
    from grass_sim.solver.solver import SolverTrample

    host, resident = (make(precision=precision, device=device) for _ in range(2))
    resident.solver = SolverTrample(resident.model, resident.solver_config, threads=1,
                                    resident=True)
    for sim in (host, resident):
        drive(sim, steps=24)
    mid = snapshot(host)
    assert np.abs(mid['nodes'] - new_state(host.model).nodes.numpy()).max() > 0.1
    for key, value in snapshot(resident).items():
        assert np.array_equal(mid[key], value), key
    for _ in range(6):                     # nobody on the field: spring-back only
        for sim in (host, resident):
            sim.step({}, 0.05)
    end = snapshot(host)
    assert not np.array_equal(end['nodes'], mid['nodes'])
    for key, value in snapshot(resident).items():
        assert np.array_equal(end[key], value), key
    assert np.array_equal(host.state.unsettled, resident.state.unsettled_dev.numpy() != 0)


def test_a_vehicle_standing_still_holds_its_grass_and_needs_no_new_collision():
    """The tank drives, stands on the grass, drives on; the other vehicle stands all along.

    Under a standing vehicle (EqF = 0) the blades it touches keep their pose to the bit; its
    collision is then reused instead of run again, and that gives bit-for-bit the state of
    colliding every step, as does the GPU's step (run here on the CPU)."""
    from grass_sim.solver.solver import SolverTrample

    def wide(threads: int) -> Simulation:
        return Simulation(FIELD.replace(size=(16.0, 5.0)),
                          [VehicleSpec(name='tank'), VehicleSpec(name='other')],
                          SolverConfig(precision=3), device='cpu', threads=threads)

    reuse, full, resident = wide(2), wide(2), wide(1)
    full.solver._holds_still = lambda state, control, ids: False
    resident.solver = SolverTrample(resident.model, resident.solver_config, threads=1,
                                    resident=True)
    reused = []
    holds = reuse.solver._holds_still
    reuse.solver._holds_still = lambda *a: reused.append(holds(*a)) or reused[-1]

    def poses(i: int) -> dict:
        x = -5.0 + 0.1 * min(i, 10) + 0.1 * max(0, i - 40)
        speed = 0.0 if 10 <= i < 40 else 2.0
        return {'tank': VehiclePose.from_xy_yaw(x, -0.4, 0.2, speed=speed),
                'other': VehiclePose.from_xy_yaw(4.5, 0.5, 0.1, speed=0.0)}

    held_nodes = []
    for i in range(50):
        for sim in (reuse, full, resident):
            sim.step(poses(i), 0.05)
        if i in (36, 38):
            held_nodes.append(reuse.state.nodes.numpy().copy())
        if i == 38:
            hit = (reuse.state.num.numpy() > 0) & (reuse.state.hit_vehicle.numpy() == 0)
    assert sum(reused) >= 40, 'both standing vehicles reuse their collisions'
    assert hit.sum() > 500
    assert np.array_equal(held_nodes[0][:, hit], held_nodes[1][:, hit])
    rest = new_state(reuse.model).nodes.numpy()
    assert np.abs(held_nodes[1][:, hit] - rest[:, hit]).max() > 0.05
    want = snapshot(full)
    for sim in (reuse, resident):
        for key, value in snapshot(sim).items():
            assert np.array_equal(want[key], value), key
