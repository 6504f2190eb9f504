"""The level-of-detail stage's per-step host tests, done on windows around each vehicle
(`lod_stage._near_in_windows`, `PatchIndex.window_all`), against the whole-index computations
they replace (`lod.near_vehicles` over every patch, `PatchIndex.window_mask`)."""

from __future__ import annotations

import numpy as np
import pytest

from grass_sim import FieldConfig, Simulation, SolverConfig, VehicleSpec
from grass_sim.core.control import VehicleControl
from grass_sim.core.field import FieldLayout
from grass_sim.core.lod import near_vehicles
from grass_sim.core.lod_stage import _near_in_windows, PatchIndex

FIELD = FieldConfig(size=(12.0, 7.0), blades_per_cell=16, patches_per_cell=2)


def control_at(x: float, y: float, index: int = 0) -> VehicleControl:
    return VehicleControl(index, np.eye(3), np.array([x, y, 0.0]), np.zeros(3))


@pytest.mark.parametrize('radius', [0.0, 0.3, 1.0, 2.6, 20.0])
def test_near_in_windows_equals_near_vehicles_over_every_patch(radius):
    layout = FieldLayout(FIELD)
    centers = layout.patch_centers().astype(np.float64)
    rng = np.random.default_rng(7)
    for _ in range(40):
        count = int(rng.integers(0, 4))
        # inside the field, near and on its edges, and well outside it
        xy = rng.uniform([-9.0, -6.0], [9.0, 6.0], size=(count, 2))
        if count and rng.random() < 0.3:
            xy[0] = centers[rng.integers(len(centers))] + 0.5 * FIELD.patch_size
        controls = [control_at(x, y, i) for i, (x, y) in enumerate(xy)]
        got = _near_in_windows(layout, centers, controls, radius)
        assert np.array_equal(got, near_vehicles(centers, controls, radius))


@pytest.mark.parametrize('residency', ['all', 'lazy'])
def test_window_all_is_the_window_masks_test(residency):
    sim = Simulation(FIELD, [VehicleSpec()], SolverConfig(), device='cpu', threads=1,
                     residency=residency)
    index = PatchIndex(sim.model, lazy=residency == 'lazy')
    if index.lazy:          # some tiles resident, some not
        pool = sim.model.pool
        sim.make_resident([(0, 0), (pool.tiles_x - 1, pool.tiles_y - 1)])
    px, py = FieldLayout(FIELD).patches
    rng = np.random.default_rng(3)
    for _ in range(200):
        x0, y0 = int(rng.integers(0, px)), int(rng.integers(0, py))
        window = (x0, int(rng.integers(x0 + 1, px + 1)), y0, int(rng.integers(y0 + 1, py + 1)))
        # True but for one patch: in the window, on a side just outside it, or nowhere
        flags = np.ones(index.size, dtype=bool)
        gx = int(np.clip(rng.choice([window[0] - 1, window[1], rng.integers(x0, window[1])]),
                         0, px - 1))
        gy = int(np.clip(rng.choice([window[2] - 1, window[3], rng.integers(y0, window[3])]),
                         0, py - 1))
        ids = index.window_ids(gx, gx + 1, gy, gy + 1).ravel()
        if rng.random() < 0.9 and ids[0] >= 0:
            flags[ids[0]] = False
        expected = not (index.window_mask(window) & ~flags).any()
        assert index.window_all(window, flags) == expected
