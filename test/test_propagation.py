"""Force propagation, "population breeding" (paper §3.3.1), on hand-built states.

A 6 m x 4 m field with 256 blades per cell: a 96 x 64 blade grid, cells of 16 x 16 blades and
patches of 4 x 4. Ancestors (generation 0) are written by hand into `state.gen` / `state.force`
and `solver.propagate` runs alone; expectations are hand computations: along the grid axis a
force component points to, generation k holds att^k times it, while the parent's |force| > L.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from grass_sim.config import FieldConfig, SolverConfig
from grass_sim.core.model import build_model
from grass_sim.core.state import new_state
from grass_sim.solver.solver import SolverTrample

FIELD = FieldConfig(size=(6.0, 4.0), blades_per_cell=256)


@pytest.fixture(scope='module')
def model(device):
    return build_model(FIELD, [], device)


def index(model, gx, gy):
    """Storage index of grid slot (gx, gy): its resident patch (the tile table,
    `grass_sim.core.residency`; this field is one tile, so patch-major over the grid) times
    the blades per patch, plus its slot, row-major inside the patch."""
    side = model.layout.side
    patch = model.pool.lookup(np.asarray(gx) // side, np.asarray(gy) // side).astype(np.int64)
    return patch * side * side + (np.asarray(gy) % side) * side + np.asarray(gx) % side


def grids(model, state):
    """(gen, force) as (H, W) and (H, W, 3) arrays indexed [gy, gx]."""
    w, h = model.layout.blade_grid
    gx, gy = np.meshgrid(np.arange(w), np.arange(h))
    idx = index(model, gx, gy)
    return state.gen.numpy()[idx], state.force.numpy()[idx]


SERIAL = False
"""Which schedule `run` uses; the autouse fixture below runs every test with both."""


@pytest.fixture(autouse=True, params=['per-generation launches', 'one serial launch'])
def schedule(request):
    """Run each test with the parallel per-generation launches and with `propagate_frontier`
    (the CPU host step's schedule, chosen by passing the listed patches as a domain mask)."""
    global SERIAL
    SERIAL = request.param == 'one serial launch'
    yield
    SERIAL = False


def run(model, ancestors, *, att=0.5, life=0.5, generations=16, threads=1, patches=None,
        serial=None):
    """Propagate from {(gx, gy): force} over the listed patches (default all); (gen, force)."""
    solver = SolverTrample(model, SolverConfig(attenuation=att, life_threshold=life),
                           threads=threads)
    state = new_state(model)
    gen = state.gen.numpy()
    force = state.force.numpy()
    for (gx, gy), f in ancestors.items():
        gen[index(model, gx, gy)] = 0
        force[index(model, gx, gy)] = f
    state.gen.assign(gen)
    state.force.assign(force)
    ids = np.arange(model.layout.patch_count) if patches is None else np.asarray(patches)
    domain = None
    if SERIAL if serial is None else serial:
        px, py = model.layout.patches
        domain = np.zeros(py * px, bool)
        domain[ids] = True
        domain = domain.reshape(py, px)
    solver.propagate(state, wp.array(ids.astype(np.int32), dtype=wp.int32, device=model.device),
                     len(ids), generations, domain=domain)
    return grids(model, state)


def expect_untouched(gen, force, reached):
    """Everything but the `reached` slots (list of (gx, gy)) is unreached with no force."""
    mask = np.ones(gen.shape, bool)
    for gx, gy in reached:
        mask[gy, gx] = False
    assert np.all(gen[mask] == -1), np.argwhere((gen != -1) & mask)[:5]
    assert np.all(force[mask] == 0.0)


def test_storage_index_matches_the_layout(model):
    gx, gy = model.layout.grid_coords()
    assert np.array_equal(index(model, gx, gy), np.arange(model.blade_count))
    assert model.layout.blade_grid == (96, 64) and model.layout.side == 4


def test_force_falls_by_att_per_generation_across_patch_and_cell_borders(model):
    # Ancestor in the last column of cell 0 (gx = 15), pushing +x with |F| = 4.
    gen, force = run(model, {(15, 21): (4.0, 0.0, 0.0)}, att=0.5, life=0.5)
    for k, f in ((1, 2.0), (2, 1.0), (3, 0.5)):          # 16, 17, 18 lie in cell 1
        assert gen[21, 15 + k] == k
        assert np.allclose(force[21, 15 + k], (f, 0.0, 0.0), rtol=1e-6, atol=0)
    # Generation 3 has |F| = 0.5 = L: it is dead, so it has no children.
    assert gen[21, 19] == -1 and not force[21, 19].any()
    expect_untouched(gen, force, [(15 + k, 21) for k in range(4)])
    assert gen[21, 15] == 0


def test_force_splits_into_its_grid_axis_components(model):
    # F = (-3, 2): a -x ray of -3 att^k and a +y ray of 2 att^k, from a cell corner.
    att, life = 0.8, 0.5
    gen, force = run(model, {(32, 16): (-3.0, 2.0, 0.0)}, att=att, life=life, generations=20)
    # Child k exists while its parent (k - 1) is alive: c att^(k-1) > L.
    kx = 1 + max(k for k in range(1, 40) if 3.0 * att ** (k - 1) > life)
    ky = 1 + max(k for k in range(1, 40) if 2.0 * att ** (k - 1) > life)
    assert (kx, ky) == (10, 8)               # last reached: 9 along -x, 7 along +y
    reached = [(32, 16)]
    for k in range(1, kx):
        assert gen[16, 32 - k] == k, k
        assert np.allclose(force[16, 32 - k], (-3.0 * att ** k, 0.0, 0.0), rtol=1e-5, atol=0)
        reached.append((32 - k, 16))
    for k in range(1, ky):
        assert gen[16 + k, 32] == k, k
        assert np.allclose(force[16 + k, 32], (0.0, 2.0 * att ** k, 0.0), rtol=1e-5, atol=0)
        reached.append((32, 16 + k))
    expect_untouched(gen, force, reached)     # nothing behind (+x, -y), nothing diagonal


def test_generation_limit_stops_the_spread(model):
    gen, force = run(model, {(50, 40): (0.0, -8.0, 0.0)}, att=0.9, life=0.1, generations=3)
    expect_untouched(gen, force, [(50, 40 - k) for k in range(4)])
    assert [gen[40 - k, 50] for k in range(4)] == [0, 1, 2, 3]
    assert np.allclose(force[37, 50], (0.0, -8.0 * 0.9 ** 3, 0.0), rtol=1e-6)


def test_meeting_rays_sum_and_do_not_revisit(model):
    # Two ancestors four slots apart push at each other: generation 2 meets in the middle.
    gen, force = run(model, {(40, 30): (2.0, 0.0, 0.0), (44, 30): (-2.0, 0.0, 0.0)},
                     att=0.9, life=0.1)
    assert [gen[30, x] for x in range(40, 45)] == [0, 1, 2, 1, 0]
    assert np.allclose(force[30, 41], (1.8, 0, 0), rtol=1e-6)
    assert np.allclose(force[30, 43], (-1.8, 0, 0), rtol=1e-6)
    assert np.allclose(force[30, 42], (0, 0, 0), atol=1e-6)      # 1.62 - 1.62, then dead
    assert np.allclose(force[30, 40], (2, 0, 0)) and np.allclose(force[30, 44], (-2, 0, 0))
    expect_untouched(gen, force, [(x, 30) for x in range(40, 45)])


def test_an_ancestor_in_the_way_is_not_revisited(model):
    gen, force = run(model, {(10, 5): (2.0, 0.0, 0.0), (12, 5): (0.0, 3.0, 0.0)})
    assert gen[5, 11] == 1 and np.allclose(force[5, 11], (1.0, 0, 0))
    assert gen[5, 12] == 0 and np.allclose(force[5, 12], (0, 3.0, 0))   # untouched ancestor
    assert gen[5, 13] == -1                                              # A's ray ends at B
    assert [gen[5 + k, 12] for k in range(1, 4)] == [1, 2, 3]
    assert np.allclose(force[8, 12], (0, 0.375, 0))
    expect_untouched(gen, force, [(10, 5), (11, 5), (12, 5), (12, 6), (12, 7), (12, 8)])


@pytest.mark.parametrize('slot, f', [((95, 10), (5.0, 0.0, 0.0)), ((0, 10), (-5.0, 0.0, 0.0)),
                                     ((7, 63), (0.0, 5.0, 0.0)), ((7, 0), (0.0, -5.0, 0.0))])
def test_nothing_beyond_the_field_edge(model, slot, f):
    """A force pointing out of the field reaches nobody (no wrap-around to the next row)."""
    gen, force = run(model, {slot: f})
    expect_untouched(gen, force, [slot])


def test_only_listed_patches_are_reached(model):
    # Patches of cell 0 only (patch columns 0-3, rows 0-3): the +x ray stops at the cell edge.
    px, _ = model.layout.patches
    cell0 = [py * px + qx for py in range(4) for qx in range(4)]
    gen, force = run(model, {(13, 9): (4.0, 0.0, 0.0)}, patches=cell0)
    assert [gen[9, x] for x in range(13, 17)] == [0, 1, 2, -1]
    expect_untouched(gen, force, [(13, 9), (14, 9), (15, 9)])


def reference_propagation(gen, force, att, life, generations):
    """Plain-numpy statement of the documented rule on the (H, W) grid (float32 arithmetic)."""
    gen = gen.copy()
    force = force.astype(np.float32).copy()
    att = np.float32(att)
    h, w = gen.shape
    for g in range(1, generations + 1):
        alive = (gen == g - 1) & (np.linalg.norm(force.astype(np.float64), axis=2) > life)
        fx = np.zeros((h, w), np.float32)
        fy = np.zeros((h, w), np.float32)
        reached = np.zeros((h, w), bool)
        # from the left neighbour pushing +x, the right one pushing -x, below +y, above -y
        left = np.zeros((h, w), bool)
        left[:, 1:] = alive[:, :-1] & (force[:, :-1, 0] > 0)
        fx[left] += att * np.roll(force[..., 0], 1, axis=1)[left]
        right = np.zeros((h, w), bool)
        right[:, :-1] = alive[:, 1:] & (force[:, 1:, 0] < 0)
        fx[right] += att * np.roll(force[..., 0], -1, axis=1)[right]
        below = np.zeros((h, w), bool)
        below[1:] = alive[:-1] & (force[:-1, :, 1] > 0)
        fy[below] += att * np.roll(force[..., 1], 1, axis=0)[below]
        above = np.zeros((h, w), bool)
        above[:-1] = alive[1:] & (force[1:, :, 1] < 0)
        fy[above] += att * np.roll(force[..., 1], -1, axis=0)[above]
        reached = (left | right | below | above) & (gen == -1)
        force[reached, 0] += fx[reached]
        force[reached, 1] += fy[reached]
        gen[reached] = g
    return gen, force


@pytest.fixture(scope='module')
def random_ancestors():
    rng = np.random.default_rng(11)
    slots = rng.choice(96 * 64, size=60, replace=False)
    forces = rng.normal(size=(60, 3)) * 3.0
    return {(int(s % 96), int(s // 96)): tuple(map(float, f)) for s, f in zip(slots, forces)}


def test_many_ancestors_match_the_reference(model, random_ancestors):
    gen, force = run(model, random_ancestors, att=0.7, life=0.3, generations=12)
    w, h = model.layout.blade_grid
    g0 = np.full((h, w), -1, np.int32)
    f0 = np.zeros((h, w, 3), np.float32)
    for (gx, gy), f in random_ancestors.items():
        g0[gy, gx] = 0
        f0[gy, gx] = f
    rg, rf = reference_propagation(g0, f0, 0.7, 0.3, 12)
    assert np.array_equal(gen, rg)
    assert np.allclose(force, rf, rtol=1e-6, atol=1e-7)
    assert (gen > 0).sum() > 200 and gen.max() >= 8


def test_propagation_is_identical_run_to_run_and_across_threads(model, random_ancestors):
    a = run(model, random_ancestors, att=0.7, life=0.3, generations=12, threads=1)
    b = run(model, random_ancestors, att=0.7, life=0.3, generations=12, threads=1)
    c = run(model, random_ancestors, att=0.7, life=0.3, generations=12, threads=2)
    for x, y in ((a, b), (a, c)):
        assert np.array_equal(x[0], y[0])
        assert np.array_equal(x[1], y[1])      # bit-identical forces


def test_serial_and_parallel_schedules_are_bit_identical(model, random_ancestors):
    cell0 = [p for p in range(model.layout.patch_count) if p % 24 < 12]
    for patches in (None, cell0):
        a = run(model, random_ancestors, att=0.7, life=0.3, generations=12, serial=False,
                patches=patches)
        b = run(model, random_ancestors, att=0.7, life=0.3, generations=12, serial=True,
                patches=patches)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
        assert (a[0] > 0).sum() > 100


@pytest.mark.parametrize('att, life, speed', [(0.5, 0.5, 5.0), (0.5, 0.625, 5.0),
                                              (0.8, 0.5, 3.0), (0.9, 0.05, 5.0)])
def test_generation_bound_covers_the_whole_spread(model, att, life, speed):
    """`generations` (the count a step launches) reaches as far as unlimited generations."""
    solver = SolverTrample(model, SolverConfig(attenuation=att, life_threshold=life,
                                               max_generations=64), threads=1)
    g = solver.generations([speed])
    ancestors = {(40, 30): (speed, 0.0, 0.0)}
    bounded = run(model, ancestors, att=att, life=life, generations=g)
    full = run(model, ancestors, att=att, life=life, generations=64)
    assert np.array_equal(bounded[0], full[0]) and np.array_equal(bounded[1], full[1])
    # Hand count of the last generation: the child k exists while speed att^(k-1) > L.
    last = max(k for k in range(1, 65) if speed * att ** (k - 1) > life)
    assert full[0].max() == min(last, 96 - 41)
    capped = SolverTrample(model, SolverConfig(attenuation=att, life_threshold=life,
                                               max_generations=2), threads=1)
    assert capped.generations([speed]) == 2
