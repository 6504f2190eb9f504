"""The built-in tank driven across a field, and the trampling map's geometry.

A 6 m x 6 m field (256 blades per cell, map cells of 0.25 m). Tank A drives along +x at
y = -1 m at 5 m/s right across; then tank B, on a crossing path along +y at x = +1 m, does the
same (both are in every step's poses; the one away from the field is culled). Expectations come
from the tank's geometry: its vehicle-frame x-y bounding box swept along the path, and its
tracks (y = +-1.45 m, 0.6 m wide, ground run 1 cm above the grass).
"""

from __future__ import annotations

import functools
import math
import types

import numpy as np
import pytest

from grass_sim.config import EXACT_DEPTH, FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.simulation import Simulation
from grass_sim.core.trampling_map import MapSampler
from grass_sim.vehicle.tank import TRACK_WIDTH, TRACK_Y

FIELD = FieldConfig(size=(6.0, 6.0), blades_per_cell=256)
SPEED, DT = 5.0, 0.05
A_Y, B_X = -1.0, 1.0
START, END = -7.5, 7.5                 # along each path [m]: from fully off to fully off


def _path(start, end):
    n = int(round((end - start) / (SPEED * DT))) + 1
    return start + SPEED * DT * np.arange(n)


@functools.lru_cache(maxsize=None)
def _shared() -> Simulation:
    return Simulation(FIELD, [VehicleSpec(name='A'), VehicleSpec(name='B')], device='cpu')


def run_scenario(precision):
    """A crosses, then B; returns what the tests need (the simulation is reused after)."""
    sim = _shared()
    sim.reset()
    sim.set_solver_config(SolverConfig(precision=precision))
    path = _path(START, END)
    far = START - (END - START)            # B waits this far down its path while A drives
    for s in path:
        sim.step({'A': VehiclePose.from_xy_yaw(s, A_Y, 0.0, speed=SPEED),
                  'B': VehiclePose.from_xy_yaw(B_X, far + (s - START), math.pi / 2,
                                               speed=SPEED)}, DT)
    after_a = sim.trampling_map()
    for s in path:
        sim.step({'A': VehiclePose.from_xy_yaw(END + (s - START), A_Y, 0.0, speed=SPEED),
                  'B': VehiclePose.from_xy_yaw(B_X, s, math.pi / 2, speed=SPEED)}, DT)
    return types.SimpleNamespace(
        model=sim.model, solver_config=sim.solver_config, after_a=after_a,
        grid=sim.trampling_map(), flat=sim.patch_flattened().copy(),
        verts=sim.blade_vertices().copy())


@pytest.fixture(scope='module', params=[3, EXACT_DEPTH], ids=['precision3', 'exact'])
def scenario(request):
    return run_scenario(request.param)


def margin(sim, res):
    """Blade reach + propagation reach + one map cell [m]."""
    cfg = sim.solver_config
    return sim.model.max_length + cfg.max_generations * sim.model.layout.blade_spacing + res


def cell_bounds(grid):
    """(x0, x1, y0, y1) arrays (height, width) of every map cell's rectangle [m]."""
    xc, yc = grid.cell_centers()
    h = 0.5 * grid.resolution
    return xc - h, xc + h, yc - h, yc + h


def swept_box(sim, name, along_x, offset, start, end, grow):
    """Map-frame rectangle of the vehicle's x-y bounding box swept from start to end."""
    veh = sim.model.vehicles[sim.model.vehicle_index(name)]
    lo, hi = veh.lo, veh.hi                       # vehicle frame: x forward, y left
    if along_x:                                   # yaw 0: map x = s + vx, map y = off + vy
        return (start + lo[0] - grow, end + hi[0] + grow, offset + lo[1] - grow,
                offset + hi[1] + grow)
    # yaw +90 deg: map x = off - vy, map y = s + vx
    return (offset - hi[1] - grow, offset - lo[1] + grow, start + lo[0] - grow,
            end + hi[0] + grow)


def touches(bounds, box):
    x0, x1, y0, y1 = bounds
    return (x1 > box[0]) & (x0 < box[1]) & (y1 > box[2]) & (y0 < box[3])


def track_cells(bounds, along_x, offset, field_lo, field_hi, inset):
    """Cells lying entirely under a track's path, `inset` [m] in from the field's ends."""
    x0, x1, y0, y1 = bounds
    a0, a1, b0, b1 = (y0, y1, x0, x1) if along_x else (x0, x1, y0, y1)
    lo_f, hi_f = (field_lo[0], field_hi[0]) if along_x else (field_lo[1], field_hi[1])
    under = np.zeros(x0.shape, bool)
    for side in (-1.0, 1.0):
        t0 = offset + side * TRACK_Y - 0.5 * TRACK_WIDTH
        t1 = offset + side * TRACK_Y + 0.5 * TRACK_WIDTH
        under |= (a0 >= t0) & (a1 <= t1)
    return under & (b0 >= lo_f + inset) & (b1 <= hi_f - inset)


def field_box():
    ox, oy = FIELD.origin
    cx, cy = FIELD.cells
    return np.array([ox, oy]), np.array([ox + cx * FIELD.cell_size, oy + cy * FIELD.cell_size])


def test_tank_tramples_its_tracks_and_nothing_outside_its_swept_footprint(scenario):
    sim, grid = scenario, scenario.after_a
    bounds = cell_bounds(grid)
    grow = margin(sim, grid.resolution)
    box = swept_box(sim, 'A', True, A_Y, START, END, grow)
    inside = touches(bounds, box)
    trampled = grid.data >= 50
    assert trampled.sum() >= 40
    assert not np.any(trampled & ~inside), np.argwhere(trampled & ~inside)[:5]
    # Far from the vehicle nothing moved at all.
    assert np.all(grid.data[~inside] == 0)
    assert (~inside).sum() >= 24, 'the field must extend beyond the footprint'
    lo, hi = field_box()
    under = track_cells(bounds, True, A_Y, lo, hi, inset=0.5)
    assert under.sum() >= 4 * 16
    assert np.all(grid.data[under] >= 50), grid.data[under].min()
    if sim.solver_config.precision >= EXACT_DEPTH:
        # Under the hull, between the tracks (45 cm up), the middle of the path stays < 50.
        # (At precision 3 the depth-3 boxes span the gap and flatten it too, by design.)
        ys = grid.cell_centers()[1]
        assert np.all(grid.data[np.abs(ys - A_Y) < 0.2] < 50)


def test_crossing_vehicle_tramples_its_path_too(scenario):
    sim, after_a, grid = scenario, scenario.after_a, scenario.grid
    bounds = cell_bounds(grid)
    grow = margin(sim, grid.resolution)
    box_a = swept_box(sim, 'A', True, A_Y, START, END, grow)
    box_b = swept_box(sim, 'B', False, B_X, START, END, grow)
    in_a, in_b = touches(bounds, box_a), touches(bounds, box_b)
    trampled = grid.data >= 50
    assert not np.any(trampled & ~(in_a | in_b))
    assert np.all(grid.data[~(in_a | in_b)] == 0)
    lo, hi = field_box()
    under_b = track_cells(bounds, False, B_X, lo, hi, inset=0.5)
    assert under_b.sum() >= 4 * 16
    assert np.all(grid.data[under_b] >= 50), grid.data[under_b].min()
    # What B changed lies in B's footprint; A's track cells elsewhere stay trampled.
    changed = grid.data != after_a.data
    assert changed.any() and not np.any(changed & ~in_b)
    under_a = track_cells(bounds, True, A_Y, lo, hi, inset=0.5)
    assert np.all(grid.data[under_a & ~in_b] >= 50)
    assert grid.version > after_a.version


def test_trampling_map_geometry(scenario):
    grid = scenario.grid
    cx, cy = FIELD.cells
    assert grid.resolution == pytest.approx(FIELD.patch_size)
    assert grid.origin == pytest.approx(FIELD.origin)
    assert grid.width * grid.resolution == pytest.approx(cx * FIELD.cell_size)
    assert grid.height * grid.resolution == pytest.approx(cy * FIELD.cell_size)
    assert grid.data.dtype == np.int8
    assert grid.data.min() >= 0 and grid.data.max() <= 100      # no -1 inside the field
    assert grid.cell_of(*FIELD.origin) == (0, 0)
    assert grid.cell_of(FIELD.origin[0] + 6.0 - 1e-6, FIELD.origin[1] + 1e-6) == (0, 23)


def _flattened_by_hand(sc):
    """Mean over each patch's blades of clamp(1 - tip height / rest tip height, 0, 1)."""
    rest = sc.model.rest_tip_z.numpy().astype(np.float64)
    flat = np.clip(1.0 - sc.verts[:, -1, 2].astype(np.float64) / rest, 0.0, 1.0)
    px, py = sc.model.layout.patches
    return flat.reshape(py * px, -1).mean(axis=1).reshape(py, px)


def test_map_values_are_the_flattened_fraction(scenario):
    by_hand = _flattened_by_hand(scenario)
    assert np.allclose(scenario.flat, by_hand, atol=1e-5)
    assert np.all(np.abs(scenario.grid.data - 100.0 * by_hand) <= 0.5 + 1e-3)


def _block_means(flat, block, height, width):
    """Mean of the block x block patches under each map cell (fewer at a partial edge)."""
    py, px = flat.shape
    return np.array([[flat[r * block:min((r + 1) * block, py),
                           c * block:min((c + 1) * block, px)].mean()
                      for c in range(width)] for r in range(height)])


def _check_block_map(data, flat, block):
    mean = _block_means(flat, block, *data.shape)
    want = np.rint(100.0 * mean)
    got = data.astype(np.float64)
    near_half = np.abs(100.0 * mean - np.floor(100.0 * mean) - 0.5) < 1e-6
    assert np.all((got == want) | near_half), np.argwhere((got != want) & ~near_half)[:5]
    assert np.ptp(want) >= 30 and len(np.unique(want)) >= 5, "a map with some contrast"


def test_coarser_map_is_the_block_mean_of_the_patch_map():
    sim = Simulation(FieldConfig(size=(6.0, 4.0), blades_per_cell=256), [VehicleSpec()],
                     SolverConfig(precision=3), device='cpu', map_resolution=0.5)
    for s in _path(-6.0, 1.0):
        sim.step({'tank': VehiclePose.from_xy_yaw(s, 0.3, 0.2, speed=SPEED)}, DT)
    grid = sim.trampling_map()
    flat = sim.patch_flattened().astype(np.float64)               # (16, 24) patches of 0.25
    assert grid.resolution == 0.5 and grid.origin == pytest.approx((-3.0, -2.0))
    assert (grid.height, grid.width) == (8, 12)
    assert grid.data.min() >= 0, 'no -1 inside the field'
    _check_block_map(grid.data, flat, 2)
    # Other multiples of the patch edge, through the same sampler: 1 m (4 x 4 patches) and
    # 0.75 m (3 x 3, the last row of cells holding only one row of patches).
    for res, block in ((1.0, 4), (0.75, 3)):
        sampler = MapSampler(sim.field, res)
        data = sampler.sample(sim.snapshot().patch_flat)
        assert data.shape == (math.ceil(4.0 / res), math.ceil(6.0 / res))
        assert sampler.origin == pytest.approx((-3.0, -2.0))
        assert data.min() >= 0
        _check_block_map(data, flat, block)
