"""The lowest point of a vehicle mesh over a grid of its footprint (vehicle frame).

A point inside a closed mesh has the mesh's surface straight below it (a ray down from it
leaves the mesh), on a triangle whose xy bounding box holds the point and whose lowest vertex
is no higher than the point. So where every triangle whose xy box meets a grid cell lies
higher than a blade's top, no point of the blade above that cell can be inside the mesh: the
penetration pass (`kernels.penetration`) skips its ray queries there (the grass between a
tank's tracks, under its hull; the grass beside a wheel inside the mesh's bounding box).
"""

from __future__ import annotations

import math

import numpy as np

FLOOR_CELL = 0.1
"""Edge of a floor-grid cell [m] (vehicle frame); coarser for a mesh wider than
FLOOR_MAX_CELLS cells."""
FLOOR_MAX_CELLS = 512
"""Most cells of a floor grid along x or y."""
NO_MESH = 1.0e9
"""Floor of a cell no triangle's xy box meets [m]: above any blade."""


def floor_grid(triangles: np.ndarray) -> tuple[np.ndarray, tuple[float, float, float]]:
    """(ny, nx) float32 grid: per cell the lowest vertex z [m] of the triangles whose xy
    bounding box meets the cell (NO_MESH where none does), and (x0, y0, cell) of the grid:
    cell (j, i) covers [x0 + i cell, x0 + (i + 1) cell) x [y0 + j cell, ...), vehicle frame.

    Args:
        triangles: (T, 3, 3) triangle vertices, vehicle frame [m].
    """
    tri = np.asarray(triangles, dtype=np.float64)
    lo, hi = tri.min(axis=1), tri.max(axis=1)           # (T, 3) per-triangle boxes
    x0, y0 = float(lo[:, 0].min()), float(lo[:, 1].min())
    span = max(float(hi[:, 0].max()) - x0, float(hi[:, 1].max()) - y0, 1e-6)
    cell = max(FLOOR_CELL, span / FLOOR_MAX_CELLS)
    nx = max(1, math.ceil((float(hi[:, 0].max()) - x0) / cell) + 1)
    ny = max(1, math.ceil((float(hi[:, 1].max()) - y0) / cell) + 1)
    i0 = np.clip(np.floor((lo[:, 0] - x0) / cell).astype(np.int64) - 1, 0, nx - 1)
    i1 = np.clip(np.floor((hi[:, 0] - x0) / cell).astype(np.int64) + 1, 0, nx - 1)
    j0 = np.clip(np.floor((lo[:, 1] - y0) / cell).astype(np.int64) - 1, 0, ny - 1)
    j1 = np.clip(np.floor((hi[:, 1] - y0) / cell).astype(np.int64) + 1, 0, ny - 1)
    grid = np.full(ny * nx, np.inf)
    # Each triangle's cells (its padded xy box: one cell more each way covers float rounding)
    # as (cell index, z) pairs, reduced with a minimum per cell.
    wi, wj = i1 - i0 + 1, j1 - j0 + 1
    count = wi * wj
    owner = np.repeat(np.arange(len(tri)), count)
    k = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    ci = i0[owner] + k % wi[owner]
    cj = j0[owner] + k // wi[owner]
    np.minimum.at(grid, cj * nx + ci, lo[owner, 2])
    grid[~np.isfinite(grid)] = NO_MESH
    return grid.reshape(ny, nx).astype(np.float32), (x0, y0, cell)
