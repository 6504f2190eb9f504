"""Sparse residency (`grass_sim.core.residency`): tiles planted per tile from the seed, storage
tile-major, tiles made resident when a vehicle's reach first needs them.

A field run lazily resident must give, blade by blade (matched by grid patch and local index),
what the same field resident whole gives, on the host-culled and the device-resident path; a
drive over a field much larger than what it touches keeps only the swept tiles resident.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from grass_sim import FieldConfig, Simulation, SolverConfig, VehiclePose, VehicleSpec
from grass_sim.core.field import plant_tile, tile_patches
from grass_sim.core.tiles import TileGrid
from grass_sim.errors import FieldTooLargeError, ParameterError
from grass_sim.solver.solver import SolverTrample

FIELD = FieldConfig(size=(40.0, 20.0), blades_per_cell=256)
TANK = [VehicleSpec('tank', scale=(0.5, 0.5, 0.5))]
BLADE_ARRAYS = ('nodes', 'lodge', 'force', 'gen', 'num', 'normal', 'hit_vehicle', 'travel_dir',
                'lodged', 'damage', 'contact_time', 'passes', 'pass_peak')


def curve(sim: Simulation, steps: int = 60, x0: float = -15.0) -> None:
    """A tank curving along x, then a few steps with no vehicle."""
    for k in range(steps):
        t = 0.02 * k
        sim.step({'tank': VehiclePose.from_xy_yaw(x0 + 5.0 * t, math.sin(t), 0.2 * t,
                                                  speed=5.0)}, 0.02)
    for _ in range(5):
        sim.step({}, 0.02)


def make(residency: str, resident: bool, field: FieldConfig = FIELD) -> Simulation:
    sim = Simulation(field, TANK, SolverConfig(precision=3), device='cpu', threads=1,
                     residency=residency)
    sim.plant_ahead_s = ()      # the tiles a step needs alone (planting ahead: its own test)
    if resident:
        sim.solver = SolverTrample(sim.model, sim.solver_config, threads=1, resident=True)
    return sim


def by_identity(sim: Simulation, grid_patches: np.ndarray) -> np.ndarray:
    """Storage indices of the blades of the listed grid patches (patch by patch, local order)."""
    pool = sim.model.pool
    return pool.blades_of(pool.resident_of_grid()[grid_patches])


@pytest.mark.parametrize('resident', [False, True], ids=['host_step', 'resident_step'])
def test_lazy_residency_gives_the_all_resident_results_blade_by_blade(resident):
    full, lazy = make('all', resident), make('lazy', resident)
    assert lazy.resident_tiles == 0 and full.resident_tiles == TileGrid(FIELD).tile_count
    for sim in (full, lazy):
        curve(sim)
    assert 0 < lazy.resident_tiles < full.resident_tiles
    grid = lazy.model.pool.grid_index()
    touched = np.sort(grid[grid >= 0])
    a, b = by_identity(full, touched), by_identity(lazy, touched)
    for name in BLADE_ARRAYS:
        x, y = getattr(full.state, name).numpy(), getattr(lazy.state, name).numpy()
        same = np.array_equal(x[:, a], y[:, b]) if name == 'nodes' else \
            np.array_equal(x[a], y[b])
        assert same, name
    hit = full.state.contact_time.numpy()[a] >= 0.0
    assert hit.sum() > 1000, 'the drive should touch blades'
    # Every blade of the tiles never made resident is still at rest in the full field.
    rest = np.setdiff1d(np.arange(full.model.layout.patch_count), touched)
    others = by_identity(full, rest)
    nodes = full.state.nodes.numpy()[:, others]
    root, length = full.model.host_root[others], full.model.length.numpy()[others]
    rest_dir = full.model.rest_dir.numpy()[others]
    np.testing.assert_allclose(nodes[-1], root + length[:, None] * rest_dir, atol=1e-6)
    for bounds in ('field', None):
        ma, mb = full.trampling_map(bounds), lazy.trampling_map(bounds)
        assert np.array_equal(ma.data, mb.data) and ma.origin == mb.origin
    assert full.trampling_map().trampled_area() > 1.0


def test_tiles_are_planted_ahead_one_a_step_and_change_no_result():
    """With `plant_ahead_s` a step whose vehicles need no new tile plants at most one tile
    they would reach if they kept their velocity (the half-scale tank at 5 m/s along
    y = -0.5 m: the tiles 8 m wide ahead along x), so that the step reaching a tile finds it
    planted; every blade ends as in the field resident whole."""
    full, lazy = make('all', False), make('lazy', False)
    lazy.plant_ahead_s = (1.0, 2.0)
    before = resident_tiles(lazy)
    planted_at_reach = 0
    for k in range(60):
        pose = VehiclePose.from_xy_yaw(-15.0 + 0.1 * k, -0.5, 0.0, speed=5.0)
        needed = lazy.solver.reach_windows([lazy._control('tank', pose, 0.02)[0]])
        missing = {t for w in needed for t in lazy.model.pool.tiles_in(*w)}
        for sim in (full, lazy):
            sim.step({'tank': pose}, 0.02)
        now = resident_tiles(lazy)
        if not missing:
            assert len(now - before) <= 1              # ahead: one tile a step at most
        planted_at_reach += len(missing)
        before = now
        x = -15.0 + 0.1 * k
        if x + 5.0 * 2.0 < 5.0:                        # 2 s ahead still on the field
            tx = int((x + 5.0 * 2.0 + 20.0) // 8.0)    # the tile 10 m ahead (origin -20 m)
            assert (tx, 1) in now or k < 2, (k, tx)
    # the tank's first tiles (its reach at the start) alone were planted by a reach
    assert planted_at_reach <= 4
    assert assert_same_blades(full, lazy) > 1000
    assert np.array_equal(full.trampling_map('field').data, lazy.trampling_map('field').data)


def test_a_tile_is_planted_from_the_seed_and_its_place_alone():
    """A blade's rest state is a pure function of the seed and its place: planting a tile
    again, or after others, gives the same blades; another tile or seed gives others."""
    a = plant_tile(FIELD, 2, 1)
    plant_tile(FIELD, 0, 0)
    again = plant_tile(FIELD, 2, 1)
    for name in ('root', 'length', 'rest_dir', 'stiffness', 'width'):
        assert np.array_equal(getattr(a, name), getattr(again, name)), name
    assert (plant_tile(FIELD.replace(seed=8), 2, 1).length != a.length).mean() > 0.99
    # Every root inside its own patch of the tile (patch-major inside the tile).
    gx0, gy0, w, h = tile_patches(FIELD, 2, 1)
    bpp = 16
    patch = np.arange(len(a.root)) // bpp
    ps = FIELD.patch_size
    ox, oy = FIELD.origin
    x0 = ox + (gx0 + patch % w) * ps
    y0 = oy + (gy0 + patch // w) * ps
    assert np.all((a.root[:, 0] > x0 - 1e-5) & (a.root[:, 0] < x0 + ps + 1e-5))
    assert np.all((a.root[:, 1] > y0 - 1e-5) & (a.root[:, 1] < y0 + ps + 1e-5))
    assert len(a.root) == w * h * bpp


def test_a_drive_over_a_large_field_keeps_only_the_swept_tiles_resident():
    big = FieldConfig(size=(2000.0, 2000.0), blades_per_cell=256)       # 1e9 blades nominal
    sim = make('auto', False, big)
    assert sim.residency == 'lazy' and sim.resident_tiles == 0
    curve(sim, steps=100)
    # The half-scale tank (3.4 m x 1.8 m) sweeps x from -15 to -5 m and y from 0 to 1 m
    # (tile edges every 8 m from the origin at -1000 m: at x = -16, -8, 0 and y = 0): within
    # the tiles of that sweep grown by the tank's extent and the blades' reach (`reach`),
    # a tile more each way at most.
    reach = sim.model.max_length + 4.0
    span = 10.0 + 2 * reach
    most = (math.ceil(span / 8.0) + 1) * (math.ceil((2 + 2 * reach) / 8.0) + 1)
    assert 2 <= sim.resident_tiles <= most
    assert sim.resident_bytes <= 2 * sim.resident_tiles * 8 * 8 * 256 * 168
    area = sim.trampling_map().trampled_area()
    assert area > 1.0


def test_resident_tiles_that_would_not_fit_are_refused_with_the_bytes(monkeypatch):
    sim = make('lazy', False)
    import grass_sim.core.model as model_module
    monkeypatch.setattr(model_module, '_available_bytes', lambda device: 5_000_000)
    with pytest.raises(FieldTooLargeError, match=r'resident tiles of [\d,]+ blades needs '
                                                 r'about [\d,]+ bytes'):
        curve(sim, steps=2)


def test_a_10_km_field_is_accepted_and_built_with_no_blade_planted():
    """10 km x 10 km at the default density (10^11 blades nominal): nothing of the field is
    planted or allocated at build but the tile table (one int32 per 8 m tile); a step plants
    the tiles under the vehicle's reach alone."""
    field = FieldConfig(size=(10_000.0, 10_000.0))
    assert field.blade_count == 102_400_000_000
    sim = Simulation(field, TANK, device='cpu', threads=1)
    assert sim.residency == 'lazy' and sim.resident_tiles == 0 and sim.model.blade_count == 0
    assert sim.model.pool.tile_base.size == 1250 * 1250
    sim.step({'tank': VehiclePose.from_xy_yaw(0.0, 0.0, 0.0, speed=5.0)}, 0.02)
    # The half-scale tank (3.4 m x 1.8 m) at the field's centre, a tile corner: it
    # reaches and tramples the 4 tiles around it (the global map: 2 x 2 tiles at 0.25 m).
    assert sim.resident_tiles == 4
    assert sim.trampling_map().data.shape == (64, 64)


def test_huge_field_bench_tramples_the_same_cells_on_both_fields():
    from grass_sim.bench import registry as bench

    rows = {r['name']: r for r in bench.run(['huge_field'], 'cpu', quick=True,
                                            note=lambda line: None)['scenarios']}
    small, big = rows['huge_field_16m'], rows['huge_field_1km']
    assert big['blades'] == 1_024_000_000 and big['residency'] == 'lazy'
    assert small['residency'] == 'all' and small['resident_tiles'] == 4
    assert big['same_trampled_cells'] and big['trampled_cells'] == small['trampled_cells'] > 0
    # the tiles the tank reaches, and at most a 2 x 2 of tiles planted ahead of it along
    # its path beyond the drive's end (`Simulation.plant_ahead_s`, 2 s at most: 10 m)
    assert 0 < big['resident_tiles'] <= small['resident_tiles'] + 4
    for row in (small, big):
        assert row['resident_bytes'] > 0 and row['build_s'] >= 0.0


# -- tiles going back to the procedural pool ------------------------------------------------

def straight(sim: Simulation, y: float, steps: int = 60) -> None:
    """The tank along +x at height y from x = -15 m, then 3 s with no vehicle (the elastic
    deflections spring back and settle)."""
    for k in range(steps):
        sim.step({'tank': VehiclePose.from_xy_yaw(-15.0 + 0.1 * k, y, 0.0, speed=5.0)}, 0.02)
    for _ in range(150):
        sim.step({}, 0.02)


def resident_tiles(sim: Simulation) -> set[tuple[int, int]]:
    pool = sim.model.pool
    return {pool.tile_xy(s.tile) for s in pool.slots if s.tile >= 0}


def assert_same_blades(full: Simulation, lazy: Simulation) -> int:
    """Every blade resident in `lazy` equals its twin of `full`; returns how many were hit."""
    grid = lazy.model.pool.grid_index()
    patches = np.sort(grid[grid >= 0])
    a, b = by_identity(full, patches), by_identity(lazy, patches)
    for name in BLADE_ARRAYS:
        x, y = getattr(full.state, name).numpy(), getattr(lazy.state, name).numpy()
        same = np.array_equal(x[:, a], y[:, b]) if name == 'nodes' else \
            np.array_equal(x[a], y[b])
        assert same, name
    return int((full.state.contact_time.numpy()[a] >= 0.0).sum())


@pytest.mark.parametrize('resident', [False, True], ids=['host_step', 'resident_step'])
def test_settled_tiles_go_back_to_the_pool_and_come_back_as_they_were(resident):
    """The tank along y = -0.5 m makes the tile row below y = -2 m (a tile edge) resident (its
    reach and the propagation's margin) without lodging a blade there: once the grass has
    settled those tiles are released, the trampled ones (lodged, recovering) kept. Driven over
    again, the released tiles are planted anew and every blade ends as in the field resident
    whole, which never released anything."""
    full, lazy = make('all', resident), make('lazy', resident)
    lazy.release_every = 0                        # released by hand below
    lazy.keep_s = 0.0                             # at once (no keep-alive)
    for sim in (full, lazy):
        straight(sim, -0.5)
    assert resident_tiles(lazy) == {(0, 0), (1, 0), (0, 1), (1, 1)}
    assert lazy.release_settled() == 2
    assert resident_tiles(lazy) == {(0, 1), (1, 1)}           # the trampled row
    assert assert_same_blades(full, lazy) > 1000
    # The released blades are at rest in the full field (within float32 rounding).
    released = np.flatnonzero(full.model.pool.grid_index() >= 0)
    low = released[full.model.pool.patch_xy[released, 1] < full.model.pool.ppt]
    ids = full.model.pool.blades_of(low)
    rest = full.model.host_root[ids] + full.model.length.numpy()[ids, None] \
        * full.model.rest_dir.numpy()[ids]
    np.testing.assert_allclose(full.state.nodes.numpy()[-1, ids], rest, atol=1e-6)
    for sim in (full, lazy):
        straight(sim, -2.5)                        # over the released row
    assert resident_tiles(lazy) == {(0, 0), (1, 0), (0, 1), (1, 1)}
    assert assert_same_blades(full, lazy) > 2000
    assert np.array_equal(full.trampling_map('field').data, lazy.trampling_map('field').data)


def test_recovered_tiles_are_released_by_advance_and_the_map_keeps_its_extent():
    """With the recovery model, trampled tiles stay until their blades have re-erected and
    regrown; advancing 400 days (closed form) brings them back, and they leave storage; the
    global map keeps the trampled box, now upright (0)."""
    sim = make('lazy', False)
    sim.release_every, sim.keep_s = 0, 0.0
    straight(sim, -0.5)
    box = sim.trampled_tiles
    assert box is not None and sim.trampling_map().data.max() > 50
    sim.step({}, 0.02)
    assert sim.release_settled() >= 1 and sim.resident_tiles >= 2      # lodged: kept
    sim.advance(400 * 86400.0)
    assert sim.resident_tiles == 0
    grid = sim.trampling_map()
    assert sim.trampled_tiles == box and grid.data.shape == (32, 64)
    assert grid.data.max() == 0


def test_a_step_checks_for_settled_tiles_every_release_every_steps():
    sim = make('lazy', False)
    sim.release_every, sim.keep_s = 40, 0.0
    for k in range(39):
        sim.step({'tank': VehiclePose.from_xy_yaw(-15.0 + 0.1 * k, -0.5, 0.0, speed=5.0)},
                 0.02)
    assert sim.resident_tiles == 4
    sim.step({}, 0.02)                          # step 40: the untouched row leaves
    assert sim.resident_tiles < 4


def test_a_tile_left_behind_stays_resident_for_keep_s_and_comes_back_as_it_was():
    """Keep-alive: a settled tile the tank's reach planted stays resident until it has not
    been needed for `keep_s` of simulated time (checked every `release_every` steps), then
    leaves; without keep-alive the untouched row leaves as soon as the tank is past.
    Driving over it afterwards gives, blade by blade, what the field resident whole gives."""
    full, kept, eager = make('all', False), make('lazy', False), make('lazy', False)
    kept.release_every, kept.keep_s = 10, 2.0
    eager.release_every, eager.keep_s = 10, 0.0
    row = {(0, 1), (1, 1)}                       # the tank's row; (0, 0), (1, 0) only reached
    for sim in (full, kept, eager):
        for k in range(60):                      # 1.2 s of driving
            sim.step({'tank': VehiclePose.from_xy_yaw(-15.0 + 0.1 * k, -0.5, 0.0, speed=5.0)},
                     0.02)
        for _ in range(40):                      # to 2.0 s: each tile needed < 2 s ago
            sim.step({}, 0.02)
    assert resident_tiles(kept) == row | {(0, 0), (1, 0)}
    assert resident_tiles(eager) == row
    for sim in (full, kept, eager):
        for _ in range(100):                     # to 4.0 s: none needed since 1.2 s
            sim.step({}, 0.02)
    assert resident_tiles(kept) == row
    for sim in (full, kept, eager):
        straight(sim, -2.5)                      # over the released row
    assert assert_same_blades(full, kept) > 1000
    assert assert_same_blades(full, eager) > 1000


# -- propagation across a tile edge ---------------------------------------------------------

def test_propagation_crosses_a_tile_edge_and_stops_at_a_tile_not_resident():
    """Generation k of a blade pushing +x next to the edge between tiles 0 and 1 carries
    att^k of its force into tile 1 (§3.3.1, through the neighbour table), as inside a tile;
    with tile 1 not resident its blades are at rest: nothing crosses."""
    import warp as wp

    from grass_sim.core.model import build_model
    from grass_sim.core.state import new_state

    field = FieldConfig(size=(12.0, 4.0), blades_per_cell=256)       # tiles of 128 x 64 slots
    side = 4
    edge = 8 * 16                                # first grid column of tile 1
    for resident in ('all', 'lazy'):
        model = build_model(field, [], 'cpu', resident)
        if resident == 'lazy':
            model.make_resident([(0, 0)])
        solver = SolverTrample(model, SolverConfig(attenuation=0.5, life_threshold=0.5),
                               threads=1)
        state = new_state(model)
        pool = model.pool

        def at(gx, gy, pool=pool):
            patch = int(pool.lookup(np.array(gx // side), np.array(gy // side)))
            return -1 if patch < 0 else patch * side * side + (gy % side) * side + gx % side

        gen, force = state.gen.numpy(), state.force.numpy()
        gen[at(edge - 2, 9)] = 0
        force[at(edge - 2, 9)] = (8.0, 0.0, 0.0)
        state.gen.assign(gen)
        state.force.assign(force)
        ids = np.flatnonzero(pool.live()).astype(np.int32)
        solver.propagate(state, wp.array(ids, dtype=wp.int32), len(ids), 8)
        gen, force = state.gen.numpy(), state.force.numpy()
        assert gen[at(edge - 1, 9)] == 1 and force[at(edge - 1, 9)][0] == 4.0
        if resident == 'all':
            for k, f in ((2, 2.0), (3, 1.0), (4, 0.5)):
                b = at(edge - 2 + k, 9)
                assert gen[b] == k and np.allclose(force[b], (f, 0.0, 0.0), rtol=1e-6, atol=0)
            assert gen[at(edge + 3, 9)] == -1          # generation 4 (0.5 = L) is dead
        else:
            assert at(edge, 9) == -1                   # tile 1 is not in storage
            assert (gen >= 0).sum() == 2              # the ancestor and its one child


def test_blades_asked_for_by_place_are_planted_first():
    """`blade_segments` around a point of a lazily resident field plants its tiles and gives
    the blades the whole field holds there."""
    full, lazy = make('all', False), make('lazy', False)
    a, flat_a = full.blade_segments((3.0, 1.0), 0.5)
    b, flat_b = lazy.blade_segments((3.0, 1.0), 0.5)
    assert lazy.resident_tiles == 1 and len(a) > 100
    assert np.array_equal(a, b) and np.array_equal(flat_a, flat_b)
    assert np.linalg.norm(a[:, 0, :2] - (3.0, 1.0), axis=1).max() <= 0.5


def test_drawn_tiles_are_planted_and_kept_while_drawn():
    """The drawing names grid patches (`require_patches`, as the markers do): their tiles are
    planted, kept by `release_settled` while they are the last drawn, released after."""
    sim = make('lazy', False)
    sim.keep_s = 0.0
    k = sim.model.pool.ppt
    first, second = 0, 3 * k                      # a patch of tile (0, 0), one of tile (3, 0)
    assert sim.require_patches(np.array([first, first + 1])) and sim.resident_tiles == 1
    assert not sim.require_patches(np.array([first]))            # already resident
    assert sim.release_settled() == 0 and sim.resident_tiles == 1
    assert sim.require_patches(np.array([second]))
    assert resident_tiles(sim) == {(0, 0), (3, 0)}
    assert sim.release_settled() == 1 and resident_tiles(sim) == {(3, 0)}


def test_a_patch_grid_window_reads_the_resident_values_and_fill_elsewhere():
    """`PatchGrid.window` (a slice of the resident tiles' box table) against a brute force:
    each grid patch's resident value by its tile's storage block (local patch lpy * w + lpx),
    `fill` for a patch not resident or outside the field, windows reaching past the field."""
    from grass_sim.core.residency import PatchGrid

    sim = make('lazy', False)
    pool = sim.model.pool
    sim.make_resident([(1, 0), (3, 1), (4, 2)])
    values = np.random.default_rng(3).random(pool.capacity).astype(np.float32)
    grid = PatchGrid(pool, values, fill=-2.0)
    px, py = pool.layout.patches
    k = pool.ppt

    def expected(gx: int, gy: int) -> float:
        if not (0 <= gx < px and 0 <= gy < py):
            return -2.0
        tx, ty = gx // k, gy // k
        base = int(pool.tile_base[ty * pool.tiles_x + tx])
        if base < 0:
            return -2.0
        w = min(k, px - tx * k)
        return float(values[base + (gy - ty * k) * w + (gx - tx * k)])

    for r0, r1, c0, c1 in ((0, py, 0, px), (-3, 5, 10, 70), (30, 90, 100, 170), (5, 6, 0, 1)):
        want = np.array([[expected(c, r) for c in range(c0, c1)] for r in range(r0, r1)],
                        np.float32)
        np.testing.assert_array_equal(grid.window(r0, r1, c0, c1), want)


@pytest.mark.parametrize('name,bad', [('keep_s', -1.0), ('keep_s', float('nan')),
                                      ('keep_s', '15'), ('release_every', -1),
                                      ('release_every', 2.5), ('release_every', True),
                                      ('time_step', 0.0), ('time_step', -0.02),
                                      ('time_step', math.inf), ('time_step', '0.02'),
                                      ('real_time', 1), ('real_time', 'yes'),
                                      ('plant_ahead_s', 0.5), ('plant_ahead_s', (0.5, -1.0)),
                                      ('plant_ahead_s', (math.inf,)), ('plant_ahead_s', '1')])
def test_bad_stepping_settings_are_one_line_errors(name, bad):
    sim = Simulation(FieldConfig(size=(4.0, 4.0), blades_per_cell=16), [VehicleSpec()],
                     SolverConfig(), device='cpu')
    before = getattr(sim, name)
    with pytest.raises(ParameterError, match=name) as err:
        setattr(sim, name, bad)
    assert '\n' not in str(err.value)
    assert getattr(sim, name) == before          # nothing changed


def test_good_stepping_settings_are_taken():
    sim = Simulation(FieldConfig(size=(4.0, 4.0), blades_per_cell=16), [VehicleSpec()],
                     SolverConfig(), device='cpu')
    sim.keep_s, sim.release_every, sim.time_step = math.inf, 0, 0.01
    assert (sim.keep_s, sim.release_every, sim.time_step) == (math.inf, 0, 0.01)
    sim.time_step = None                         # one step of each call's dt
    assert sim.time_step is None
    sim.plant_ahead_s, sim.real_time = [0.5, 1], True
    assert sim.plant_ahead_s == (0.5, 1.0) and sim.real_time is True
    sim.keep_s = 3
    assert sim.keep_s == 3.0 and isinstance(sim.keep_s, float)


def test_tiles_in_lists_the_missing_tiles_row_by_row_at_any_window_size():
    """`TilePool.tiles_in` (plain loops up to 64 tiles, arrays beyond) against every tile
    tested one by one."""
    sim = make('lazy', False, FieldConfig(size=(400.0, 200.0), blades_per_cell=16))
    pool = sim.model.pool
    sim.make_resident([(3, 2), (4, 2), (10, 5), (30, 7)])
    k = pool.ppt
    for x0, x1, y0, y1 in ((3 * k, 5 * k, 2 * k, 3 * k), (0, 1, 0, 1), (5, 9 * k + 3, 1, 3 * k),
                           (0, 50 * k, 0, 25 * k), (4 * k - 1, 31 * k, 2 * k, 8 * k)):
        want = [(tx, ty) for ty in range(y0 // k, (y1 - 1) // k + 1)
                for tx in range(x0 // k, (x1 - 1) // k + 1) if not pool.is_resident(tx, ty)]
        assert pool.tiles_in(x0, x1, y0, y1) == want
    assert pool.tiles_in(5, 5, 0, 9) == []


def test_the_look_ahead_waits_a_patch_of_travel_once_all_ahead_is_planted():
    """Once a look ahead finds every tile ahead planted, the next is taken only after the
    vehicles moved `AHEAD_EVERY_M` (fails with it 0: a look every step)."""
    from grass_sim.core.simulation import AHEAD_EVERY_M

    sim = make('lazy', False)
    sim.plant_ahead_s = (0.5,)
    looks = []
    real = sim.solver.reach_windows

    def spy(controls):
        looks.append(len(controls))
        return real(controls)

    sim.solver.reach_windows = spy
    dx = 0.02 * 5.0
    for k in range(40):         # the first tiles and those ahead planted
        sim.step({'tank': VehiclePose.from_xy_yaw(-15.0 + dx * k, -0.5, 0.0, speed=5.0)}, 0.02)
    # Then one call a step for the step's reach, plus one for a look ahead about every
    # 0.25 / 0.1 m = 3 steps (every step without the wait: 30).
    steps, looked = [], 0
    for k in range(40, 70):
        looks.clear()
        sim.step({'tank': VehiclePose.from_xy_yaw(-15.0 + dx * k, -0.5, 0.0, speed=5.0)}, 0.02)
        steps.append(len(looks))
        looked += len(looks) - 1
    assert all(n in (1, 2) for n in steps)
    assert looked <= math.ceil(30 * dx / AHEAD_EVERY_M) + 1 and looked >= 30 * dx / 0.5
