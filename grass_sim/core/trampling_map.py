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
from grass_sim.core.residency import grid_window
from grass_sim.errors import ParameterError

NO_GRASS = -1

DEFAULT_MAX_CELLS = 4_000_000
"""Default `map.max_cells`: most cells of the global trampling map."""

DEFAULT_LOCAL_SIZE = 40.0
"""Default `map.local_size`: edge of the local (rolling) trampling map [m]."""

TRAMPLED_FRACTION = 0.005
"""A patch whose mean flattened fraction reaches this counts as trampled for the global map's
extent (`Simulation.trampled_tiles`): the least that shows as 1 (%) in a map cell of one patch."""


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


@dataclass(frozen=True)
class TrackAgeMap:
    """Hours since the last contact per cell, map frame (`Simulation.track_age_map`).

    Attributes:
        data: (height, width) float32 [h], row index = y; -1 never touched or no grass.
        origin: Map-frame (x, y) of the lower-left corner of cell (0, 0) [m].
        resolution: Edge of a map cell [m].
    """

    data: np.ndarray
    origin: tuple[float, float]
    resolution: float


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
        self._patches = (py, px)
        self._patch_size = ps

    def sample(self, patch_flat: np.ndarray) -> np.ndarray:
        """(height, width) int8 map of the whole field from per-patch flattened fractions (P,)
        in [0, 1].

        A non-finite fraction (a corrupted state) counts as no value: a map cell with only
        such patches is -1, a cell averaging several patches averages the finite ones.
        """
        return self.sample_window(patch_flat, 0, 0, self.width, self.height)

    def sample_window(self, patch_flat: np.ndarray, col0: int, row0: int, width: int,
                      height: int) -> np.ndarray:
        """(height, width) int8 map of a window of the field's map grid.

        The field's map grid has its cell (0, 0) at `origin` (the field's lower-left corner)
        and cells of edge `resolution` [m]; the window holds its cells [col0, col0 + width) x
        [row0, row0 + height), which may reach outside the field: those cells are -1, as are
        cells with only non-finite fractions (see `sample`).
        """
        values, inside = self.reduce_window(patch_flat, col0, row0, width, height)
        out = np.full((height, width), NO_GRASS, dtype=np.int8)
        out[inside] = np.clip(np.rint(100.0 * values[inside]), 0, 100).astype(np.int8)
        return out

    def reduce(self, per_patch: np.ndarray, how: str = 'mean') -> tuple[np.ndarray, np.ndarray]:
        """Per-patch values (P,) onto the whole field's map grid (`reduce_window`)."""
        return self.reduce_window(per_patch, 0, 0, self.width, self.height, how)

    def reduce_window(self, per_patch: np.ndarray, col0: int, row0: int, width: int,
                      height: int, how: str = 'mean') -> tuple[np.ndarray, np.ndarray]:
        """Per-patch values (P,) in grid order (an array or a `residency.PatchGrid`) onto a
        window of the map grid (see `sample_window`):
        ((height, width) float64 values, bool mask of the cells that have one). Several
        patches per cell give their `mean` or `min` (non-finite values count as none); a cell
        smaller than a patch takes its patch's."""
        py, px = self._patches
        k = self._block
        if k >= 1:
            pad = np.full((height * k, width * k), np.nan)
            r0, c0 = row0 * k, col0 * k          # first patch row / column of the window
            ra, rb = max(r0, 0), min(r0 + height * k, py, self.height * k)
            ca, cb = max(c0, 0), min(c0 + width * k, px, self.width * k)
            if ra < rb and ca < cb:
                pad[ra - r0:rb - r0, ca - c0:cb - c0] = grid_window(per_patch, ra, rb, ca, cb,
                                                                    py, px)
            blocks = pad.reshape(height, k, width, k)
            finite = np.isfinite(blocks)
            counts = finite.sum(axis=(1, 3))
            inside = counts > 0
            if how == 'min':
                values = np.where(finite, blocks, np.inf).min(axis=(1, 3))
            else:
                values = np.where(finite, blocks, 0.0).sum(axis=(1, 3)) / np.maximum(counts, 1)
        else:
            res, ps = self.resolution, self._patch_size
            rows = np.floor((row0 + np.arange(height) + 0.5) * res / ps).astype(np.int64)
            cols = np.floor((col0 + np.arange(width) + 0.5) * res / ps).astype(np.int64)
            in_rows = (rows >= 0) & (rows < py)
            in_cols = (cols >= 0) & (cols < px)
            rows, cols = np.clip(rows, 0, py - 1), np.clip(cols, 0, px - 1)
            ra, ca = int(rows.min(initial=0)), int(cols.min(initial=0))
            grid = grid_window(per_patch, ra, int(rows.max(initial=0)) + 1, ca,
                               int(cols.max(initial=0)) + 1, py, px)
            values = grid[(rows - ra)[:, None], (cols - ca)[None, :]]
            inside = in_rows[:, None] & in_cols[None, :] & np.isfinite(values)
        return values, inside

    def window_of(self, x0: float, y0: float, x1: float, y1: float
                  ) -> tuple[int, int, int, int]:
        """(col0, row0, width, height): the cells of the field's map grid that cover the
        map-frame rectangle [x0, x1) x [y0, y1) [m] (at least one cell each way)."""
        ox, oy = self.origin
        res = self.resolution
        col0 = math.floor((x0 - ox) / res + 1e-9)
        row0 = math.floor((y0 - oy) / res + 1e-9)
        col1 = max(col0 + 1, math.ceil((x1 - ox) / res - 1e-9))
        row1 = max(row0 + 1, math.ceil((y1 - oy) / res - 1e-9))
        return col0, row0, col1 - col0, row1 - row0

    def cell_origin(self, col0: int, row0: int) -> tuple[float, float]:
        """Map-frame (x, y) of the lower-left corner of cell (col0, row0) of the grid [m]."""
        return (self.origin[0] + col0 * self.resolution, self.origin[1] + row0 * self.resolution)

    def sample_coarse(self, patch_flat: np.ndarray, window: tuple[int, int, int, int],
                      factor: int, chunk_cells: int = 1 << 22) -> np.ndarray:
        """The window's map coarsened by `factor` (see `coarsen`), sampled in strips of at most
        about `chunk_cells` fine cells so a big window never exists at full resolution."""
        col0, row0, width, height = window
        if factor == 1:
            return self.sample_window(patch_flat, col0, row0, width, height)
        cw, ch = -(-width // factor), -(-height // factor)
        strip = max(1, chunk_cells // max(1, cw * factor * factor))    # coarse rows per strip
        out = np.empty((ch, cw), dtype=np.int8)
        for r in range(0, ch, strip):
            n = min(strip, ch - r)
            fine = self.sample_window(patch_flat, col0, row0 + r * factor, cw * factor,
                                      n * factor)
            if r + n == ch:           # fine rows past the window's top are not in the map
                fine[height - r * factor:] = NO_GRASS
            fine[:, width:] = NO_GRASS
            out[r:r + n] = coarsen(fine, factor)
        return out


def coarsening_factor(width: int, height: int, max_cells: int) -> int:
    """Smallest power of 2, f, with ceil(width / f) * ceil(height / f) <= max_cells."""
    if max_cells < 1:
        raise ParameterError(f'map.max_cells must be >= 1, got {max_cells!r}')
    f = 1
    while -(-width // f) * -(-height // f) > max_cells:
        f *= 2
    return f


def coarsen(data: np.ndarray, factor: int) -> np.ndarray:
    """A map with cells `factor` times larger: each coarse cell is the MAX of its
    factor x factor fine cells (the most flattened one: a trampled spot is never averaged
    away), -1 only where every fine cell is -1 (no grass; -1 is below every grass value, so
    the max skips it). The fine map is padded with -1 to whole coarse cells."""
    if factor == 1:
        return data
    h, w = data.shape
    ch, cw = -(-h // factor), -(-w // factor)
    pad = np.full((ch * factor, cw * factor), NO_GRASS, dtype=np.int8)
    pad[:h, :w] = data
    return pad.reshape(ch, factor, cw, factor).max(axis=(1, 3))


TRACK_AGE_MAX_H = 100
"""Largest value of a quantised track age map: 100 = 100 hours or more since the last contact."""


def quantise_track_age(hours: np.ndarray) -> np.ndarray:
    """The OccupancyGrid cells of a track age map: hours since the last contact [h] to int8.

    A cell's value is the WHOLE hours since the last direct contact, floor(hours), clipped to
    0..TRACK_AGE_MAX_H: 0 = touched less than an hour ago (a fresh track), 47 = 47 h to 48 h
    ago, 100 = 100 h or more (re-erection of the default profile is over after ~60 h); -1 =
    never touched or no grass (a negative or non-finite input).
    """
    hours = np.asarray(hours, dtype=np.float64)
    known = np.isfinite(hours) & (hours >= 0.0)
    out = np.full(hours.shape, NO_GRASS, dtype=np.int8)
    out[known] = np.minimum(np.floor(hours[known]), TRACK_AGE_MAX_H).astype(np.int8)
    return out


def regrid(values: np.ndarray, origin: tuple[float, float], resolution: float,
           like: TramplingMap, how: str) -> np.ndarray:
    """Per-cell values of a map of the field's grid (cell (0, 0) at `origin`, edge
    `resolution` [m], NaN = no value) on the grid of `like`: a window of the same grid,
    possibly coarsened by a whole factor f (the global trampling map, `coarsen`), possibly
    reaching beyond the field (the local map). A coarse cell takes the `max` or the `min` of
    the values of its f x f cells; NaN where none has one (and outside the field).

    Returns:
        (like.height, like.width) float64.
    """
    values = np.asarray(values, dtype=np.float64)
    ratio = like.resolution / resolution
    f = int(round(ratio))
    if f < 1 or abs(ratio - f) > 1e-6:
        raise ParameterError(f'regrid: a {like.resolution:g} m grid is no whole multiple of '
                             f'the {resolution:g} m map grid')
    col0 = int(round((like.origin[0] - origin[0]) / resolution))
    row0 = int(round((like.origin[1] - origin[1]) / resolution))
    h, w = like.height * f, like.width * f
    fine = np.full((h, w), np.nan)
    ra, rb = max(row0, 0), min(row0 + h, values.shape[0])
    ca, cb = max(col0, 0), min(col0 + w, values.shape[1])
    if ra < rb and ca < cb:
        fine[ra - row0:rb - row0, ca - col0:cb - col0] = values[ra:rb, ca:cb]
    blocks = fine.reshape(like.height, f, like.width, f)
    has = np.isfinite(blocks).any(axis=(1, 3))
    fill = -np.inf if how == 'max' else np.inf
    reduce = np.max if how == 'max' else np.min
    out = reduce(np.where(np.isfinite(blocks), blocks, fill), axis=(1, 3))
    return np.where(has, out, np.nan)


def slow_maps_on(like: TramplingMap, damage: TramplingMap,
                 track_age: TrackAgeMap) -> tuple[TramplingMap, TramplingMap]:
    """`Simulation.damage_map()` and `Simulation.track_age_map()` (whole field) on the grid
    of the trampling map `like` (same origin, resolution and size): what
    `/grass_sim/damage_map` and `/grass_sim/track_age_map` carry beside
    `/grass_sim/trampling_map`.

    A coarse cell's damage is the MAX of its cells (as the trampling map's: a dead spot is
    never averaged away); its track age the MIN (the freshest contact). Damage stays 0..100
    percent (-1 no grass); the track age is quantised by `quantise_track_age` (whole hours,
    0..100, -1 never touched or no grass). Both carry `like.version`.
    """
    d = damage.data.astype(np.float64)
    d[damage.data < 0] = np.nan
    dmg = regrid(d, damage.origin, damage.resolution, like, 'max')
    dmg_data = np.full(dmg.shape, NO_GRASS, dtype=np.int8)
    known = np.isfinite(dmg)
    dmg_data[known] = dmg[known].astype(np.int8)
    a = track_age.data.astype(np.float64)
    a[track_age.data < 0] = np.nan
    age = regrid(a, track_age.origin, track_age.resolution, like, 'min')
    return (TramplingMap(dmg_data, like.origin, like.resolution, like.version),
            TramplingMap(quantise_track_age(age), like.origin, like.resolution, like.version))


def slow_maps_window(sampler: MapSampler, damage: object, track_age: object,
                     like: TramplingMap, chunk_cells: int = 1 << 22
                     ) -> tuple[TramplingMap, TramplingMap]:
    """Damage and quantised track age on the grid of the trampling map `like`, from per-patch
    values in grid order (arrays of the whole grid or `residency.PatchGrid`s): what
    `slow_maps_on` gives from whole-field maps, read from `like`'s window alone, in strips of
    about `chunk_cells` fine cells (nothing the size of the field, nor of the fine window of a
    coarsened map).

    Args:
        sampler: The simulation's map sampler (the fine map grid).
        damage: Mean damage D per patch in [0, 1] (non-finite: no value).
        track_age: Hours since the last contact per patch, NaN never touched.
        like: The map whose grid the results take (a window of the fine grid, possibly
            coarsened by a whole factor f).

    Returns:
        (damage 0..100 percent, -1 no grass; track age `quantise_track_age`), both carrying
        `like`'s origin, resolution and version. A coarse cell's damage is the MAX of its
        cells, its track age the MIN (as `slow_maps_on`).
    """
    res = sampler.resolution
    ratio = like.resolution / res
    f = int(round(ratio))
    if f < 1 or abs(ratio - f) > 1e-6:
        raise ParameterError(f'slow maps: a {like.resolution:g} m grid is no whole multiple '
                             f'of the {res:g} m map grid')
    col0 = int(round((like.origin[0] - sampler.origin[0]) / res))
    row0 = int(round((like.origin[1] - sampler.origin[1]) / res))
    h, w = like.height, like.width
    dmg = np.empty((h, w), dtype=np.int8)
    age = np.empty((h, w), dtype=np.int8)
    strip = max(1, chunk_cells // max(1, w * f * f))          # coarse rows per strip
    for r in range(0, h, strip):
        n = min(strip, h - r)
        window = (col0, row0 + r * f, w * f, n * f)
        dmg[r:r + n] = coarsen(sampler.sample_window(damage, *window), f)
        values, inside = sampler.reduce_window(track_age, *window, 'min')
        # The whole-field map holds float32 hours (`Simulation.track_age_map`).
        values = np.where(inside, values.astype(np.float32), np.inf).astype(np.float64)
        blocks = values.reshape(n, f, w, f).min(axis=(1, 3))
        age[r:r + n] = quantise_track_age(np.where(np.isfinite(blocks), blocks, np.nan))
    return (TramplingMap(dmg, like.origin, like.resolution, like.version),
            TramplingMap(age, like.origin, like.resolution, like.version))
