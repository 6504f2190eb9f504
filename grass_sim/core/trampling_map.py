"""TramplingMap: where the grass is flattened, as a grid ready to become a nav_msgs/OccupancyGrid.

A map cell's value is the mean flattened fraction of the blades in it, in percent:
flattened = 1 - (tip height / rest tip height), clamped to [0, 1], so 0 is upright grass and
100 grass lying on the ground; -1 marks a map cell with no grass (outside the field).
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from grass_sim.config import FieldConfig
from grass_sim.errors import ParameterError

NO_GRASS = -1


@dataclass(frozen=True)
class TramplingMap:
    """A trampling map in the `map` frame.

    Attributes:
        data: (height, width) int8, row-major with row index = y; 0..100 flattened, -1 no grass.
        origin: Map-frame (x, y) of the lower-left corner of cell (0, 0) [m].
        resolution: Edge of a map cell [m].
        version: Increases whenever the content changes.
    """

    data: np.ndarray
    origin: tuple[float, float]
    resolution: float
    version: int = 0

    @property
    def width(self) -> int:
        """Cells along x."""
        return int(self.data.shape[1])

    @property
    def height(self) -> int:
        """Cells along y."""
        return int(self.data.shape[0])

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """(row, col) of the map cell containing map-frame point (x, y) [m]."""
        return (int(math.floor((y - self.origin[1]) / self.resolution)),
                int(math.floor((x - self.origin[0]) / self.resolution)))

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Map-frame x and y of every cell centre, each (height, width) float64 [m]."""
        xs = self.origin[0] + (np.arange(self.width) + 0.5) * self.resolution
        ys = self.origin[1] + (np.arange(self.height) + 0.5) * self.resolution
        return np.meshgrid(xs, ys)

    def trampled_area(self, threshold: int = 50) -> float:
        """Area whose flattened value is >= threshold [m^2]."""
        return float(np.count_nonzero(self.data >= threshold)) * self.resolution ** 2


class MapSampler:
    """Turns the per-patch flattened fractions into a map grid at a chosen resolution."""

    def __init__(self, field: FieldConfig, resolution: float | None = None):
        """Plan the resampling; resolution defaults to the patch edge [m]."""
        res = field.patch_size if resolution is None else resolution
        if not (isinstance(res, (int, float)) and math.isfinite(res) and res > 0):
            raise ParameterError(f'map.resolution must be a finite number > 0 m, got {res!r}')
        cx, cy = field.cells
        self.resolution = float(res)
        self.origin = field.origin
        ext_x, ext_y = cx * field.cell_size, cy * field.cell_size
        self.width = max(1, math.ceil(ext_x / res - 1e-9))
        self.height = max(1, math.ceil(ext_y / res - 1e-9))
        ps = field.patch_size
        px, py = cx * field.patches_per_cell, cy * field.patches_per_cell
        ratio = res / ps
        self._block = int(round(ratio)) if abs(ratio - round(ratio)) < 1e-9 else 0
        cols = np.floor((np.arange(self.width) + 0.5) * res / ps).astype(int)
        rows = np.floor((np.arange(self.height) + 0.5) * res / ps).astype(int)
        self._cols, self._rows = cols, rows
        self._inside = (rows[:, None] < py) & (cols[None, :] < px)
        self._patches = (py, px)

    def sample(self, patch_flat: np.ndarray) -> np.ndarray:
        """(height, width) int8 map from per-patch flattened fractions (P,) in [0, 1].

        A non-finite fraction (a corrupted state) counts as no value: a map cell with only
        such patches is -1, a cell averaging several patches averages the finite ones.
        """
        py, px = self._patches
        grid = np.asarray(patch_flat, dtype=np.float64).reshape(py, px)
        k = self._block
        if k >= 1:
            pad = np.full((self.height * k, self.width * k), np.nan)
            h, w = min(py, pad.shape[0]), min(px, pad.shape[1])
            pad[:h, :w] = grid[:h, :w]
            blocks = pad.reshape(self.height, k, self.width, k)
            finite = np.isfinite(blocks)
            counts = finite.sum(axis=(1, 3))
            inside = counts > 0
            values = np.where(finite, blocks, 0.0).sum(axis=(1, 3)) / np.maximum(counts, 1)
        else:
            rows = np.clip(self._rows, 0, py - 1)
            cols = np.clip(self._cols, 0, px - 1)
            values = grid[rows[:, None], cols[None, :]]
            inside = self._inside & np.isfinite(values)
        out = np.full((self.height, self.width), NO_GRASS, dtype=np.int8)
        out[inside] = np.clip(np.rint(100.0 * values[inside]), 0, 100).astype(np.int8)
        return out
