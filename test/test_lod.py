"""Levels of detail (paper §2.2, eqs. 1-5), billboards (eq. 14) and level switches (eqs. 15-19).

Fields are 12 m x 12 m at 256 blades per cell (4 x 4 patches of 16 blades per cell); the built-in
tank drives along +x at y = 0, so its left track runs along y = 1.45.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.lod import (
    billboard_weight,
    blade_count,
    compute_levels,
    drawn_cells,
    far_billboard_weight,
    LodConfig,
    polygon_weight,
    texture_weight,
)
from grass_sim.core.simulation import Simulation
from grass_sim.errors import ParameterError

FIELD = FieldConfig(size=(12.0, 12.0), blades_per_cell=256)
BANDS = dict(blade_far=2.0, billboard_far=3.0, ground_near=6.0, ground_far=8.0)
TRACK = (0.0, 1.45)
"""A point on the left track's path [m]."""
FAR = (-5.5, -5.5)
"""A viewpoint far (> d2 = 3 m) from the whole track."""


def make_sim(lod: LodConfig | None, device: str = 'cpu') -> Simulation:
    # precision 3, the default these level-transfer tests were measured at
    return Simulation(FIELD, [VehicleSpec()], SolverConfig(precision=3), device=device, lod=lod,
                      threads=2)


def drive(sim: Simulation, x0: float = -4.0, x1: float = 4.0, *, speed: float = 5.0,
          dt: float = 0.02) -> None:
    """Tank along +x at y = 0 from x0 to x1 [m]."""
    steps = int(round((x1 - x0) / (speed * dt)))
    for k in range(steps + 1):
        sim.step({'tank': VehiclePose.from_xy_yaw(x0 + speed * dt * k, 0.0, 0.0, speed=speed)},
                 dt)


def settle(sim: Simulation, steps: int = 300) -> None:
    """Step without vehicles until no blade moves."""
    for _ in range(steps):
        sim.step({}, 0.02)
        if not sim.state.unsettled.any():
            return


def tips(sim: Simulation) -> np.ndarray:
    return sim.blade_vertices()[:, -1, 2]


# -- eqs. 1-5 -------------------------------------------------------------------------------------

def test_weights_and_blade_counts_follow_eqs_1_to_5():
    d1, d2, d1p, d2p = 10.0, 20.0, 30.0, 50.0
    d = np.array([0.0, 10.0, 12.5, 15.0, 17.5, 20.0, 25.0, 30.0, 40.0, 45.0, 50.0, 60.0])
    kb = np.array([0, 0, 0.25, 0.5, 0.75, 1, 1, 1, 1, 1, 1, 1])
    kt = np.array([0, 0, 0, 0, 0, 0, 0, 0, 0.5, 0.75, 1, 1])
    np.testing.assert_allclose(billboard_weight(d, d1, d2), kb)            # eq. 1
    np.testing.assert_allclose(polygon_weight(d, d1, d2), 1.0 - kb)        # eq. 2
    np.testing.assert_allclose(texture_weight(d, d1p, d2p), kt)            # eq. 4
    np.testing.assert_allclose(far_billboard_weight(d, d1p, d2p), 1.0 - kt)  # eq. 5
    expected = [256, 256, 192, 128, 64, 0, 0, 0, 0, 0, 0, 0]               # eq. 3
    np.testing.assert_array_equal(blade_count(256, d, d1, d2), expected)
    assert blade_count(1024, 19.99, d1, d2) == math.floor(1024 * 0.001)   # 1 blade left
    assert blade_count(10, 17.0, d1, d2) == 3                               # 10 * 0.3, exactly
    assert blade_count(1024, 10.0 + 1e-9, d1, d2) == 1023


def test_patch_levels_on_band_edges():
    field = FieldConfig(size=(40.0, 4.0), center=(20.0, 0.0), blades_per_cell=256)
    lod = LodConfig(blade_far=10.0, billboard_far=20.0, ground_near=25.0, ground_far=35.0)
    lv = compute_levels(field, lod, 0.0, 0.125)      # on the centre line of patch row 8
    row = 8
    d = lv.distance[row]
    np.testing.assert_allclose(d, 0.125 + 0.25 * np.arange(d.size), rtol=1e-6)
    np.testing.assert_array_equal(lv.blade_count[row], blade_count(16, d, 10.0, 20.0))
    np.testing.assert_allclose(lv.blade_alpha[row], polygon_weight(d, 10.0, 20.0), atol=1e-6)
    bb = np.minimum(billboard_weight(d, 10.0, 20.0), far_billboard_weight(d, 25.0, 35.0))
    np.testing.assert_allclose(lv.billboard_alpha[row], bb, atol=1e-6)
    np.testing.assert_allclose(lv.ground_alpha[row], texture_weight(d, 25.0, 35.0), atol=1e-6)
    np.testing.assert_array_equal(lv.level[row], np.where(d < 20.0, 0, np.where(d < 35.0, 1, 2)))
    at = lambda x: int(round((x - 0.125) / 0.25))  # noqa: E731  patch whose centre is x
    assert lv.blade_count[row, at(10.125)] == 15 and lv.blade_count[row, at(9.875)] == 16
    assert lv.level[row, at(19.875)] == 0 and lv.level[row, at(20.125)] == 1
    assert lv.level[row, at(35.125)] == 2 and lv.cell_visible.all()


def test_config_errors_name_the_parameter():
    for kwargs, name in [(dict(blade_far=-1.0), 'lod.blade_far'),
                         (dict(blade_far=16.0), 'lod.billboard_far'),
                         (dict(ground_near=12.0), 'lod.ground_near'),
                         (dict(ground_far=30.0), 'lod.ground_far'),
                         (dict(fov=0.0), 'lod.fov'), (dict(fov=7.0), 'lod.fov'),
                         (dict(vehicle_radius=math.nan), 'lod.vehicle_radius'),
                         (dict(blades_near_vehicles=1), 'lod.blades_near_vehicles'),
                         (dict(billboard_tufts=0), 'lod.billboard_tufts')]:
        with pytest.raises(ParameterError, match=name):
            LodConfig(**kwargs)


def test_fov_culls_cells_behind_the_viewpoint():
    lod = LodConfig(fov=math.pi / 2)
    for yaw, sign in [(0.0, 1.0), (math.pi, -1.0)]:
        lv = compute_levels(FIELD, lod, 0.0, 0.0, yaw)
        xs = np.arange(-5.5, 6.0, 1.0)                 # cell centres, x and y
        cx, cy = np.meshgrid(xs, xs)
        behind = sign * cx < -1.0
        ahead = (sign * cx > 1.0) & (np.abs(cy) < 0.5 * sign * cx)
        assert not lv.cell_visible[behind].any()
        assert lv.cell_visible[ahead].all()
        assert lv.cell_visible[6, 6 if sign > 0 else 5]  # the cells next to the viewpoint
        hidden = ~lv.visible
        assert (lv.blade_count[hidden] == 0).all() and (lv.level[hidden] >= 1).all()
        assert (lv.billboard_alpha[hidden] == 0).all() and (lv.ground_alpha[hidden] == 0).all()
    assert compute_levels(FIELD, LodConfig(), 0.0, 0.0, 1.0).cell_visible.all()


def test_levels_of_a_window_are_the_whole_fields_there_and_none_drawn_beyond_it():
    """`compute_levels(cells=...)` gives the whole field's levels on the window's patches;
    `drawn_cells` holds every patch drawn as blades or a billboard (so a viewer of a huge
    field needs only that window: 2 * 40 m + 1 cell a side at the default bands)."""
    lod = LodConfig(fov=math.pi / 2, **BANDS)
    view = (2.3, -1.7, 0.6)
    whole = compute_levels(FIELD, lod, *view)
    p = FIELD.patches_per_cell
    for cells in [(3, 9, 1, 5), (-4, 4, 8, 20)]:          # inside; reaching past two edges
        part = compute_levels(FIELD, lod, *view, cells=cells)
        x0, x1 = max(cells[0], 0), min(cells[1], 12)
        y0, y1 = max(cells[2], 0), min(cells[3], 12)
        assert part.cell_visible.shape == (y1 - y0, x1 - x0)
        assert np.array_equal(part.cell_visible, whole.cell_visible[y0:y1, x0:x1])
        for name in ('distance', 'level', 'blade_alpha', 'billboard_alpha', 'ground_alpha',
                     'blade_count'):
            got, want = getattr(part, name), getattr(whole, name)[y0 * p:y1 * p, x0 * p:x1 * p]
            assert got.shape == ((y1 - y0) * p, (x1 - x0) * p) and np.array_equal(got, want), name
    x0, x1, y0, y1 = drawn_cells(FIELD, lod, *view[:2])
    drawn = (whole.level < 2) | (whole.blade_alpha > 0) | (whole.billboard_alpha > 0)
    inside = np.zeros_like(drawn)
    inside[y0 * p:y1 * p, x0 * p:x1 * p] = True
    assert drawn.any() and not (drawn & ~inside).any()
    huge = FieldConfig(size=(10_000.0, 10_000.0))
    cells = drawn_cells(huge, LodConfig(), 123.4, -56.7)
    assert cells[1] - cells[0] == cells[3] - cells[2] == 81
    levels = compute_levels(huge, LodConfig(), 123.4, -56.7, cells=cells)
    assert levels.level.shape == (324, 324) and (levels.level == 0).any()


# -- switching levels -----------------------------------------------------------------------------

def trampled_near_track(lod: LodConfig) -> tuple[Simulation, np.ndarray]:
    """A sim whose viewpoint sat on the track while the tank passed and the grass settled."""
    sim = make_sim(lod)
    sim.set_viewpoint(*TRACK)
    drive(sim)
    settle(sim)
    near = sim.patch_levels().distance < lod.billboard_far
    return sim, near


def test_away_and_back_keeps_a_trampled_patch_trampled():
    lod = LodConfig(**BANDS, blades_near_vehicles=False)
    sim, near = trampled_near_track(lod)
    flat0, tips0 = sim.patch_flattened().copy(), tips(sim)
    assert flat0[near].max() > 0.8                      # the track crossed the blade disc
    sim.set_viewpoint(*FAR)
    for _ in range(3):
        sim.step({}, 0.02)
    assert not sim.patch_levels().simulated[near].any()
    np.testing.assert_allclose(sim.patch_flattened(), flat0, atol=0.05)
    sim.set_viewpoint(*TRACK)
    sim.step({}, 0.02)
    assert sim.patch_levels().simulated[near].all()
    flat1 = sim.patch_flattened()
    assert np.all(np.abs(flat1 - flat0) <= 0.05 * np.maximum(flat0, 0.01))
    assert np.all(tips(sim) <= tips0 + 1e-5)            # no blade springs upright


def test_a_pass_at_billboard_level_carries_over_to_the_blades():
    lod = LodConfig(**BANDS, blades_near_vehicles=False)
    sim, near = trampled_near_track(lod)
    slope0 = sim.patch_levels().slope.copy()
    tips0 = tips(sim)
    sim.set_viewpoint(*FAR)
    sim.step({}, 0.02)
    drive(sim, -3.0, 3.0)                               # over the same grass, as billboards
    away = sim.patch_levels()
    flat_bb = sim.patch_flattened().copy()
    # Recovery model: a tuft touched only elastically (reached by the spread force, or below
    # the yield) springs back to its lodge, and a tuft's lodge and dir at the switch are two
    # float32 means of its blades (lodge z ratio, tip height ratio) that agree only to rounding
    # (measured 1.6e-5 apart), so the slope may end that much above where blades left it.
    assert (away.slope[..., 2] <= slope0[..., 2] + 1e-4).all()
    assert (away.slope[near, 2] < slope0[near, 2] - 0.05).any()    # eq. 14 pressed them
    sim.set_viewpoint(*TRACK)
    sim.step({}, 0.02)
    # An elastic tuft the pass pushed over to the far side of its lodge (its lodge unchanged)
    # hands its blades that push (eq. 19); springing back to their lodge they swing over the top
    # (the spring-back pulls the vertices toward the lodged pose, segment lengths kept), so their
    # tips may pass above their lodged height on the way. Those blades (tip leaning away from
    # their lodge, measured 56 of 36864 on the field of the old planting stream, 36 on the
    # per-tile one) are checked once the grass has settled. On the per-tile field 3 more blades
    # lying along their lodge (tips 3-4 cm high) rise by 0.03-1.3 mm in that one step the same
    # way; they too settle back (checked below). Only blades at blade level count: a patch
    # still at billboard level keeps its blades' poses as they were when it left blade level,
    # while a tuft's pass lodges its blades (their slow state), so their lodges may lean
    # elsewhere until eq. 19 lays them.
    drawn = np.repeat(sim.model.pool.from_grid(sim.patch_levels().simulated),
                      sim.model.layout.blades_per_patch)
    assert drawn.mean() > 0.05
    lean = sim.blade_vertices()[:, -1, :2] - sim.blade_vertices()[:, 0, :2]
    lodge = sim.state.lodge.numpy()
    across = drawn & ((lean * lodge[:, :2]).sum(axis=1) < 0.0)
    assert across.sum() < 0.01 * drawn.sum()
    rise = tips(sim) - tips0
    risers = drawn & ~across & (rise > 1e-5)
    assert risers.sum() < 1e-3 * drawn.sum() and (rise[risers].max(initial=0.0) < 2e-3)
    np.testing.assert_allclose(sim.patch_flattened()[near], flat_bb[near], atol=0.05)
    settle(sim)
    assert not sim.state.unsettled.any()
    assert np.all(tips(sim) <= tips0 + 1e-5)            # no blade lodges higher than before


def test_map_does_not_depend_on_the_viewpoint_near_vehicles(device):
    maps = []
    for viewpoint in [TRACK, FAR, None]:
        sim = make_sim(None if viewpoint is None else LodConfig(**BANDS), device=device)
        if viewpoint is not None:
            sim.set_viewpoint(*viewpoint)
        drive(sim)
        for _ in range(20):
            sim.step({}, 0.02)
        maps.append(sim.trampling_map().data)
        if viewpoint is not None:
            levels = sim.patch_levels()
            assert not levels.simulated.all() and (levels.level > 0).any()
    assert maps[0].max() > 50
    np.testing.assert_array_equal(maps[0], maps[1])
    np.testing.assert_array_equal(maps[0], maps[2])     # and equal to no LOD at all


def test_far_drive_tilts_billboards_and_the_map_shows_the_track(device):
    sim = make_sim(LodConfig(**BANDS, blades_near_vehicles=False), device=device)
    sim.set_viewpoint(*FAR)
    drive(sim)
    levels = sim.patch_levels()
    grid = sim.trampling_map()
    for x in (-2.0, 0.0, 2.0):
        row, col = grid.cell_of(x, TRACK[1])
        assert grid.data[row, col] > 50
        py, px = int((TRACK[1] + 6.0) / 0.25), int((x + 6.0) / 0.25)
        assert not levels.simulated[py, px]
        assert levels.slope[py, px, 2] < 0.5               # eq. 14 laid the tussock down
        assert np.linalg.norm(levels.slope[py, px, :2]) > 0.1
    row, col = grid.cell_of(0.0, -4.0)
    assert grid.data[row, col] == 0 and (levels.slope[:4, :, 2] > 0.999).all()
    assert (levels.slope[..., 2] >= 0.0).all()


def test_without_lod_nothing_changes(device):
    sim = make_sim(None, device=device)
    sim.set_viewpoint(1.0, 2.0)
    assert sim.lod is None and sim.patch_levels() is None and sim.solver.blade_level is None


def test_reset_stands_the_billboards_up(device):
    sim = make_sim(LodConfig(**BANDS, blades_near_vehicles=False), device=device)
    sim.set_viewpoint(*FAR)
    drive(sim, -1.0, 1.0)
    sim.reset()
    assert (sim.patch_levels().slope[..., 2] == 1.0).all()
    assert not sim.patch_flattened().any()


@pytest.mark.parametrize('side, per_edge', [(4, 4), (8, 4), (8, 2), (16, 4)])
def test_tuft_sums_equal_the_membership_product_bit_for_bit(side, per_edge):
    """`lod_stage._tuft_sums` (the billboards' tuft feet and lean, summed as a tile is
    planted) gives the 0/1 membership product `einsum('jb,pbk->pjk')` bit for bit."""
    from grass_sim.core.lod_stage import _tuft_sums

    bpp = side * side
    local = np.arange(bpp)
    t = min(per_edge, side)
    blade_tuft = ((local // side) * t // side) * t + (local % side) * t // side
    members = np.zeros((t * t, bpp))
    members[blade_tuft, local] = 1.0
    values = np.random.default_rng(side * 10 + per_edge).normal(size=(300, bpp, 2)) * 7.3
    want = np.einsum('jb,pbk->pjk', members, values)
    got = _tuft_sums(blade_tuft, t * t, values)
    assert got.shape == want.shape and np.array_equal(got, want)
