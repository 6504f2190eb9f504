# SPDX-License-Identifier: Apache-2.0
"""Marker tiles: which square group of cells each marker covers, and what a viewer was sent.

`~/markers` is sent in tiles (no rclpy here):

* `TileGrid`: a tile is `tile_cells` x `tile_cells` culling cells of the field (default 1 x 1,
  i.e. 1 m x 1 m on the default field), numbered row-major from the field's lower-left
  corner: tile = ty * tiles_x + tx, with tx = cell column // tile_cells, ty = cell row //
  tile_cells. A tile is the `id` of its marker in `billboards` and `ground`; `blades` have
  several markers per tile (ids tile * BLADE_MARKERS_PER_TILE + ..., see
  `grass_sim.ros.markers`); the last tile of a row or column may hold fewer cells.
* `TileContents`: what each (ns, id) marker draws now, grouped by (ns, tile), with a version
  that changes only when what a viewer should hold changes: a rebuilt marker that draws the
  same items in the same colours, every vertex within MOVE_THRESHOLD (5 mm) of the one held,
  keeps the old one (`compare`, `put_tile`); a full refresh rebuilds exactly.
* `TileStream`: what one viewer (the live topic, the recording) was sent: a full refresh
  (DELETEALL, then every marker) at its first message and every `refresh_s` of node clock,
  else only the markers whose version changed (ADD, which RViz treats as MODIFY for a known
  (ns, id)) and a DELETE for each marker that is no longer drawn.

Which tiles are rebuilt at all, and how the blades are split into markers, is
`grass_sim.ros.markers.GrassMarkers.stream_specs`'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Any, Iterable

import numpy as np

TILE_CELLS = 1
"""Default tile edge, in culling cells."""


@dataclass(frozen=True)
class TileGrid:
    """Tiles of `tile_cells` x `tile_cells` cells over a field of cells_y x cells_x cells."""

    cells_x: int
    """Cells along x."""
    cells_y: int
    """Cells along y."""
    tile_cells: int = TILE_CELLS
    """Tile edge in cells (>= 1)."""
    patches_per_cell: int = 1
    """Patches along a cell edge (for `tile_of_patch`)."""
    origin: tuple[float, float] = (0.0, 0.0)
    """Map-frame (x, y) of the field's lower-left corner [m]."""
    cell_size: float = 1.0
    """Cell edge [m]."""

    def __post_init__(self) -> None:
        if self.tile_cells < 1:
            raise ValueError(f'tile_cells must be >= 1, got {self.tile_cells!r}')

    @classmethod
    def for_field(cls, field_config, tile_cells: int = TILE_CELLS) -> 'TileGrid':
        """The tile grid of a `grass_sim.config.FieldConfig`."""
        cols = int(round(field_config.size[0] / field_config.cell_size))
        rows = int(round(field_config.size[1] / field_config.cell_size))
        return cls(cols, rows, tile_cells, field_config.patches_per_cell,
                   (float(field_config.origin[0]), float(field_config.origin[1])),
                   float(field_config.cell_size))

    @property
    def tiles_x(self) -> int:
        """Tiles along x."""
        return math.ceil(self.cells_x / self.tile_cells)

    @property
    def tiles_y(self) -> int:
        """Tiles along y."""
        return math.ceil(self.cells_y / self.tile_cells)

    @property
    def count(self) -> int:
        """Number of tiles."""
        return self.tiles_x * self.tiles_y

    @property
    def tile_size(self) -> float:
        """Tile edge [m]."""
        return self.tile_cells * self.cell_size

    def tile_of(self, row, col) -> np.ndarray:
        """Tile of cells (row = y index, col = x index), int64, vectorised."""
        row, col = np.asarray(row, np.int64), np.asarray(col, np.int64)
        return (row // self.tile_cells) * self.tiles_x + col // self.tile_cells

    def cells_of(self, tile: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the cells of `tile`, int64 arrays of equal length."""
        if not 0 <= tile < self.count:
            raise ValueError(f'tile {tile} outside 0..{self.count - 1}')
        ty, tx = divmod(int(tile), self.tiles_x)
        rows = np.arange(ty * self.tile_cells, min((ty + 1) * self.tile_cells, self.cells_y))
        cols = np.arange(tx * self.tile_cells, min((tx + 1) * self.tile_cells, self.cells_x))
        r, c = np.meshgrid(rows, cols, indexing='ij')
        return r.ravel().astype(np.int64), c.ravel().astype(np.int64)

    def tile_of_patch(self, patches) -> np.ndarray:
        """Tile of flat patch indices (row-major over (patches_y, patches_x)), int64."""
        patches = np.asarray(patches, np.int64)
        px = self.cells_x * self.patches_per_cell
        return self.tile_of(patches // px // self.patches_per_cell,
                            patches % px // self.patches_per_cell)

    def tile_of_point(self, x, y) -> np.ndarray:
        """Tile of map-frame points (x, y) [m] (clamped into the field), int64."""
        col = np.floor((np.asarray(x, np.float64) - self.origin[0]) / self.cell_size)
        row = np.floor((np.asarray(y, np.float64) - self.origin[1]) / self.cell_size)
        col = np.clip(col, 0, self.cells_x - 1).astype(np.int64)
        row = np.clip(row, 0, self.cells_y - 1).astype(np.int64)
        return self.tile_of(row, col)

    def tile_center(self, tiles) -> np.ndarray:
        """(n, 2) map-frame centres of whole tiles [m] (of the tile's full square)."""
        tiles = np.asarray(tiles, np.int64)
        ty, tx = np.divmod(tiles, self.tiles_x)
        edge = self.tile_size
        return np.stack([self.origin[0] + (tx + 0.5) * edge,
                         self.origin[1] + (ty + 0.5) * edge], axis=-1)


def split_by_tile(tiles: np.ndarray, per_item: int) -> Iterable[tuple[int, slice]]:
    """(tile, slice of the item-major vertex arrays) per run of equal `tiles` (sorted).

    Args:
        tiles: Tile of each item (blade, quad), sorted so that each tile is one run.
        per_item: Vertices per item.
    """
    if len(tiles) == 0:
        return []
    starts = np.flatnonzero(np.r_[True, tiles[1:] != tiles[:-1]])
    ends = np.r_[starts[1:], len(tiles)]
    return [(int(tiles[s]), slice(int(s) * per_item, int(e) * per_item))
            for s, e in zip(starts, ends)]


JOURNAL_FACTOR = 4
"""`TileContents.journal` is cleared when it holds more than this many keys per marker
(plus JOURNAL_SLACK): a stream that last planned before then compares every marker once."""
JOURNAL_SLACK = 1024
"""See JOURNAL_FACTOR."""

MOVE_THRESHOLD = 0.005
"""[m] Between full refreshes a rebuilt marker is resent only when one of its vertices moved
further than this from where the viewer holds it (or what it draws or its colours changed):
grass springing back by a few millimetres per update is not resent at 10 Hz. A full refresh
sends every marker exactly, so a viewer is never more than this off, and not for longer than
`markers.refresh_s`."""


@dataclass
class TileMarker:
    """What one (ns, id) marker draws: vertices [m, map frame] and colours."""

    type: int
    """Marker type (LINE_LIST, TRIANGLE_LIST)."""
    scale: tuple[float, float, float]
    """Marker scale (line width [m] in x for LINE_LIST)."""
    points: np.ndarray
    """(N, 3) float64 vertices."""
    colors: np.ndarray | None
    """(N, 4) float32 per-vertex colours, or None: `color` for all."""
    color: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """Uniform colour (r, g, b, a) when `colors` is None."""
    items: np.ndarray | None = None
    """What it draws (blade or patch indices, in vertex order): a marker drawing other items
    is always resent, whatever the distance."""
    version: int = 0
    """Changes whenever what the viewer should hold changes."""


SAME, CLOSE, CHANGED = 0, 1, 2
"""`compare` verdicts: bit-identical, within the movement threshold, changed."""


def compare(old: TileMarker | None, new: TileMarker, threshold: float) -> int:
    """SAME, CLOSE (same items and colours, every vertex within `threshold` [m] of the old
    one) or CHANGED."""
    if (old is None or old.type != new.type or old.scale != new.scale
            or old.color != new.color or old.points.shape != new.points.shape
            or (old.items is None) != (new.items is None)
            or (old.items is not None and not np.array_equal(old.items, new.items))
            or (old.colors is None) != (new.colors is None)
            or (old.colors is not None and not np.array_equal(old.colors, new.colors))):
        return CHANGED
    if np.array_equal(old.points, new.points):
        return SAME
    if threshold <= 0.0:
        return CHANGED
    with np.errstate(invalid='ignore'):
        moved = np.einsum('ij,ij->i', old.points - new.points, old.points - new.points)
    return CLOSE if bool(np.all(moved <= threshold * threshold)) else CHANGED


@dataclass
class TileContents:
    """The markers drawn now per (ns, id), each with a version (see the module docstring),
    grouped by (ns, tile); `memo` is what the builder (`GrassMarkers.stream_specs`) keeps of
    the last update to rebuild only the tiles that can have changed."""

    markers: dict[tuple[str, int], TileMarker] = field(default_factory=dict)
    by_tile: dict[tuple[str, int], list[tuple[str, int]]] = field(default_factory=dict)
    """Marker keys of each (ns, tile)."""
    pending: set[tuple[str, int]] = field(default_factory=set)
    """(ns, tile) whose markers were kept within the movement threshold: what the viewers
    hold lags the exact geometry, so the builder looks at them again at every update."""
    memo: dict[str, Any] = field(default_factory=dict)
    journal: list[tuple[str, int]] = field(default_factory=list)
    """Every marker key given a new version or removed, in that order (a key may repeat):
    a stream looks at the keys past where it last looked (`TileStream.plan`) instead of at
    every marker. Cleared (`epoch` + 1) when longer than JOURNAL_FACTOR x the markers."""
    epoch: int = 0
    """Increases when `journal` is cleared."""
    token: object = field(default_factory=object, repr=False, compare=False)
    """Names these contents for a stream (`TileStream.read_to`)."""
    _counter: int = 0

    def _note(self, key: tuple[str, int]) -> None:
        """`key` got a new version or was removed."""
        if len(self.journal) > JOURNAL_FACTOR * len(self.markers) + JOURNAL_SLACK:
            self.journal = []
            self.epoch += 1
        self.journal.append(key)

    def update(self, new: dict[tuple[str, int], TileMarker]) -> None:
        """Replace all contents by `new` (one marker per tile, id = tile); a marker keeps its
        version if nothing changed."""
        tiles: dict[tuple[str, int], dict[tuple[str, int], TileMarker]] = {}
        for key, marker in new.items():
            tiles.setdefault(key, {})[key] = marker
        for ns_tile in list(self.by_tile):
            if ns_tile not in tiles:
                self.put_tile(ns_tile, {}, 0.0)
        for ns_tile, markers in tiles.items():
            self.put_tile(ns_tile, markers, 0.0)

    def put_tile(self, ns_tile: tuple[str, int], new: dict[tuple[str, int], TileMarker],
                 threshold: float) -> None:
        """Replace the markers of one (ns, tile) by `new` ({} removes them): a marker that
        is the same, or within `threshold` [m] (see `compare`), keeps the old one and its
        version; the others get a new version."""
        for key in self.by_tile.pop(ns_tile, []):
            if key not in new:
                del self.markers[key]
                self._note(key)
        lags = False
        for key, marker in new.items():
            verdict = compare(self.markers.get(key), marker, threshold)
            if verdict == CHANGED:
                self._counter += 1
                marker.version = self._counter
                self.markers[key] = marker
                self._note(key)
            lags |= verdict == CLOSE
        if new:
            self.by_tile[ns_tile] = list(new)
        if lags:
            self.pending.add(ns_tile)
        else:
            self.pending.discard(ns_tile)

    def tiles_of(self, ns: str) -> np.ndarray:
        """Tiles of namespace `ns` that hold markers, int64."""
        return np.array([t for n, t in self.by_tile if n == ns], np.int64)

    def pending_of(self, ns: str) -> np.ndarray:
        """Tiles of namespace `ns` whose markers lag (see `pending`), int64."""
        return np.array([t for n, t in self.pending if n == ns], np.int64)


@dataclass
class TileStream:
    """What one viewer was sent (see the module docstring)."""

    refresh_s: float
    """Full refresh period [s] of node clock; 0: every message is a full refresh."""
    shown: dict[tuple[str, int], int] = field(default_factory=dict)
    """Version of each marker the viewer holds."""
    last_full_ns: int | None = None
    """Node-clock time of the last full refresh [ns]."""
    full_refreshes: int = 0
    """Full refreshes sent."""
    read_to: tuple[object, int, int] | None = None
    """(the contents' `token`, their `epoch`, length of their `journal`) when this stream last
    planned: the keys past it are all that can have changed for it since."""

    def full_due(self, now_ns: int) -> bool:
        """Whether the message at `now_ns` [ns] is a full refresh (also after a clock jump
        back)."""
        last = self.last_full_ns
        return (last is None or now_ns < last
                or now_ns - last >= self.refresh_s * 1e9 - 1e6)   # 1 ms slack for timers

    def plan(self, contents: TileContents, now_ns: int
             ) -> tuple[bool, list[tuple[str, int]], list[tuple[str, int]]]:
        """(full, keys to send, keys to delete) for a message at `now_ns` [ns]; updates
        what the viewer holds."""
        current = contents.markers
        read_to, self.read_to = self.read_to, (contents.token, contents.epoch,
                                               len(contents.journal))
        if self.full_due(now_ns):
            self.last_full_ns = now_ns
            self.full_refreshes += 1
            self.shown = {key: m.version for key, m in current.items()}
            return True, list(current), []
        if read_to is not None and read_to[:2] == self.read_to[:2]:
            keys = dict.fromkeys(contents.journal[read_to[2]:])   # once each, in order
        else:                           # other contents, or its journal was cleared since
            keys = dict.fromkeys([*self.shown, *current])
        gone = [key for key in keys if key not in current and key in self.shown]
        send = [key for key in keys
                if key in current and self.shown.get(key) != current[key].version]
        for key in gone:
            del self.shown[key]
        for key in send:
            self.shown[key] = current[key].version
        return False, send, gone
