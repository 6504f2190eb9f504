"""Residency: which tiles of the field have their blades in storage, and where.

The field's blades are procedural (`field.plant_tile`): a tile (`grass_sim.core.tiles`, 8 x 8
cells) is planted and put in storage when it is first needed (a vehicle's reach, the drawn
area) and nothing of the others exists. Storage is tile-major: a resident tile's patches take
a contiguous block of resident patch indices (patch-major inside the tile: local patch =
lpy * w + lpx for a tile w patches wide, `field.tile_patches`), and resident patch r's blades
are r * blades_per_patch + local, so every per-patch and per-blade kernel keeps working on
resident indices. What maps positions to patches goes through the tables here:

* `tile_base` (tiles_y * tiles_x,) int32: the first resident patch of each tile, -1 not
  resident (host and device);
* `patch_xy` (capacity, 2) int32: the grid patch (px, py) of each resident patch, (-1, -1)
  for storage not in use;
* `neighbours` (capacity, 4) int32: the resident patch left, right, below and above
  (-x, +x, -y, +y), -1 where that patch is outside the field or not resident (its blades
  are at rest: propagation treats it as the field's edge).

Capacity (patches allocated) grows by doubling; a grid patch's flat index is py * patches_x
+ px (`FieldLayout`). NumPy only; `DeviceTables` holds the device copies.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from grass_sim.config import FieldConfig
from grass_sim.core.field import FieldLayout, tile_patches
from grass_sim.core.tiles import TileGrid


@dataclass
class Slot:
    """A block of resident patches holding one tile."""

    tile: int
    """Flat tile index ty * tiles_x + tx, -1 while the block is free."""
    base: int
    """First resident patch of the block."""
    count: int
    """Patches in the block (fewer than a whole tile's at the field's edge)."""


class TilePool:
    """The tile table of a field: resident tiles, their storage blocks, grid lookups."""

    def __init__(self, config: FieldConfig) -> None:
        self.config = config
        self.layout = FieldLayout(config)
        self.grid = TileGrid(config)
        self.ppt = self.grid.patches_per_tile
        self.tiles_x, self.tiles_y = self.grid.tiles
        self.tile_base = np.full(self.tiles_x * self.tiles_y, -1, dtype=np.int32)
        """First resident patch of each tile (flat tile index), -1 not resident."""
        self.slots: list[Slot] = []
        """Storage blocks in storage order."""
        self.used = 0
        """Resident patches in use or freed (the end of the last block)."""
        self.capacity = 0
        """Patches allocated."""
        self.patch_xy = np.full((0, 2), -1, dtype=np.int32)
        self.neighbours = np.full((0, 4), -1, dtype=np.int32)
        self.version = 0
        """Increases whenever a tile becomes resident or leaves."""
        self._frozen: tuple[int, np.ndarray] | None = None

    # -- tiles -------------------------------------------------------------------------------

    @property
    def resident_tiles(self) -> int:
        """Tiles in storage now."""
        return int(sum(1 for s in self.slots if s.tile >= 0))

    def frozen_table(self) -> np.ndarray:
        """A read-only copy of `tile_base` as of now (one copy per version: snapshots share
        it)."""
        if self._frozen is None or self._frozen[0] != self.version:
            table = self.tile_base.copy()
            table.setflags(write=False)
            self._frozen = (self.version, table)
        return self._frozen[1]

    def tile_xy(self, tile: int) -> tuple[int, int]:
        """(tx, ty) of a flat tile index."""
        return tile % self.tiles_x, tile // self.tiles_x

    def is_resident(self, tx: int, ty: int) -> bool:
        """Whether tile (tx, ty) is in storage."""
        return bool(self.tile_base[ty * self.tiles_x + tx] >= 0)

    def tiles_in(self, x0: int, x1: int, y0: int, y1: int) -> list[tuple[int, int]]:
        """The tiles (tx, ty) holding a patch of the grid window [x0, x1) x [y0, y1) that are
        not resident yet, row by row."""
        if x0 >= x1 or y0 >= y1:
            return []
        k, w, base = self.ppt, self.tiles_x, self.tile_base
        tys, txs = range(y0 // k, (y1 - 1) // k + 1), range(x0 // k, (x1 - 1) // k + 1)
        if len(tys) * len(txs) <= 64:
            # A vehicle's window spans a few tiles (a few calls a step per vehicle): plain
            # loops, several times faster than the arrays below at this size.
            return [(tx, ty) for ty in tys for tx in txs if base[ty * w + tx] < 0]
        ids = (np.asarray(tys)[:, None] * w + np.asarray(txs)[None, :]).ravel()
        return [self.tile_xy(int(t)) for t in ids[base[ids] < 0]]

    def add(self, tiles: list[tuple[int, int]]) -> list[Slot]:
        """Give each listed (not yet resident) tile a storage block: a freed block of its size
        when there is one, else the next patches (capacity doubles as needed). Returns the
        blocks, in the order given; the caller plants and uploads their blades."""
        out = []
        for tx, ty in tiles:
            tile = ty * self.tiles_x + tx
            if self.tile_base[tile] >= 0:
                continue
            _, _, w, h = tile_patches(self.config, tx, ty)
            slot = next((s for s in self.slots if s.tile < 0 and s.count == w * h), None)
            if slot is None:
                slot = Slot(tile, self.used, w * h)
                self.slots.append(slot)
                self.used += w * h
            slot.tile = tile
            self.tile_base[tile] = slot.base
            out.append(slot)
        if out:
            if self.used > self.capacity:
                self._grow(self.used)
            for slot in out:
                self._write_xy(slot)
            self._link()
            self.version += 1
        return out

    def capacity_after(self, tiles: list[tuple[int, int]]) -> int:
        """The capacity [patches] `add(tiles)` would leave (freed blocks reused first)."""
        free = [s.count for s in self.slots if s.tile < 0]
        used = self.used
        for tx, ty in tiles:
            if self.tile_base[ty * self.tiles_x + tx] >= 0:
                continue
            _, _, w, h = tile_patches(self.config, tx, ty)
            if w * h in free:
                free.remove(w * h)
            else:
                used += w * h
        return self.capacity if used <= self.capacity else max(used, 2 * self.capacity)

    def release(self, tiles: list[int]) -> list[Slot]:
        """Free the storage blocks of the listed flat tile indices (back to the procedural
        pool); returns the freed blocks."""
        out = []
        for tile in tiles:
            base = int(self.tile_base[tile])
            if base < 0:
                continue
            slot = next(s for s in self.slots if s.base == base)
            slot.tile = -1
            self.tile_base[tile] = -1
            self.patch_xy[base:base + slot.count] = -1
            out.append(slot)
        if out:
            self._link()
            self.version += 1
        return out

    def reserve(self, patches: int) -> None:
        """Allocate at least `patches` patches now (no doubling past it)."""
        if patches > self.capacity:
            self._grow(patches, exact=True)

    def _grow(self, need: int, exact: bool = False) -> None:
        cap = need if exact else max(need, 2 * self.capacity)
        xy = np.full((cap, 2), -1, dtype=np.int32)
        xy[:self.capacity] = self.patch_xy
        self.patch_xy = xy
        self.capacity = cap

    def _write_xy(self, slot: Slot) -> None:
        tx, ty = self.tile_xy(slot.tile)
        gx0, gy0, w, h = tile_patches(self.config, tx, ty)
        local = np.arange(w * h)
        self.patch_xy[slot.base:slot.base + slot.count, 0] = gx0 + local % w
        self.patch_xy[slot.base:slot.base + slot.count, 1] = gy0 + local // w

    def _link(self) -> None:
        """Recompute the neighbour table of every resident patch."""
        gx, gy = self.patch_xy[:, 0], self.patch_xy[:, 1]
        live = gx >= 0
        nb = np.full((self.capacity, 4), -1, dtype=np.int32)
        for k, (dx, dy) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
            nb[live, k] = self.lookup(gx[live] + dx, gy[live] + dy)
        self.neighbours = nb

    # -- lookups -----------------------------------------------------------------------------

    def lookup(self, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        """Resident patch of each grid patch (gx, gy), int32, -1 outside the field or not
        resident (arrays of any shape)."""
        px, py = self.layout.patches
        return lookup(self.tile_base, self.ppt, self.tiles_x, px, py, gx, gy)

    def window(self, x0: int, x1: int, y0: int, y1: int) -> np.ndarray:
        """(y1 - y0, x1 - x0) int32: the resident patch of each grid patch of the window."""
        px, py = self.layout.patches
        if 0 <= x0 <= x1 <= px and 0 <= y0 <= y1 <= py and px * py <= GRID_TABLE_MAX:
            return self._grid_table()[y0:y1, x0:x1].copy()
        box = self._resident_box()
        if box is not None:
            # A slice of the table of the resident tiles' bounding box: a level-of-detail
            # window over a big field is tens of thousands of patches, and `lookup` over it
            # took about 1 ms, several times a step.
            bx0, by0, table = box
            out = np.full((max(0, y1 - y0), max(0, x1 - x0)), -1, dtype=np.int32)
            cx0, cx1 = max(x0, bx0), min(x1, bx0 + table.shape[1])
            cy0, cy1 = max(y0, by0), min(y1, by0 + table.shape[0])
            if cx0 < cx1 and cy0 < cy1:
                out[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0] = \
                    table[cy0 - by0:cy1 - by0, cx0 - bx0:cx1 - bx0]
            return out
        gx = np.arange(x0, x1)[None, :]
        gy = np.arange(y0, y1)[:, None]
        return self.lookup(np.broadcast_to(gx, (y1 - y0, x1 - x0)),
                           np.broadcast_to(gy, (y1 - y0, x1 - x0)))

    def resident_box(self) -> tuple[int, int, np.ndarray] | None:
        """`_resident_box` (its table read-only: snapshots share it)."""
        return self._resident_box()

    def _resident_box(self) -> tuple[int, int, np.ndarray] | None:
        """(x0, y0, table): `lookup` of the grid patches of the resident tiles' bounding box
        from grid patch (x0, y0), kept while the resident tiles stay the same (`version`);
        None when no tile is resident or the box holds more than GRID_TABLE_MAX patches."""
        cached = getattr(self, '_box_of', None)
        if cached is None or cached[0] != self.version:
            tiles = np.flatnonzero(self.tile_base >= 0)
            box = None
            if tiles.size:
                k, (px, py) = self.ppt, self.layout.patches
                tx, ty = tiles % self.tiles_x, tiles // self.tiles_x
                x0, y0 = int(tx.min()) * k, int(ty.min()) * k
                x1, y1 = min(px, (int(tx.max()) + 1) * k), min(py, (int(ty.max()) + 1) * k)
                if (x1 - x0) * (y1 - y0) <= GRID_TABLE_MAX:
                    gy, gx = np.mgrid[y0:y1, x0:x1]
                    box = (x0, y0, self.lookup(gx, gy))
                    box[2].setflags(write=False)
            cached = self._box_of = (self.version, box)
        return cached[1]

    def _grid_table(self) -> np.ndarray:
        """(patches_y, patches_x) int32: `lookup` of the whole grid, kept while the resident
        tiles stay the same (`version`): a step's windows are slices of it."""
        cached = getattr(self, '_grid_of', None)
        if cached is None or cached[0] != self.version:
            px, py = self.layout.patches
            gy, gx = np.mgrid[0:py, 0:px]
            cached = self._grid_of = (self.version, self.lookup(gx, gy))
        return cached[1]

    def window_mask(self, x0: int, x1: int, y0: int, y1: int,
                    flags: np.ndarray | None = None) -> np.ndarray:
        """(capacity,) bool: the resident patches of a grid window (those flagged True in a
        (y1 - y0, x1 - x0) `flags`, when given)."""
        mask = np.zeros(self.capacity, dtype=bool)
        if x0 >= x1 or y0 >= y1:
            return mask
        ids = self.window(x0, x1, y0, y1)
        keep = ids >= 0 if flags is None else (ids >= 0) & flags
        mask[ids[keep]] = True
        return mask

    def live(self) -> np.ndarray:
        """(capacity,) bool: the patches of resident tiles."""
        return self.patch_xy[:, 0] >= 0

    def grid_index(self) -> np.ndarray:
        """(capacity,) int64, read-only: the flat grid index py * patches_x + px of each
        resident patch, -1 for storage not in use (kept while the resident tiles and the
        capacity stay the same: the markers read it after every step)."""
        key = (self.version, self.capacity)
        cached = getattr(self, '_grid_index_of', None)
        if cached is None or cached[0] != key:
            px = self.layout.patches[0]
            xy = self.patch_xy.astype(np.int64)
            index = np.where(xy[:, 0] >= 0, xy[:, 1] * px + xy[:, 0], -1)
            index.setflags(write=False)
            cached = self._grid_index_of = (key, index)
        return cached[1]

    def to_grid(self, values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Per resident patch values (capacity,) as a flat grid array (patches_y * patches_x,)
        in grid order, `fill` where not resident (the field's whole grid: small fields)."""
        idx = self.grid_index()
        live = idx >= 0
        values = np.asarray(values)
        out = np.full(self.layout.patch_count, fill, dtype=values.dtype)
        out[idx[live]] = values[:self.capacity][live]
        return out

    def from_grid(self, grid: np.ndarray) -> np.ndarray:
        """A flat or (patches_y, patches_x) grid array as per resident patch values
        (capacity,); storage not in use takes the zero of the dtype."""
        flat = np.asarray(grid).ravel()
        idx = self.grid_index()
        out = np.zeros(self.capacity, dtype=flat.dtype)
        live = idx >= 0
        out[live] = flat[idx[live]]
        return out

    def resident_of_grid(self) -> np.ndarray:
        """(patches_y * patches_x,) int32: the resident patch of every grid patch, -1 not
        resident (the field's whole grid: small fields, level of detail)."""
        out = np.full(self.layout.patch_count, -1, dtype=np.int32)
        idx = self.grid_index()
        live = idx >= 0
        out[idx[live]] = np.flatnonzero(live).astype(np.int32)
        return out

    def tile_box(self, mask: np.ndarray):
        """Tile window [tx0, tx1) x [ty0, ty1) of the tiles holding a True resident patch of a
        (capacity,) mask, None if none (`tiles.TileBox`)."""
        xy = self.patch_xy[:mask.size][mask]
        xy = xy[xy[:, 0] >= 0] // self.ppt
        if xy.size == 0:
            return None
        return (int(xy[:, 0].min()), int(xy[:, 0].max()) + 1,
                int(xy[:, 1].min()), int(xy[:, 1].max()) + 1)

    def tiles_of(self, mask: np.ndarray) -> np.ndarray:
        """(k, 2) int: the distinct tiles (tx, ty) holding a True resident patch of a mask."""
        xy = self.patch_xy[:mask.size][mask]
        xy = xy[xy[:, 0] >= 0] // self.ppt
        return np.unique(xy, axis=0)

    def blades_of(self, patches: np.ndarray) -> np.ndarray:
        """Storage blade indices of the listed resident patches' blades, patch by patch."""
        bpp = self.layout.blades_per_patch
        p = np.asarray(patches, dtype=np.int64)
        return (p[:, None] * bpp + np.arange(bpp)[None, :]).ravel()

    def dilate(self, mask: np.ndarray, r: int) -> np.ndarray:
        """(capacity,) bool mask grown by r patches in x and y (a square structuring element,
        `culling.dilate` on the grid) over resident patches; non-resident patches stay out."""
        if r <= 0 or not mask.any():
            return mask
        square = self._square()
        out = mask.copy()
        ids = np.flatnonzero(mask)
        for k in range(r):
            more = square[ids].ravel()
            out[more[more >= 0]] = True
            if k + 1 < r:
                ids = np.flatnonzero(out)
        return out

    def _square(self) -> np.ndarray:
        """(capacity, 8) int32: each resident patch's neighbours one step below or above
        (`neighbours` 2, 3), then one step left or right of itself and of those (0, 1), -1
        where none: a step of `dilate` (y then x, so a diagonal is reached through the patch
        below or above, as two steps on `neighbours` would), kept until `neighbours`
        changes."""
        nb = self.neighbours
        cached = getattr(self, '_square_of', None)
        if cached is not None and cached[0] is nb:
            return cached[1]
        ys = nb[:, 2:4]
        xs = np.where(ys[:, :, None] >= 0, nb[np.maximum(ys, 0)][:, :, 0:2], -1)
        square = np.concatenate([ys, nb[:, 0:2], xs.reshape(-1, 4)], axis=1)
        self._square_of = (nb, square)
        return square


GRID_TABLE_MAX = 1 << 22
"""Largest patch grid (patches) whose whole `TilePool.lookup` table is kept (16 MiB)."""


def lookup(tile_base: np.ndarray, per_tile: int, tiles_x: int, patches_x: int,
           patches_y: int, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """`TilePool.lookup` from a copy of its tile table."""
    gx = np.asarray(gx, dtype=np.int64)
    gy = np.asarray(gy, dtype=np.int64)
    inside = (gx >= 0) & (gy >= 0) & (gx < patches_x) & (gy < patches_y)
    cx, cy = np.where(inside, gx, 0), np.where(inside, gy, 0)
    k = per_tile
    tx, ty = cx // k, cy // k
    base = tile_base[ty * tiles_x + tx].astype(np.int64)
    w = np.minimum(k, patches_x - tx * k)
    r = base + (cy - ty * k) * w + (cx - tx * k)
    return np.where(inside & (base >= 0), r, -1).astype(np.int32)


class PatchGrid:
    """Per-patch values of a lazily resident field in grid terms, without the whole grid: the
    values of the resident patches and a copy of the tile table; a patch that is not resident
    has `fill` (grass at rest). Windows (`window`) and flat grid indices (`[ids]`) are read
    from the resident values; `np.asarray` gives the whole grid (small fields only)."""

    def __init__(self, pool: TilePool, values: np.ndarray, fill: float = 0.0) -> None:
        self._values = np.asarray(values)
        self._values.setflags(write=False)
        self._fill = fill
        self._tile_base = pool.frozen_table()
        self._k, self._tiles_x = pool.ppt, pool.tiles_x
        self._px, self._py = pool.layout.patches
        self.shape = (self._px * self._py,)
        self.dtype = self._values.dtype
        # The resident tiles' bounding-box table as of now (one per pool version, never
        # written): a window is a slice of it, not a `lookup` over an mgrid (a level-of-detail
        # or marker window over a big field is about 100k patches, ~3 ms each time).
        self._box = pool.resident_box()

    def _at(self, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        r = lookup(self._tile_base, self._k, self._tiles_x, self._px, self._py, gx, gy)
        return np.where(r >= 0, self._values[np.maximum(r, 0)] if self._values.size
                        else self._fill, self._fill).astype(self.dtype)

    def window(self, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        """(r1 - r0, c1 - c0) values of grid rows [r0, r1) and columns [c0, c1)."""
        if self._box is None:
            gy, gx = np.mgrid[r0:r1, c0:c1]
            return self._at(gx, gy)
        bx0, by0, table = self._box
        out = np.full((max(0, r1 - r0), max(0, c1 - c0)), self._fill, dtype=self.dtype)
        x0, x1 = max(c0, bx0), min(c1, bx0 + table.shape[1])
        y0, y1 = max(r0, by0), min(r1, by0 + table.shape[0])
        if x0 < x1 and y0 < y1 and self._values.size:
            ids = table[y0 - by0:y1 - by0, x0 - bx0:x1 - bx0]
            sub = out[y0 - r0:y1 - r0, x0 - c0:x1 - c0]
            live = ids >= 0
            sub[live] = self._values[ids[live]]
        return out

    def __getitem__(self, ids: np.ndarray) -> np.ndarray:
        ids = np.asarray(ids, dtype=np.int64)
        return self._at(ids % self._px, ids // self._px)

    def __len__(self) -> int:
        return self.shape[0]

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        out = self.window(0, self._py, 0, self._px).ravel()
        return out if dtype is None else out.astype(dtype)

    def reshape(self, *shape) -> np.ndarray:
        """The whole grid, reshaped (small fields only)."""
        return np.asarray(self).reshape(*shape)

    def astype(self, dtype) -> np.ndarray:
        """The whole grid as `dtype` (small fields only)."""
        return np.asarray(self).astype(dtype)


def grid_window(per_patch, r0: int, r1: int, c0: int, c1: int, patches_y: int,
                patches_x: int) -> np.ndarray:
    """Rows [r0, r1) and columns [c0, c1) of per-patch values in grid order: a flat array of
    the whole grid or a `PatchGrid`; float64."""
    if isinstance(per_patch, PatchGrid):
        return per_patch.window(r0, r1, c0, c1).astype(np.float64)
    grid = np.asarray(per_patch, dtype=np.float64).reshape(patches_y, patches_x)
    return grid[r0:r1, c0:c1]


class DeviceTables:
    """Device copies of a `TilePool`'s tables (re-uploaded whenever its version changes)."""

    def __init__(self, pool: TilePool, device: str) -> None:
        self.pool = pool
        self.device = device
        self.version = -1
        self.capacity = -1
        self.tile_base: wp.array | None = None
        self.patch_xy: wp.array2d | None = None
        self.neighbours: wp.array2d | None = None
        self.update()

    def update(self) -> bool:
        """Bring the copies up to date; True if the arrays were reallocated (capacity grew:
        anything that holds them, recorded launches and captured graphs, must take the new
        ones)."""
        pool = self.pool
        if pool.version == self.version and pool.capacity == self.capacity:
            return False
        grown = pool.capacity != self.capacity
        cap = max(1, pool.capacity)
        if grown:
            self.tile_base = wp.array(pool.tile_base, dtype=wp.int32, device=self.device)
            self.patch_xy = wp.zeros((cap, 2), dtype=wp.int32, device=self.device)
            self.neighbours = wp.zeros((cap, 4), dtype=wp.int32, device=self.device)
        else:
            self.tile_base.assign(pool.tile_base)
        if pool.capacity:
            self.patch_xy.assign(pool.patch_xy)
            self.neighbours.assign(pool.neighbours)
        self.version, self.capacity = pool.version, pool.capacity
        return grown
