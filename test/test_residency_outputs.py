"""Outputs of a lazily resident field read its windows only (issue 15): on a 2 km x 2 km field
(64 M patches nominal) the per-patch grid, the damage and track age maps, the published slow
maps, the snapshot's map and the blade vertices are built from the resident tiles or the asked
window, never the size of the nominal field, and equal those of a small field resident whole
that shares its lower-left corner (so the same tiles, planted from the same seed and tile
index, `field.plant_tile`) on the cells both hold.

The small field's results are the reference (the whole-field code path,
`trampling_map.slow_maps_on` of its whole-field maps); allocations are measured with
tracemalloc (NumPy reports its buffers to it), not timed.
"""

from __future__ import annotations

import tracemalloc

from lazy_support import BIG, driven_pair
import numpy as np
import pytest

from grass_sim import Simulation
from grass_sim.core.trampling_map import slow_maps_on
from grass_sim.errors import ParameterError

WINDOW_MB = 24        # far below one float32 per nominal patch (256 MB)



@pytest.fixture(scope='module')
def pair() -> tuple[Simulation, Simulation]:
    return driven_pair(5)


def peak_mb(call) -> tuple[object, float]:
    """(call(), peak of what it allocated [MB])."""
    tracemalloc.start()
    try:
        out = call()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return out, peak / 1e6


def test_whole_field_outputs_of_a_huge_lazy_field_are_refused_clearly(pair):
    _, big = pair
    for call in (big.patch_flattened, big.damage_map, big.track_age_map,
                 lambda: big.trampling_map('field')):
        with pytest.raises(ParameterError, match='exceeds map.max_cells'):
            call()


def test_patch_windows_equal_the_small_field_and_allocate_window_sized(pair):
    small, big = pair
    window = (40, 140, 50, 90)                          # patches x 40..140, y 50..90
    got, mb = peak_mb(lambda: big.patch_flattened(window))
    assert got.shape == (40, 100) and mb < WINDOW_MB
    want = small.patch_flattened()[50:90, 40:140]
    assert np.array_equal(got, want) and want.max() > 0.5
    # Clipped at the field's edge (a window reaching left of it).
    assert big.patch_flattened((-10, 5, 0, 3)).shape == (3, 5)


def test_damage_and_track_age_windows_equal_the_small_field(pair):
    small, big = pair
    bounds = (-20.0, -10.0, 20.0, 12.0)
    (damage, mb) = peak_mb(lambda: big.damage_map(bounds))
    assert mb < WINDOW_MB
    want = small.damage_map(bounds)
    assert damage.data.shape == want.data.shape == (88, 160)
    assert np.array_equal(damage.data, want.data) and damage.origin == want.origin
    assert damage.data.max() > 0, 'the drive should damage blades'
    age, want_age = big.track_age_map(bounds), small.track_age_map(bounds)
    assert np.array_equal(age.data, want_age.data) and age.origin == want_age.origin
    assert (age.data >= 0).sum() > 100
    # The small field's windows are windows of its whole-field maps.
    whole = small.damage_map()
    r, c = whole.cell_of(bounds[0] + 1e-6, bounds[1] + 1e-6)
    assert np.array_equal(whole.data[r:r + 88, c:c + 160], want.data)


@pytest.mark.parametrize('max_cells', [4_000_000, 500], ids=['full_res', 'coarsened'])
def test_published_slow_maps_read_the_global_maps_window_alone(pair, max_cells):
    small, big = pair
    for sim in pair:
        sim.map_max_cells = max_cells
        sim.step({}, 0.02)                   # a new snapshot: the global map built anew
    try:
        grid, want_grid = big.trampling_map(), small.trampling_map()
        assert grid.origin == want_grid.origin and grid.resolution == want_grid.resolution
        assert np.array_equal(grid.data, want_grid.data)
        if max_cells == 500:
            assert grid.resolution > small.trampling_map('field').resolution
        (damage, age), mb = peak_mb(lambda: big.slow_maps(grid))
        assert mb < WINDOW_MB
        assert damage.data.shape == age.data.shape == grid.data.shape
        ref = slow_maps_on(want_grid, small.damage_map(), small.track_age_map())
        assert np.array_equal(damage.data, ref[0].data) and np.array_equal(age.data,
                                                                            ref[1].data)
        assert damage.origin == grid.origin and age.version == grid.version
        assert damage.data.max() > 0 and (age.data >= 0).any()
    finally:
        for sim in pair:
            sim.map_max_cells = 4_000_000
            sim.step({}, 0.02)


def test_the_snapshot_map_of_a_huge_lazy_field_is_the_global_map(pair):
    small, big = pair
    snap = big.snapshot()
    grid, mb = peak_mb(lambda: snap.trampling_map)
    assert mb < WINDOW_MB
    assert grid is big.trampling_map()
    # The small field's snapshot map is its whole field: the global map is a window of it.
    whole = small.snapshot().trampling_map
    r, c = whole.cell_of(grid.origin[0] + 1e-6, grid.origin[1] + 1e-6)
    assert np.array_equal(whole.data[r:r + grid.height, c:c + grid.width], grid.data)
    assert grid.data.max() > 50


def test_blade_vertices_are_the_resident_blades_alone(pair):
    small, big = pair
    verts, mb = peak_mb(big.blade_vertices)
    nominal = BIG.blade_count
    assert verts.shape[0] == big.model.blade_count < nominal / 1000
    assert mb < 4 * verts.nbytes / 1e6 + 1
    # Blade by blade (matched by grid patch and local index) as the small field's.
    pool_s, pool_b = small.model.pool, big.model.pool
    grid_b = pool_b.grid_index()
    live = np.flatnonzero(grid_b >= 0)
    gx, gy = pool_b.patch_xy[live, 0], pool_b.patch_xy[live, 1]
    mine = pool_b.blades_of(live)
    theirs = pool_s.blades_of(pool_s.lookup(gx, gy))
    assert np.array_equal(verts[mine], small.blade_vertices()[theirs])
