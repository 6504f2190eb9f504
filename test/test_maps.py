"""The two trampling maps of the core (issue 15, "Maps for big fields"): tiles, the global map
over the trampled tiles with its cap `map.max_cells`, and the local (rolling) window.

Expectations are computed here independently: tiles by floor division of patch centres, the
coarse map by explicit loops over blocks of the whole-field map (`bounds='field'`, the
sampler the older tests check), the local window's centre analytically.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from grass_sim.config import FieldConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.parameters import all_params
from grass_sim.core.settings import settings_from_values
from grass_sim.core.simulation import Simulation
from grass_sim.core.tiles import TileGrid
from grass_sim.core.trampling_map import coarsen, coarsening_factor, TRAMPLED_FRACTION
from grass_sim.errors import ParameterError

FIELD = FieldConfig(size=(20.0, 20.0), blades_per_cell=64)   # 1 m cells, 0.25 m patches
RES = 0.25
TILE = 8.0                        # default tile: 8 x 8 cells of 1 m [m]
TRACK_Y = -5.0                    # the tank drives along +x at this y [m]
SPEED, DT = 5.0, 0.05


@pytest.fixture(scope='module')
def driven() -> Simulation:
    """A 20 m field; the tank drove from x = -14 to x = -4 along y = -5."""
    sim = Simulation(FIELD, [VehicleSpec()], device='cpu', map_resolution=RES)
    for x in np.arange(-14.0, -4.0 + 1e-9, SPEED * DT):
        sim.step({'tank': VehiclePose.from_xy_yaw(float(x), TRACK_Y, 0.0, speed=SPEED)}, DT)
    return sim


def trampled_tiles_by_hand(sim: Simulation) -> tuple[int, int, int, int]:
    """Tile window of the patches at or above TRAMPLED_FRACTION, from their centres."""
    centres, _, flat, _ = sim.patch_state()
    ox, oy = FIELD.origin
    hit = centres[flat >= TRAMPLED_FRACTION]
    tx = np.floor((hit[:, 0] - ox) / TILE).astype(int)
    ty = np.floor((hit[:, 1] - oy) / TILE).astype(int)
    return int(tx.min()), int(tx.max()) + 1, int(ty.min()), int(ty.max()) + 1


# ---- tiles -----------------------------------------------------------------------------------

def test_tiles_are_8_cell_squares_cut_at_the_field_edge():
    tiles = TileGrid(FIELD)
    assert tiles.tiles == (3, 3) and tiles.tile_size == 8.0 and tiles.patches_per_tile == 32
    assert tiles.bounds((0, 1, 0, 1)) == (-10.0, -10.0, -2.0, -2.0)
    assert tiles.bounds((2, 3, 1, 3)) == (6.0, -2.0, 10.0, 10.0)       # the cut last tiles
    assert tiles.tile_of(-10.0, 9.99) == (0, 2) and tiles.tile_of(-2.0, -2.0) == (1, 1)
    mask = np.zeros((80, 80), bool)
    mask[79, 40] = True                                 # patch row 79, column 40
    got = tiles.tile_mask(mask)
    assert got.shape == (3, 3) and np.argwhere(got).tolist() == [[2, 1]]
    assert tiles.box_of(got) == (1, 2, 2, 3)
    with pytest.raises(ParameterError):
        TileGrid(FIELD, 0)


# ---- the global map --------------------------------------------------------------------------

def test_untrampled_global_map_is_the_centre_tile():
    sim = Simulation(FIELD, [VehicleSpec()], device='cpu', map_resolution=RES)
    grid = sim.trampling_map()
    assert sim.trampled_tiles is None
    assert grid.origin == (-2.0, -2.0) and grid.resolution == RES   # tile (1, 1) holds (0, 0)
    assert grid.data.shape == (32, 32) and grid.data.size == grid.width * grid.height
    assert np.all(grid.data == 0)                                    # upright grass


def test_global_map_covers_the_trampled_tiles(driven):
    grid = driven.trampling_map()
    tx0, tx1, ty0, ty1 = trampled_tiles_by_hand(driven)
    assert driven.trampled_tiles == (tx0, tx1, ty0, ty1)
    x0, y0 = -10.0 + tx0 * TILE, -10.0 + ty0 * TILE
    x1, y1 = min(-10.0 + tx1 * TILE, 10.0), min(-10.0 + ty1 * TILE, 10.0)
    assert grid.origin == pytest.approx((x0, y0)) and grid.resolution == RES
    assert (grid.width, grid.height) == (round((x1 - x0) / RES), round((y1 - y0) / RES))
    assert (tx0, ty0, ty1) == (0, 0, 1)     # the track (|y + 5| < 2 m) is in the lowest row
    # The same cells as the whole-field map, which the older tests check against the patches.
    field = driven.trampling_map('field')
    c0, r0 = round((x0 + 10.0) / RES), round((y0 + 10.0) / RES)
    np.testing.assert_array_equal(grid.data, field.data[r0:r0 + grid.height,
                                                        c0:c0 + grid.width])
    assert grid.data.max() >= 50
    assert driven.trampling_map() is grid                            # built once per step


def test_global_map_coarsens_by_powers_of_2_taking_the_max(driven):
    field = driven.trampling_map('field')
    full = driven.trampling_map()
    try:
        driven.map_max_cells = 100
        driven.step({}, DT)          # a new snapshot; the cap applies to maps built from now
        field = driven.trampling_map('field')
        grid = driven.trampling_map()
    finally:
        driven.map_max_cells = 4_000_000
    w, h = full.width, full.height
    f = 1
    while math.ceil(w / f) * math.ceil(h / f) > 100:
        f *= 2
    assert f > 1 and grid.resolution == pytest.approx(RES * f)
    assert grid.origin == full.origin
    assert (grid.width, grid.height) == (math.ceil(w / f), math.ceil(h / f))
    assert grid.width * grid.height <= 100
    c0, r0 = round((full.origin[0] + 10.0) / RES), round((full.origin[1] + 10.0) / RES)
    fine = field.data[r0:r0 + h, c0:c0 + w]
    for r in range(grid.height):
        for c in range(grid.width):
            block = fine[r * f:(r + 1) * f, c * f:(c + 1) * f]
            assert grid.data[r, c] == block.max(), (r, c)
    # The most trampled fine cell shows, undiluted, in the coarse cell holding its centre.
    r, c = np.unravel_index(np.argmax(fine), fine.shape)
    x = full.origin[0] + (c + 0.5) * RES
    y = full.origin[1] + (r + 0.5) * RES
    assert grid.data[grid.cell_of(x, y)] == fine.max() >= 50


def _block_max(fine: np.ndarray, f: int) -> np.ndarray:
    """Coarse cells by explicit loops: the max of each f x f block, -1 past the edges."""
    h, w = fine.shape
    out = np.empty((math.ceil(h / f), math.ceil(w / f)), np.int8)
    for r in range(out.shape[0]):
        for c in range(out.shape[1]):
            out[r, c] = fine[r * f:(r + 1) * f, c * f:(c + 1) * f].max()
    return out


@pytest.mark.parametrize('max_cells', [4_000_000, 300])
def test_global_map_updated_by_tiles_equals_a_full_rebuild(max_cells):
    """Between extent changes only the tiles that moved are rebuilt; every map of a drive
    that turns across tiles equals the whole-field map cut (and coarsened) by hand."""
    sim = Simulation(FIELD, [VehicleSpec()], device='cpu', map_resolution=RES,
                     map_max_cells=max_cells)
    seen = set()
    for k in range(90):
        yaw = 0.02 * k
        x, y = -13.0 + 0.22 * k * math.cos(yaw), -5.0 + 0.22 * k * math.sin(yaw)
        sim.step({'tank': VehiclePose.from_xy_yaw(x, y, yaw, speed=SPEED)}, DT)
        if k % 6:
            continue
        grid = sim.trampling_map()
        field = sim.trampling_map('field')
        c0, r0 = round((grid.origin[0] + 10.0) / RES), round((grid.origin[1] + 10.0) / RES)
        f = round(grid.resolution / RES)
        span = round(TILE / RES)
        tiles = driven_tiles = sim.trampled_tiles
        w = min(tiles[1] * span, 80) - tiles[0] * span if tiles else span
        h = min(tiles[3] * span, 80) - tiles[2] * span if tiles else span
        fine = field.data[r0:r0 + h, c0:c0 + w]
        np.testing.assert_array_equal(grid.data, _block_max(fine, f))
        seen.add((driven_tiles, f))
    assert len(seen) >= 3                # the extent (and, capped, the factor) changed


def test_coarsen_keeps_no_grass_only_where_all_is_no_grass():
    data = np.array([[-1, -1, 5], [-1, 30, -1], [-1, -1, -1]], np.int8)
    np.testing.assert_array_equal(coarsen(data, 2), [[30, 5], [-1, -1]])
    assert coarsening_factor(2000, 2000, 4_000_000) == 1
    assert coarsening_factor(2001, 2000, 4_000_000) == 2
    assert coarsening_factor(40_000, 40_000, 4_000_000) == 32        # 1250 x 1250


def test_reset_forgets_the_trampled_area():
    sim = Simulation(FIELD, [VehicleSpec()], device='cpu', map_resolution=RES)
    for x in np.arange(-14.0, -8.0, SPEED * DT):
        sim.step({'tank': VehiclePose.from_xy_yaw(float(x), TRACK_Y, 0.0, speed=SPEED)}, DT)
    before = sim.trampling_map()
    assert sim.trampled_tiles is not None and before.origin == (-10.0, -10.0)
    sim.reset()
    after = sim.trampling_map()
    assert sim.trampled_tiles is None and after.origin == (-2.0, -2.0)
    assert after.version > before.version


# ---- the local map and windows ---------------------------------------------------------------

@pytest.mark.parametrize('center', [(-8.37, -5.11), (0.0, 0.0), (9.9, -9.9)])
def test_local_map_is_centred_on_the_point(driven, center):
    local = driven.local_trampling_map(center, 40.0)
    assert local.resolution == RES and local.data.shape == (160, 160)   # 40 m / 0.25 m
    mid_x = local.origin[0] + 0.5 * local.width * RES
    mid_y = local.origin[1] + 0.5 * local.height * RES
    assert abs(mid_x - center[0]) <= 0.5 * RES + 1e-9
    assert abs(mid_y - center[1]) <= 0.5 * RES + 1e-9
    # On the map grid: each cell the whole-field map's cell with the same centre, -1 outside.
    field = driven.trampling_map('field')
    xs, ys = local.cell_centers()
    inside = (np.abs(xs) < 10.0) & (np.abs(ys) < 10.0)
    rows = np.floor((ys + 10.0) / RES).astype(int)
    cols = np.floor((xs + 10.0) / RES).astype(int)
    want = np.where(inside, field.data[np.clip(rows, 0, 79), np.clip(cols, 0, 79)], -1)
    np.testing.assert_array_equal(local.data, want)
    assert local.data.min() == -1                        # a 40 m window over a 20 m field


def test_local_map_version_changes_with_the_window_only(driven):
    a = driven.local_trampling_map((-8.0, -5.0), 10.0)
    assert driven.local_trampling_map((-8.0, -5.0), 10.0) is a
    b = driven.local_trampling_map((-7.0, -5.0), 10.0)
    assert b.version > a.version and b.origin[0] == pytest.approx(a.origin[0] + 1.0)


def test_window_bounds_and_errors(driven):
    grid = driven.trampling_map((-11.0, -6.0, -9.0, -4.0))
    assert grid.origin == (-11.0, -6.0) and grid.data.shape == (8, 8)
    assert np.all(grid.data[:, :4] == -1) and grid.data[:, 4:].min() >= 0
    for bad in ((0.0, 0.0, 0.0, 1.0), 'all', (0.0, 0.0, float('nan'), 1.0), (1.0, 2.0)):
        with pytest.raises(ParameterError) as info:
            driven.trampling_map(bad)
        assert '\n' not in str(info.value)
    for center, size in (((0.0, 0.0), 0.0), ((0.0, float('inf')), 4.0), ((0.0, 0.0), 1e4)):
        with pytest.raises(ParameterError) as info:
            driven.local_trampling_map(center, size)
        assert '\n' not in str(info.value)
    with pytest.raises(ParameterError, match='map.max_cells'):
        Simulation(FIELD, [VehicleSpec()], device='cpu', map_max_cells=0)


# ---- parameters ------------------------------------------------------------------------------

def _values(**changes):
    values = {p.name: p.default for p in all_params(['tank', 'rover'])}
    values['vehicles'] = ['tank', 'rover']
    values.update(changes)
    return values


def test_map_parameters_defaults_and_checks():
    maps = settings_from_values(_values()).maps
    assert (maps.max_cells, maps.local_size, maps.local_vehicle) == (4_000_000, 40.0, 'tank')
    assert settings_from_values(_values(**{'map.local_vehicle': 'rover'})).maps.local_vehicle \
        == 'rover'
    for changes, words in (({'map.local_vehicle': 'boat'}, 'map.local_vehicle'),
                           ({'map.max_cells': 0}, 'map.max_cells'),
                           ({'map.max_cells': 2.5}, 'map.max_cells'),
                           ({'map.local_size': -1.0}, 'map.local_size'),
                           ({'map.local_size': 40.0, 'map.max_cells': 1000}, 'map.max_cells')):
        with pytest.raises(ParameterError) as info:
            settings_from_values(_values(**changes))
        assert words in str(info.value) and '\n' not in str(info.value)
