"""Levels of detail on a lazily resident field (`grass_sim.core.lod_stage.PatchIndex`): the
billboards and the blade-level masks live on the resident patches only, and the tiles the blade
level needs become resident before a step plans its levels.

The independent expectation is the same field resident whole ('all', whose billboards are
indexed by grid patch): patch by patch the lazy run must give what it gives (flattened
fractions, blade level, billboard slopes and tufts), while only the tiles the vehicle and the
viewpoint reached are resident. A 2 km x 2 km field then builds with nothing resident and
stays small after a drive.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from grass_sim import FieldConfig, LodConfig, Simulation, SolverConfig, VehiclePose, VehicleSpec
from grass_sim.core.simulation import resolve_residency
from grass_sim.core.tiles import TileGrid
from grass_sim.io import cdr
from grass_sim.ros import markers
from grass_sim.solver.solver import SolverTrample

FIELD = FieldConfig(size=(64.0, 16.0), blades_per_cell=64, patches_per_cell=2)
LOD = LodConfig(blade_far=2.0, billboard_far=3.0, ground_near=6.0, ground_far=8.0,
                vehicle_radius=5.0)


def run(residency: str, resident: bool, plant_first: bool = False) -> Simulation:
    """The tank drives +x over billboards and blades while the viewpoint waits ahead of it,
    then the viewpoint jumps to untouched grass further on and the grass settles: patches
    leave and enter blade level on both sides of the switch, tiles are planted on the way
    (`plant_first`: those around the first viewpoint before the first step)."""
    sim = Simulation(FIELD, [VehicleSpec()], SolverConfig(precision=3), device='cpu',
                     threads=1, lod=LOD, residency=residency)
    if resident:
        sim.solver = SolverTrample(sim.model, sim.solver_config, threads=1, resident=True)
    sim.set_viewpoint(-24.0, 0.0, 0.0)
    if plant_first:
        assert sim.plant_viewpoint() > 0
    for k in range(60):
        sim.step({'tank': VehiclePose.from_xy_yaw(-30.0 + 0.2 * k, 0.3, 0.0, speed=10.0)},
                 0.02)
    sim.set_viewpoint(6.0, 2.0, 0.0)
    for _ in range(30):
        sim.step({}, 0.02)
    return sim


@pytest.mark.parametrize('resident', [False, True], ids=['host_step', 'resident_step'])
def test_lod_on_a_lazy_field_gives_the_wholly_resident_results_patch_by_patch(resident):
    full, lazy = run('all', resident), run('lazy', resident)
    assert (full.residency, lazy.residency) == ('all', 'lazy')
    assert 0 < lazy.resident_tiles < full.resident_tiles == TileGrid(FIELD).tile_count
    flat = full.patch_flattened()
    assert flat.max() > 0.5                               # the tank trampled something
    np.testing.assert_array_equal(lazy.patch_flattened(), flat)
    a, b = full.patch_levels(), lazy.patch_levels()
    assert b.cells is None                                # a small field: whole-field levels
    np.testing.assert_array_equal(b.level, a.level)
    np.testing.assert_array_equal(b.simulated, a.simulated)
    store = lazy.model.pool.resident_of_grid().reshape(a.level.shape)
    live = store >= 0
    assert 0 < live.mean() < 1
    np.testing.assert_array_equal(b.slope[live], a.slope[live])
    np.testing.assert_array_equal(b.slope[~live], np.tile([0.0, 0.0, 1.0], ((~live).sum(), 1)))
    # the tufts of every resident patch: the lazy run's by resident patch, the whole one's
    # by grid patch
    t = full.lod.billboards.tufts
    grid = np.flatnonzero(live.ravel())
    r = store.ravel()[grid]
    for name in ('tuft_dir', 'tuft_lodge', 'dir_switch', 'tuft_len', 'weight', 'tuft_shear'):
        got, want = (getattr(sim.lod.billboards, name).numpy() for sim in (lazy, full))
        got = got.reshape(-1, t, *got.shape[1:])
        want = want.reshape(-1, t, *want.shape[1:])
        np.testing.assert_array_equal(got[r], want[grid], err_msg=name)
    # untouched non-resident patches are grass at rest (nothing flattened there)
    assert (flat[~live] == 0.0).all()


def test_resolve_residency_takes_lazy_for_a_big_field_with_levels_of_detail():
    assert resolve_residency('auto', FieldConfig(size=(2000.0, 2000.0)), LodConfig()) == 'lazy'
    assert resolve_residency('auto', FieldConfig(size=(32.0, 32.0)), LodConfig()) == 'all'
    assert resolve_residency('lazy', FIELD, LodConfig()) == 'lazy'


def tiles_meeting(grid: TileGrid, boxes: list[tuple[float, float, float, float]]) -> set:
    """Tiles (tx, ty) overlapping any of the map-frame boxes (x0, y0, x1, y1) [m]."""
    out = set()
    ox, oy = grid.field.origin
    s = grid.tile_size
    for x0, y0, x1, y1 in boxes:
        for tx in range(math.floor((x0 - ox) / s), math.floor((x1 - ox) / s) + 1):
            for ty in range(math.floor((y0 - oy) / s), math.floor((y1 - oy) / s) + 1):
                out.add((tx, ty))
    return out


def test_a_short_drive_on_a_2_km_field_keeps_few_tiles_resident():
    """On a 2 km field (levels of detail on, the viewpoint following the tank) a
    2 m drive leaves resident at most the tiles within reach of the tank's path (its half
    diagonal 3.9 m, the longest blade, the propagation margin and vehicle_radius, all within
    8 m) and within billboard_far of the viewpoints; the levels cover the drawn window."""
    lod = LodConfig()
    sim = Simulation(FieldConfig(size=(2000.0, 2000.0)), device='cpu', threads=1, lod=lod)
    sim.plant_ahead_s = ()          # what the steps need alone (`test_residency`: ahead)
    path = [(-1.0 + 0.1 * k, 0.5) for k in range(21)]
    for x, y in path:
        sim.set_viewpoint(x, y, 0.0)
        sim.step({'tank': VehiclePose.from_xy_yaw(x, y, 0.0, speed=5.0)}, 0.02)
    reach, view = 8.0, lod.billboard_far
    xs = [p[0] for p in path]
    bound = tiles_meeting(sim.tiles, [(min(xs) - reach, 0.5 - reach, max(xs) + reach,
                                       0.5 + reach),
                                      (min(xs) - view, 0.5 - view, max(xs) + view,
                                       0.5 + view)])
    assert 0 < sim.resident_tiles <= len(bound)
    assert sim.resident_tiles < 1e-3 * sim.tiles.tile_count
    levels = sim.patch_levels()
    assert levels.cells is not None
    p = sim.field.patches_per_cell
    cx0, cx1, cy0, cy1 = levels.cells
    assert levels.level.shape == ((cy1 - cy0) * p, (cx1 - cx0) * p)
    edge = 2 * lod.ground_far / sim.field.cell_size + 2
    assert cx1 - cx0 <= edge and cy1 - cy0 <= edge
    assert levels.simulated.sum() > 0 and levels.slope.shape == levels.level.shape + (3,)
    assert sim.trampling_map().trampled_area() > 1.0


def test_markers_of_a_2_km_field_draw_the_simulated_levels_near_the_viewpoint():
    """The node's drawing on a 2 km field (levels of detail on, lazily resident): the
    markers come from a window around the simulation's viewpoint, every blade line lies within
    billboard_far (where eq. 3 still draws blades) of it, widened by a patch's half diagonal
    and the longest blade, and the window's billboards take the simulation's slopes (the
    tank's tracks 12 m off, where the blades fade into billboards) where its levels cover
    the window."""
    lod = LodConfig()
    sim = Simulation(FieldConfig(size=(2000.0, 2000.0)), device='cpu', threads=1, lod=lod)
    view = (-12.0, 0.0)
    sim.set_viewpoint(*view, 0.0)
    for k in range(5):
        sim.step({'tank': VehiclePose.from_xy_yaw(0.1 * k, 0.0, 0.0, speed=5.0)}, 0.02)
    drawing = markers.GrassMarkers(sim, 0.005)
    assert drawing.windowed
    scene = drawing.capture(sim, lod, (500.0, 500.0, 0.0), 20_000)   # its own viewpoint wins
    assert scene.viewpoint[:2] == view
    specs = {s.ns: s for s in drawing.specs(scene, cdr.HeaderSpec.from_nanoseconds(1, 'map'))}
    points = np.asarray(specs['blades'].points, np.float64).reshape(-1, 3)
    assert len(points) > 1000 and len(specs['billboards'].points) > 0
    reach = lod.billboard_far + sim.field.patch_size * math.sqrt(0.5) + sim.model.max_length
    assert np.hypot(points[:, 0] - view[0], points[:, 1] - view[1]).max() <= reach
    own = sim.patch_levels()
    assert (own.slope[..., 2] < 0.9).any()              # the tracks, as billboards
    p = sim.field.patches_per_cell
    wx0, _, wy0, _ = drawing.window
    sx0, sx1, sy0, sy1 = own.cells
    sub = scene.levels.slope[(sy0 - wy0) * p:(sy1 - wy0) * p, (sx0 - wx0) * p:(sx1 - wx0) * p]
    np.testing.assert_array_equal(sub, own.slope)


class SteppingLock:
    """A lock whose `step_at`-th acquisition first steps the simulation (as the node's step
    worker would, between the two parts of a capture); counts its acquisitions."""

    def __init__(self, sim: Simulation, step_at: int | None) -> None:
        self.sim, self.step_at, self.taken = sim, step_at, 0

    def __enter__(self) -> None:
        self.taken += 1
        if self.taken == self.step_at:
            self.sim.step({'tank': VehiclePose.from_xy_yaw(0.6, 0.0, 0.0, speed=5.0)}, 0.02)

    def __exit__(self, *exc) -> None:
        return None


def test_a_capture_taking_the_lock_itself_draws_what_one_under_the_lock_draws():
    """`GrassMarkers.capture(..., lock=)` (the node's: the window's levels and the blade
    selection computed without the lock) gives the scene of a capture made under the lock
    throughout; when a step comes between its two holds of the lock, the blades it draws are
    the new snapshot's (no StaleSnapshot), selected by the older levels."""
    lod = LodConfig()

    def driven() -> tuple[Simulation, markers.GrassMarkers]:
        sim = Simulation(FieldConfig(size=(2000.0, 2000.0)), device='cpu', threads=1, lod=lod)
        sim.set_viewpoint(-3.0, 0.0, 0.0)
        for k in range(5):
            sim.step({'tank': VehiclePose.from_xy_yaw(0.1 * k, 0.0, 0.0, speed=5.0)}, 0.02)
        return sim, markers.GrassMarkers(sim, 0.005)

    (a, draw_a), (b, draw_b) = driven(), driven()
    whole = draw_a.capture(a, lod, (0.0, 0.0, 0.0), 20_000)
    lock = SteppingLock(b, None)
    split = draw_b.capture(b, lod, lambda: (0.0, 0.0, 0.0), 20_000, lock=lock)
    assert lock.taken == 2
    assert split.viewpoint == whole.viewpoint and split.noted == whole.noted
    np.testing.assert_array_equal(split.selection.ids, whole.selection.ids)
    np.testing.assert_array_equal(split.blade_nodes, whole.blade_nodes)
    np.testing.assert_array_equal(split.patch_flat, whole.patch_flat)
    np.testing.assert_array_equal(split.grid.data, whole.grid.data)
    for name in ('level', 'blade_alpha', 'billboard_alpha', 'slope', 'simulated'):
        np.testing.assert_array_equal(getattr(split.levels, name), getattr(whole.levels, name))
    # A step between the two holds: the vertices are those of the snapshot after it.
    lock = SteppingLock(b, 2)
    late = draw_b.capture(b, lod, (0.0, 0.0, 0.0), 20_000, lock=lock)
    stored = draw_b._stored(b, late.selection.ids)
    np.testing.assert_array_equal(late.blade_nodes, b.snapshot().blade_nodes(stored))
    assert late.viewpoint == whole.viewpoint


@pytest.mark.parametrize('resident', [False, True], ids=['host_step', 'resident_step'])
def test_tiles_planted_around_the_viewpoint_before_the_first_step_change_no_result(resident):
    """`Simulation.plant_viewpoint` (the node's, before it is ready) plants exactly the tiles
    meeting the square of billboard_far around the viewpoint; the run then gives, patch by
    patch, what the field resident whole gives (`run`'s drive)."""
    lod_sim = Simulation(FIELD, [VehicleSpec()], SolverConfig(precision=3), device='cpu',
                         threads=1, lod=LOD, residency='lazy')
    lod_sim.set_viewpoint(-24.0, 0.0, 0.0)
    r = LOD.billboard_far
    want = tiles_meeting(lod_sim.tiles, [(-24.0 - r, -r, -24.0 + r, r)])
    assert lod_sim.plant_viewpoint() == len(want) and lod_sim.plant_viewpoint() == 0
    pool = lod_sim.model.pool
    assert {pool.tile_xy(s.tile) for s in pool.slots if s.tile >= 0} == want
    full, lazy = run('all', resident), run('lazy', resident, plant_first=True)
    np.testing.assert_array_equal(lazy.patch_flattened(), full.patch_flattened())
    a, b = full.patch_levels(), lazy.patch_levels()
    np.testing.assert_array_equal(b.level, a.level)
    np.testing.assert_array_equal(b.simulated, a.simulated)
    live = lazy.model.pool.resident_of_grid().reshape(a.level.shape) >= 0
    np.testing.assert_array_equal(b.slope[live], a.slope[live])
