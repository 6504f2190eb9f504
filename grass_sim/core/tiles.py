"""Tiles: fixed square blocks of culling cells, the unit the trampling map grows by.

A tile is `cells_per_tile` x `cells_per_tile` culling cells (`TILE_CELLS` = 8 by default, so
8 m x 8 m with the default 1 m cells), counted from the field's lower-left corner
(`FieldConfig.origin`, map frame): tile (tx, ty) holds cells [8 tx, 8 tx + 8) x [8 ty, 8 ty + 8).
The last tile along an axis is cut by the field's edge when the cell count is not a multiple
of `cells_per_tile`. The global trampling map covers whole tiles, and the blades are planted
and kept in storage by the same tiles (`grass_sim.core.residency`).

NumPy only, no Warp.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from grass_sim.config import FieldConfig
from grass_sim.errors import ParameterError

TILE_CELLS = 8
"""Culling cells along a tile edge (a tile is 8 x 8 cells: 8 m x 8 m with 1 m cells)."""

TileBox = tuple[int, int, int, int]
"""A tile index window [tx0, tx1) x [ty0, ty1)."""


@dataclass(frozen=True)
class TileGrid:
    """The tiles of a field: index arithmetic between tiles, cells, patches and metres."""

    field: FieldConfig
    """The field tiled."""
    cells_per_tile: int = TILE_CELLS
    """Culling cells along a tile edge."""

    def __post_init__(self) -> None:
        if isinstance(self.cells_per_tile, bool) or not isinstance(self.cells_per_tile, int) \
                or self.cells_per_tile < 1:
            raise ParameterError(
                f'cells_per_tile must be an integer >= 1, got {self.cells_per_tile!r}')

    @property
    def tile_size(self) -> float:
        """Edge of a whole tile [m]."""
        return self.cells_per_tile * self.field.cell_size

    @property
    def patches_per_tile(self) -> int:
        """Patches along a whole tile's edge."""
        return self.cells_per_tile * self.field.patches_per_cell

    @property
    def tiles(self) -> tuple[int, int]:
        """Tiles along x and y (the last ones may be cut by the field's edge)."""
        cx, cy = self.field.cells
        return math.ceil(cx / self.cells_per_tile), math.ceil(cy / self.cells_per_tile)

    @property
    def tile_count(self) -> int:
        """Tiles in the field."""
        tx, ty = self.tiles
        return tx * ty

    def tile_of(self, x: float, y: float) -> tuple[int, int]:
        """(tx, ty) of the tile holding map-frame point (x, y) [m], clamped to the field."""
        ox, oy = self.field.origin
        tx, ty = self.tiles
        return (int(np.clip(math.floor((x - ox) / self.tile_size), 0, tx - 1)),
                int(np.clip(math.floor((y - oy) / self.tile_size), 0, ty - 1)))

    def bounds(self, box: TileBox) -> tuple[float, float, float, float]:
        """Map-frame rectangle (x0, y0, x1, y1) [m] of a tile window, cut at the field's edge."""
        tx0, tx1, ty0, ty1 = box
        ox, oy = self.field.origin
        cx, cy = self.field.cells
        edge, cell = self.tile_size, self.field.cell_size
        return (ox + tx0 * edge, oy + ty0 * edge,
                ox + min(tx1 * edge, cx * cell), oy + min(ty1 * edge, cy * cell))

    def tile_mask(self, patch_mask: np.ndarray) -> np.ndarray:
        """(tiles_y, tiles_x) bool: tiles holding at least one True patch.

        Args:
            patch_mask: (patches_y * patches_x,) or (patches_y, patches_x) bool, flat patch
                order `py * patches_x + px` (`grass_sim.core.field`).
        """
        cx, cy = self.field.cells
        ppc = self.field.patches_per_cell
        py, px = cy * ppc, cx * ppc
        grid = np.asarray(patch_mask, dtype=bool).reshape(py, px)
        tx, ty = self.tiles
        k = self.patches_per_tile
        pad = np.zeros((ty * k, tx * k), dtype=bool)
        pad[:py, :px] = grid
        return pad.reshape(ty, k, tx, k).any(axis=(1, 3))

    def box_of(self, tile_mask: np.ndarray) -> TileBox | None:
        """Bounding tile window of the True tiles of a (tiles_y, tiles_x) mask; None if none."""
        rows = np.flatnonzero(tile_mask.any(axis=1))
        cols = np.flatnonzero(tile_mask.any(axis=0))
        if rows.size == 0:
            return None
        return int(cols[0]), int(cols[-1]) + 1, int(rows[0]), int(rows[-1]) + 1


def union(a: TileBox | None, b: TileBox | None) -> TileBox | None:
    """Smallest tile window holding both windows (None is the empty window)."""
    if a is None:
        return b
    if b is None:
        return a
    return min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])
