# SPDX-License-Identifier: Apache-2.0
"""Marker geometry of the grass by level of detail, as numpy arrays (no rclpy).

What `~/markers` shows follows the levels of `grass_sim.core.lod` (paper §2.2, eqs. 1-5), from the
simulation's snapshot (`Simulation.snapshot().levels`) when it runs with a `LodConfig`, else
computed for drawing alone from the same bands and the viewpoint given:

* `blades` (LINE_LIST): the blades of level-0 patches, thinned to the first K = floor(n Kp(d))
  of each patch's fixed `draw_order` (eq. 3), vertex alpha Kp (eq. 2), coloured from the root
  colour to a tip colour by flattening. At most `max_blades` blades: when the blade level holds
  more, the patches nearest the viewpoint keep their blades and the others become billboards.
* `billboards` (TRIANGLE_LIST): one quad per patch facing the viewpoint, as wide as the patch;
  its bottom edge on the ground at the patch centre, its top edge at bottom + height * slope
  (the simulation's billboard slope, so tilted billboards are tilted quads; upright and lowered
  by the flattened fraction where no slope is known); vertex alpha Kb in [d1, d2], 1 between
  the bands, Kb' = 1 - Kt in [d1', d2'] (eqs. 1, 5).
* `ground` (TRIANGLE_LIST): blocks of the trampling map at z = 0 coloured by it, vertex alpha
  Kt (eq. 4) from each corner's distance; blocks that are fully transparent are left out.
* nothing of the grass in cells culled by the field of view (their alphas and K are 0).
* `vehicles` (TRIANGLE_LIST): each placed vehicle's mesh at its pose.

`GrassMarkers.stream_specs` sends the same layers in marker tiles (`grass_sim.ros.marker_tiles`),
rebuilding only the tiles that can have changed since the last update (`note_step` after every
step collects the patches the solver touched; after resident steps `capture` reads them from
the device once): blades as one uniformly coloured LINE_LIST per
(tile, colour band, alpha step) with TILE_BLADE_SEGMENTS segments per blade, billboards facing
their tile's rounded direction (FACING_STEP), alphas in steps (ALPHA_STEPS, BLADE_ALPHA_STEPS),
tiles of untouched grass beyond the blade level drawn coarse (COARSE_QUADS, one colour and
alpha per tile: `GrassMarkers._coarse_tiles`), tile ids of the whole field (also when drawn
from a window), and a marker resent only past MOVE_THRESHOLD or when what it draws changed.

All coordinates are in the map frame [m]. `MarkerScene` is what `GrassMarkers.capture` copies
from the simulation's snapshot (call it under the simulation's lock; it never sets the
simulation's viewpoint, an input); `GrassMarkers.specs` then builds the
`cdr.MarkerSpec` list without touching the simulation. The colours and the geometry of the
layers are `grass_sim.ros.marker_geometry`'s (re-exported here). The offline replay shares
`ground` and `vehicle_markers`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import functools
import hashlib
import math
import os
from pathlib import Path
import tempfile
from typing import Any, Mapping, Sequence

import numpy as np

from grass_sim.core.control import VehiclePose
from grass_sim.core.lod import (
    compute_levels,
    drawn_cells,
    LEVELS_WINDOW_FROM,
    LodConfig,
    PatchLevels,
)
from grass_sim.io import cdr
from grass_sim.ros.marker_geometry import (  # noqa: F401 - re-exported: replay and tests
    billboard_quads,
    blade_lines,
    color_level,
    COLOR_LEVELS,
    FLATTENED_COLOR,
    grass_color,
    ground,
    GROUND_CELLS,
    GROUND_SHADE,
    GroundFade,
    quads,
    ROOT_COLOR,
    UPRIGHT_COLOR,
    VEHICLE_COLOR,
)
from grass_sim.ros.marker_tiles import (
    MOVE_THRESHOLD,
    split_by_tile,
    TileContents,
    TileGrid,
    TileMarker,
    TileStream,
)

WINDOW_FROM = LEVELS_WINDOW_FROM
"""Patches beyond which a lazily resident field is drawn from a window of cells around the
viewpoint (`GrassMarkers`): nothing of the markers is then the size of the field."""

WINDOW_MARGIN = 16.0
"""Margin [m] the drawing window keeps around the drawn area (`lod.ground_far` of the
viewpoint), so it moves (and the markers are rebuilt) only every WINDOW_MARGIN or so."""

NAMESPACES = ('blades', 'billboards', 'ground', 'vehicles')
"""Marker namespaces, in the order they appear after the DELETEALL."""


# ---- vehicles --------------------------------------------------------------------------------

def vehicle_markers(header: cdr.HeaderSpec, poses: Mapping[str, VehiclePose | None],
                    points: Mapping[str, np.ndarray]) -> list[cdr.MarkerSpec]:
    """One TRIANGLE_LIST per placed vehicle, namespace `vehicles`, id = its index in `poses`.

    Args:
        header: Stamp and frame of the markers.
        poses: Last pose per vehicle name (None: not placed yet, left out), map frame.
        points: Triangle vertices per vehicle, (3 T, 3) in the vehicle frame [m].
    """
    return _posed_vehicles(header, poses, lambda name: {'type': cdr.TRIANGLE_LIST,
                                                        'points': points[name]})


def _posed_vehicles(header: cdr.HeaderSpec, poses: Mapping[str, VehiclePose | None],
                    shape) -> list[cdr.MarkerSpec]:
    """One marker per placed vehicle, namespace `vehicles`, id = its index in `poses`, posed
    in the map frame; `shape(name)` gives its type and geometry fields."""
    specs = []
    for index, (name, pose) in enumerate(poses.items()):
        if pose is not None:
            specs.append(cdr.MarkerSpec(
                header=header, ns='vehicles', id=index,
                pose=cdr.PoseSpec(tuple(map(float, pose.position)),
                                  tuple(map(float, pose.orientation))),
                color=VEHICLE_COLOR, **shape(name)))
    return specs


def export_vehicle_mesh(points: np.ndarray, folder: Path | None = None) -> Path:
    """Write a vehicle's triangles (vehicle frame [m]) once to a binary STL file and return
    its path; the name is the hash of the triangles, so an existing file is reused.

    The folder is `$XDG_CACHE_HOME/grass_sim/meshes` (default `~/.cache/...`), or a folder
    in the temporary directory when that cannot be written.

    Args:
        points: (3 T, 3) triangle vertices in the vehicle frame [m].
        folder: Where to write; None: as above.
    """
    import trimesh

    points = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    name = hashlib.sha1(points.tobytes()).hexdigest()[:16] + '.stl'
    cache = Path(os.environ.get('XDG_CACHE_HOME') or Path.home() / '.cache')
    folders = [folder] if folder is not None else [
        cache / 'grass_sim' / 'meshes', Path(tempfile.gettempdir()) / 'grass_sim_meshes']
    error: OSError | None = None
    for where in folders:
        path = Path(where) / name
        if path.is_file() and path.stat().st_size > 0:
            return path
        mesh = trimesh.Trimesh(vertices=points, faces=np.arange(len(points)).reshape(-1, 3),
                               process=False)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            partial = path.with_suffix(f'.{os.getpid()}.part')
            mesh.export(partial, file_type='stl')
            os.replace(partial, path)
            return path
        except OSError as exc:
            error = exc
    raise OSError(f'cannot write the vehicle mesh {name}: {error}')


def vehicle_mesh_markers(header: cdr.HeaderSpec, poses: Mapping[str, VehiclePose | None],
                         uris: Mapping[str, str]) -> list[cdr.MarkerSpec]:
    """One MESH_RESOURCE marker per placed vehicle, namespace `vehicles`, id = its index in
    `poses`, posed in the map frame; `uris` gives each vehicle's `file://` mesh."""
    return _posed_vehicles(header, poses, lambda name: {'type': cdr.MESH_RESOURCE,
                                                        'mesh_resource': uris[name]})


ALPHA_STEPS = 16
"""Tiled markers round vertex alphas up to multiples of 1 / ALPHA_STEPS, so that a tile in a
fading band is resent only when its alpha moves by a step, not at every viewpoint move."""
FACING_STEP = math.radians(45.0)
"""Tiled billboards of one tile all face the direction from the tile's centre to the
viewpoint, rounded to this step [rad]: a tile is resent when that direction turns by a step."""


COARSE_QUADS = 2
"""Quads along a tile edge of a tile of untouched grass beyond the blade level (see
`GrassMarkers._coarse_tiles`): 4 quads instead of 16 (one per patch) for a tile of 1 m x 1 m,
each 0.5 m wide: at 15-40 m from the viewpoint (between lod.billboard_far and lod.ground_far)
these make most of the billboards, and of the bytes of a full refresh of a big field."""
COARSE_ALPHA_STEPS = 4
"""A coarse tile's alpha (its patches' mean billboard alpha) is rounded up to whole
1 / COARSE_ALPHA_STEPS: in the far band [d1', d2'] (eq. 5) a tile is resent once every
(d2' - d1') / COARSE_ALPHA_STEPS of viewpoint travel towards or away from it."""
COARSE_SIG = 100.0
"""Offset of a coarse tile's alpha step in the billboards' change signature (apart from a
patch's alpha steps, 0..ALPHA_STEPS)."""
REST_SLOPE = 0.015
"""Largest deviation of a billboard's slope (eq. 18, units of its height) from upright for
its tile to be drawn coarse: its top edge is then within 0.015 x 0.3 m = 4.5 mm of upright,
under the movement threshold (`marker_tiles.MOVE_THRESHOLD`)."""


BLADE_BANDS = 4
"""Colour bands of the tiled blades: a blade's band is its flattening colour step
(`color_level`, COLOR_LEVELS steps) in BLADE_BANDS groups. The blades of a tile are drawn as
one LINE_LIST per (band, alpha step), with one uniform `color` and no per-vertex `colors`:
24 bytes per point instead of 40, and a band is resent only when its own blades move."""
BLADE_ALPHA_STEPS = 4
"""The tiled blades' alpha Kp (eq. 2) is rounded up to whole 1 / BLADE_ALPHA_STEPS: few
markers per tile (each costs its header, pose and name in every message it is in)."""
TILE_BLADE_SEGMENTS = 2
"""Segments of each blade in the marker tiles (root -> middle node -> tip for the 4 segments
of precision 3): the blades move wherever a vehicle is, so their bytes are most of what the
tiles send; two segments per blade (4 points, 96 bytes) keep every blade and its bend, at
half the bytes of all of its segments. `specs` (the one-marker redraw) draws them all."""
BLADE_MARKERS_PER_TILE = BLADE_BANDS * (BLADE_ALPHA_STEPS + 1)
"""Blade marker ids per tile: id = tile * BLADE_MARKERS_PER_TILE + alpha step * BLADE_BANDS
+ band (alpha steps 0..BLADE_ALPHA_STEPS)."""


def drawn_nodes(segments: int) -> np.ndarray:
    """Indices of the blade nodes the marker tiles draw: TILE_BLADE_SEGMENTS segments (or
    all, when a blade has fewer) from the root to the tip, evenly spaced in node index."""
    count = min(segments, TILE_BLADE_SEGMENTS)
    return np.unique(np.round(np.linspace(0, segments, count + 1)).astype(np.intp))


def alpha_steps(alpha: np.ndarray, steps: int = ALPHA_STEPS) -> np.ndarray:
    """`alpha` in [0, 1] rounded up to whole 1 / `steps` (0 stays 0), int8."""
    out = np.ceil(np.nan_to_num(np.asarray(alpha, np.float32)) * steps - 1e-4)
    return out.clip(0, steps).astype(np.int8)


def quantized_alpha(alpha: np.ndarray, steps: int = ALPHA_STEPS) -> np.ndarray:
    """`alpha` rounded up to a multiple of 1 / `steps` (0 stays 0), float32."""
    return (alpha_steps(alpha, steps) / np.float32(steps)).astype(np.float32)


@functools.lru_cache(maxsize=COARSE_ALPHA_STEPS + 1)
def coarse_color(alpha: float) -> tuple[float, float, float, float]:
    """Uniform colour of a coarse billboard tile (no per-vertex colours: 24 bytes a vertex
    instead of 40): halfway from the root colour to the upright tip colour, alpha `alpha`."""
    rgb = 0.5 * (ROOT_COLOR[:3] + UPRIGHT_COLOR[:3])
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]), float(alpha))


@functools.lru_cache(maxsize=BLADE_MARKERS_PER_TILE)
def blade_band_color(band: int, step: int) -> tuple[float, float, float, float]:
    """Uniform colour of a tiled blade marker: halfway from the root colour to the tip
    colour at the middle of colour band `band`, alpha `step` / BLADE_ALPHA_STEPS (Kp, eq. 2)."""
    tip = grass_color(np.float32((band + 0.5) / BLADE_BANDS))
    rgb = 0.5 * (ROOT_COLOR[:3] + tip[:3])
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]), step / BLADE_ALPHA_STEPS)


# ---- blade selection -------------------------------------------------------------------------

@dataclass(frozen=True)
class BladeSelection:
    """Which blades the markers draw: K of eq. 3 per patch, nearest patches first."""

    ids: np.ndarray
    """Blade indices (storage order), patch by patch: `draw_order[:K]` of each, int64."""
    patches: np.ndarray
    """Flat indices of the patches whose blades are drawn, nearest first, int64."""
    counts: np.ndarray
    """Blades drawn per patch of `patches` (K of eq. 3), int64."""
    cut: np.ndarray
    """Flat indices of blade-level patches left out for `max_blades` (drawn as billboards)."""

    @property
    def total(self) -> int:
        """Blades selected."""
        return len(self.ids)


def select_blades(levels: PatchLevels, blades_per_patch: int, draw_order: np.ndarray,
                  max_blades: int, patch_tile: np.ndarray | None = None) -> BladeSelection:
    """The blades to draw: K of eq. 3 per level-0 patch, nearest patches first.

    As many patches as fit in `max_blades` (the last one possibly with fewer than its K, so
    that exactly `max_blades` are drawn when the blade level holds more).

    With `patch_tile` (the marker tile of each flat patch index) whole tiles are taken,
    nearest tile first (a tile's distance is that of its nearest candidate patch), and the
    patches are grouped tile by tile (in index order within a tile): the set of drawn blades
    then changes only where a tile enters or leaves it, not along a moving circle, so the
    marker tiles stay unchanged while the viewpoint moves inside a tile.

    Args:
        levels: Levels and K per patch (K is 0 in culled cells).
        blades_per_patch: n, blades in a patch.
        draw_order: A permutation of a patch's local blade indices; the first K are drawn.
        max_blades: Most blades in total.
        patch_tile: Tile of each flat patch index (int64), or None: patch by patch.
    """
    count = levels.blade_count.ravel()
    candidates = np.flatnonzero((levels.level.ravel() == 0) & (count > 0))
    k = count[candidates].astype(np.int64)
    distance = levels.distance.ravel()[candidates]
    if patch_tile is not None and len(candidates):
        tiles = patch_tile[candidates]
        nearest = np.full(int(tiles.max()) + 1, np.inf)
        np.minimum.at(nearest, tiles, distance)
        # Patch order within a tile (candidates are ascending) so its lines keep their order.
        order = np.lexsort((tiles, nearest[tiles]))
        candidates, k = candidates[order], k[order]
    elif k.sum() > max_blades:
        order = np.argsort(distance, kind='stable')
        candidates, k = candidates[order], k[order]
    total = np.cumsum(k)
    kept = int(np.searchsorted(total, max_blades, side='right'))
    if kept < len(candidates) and (total[kept - 1] if kept else 0) < max_blades:
        kept += 1                # the budget's last patch: only its first blades
        k = k.copy()
        k[kept - 1] -= int(total[kept - 1]) - max_blades
    patches, k, cut = candidates[:kept], k[:kept], candidates[kept:]
    drawn = int(k.sum())
    starts = np.repeat(total[:kept] - k, k)
    local = np.asarray(draw_order, np.int64)[np.arange(drawn) - starts]
    ids = np.repeat(patches * blades_per_patch, k) + local
    return BladeSelection(ids, patches, k, cut)


# ---- scenes ----------------------------------------------------------------------------------

@dataclass
class MarkerScene:
    """What one MarkerArray draws, copied from the simulation."""

    viewpoint: tuple[float, float, float]
    """(x [m], y [m], yaw [rad]) in the map frame the levels are for."""
    lod: LodConfig
    """Bands and field of view the levels are for."""
    levels: PatchLevels
    """Levels, weights and culling per patch."""
    selection: BladeSelection
    """The blades drawn."""
    blade_nodes: np.ndarray
    """(segments + 1, k, 3) float32 vertices of the selected blades [m]."""
    blade_flat: np.ndarray
    """(k,) flattened fraction of the selected blades."""
    patch_flat: np.ndarray
    """(P,) flattened fraction per patch."""
    grid: Any
    """The trampling map (`grass_sim.core.trampling_map.TramplingMap`)."""
    poses: dict[str, VehiclePose | None]
    """Last pose per vehicle."""
    noted: int = 0
    """`GrassMarkers.note_step` count the scene is as of (which moved patches it shows)."""


class GrassMarkers:
    """Builds the grass_sim MarkerArray of one simulation (see the module docstring)."""

    def __init__(self, sim: Any, line_width: float) -> None:
        """Cache the static arrays of `sim` (a `grass_sim.core.simulation.Simulation`).

        Args:
            sim: The simulation; its field, model and vehicles do not change afterwards.
            line_width: LINE_LIST width of the blades [m].
        """
        model = sim.model
        self.line_width = float(line_width)
        self.full_field = sim.field
        """The simulation's field (map frame)."""
        self.windowed = getattr(sim, 'residency', 'all') == 'lazy' \
            and model.layout.patch_count > WINDOW_FROM
        """Whether a window of cells around the viewpoint is drawn (a field of more than
        WINDOW_FROM patches, lazily resident): `field` and every per-patch array are then the
        window's, flat patch indices row-major over the window (`_grid_patches`)."""
        self.blades_per_patch = model.layout.blades_per_patch
        self.rest_tip_z = np.asarray(model.rest_tip_z.numpy(), np.float32).copy()
        self._rest_version: int | None = model.pool.version
        self.draw_order = (sim.lod.draw_order if sim.lod is not None else
                           np.random.default_rng(self.full_field.seed).permutation(
                               self.blades_per_patch).astype(np.int32))
        self.vehicle_points = {
            name: np.ascontiguousarray(sim.vehicle_triangles(name).reshape(-1, 3), np.float64)
            for name in sim.vehicle_names}
        self._mesh_uris: dict[str, str] | None = None
        self._noted = 0
        self._noted_state: Any = sim.state
        self._synced: tuple[int, int] = (-1, 0)   # (sim steps, notes) at the last capture
        # Resident steps since the last capture (their moved flags wait on the device), and
        # the tile table (storage slot -> flat grid patch) as of the last capture.
        self._device_moved = False
        self._storage: tuple[int, np.ndarray] = (model.pool.version, model.pool.grid_index())
        self.window: tuple[int, int, int, int] | None = None
        """Cells [cx0, cx1) x [cy0, cy1) of the field drawn (the whole field unless
        `windowed`)."""
        self._anchors = 0
        if self.windowed:
            cx, cy = self.full_field.cells
            self._anchor(sim, (cx // 2, cx // 2 + 1, cy // 2, cy // 2 + 1))
        else:
            self._anchor(sim, None)

    def _anchor(self, sim: Any, cells: tuple[int, int, int, int] | None) -> None:
        """Draw the cells `cells` [cx0, cx1) x [cy0, cy1) (None: the whole field): the
        window's field, patch centres and heights, marker tiles and moved-patch counts (every
        tile is rebuilt at the next update)."""
        full = self.full_field
        self._levels_key, self._levels = None, None
        self._anchors += 1
        if cells is None:
            self.field = full
            self.window = (0, full.cells[0], 0, full.cells[1])
            self.centers, self.patch_size, _, self.heights = sim.patch_state()
            self._store = sim.model.pool.resident_of_grid()
        else:
            x0, x1, y0, y1 = self.window = cells
            s = full.cell_size
            ox, oy = full.origin
            self.field = full.replace(size=((x1 - x0) * s, (y1 - y0) * s),
                                      center=(ox + 0.5 * (x0 + x1) * s,
                                              oy + 0.5 * (y0 + y1) * s))
            self.patch_size = full.patch_size
            gx, gy = self._window_xy()
            ps = full.patch_size
            # float64: map-frame positions may be UTM-sized (see `Simulation.local_origin`).
            self.centers = np.stack([ox + (gx + 0.5) * ps, oy + (gy + 0.5) * ps], axis=1)
            self._window_store(sim)
        self.tiles = TileGrid.for_field(full)
        """The marker tiles (`grass_sim.ros.marker_tiles`) of the whole field, also when
        `windowed`: a tile keeps its ids when the window moves, so a tile drawn before and
        after a move is not sent again (ids up to 10^8 tiles * BLADE_MARKERS_PER_TILE on a
        10 km field of 1 m cells: within a marker id's int32)."""
        self.patch_tile = self.tiles.tile_of_patch(
            self._grid_patches(np.arange(len(self.centers))))
        self._tile_ids, self._tile_local = np.unique(self.patch_tile, return_inverse=True)
        """The drawn tiles (sorted) and each patch's index into them."""
        self._tile_patches = np.bincount(self._tile_local, minlength=len(self._tile_ids))
        # Patches moved by the steps (`note_step`): the note count when each last moved.
        self._moved_at = np.full(len(self.centers), self._noted, np.int64)

    def _window_xy(self) -> tuple[np.ndarray, np.ndarray]:
        """Grid patch (gx, gy) of each patch of the window, row-major over the window."""
        x0, x1, y0, y1 = self.window
        p = self.full_field.patches_per_cell
        gy, gx = np.mgrid[y0 * p:y1 * p, x0 * p:x1 * p]
        return gx.ravel().astype(np.int64), gy.ravel().astype(np.int64)

    def _window_store(self, sim: Any) -> None:
        """The window's storage lookup and rest heights, from the tile table now: a patch
        not resident (-1; its blades at rest, never planted) is drawn at the field's mean rest
        height (the mean of `height_range`: a blade's rest tip height is its drawn height),
        since its exact mean would need planting it."""
        pool = sim.model.pool
        gx, gy = self._window_xy()
        self._store = pool.lookup(gx, gy)
        tips = self.rest_tip_z.reshape(-1, self.blades_per_patch).mean(axis=1)
        live = self._store >= 0
        self.heights = np.full(len(self._store), np.mean(self.full_field.height_range),
                               np.float32)
        if len(tips):
            self.heights[live] = tips[self._store[live]]

    def _grid_patches(self, patches: np.ndarray) -> np.ndarray:
        """The field's flat grid patch indices (py * patches_x + px) of patches of the
        drawing (row-major over the window when `windowed`)."""
        patches = np.asarray(patches, np.int64)
        if not self.windowed:
            return patches
        x0, _, y0, _ = self.window
        p = self.full_field.patches_per_cell
        wpx = (self.window[1] - x0) * p
        px = self.full_field.cells[0] * p
        return (patches // wpx + y0 * p) * px + patches % wpx + x0 * p

    def _follow(self, sim: Any, lod: LodConfig, view: Sequence[float]) -> None:
        """Move the window (`windowed`) when the drawn area around `view` leaves it."""
        x0, x1, y0, y1 = drawn_cells(self.full_field, lod, float(view[0]), float(view[1]))
        wx0, wx1, wy0, wy1 = self.window
        if wx0 <= x0 and x1 <= wx1 and wy0 <= y0 and y1 <= wy1 and (x0 < x1 and y0 < y1):
            return
        m = math.ceil(WINDOW_MARGIN / self.full_field.cell_size)
        cx, cy = self.full_field.cells
        if x0 >= x1 or y0 >= y1:          # the viewpoint far off the field: its nearest cell
            x0 = x1 = min(max(int((view[0] - self.full_field.origin[0])
                                  // self.full_field.cell_size), 0), cx - 1)
            y0 = y1 = min(max(int((view[1] - self.full_field.origin[1])
                                  // self.full_field.cell_size), 0), cy - 1)
            x1, y1 = x1 + 1, y1 + 1
        self._anchor(sim, (max(x0 - m, 0), min(x1 + m, cx), max(y0 - m, 0), min(y1 + m, cy)))

    def mesh_uris(self) -> dict[str, str]:
        """`file://` URI of each vehicle's mesh file, exported on first use."""
        if self._mesh_uris is None:
            self._mesh_uris = {name: export_vehicle_mesh(points).resolve().as_uri()
                               for name, points in self.vehicle_points.items()}
        return self._mesh_uris

    def levels(self, sim: Any, lod: LodConfig, viewpoint: Sequence[float],
               defer: bool = False) -> tuple[Any, tuple[float, float, float]]:
        """Return the levels and viewpoint of the simulation's snapshot if it has a lod, else
        compute them for `lod` and `viewpoint` ((x [m], y [m], yaw [rad]), map frame). When
        `windowed` and the simulation has a lod, the window's levels for its viewpoint, with
        its billboard slopes and blade level pasted in where its levels (the cells it draws,
        `PatchLevels.cells`) cover the window. `defer`: the levels as a callable that
        computes them (it reads only the snapshot's immutable levels, not the simulation)."""
        snap = sim.snapshot()
        own = snap.levels
        if own is not None and not self.windowed and own.cells is None:
            return (lambda: own) if defer else own, snap.viewpoint
        if own is not None and self.windowed and own.cells is not None:
            view = tuple(float(v) for v in snap.viewpoint)
            key = (snap.lod, view, snap.version)
            lod = snap.lod

            def build() -> PatchLevels:
                if self._levels_key != key:
                    self._levels = self._with_simulated(
                        compute_levels(self.field, lod, *view), own)
                    self._levels_key = key
                return self._levels
        else:
            view = tuple(float(v) for v in viewpoint)
            key = (lod, view)

            def build() -> PatchLevels:
                if self._levels_key != key:
                    self._levels = compute_levels(self.field, lod, *view)
                    self._levels_key = key
                return self._levels
        return (build if defer else build()), view

    def _with_simulated(self, levels: PatchLevels, own: PatchLevels) -> PatchLevels:
        """The window's `levels` with the slopes and blade level of the simulation's levels
        `own` (of its cells `own.cells`) where these cover the window; elsewhere upright, not
        simulated (ground only there: beyond the drawn cells)."""
        p = self.full_field.patches_per_cell
        wx0, wx1, wy0, wy1 = self.window
        sx0, sx1, sy0, sy1 = own.cells
        slope = np.zeros(levels.level.shape + (3,), np.float32)
        slope[..., 2] = 1.0
        simulated = np.zeros(levels.level.shape, dtype=bool)
        x0, x1, y0, y1 = max(wx0, sx0), min(wx1, sx1), max(wy0, sy0), min(wy1, sy1)
        if x0 < x1 and y0 < y1:
            dst = (slice((y0 - wy0) * p, (y1 - wy0) * p), slice((x0 - wx0) * p, (x1 - wx0) * p))
            src = (slice((y0 - sy0) * p, (y1 - sy0) * p), slice((x0 - sx0) * p, (x1 - sx0) * p))
            slope[dst] = own.slope[src]
            simulated[dst] = own.simulated[src]
        return dataclasses.replace(levels, slope=slope, simulated=simulated)

    def capture(self, sim: Any, lod: LodConfig, viewpoint: Sequence[float],
                max_blades: int, lock: Any = None) -> MarkerScene:
        """Copy what the markers need from `sim.snapshot()`.

        Args:
            sim: The simulation (the one given to the constructor).
            lod: Bands and field of view to draw by when the simulation has no lod.
            viewpoint: (x, y, yaw) of the viewpoint, map frame [m, m, rad], when the
                simulation has no lod (else its own viewpoint is used), or a callable giving
                it (called with the lock held).
            max_blades: Most blades drawn.
            lock: None: the caller holds the simulation's lock throughout. Else the
                simulation's lock (a context manager), taken here only to read the
                simulation: the window's levels and the blade selection (numpy over the
                drawn window, several ms on a big field) are computed between, so that a step
                does not wait for them. If a step came between, the selection (and the
                levels and viewpoint drawn with it) is the one step older snapshot's, the
                vertices and values the new one's.
        """
        if lock is None:
            snap, levels, view, config = self._capture_levels(sim, lod, viewpoint)
            selection = select_blades(levels, self.blades_per_patch, self.draw_order,
                                      max_blades, self.patch_tile)
            return self._capture_blades(sim, snap, levels, view, config, selection)
        with lock:
            snap, levels, view, config = self._capture_levels(sim, lod, viewpoint,
                                                              defer=True)
        levels = levels()
        selection = select_blades(levels, self.blades_per_patch, self.draw_order, max_blades,
                                  self.patch_tile)
        with lock:       # the window moves only in `_capture_levels`, on this thread
            return self._capture_blades(sim, sim.snapshot(), levels, view, config, selection)

    def _capture_levels(self, sim: Any, lod: LodConfig, viewpoint: Sequence[float],
                        defer: bool = False) -> tuple[Any, Any, tuple, LodConfig]:
        """(snapshot, levels, viewpoint, bands) of a capture (the simulation's lock held);
        `defer`: the levels as a callable to compute without the lock."""
        snap = sim.snapshot()
        if snap.levels is not None:      # the simulation's own viewpoint, as its levels have
            viewpoint = snap.viewpoint
        elif callable(viewpoint):
            viewpoint = viewpoint()
        if self.windowed:
            self._follow(sim, snap.lod or lod, viewpoint)
        levels, view = self.levels(sim, lod, viewpoint, defer=defer)
        config = snap.lod if snap.lod is not None else lod
        return snap, levels, view, config

    def _capture_blades(self, sim: Any, snap: Any, levels: PatchLevels, view: tuple,
                        config: LodConfig, selection: BladeSelection) -> MarkerScene:
        """The rest of a capture (the simulation's lock held): the selected blades resident,
        their vertices, poses, moved patches, flattened fractions and map."""
        if sim.require_patches(self._grid_patches(selection.patches)):   # made resident
            snap = sim.snapshot()
        stored = self._stored(sim, selection.ids)
        nodes = snap.blade_nodes(stored)
        rest = self.rest_tip_z[stored]
        origin = getattr(sim, 'local_origin', (0.0, 0.0))
        if origin != (0.0, 0.0):          # device frame -> map frame, in float64
            nodes = nodes.astype(np.float64)
            nodes[..., :2] += np.asarray(origin)
        flat = np.clip(1.0 - nodes[-1, :, 2] / np.maximum(rest, 1e-6), 0.0, 1.0)
        poses = {name: snap.poses.get(name) for name in self.vehicle_points}
        noted = self._sync_steps(snap, sim.state)
        self._take_device_moved(sim)
        patch_flat, grid = snap.patch_flat, None
        if self.windowed:            # the window's values and map alone
            x0, x1, y0, y1 = self.window
            p = self.full_field.patches_per_cell
            patch_flat = np.asarray(snap.patch_flat.window(y0 * p, y1 * p, x0 * p, x1 * p)
                                    ).ravel()
            f = self.field
            grid = sim.trampling_map((f.origin[0], f.origin[1],
                                      f.origin[0] + f.size[0], f.origin[1] + f.size[1]))
        return MarkerScene(view, config, levels, selection, nodes, flat, patch_flat,
                           snap.trampling_map if grid is None else grid, poses, noted)

    def specs(self, scene: MarkerScene, header: cdr.HeaderSpec) -> list[cdr.MarkerSpec]:
        """Return the markers: DELETEALL, blades, billboards, ground, vehicles.

        Grass layers are left out when empty and have id 0; vehicles have their index as id.
        """
        layers = [('blades', cdr.LINE_LIST, (self.line_width, 0.0, 0.0), self.blades(scene)),
                  ('billboards', cdr.TRIANGLE_LIST, (1.0, 1.0, 1.0), self.billboards(scene)),
                  ('ground', cdr.TRIANGLE_LIST, (1.0, 1.0, 1.0), self.ground(scene))]
        specs = [cdr.MarkerSpec(header=header, action=cdr.DELETEALL)]
        for ns, kind, scale, (points, colors) in layers:
            if len(points):
                specs.append(cdr.MarkerSpec(header=header, ns=ns, id=0, type=kind, scale=scale,
                                            points=points, colors=colors))
        specs.extend(vehicle_markers(header, scene.poses, self.vehicle_points))
        return specs

    def blades(self, scene: MarkerScene) -> tuple[np.ndarray, np.ndarray]:
        """LINE_LIST of the selected blades, alpha Kp of their patch."""
        sel = scene.selection
        alpha = np.repeat(scene.levels.blade_alpha.ravel()[sel.patches], sel.counts)
        return blade_lines(scene.blade_nodes, scene.blade_flat, alpha, node_major=True)

    def billboards(self, scene: MarkerScene) -> tuple[np.ndarray, np.ndarray]:
        """Billboards where their alpha is > 0, opaque ones where `max_blades` cut blades."""
        levels = scene.levels
        alpha = levels.billboard_alpha.ravel().copy()
        alpha[scene.selection.cut] = 1.0
        ids = np.flatnonzero(alpha > 0.0)
        slope = billboard_slopes(levels, scene, ids, alpha.shape)
        return billboard_quads(self.centers[ids], self.patch_size, self.heights[ids],
                               scene.patch_flat[ids], alpha[ids], scene.viewpoint[:2], slope)

    def ground(self, scene: MarkerScene) -> tuple[np.ndarray, np.ndarray]:
        """Ground blocks coloured by the map, alpha Kt, none in culled cells."""
        lod, grid = scene.lod, scene.grid
        fade = GroundFade(scene.viewpoint[:2], lod.ground_near, lod.ground_far,
                          scene.levels.cell_visible, tuple(self.field.origin),
                          self.field.cell_size)
        return ground(grid.data, grid.origin, grid.resolution, fade=fade)

    def _stored(self, sim: Any, ids: np.ndarray) -> np.ndarray:
        """Storage indices (`grass_sim.core.residency`) of blades named by grid patch and local
        index (grid patch * blades_per_patch + local, the selection's ids); the tables are
        read again when the resident tiles changed."""
        pool = sim.model.pool
        if self._rest_version != pool.version:
            self.rest_tip_z = np.asarray(sim.model.rest_tip_z.numpy(), np.float32).copy()
            self._rest_version = pool.version
            if self.windowed:
                self._window_store(sim)
            else:
                self._store = pool.resident_of_grid()
        bpp = self.blades_per_patch
        ids = np.asarray(ids, np.int64)
        return self._store[ids // bpp].astype(np.int64) * bpp + ids % bpp

    # ---- tiles -------------------------------------------------------------------------------

    def note_step(self, sim: Any) -> None:
        """Remember the patches the last `sim.step` may have moved: call after every step
        (under the simulation's lock), so that `stream_specs` rebuilds only their tiles.

        The host-culled step lists the patches it deformed (`solver.cache(state).touched`:
        the unsettled ones, those hit and the propagation domain, blade level only); the
        state guard repairs only those, and a level-of-detail transfer marks the patches it
        writes unsettled before the solver runs, so they are listed too. A resident (CUDA)
        step lists nothing on the host: it ORs the same patches (its device-built active
        list) into the cache's per-patch `moved` flags, which `capture` downloads and clears
        once per marker update (`_take_device_moved`), not here. numpy over the listed
        patches only; no loop over blades.
        """
        self._noted += 1
        cache = sim.solver.cache(sim.state)
        if cache.last_resident:
            self._device_moved = True
        if sim.state is not self._noted_state:
            self._moved_at[:] = self._noted
            self._noted_state = sim.state
        elif not cache.last_resident:
            self._mark_moved(sim.model.pool.grid_index()[cache.touched])

    def _mark_moved(self, grid: np.ndarray) -> None:
        """Count the patches of flat grid indices `grid` (-1: none, ignored) as moved at the
        current note count."""
        grid = np.asarray(grid, np.int64)
        grid = grid[grid >= 0]
        if self.windowed:        # the window's patches among them
            p = self.full_field.patches_per_cell
            px = self.full_field.cells[0] * p
            x0, x1, y0, y1 = (v * p for v in self.window)
            gx, gy = grid % px, grid // px
            keep = (gx >= x0) & (gx < x1) & (gy >= y0) & (gy < y1)
            grid = (gy[keep] - y0) * (x1 - x0) + gx[keep] - x0
        self._moved_at[grid] = self._noted

    def _take_device_moved(self, sim: Any) -> None:
        """After resident steps (`note_step`), count the patches they moved as moved: one
        download and clear of the state cache's flags (`SolverCache.take_moved`), at marker
        rate. The flags are per storage slot; they are named by grid patch through the
        tile table of now and, when tiles were planted or released since the last capture
        (`TilePool.version`), of then as well, and every patch whose storage changed counts
        as moved (its blades are drawn from another slot, or from the procedural pool)."""
        pool = sim.model.pool
        version, before = self._storage
        now = before if version == pool.version else pool.grid_index()
        if self._device_moved:
            self._device_moved = False
            ids = sim.solver.cache(sim.state).take_moved()
            parts = [now[ids[ids < len(now)]]]
            if version != pool.version:
                n = min(len(before), len(now))
                changed = np.flatnonzero(before[:n] != now[:n])
                parts += [before[ids[ids < len(before)]], before[changed], now[changed],
                          now[n:]]
            self._mark_moved(np.concatenate(parts))
        self._storage = (pool.version, now)

    def forget_steps(self) -> None:
        """Count every patch as moved (after a reset or a state replacement)."""
        self._noted += 1
        self._moved_at[:] = self._noted

    def _sync_steps(self, snap: Any, state: Any) -> int:
        """Check that every step since the last capture was noted (`note_step`), else count
        every patch as moved; returns the note count the scene is as of."""
        expected = self._synced[0] + (self._noted - self._synced[1])
        if snap.step != expected or state is not self._noted_state:
            self.forget_steps()
            self._noted_state = state
            self._device_moved = True     # un-noted resident steps' flags: cleared
        self._synced = (snap.step, self._noted)
        return self._noted

    def stream_specs(self, scene: MarkerScene, header: cdr.HeaderSpec, contents: TileContents,
                     streams: Sequence[TileStream], now_ns: int
                     ) -> list[list[cdr.MarkerSpec]]:
        """The markers of one update for each viewer of `streams` (see
        `grass_sim.ros.marker_tiles`): `contents` is updated from `scene` once, rebuilding
        only the tiles that can have changed (`_update_tiles`), then each stream gets a full
        refresh (DELETEALL, every marker) when due, else the changed markers and a DELETE
        per marker no longer drawn; vehicles are MESH_RESOURCE markers, posed in every update.

        Args:
            scene: What to draw.
            header: Stamp and frame of the markers.
            contents: The tiles drawn so far (updated in place).
            streams: One per viewer (updated in place).
            now_ns: Node-clock time of the update [ns] (for the refresh period).
        """
        exact = any(stream.full_due(now_ns) for stream in streams)
        self._update_tiles(scene, contents, 0.0 if exact else MOVE_THRESHOLD)
        vehicles = vehicle_mesh_markers(header, scene.poses, self.mesh_uris())
        out = []
        for stream in streams:
            full, send, gone = stream.plan(contents, now_ns)
            specs = [cdr.MarkerSpec(header=header, action=cdr.DELETEALL)] if full else []
            specs.extend(cdr.MarkerSpec(header=header, ns=ns, id=tile, action=cdr.DELETE)
                         for ns, tile in gone)
            for key in send:
                m = contents.markers[key]
                specs.append(cdr.MarkerSpec(header=header, ns=key[0], id=key[1], type=m.type,
                                            scale=m.scale, points=m.points, colors=m.colors,
                                            color=m.color))
            specs.extend(vehicles)
            out.append(specs)
        return out

    def _update_tiles(self, scene: MarkerScene, contents: TileContents,
                      threshold: float) -> None:
        """Rebuild the tiles of `contents` that can have changed since its last update.

        Which those are, by numpy over per-patch (per-block) arrays kept in `contents.memo`:
        blade tiles holding a patch moved since (`note_step`) or whose drawn blade count K or
        alpha step changed (draw-set membership, level changes), billboard tiles where a
        patch's alpha step, facing step, flattened fraction or slope changed, ground tiles
        where a block's colour or alphas changed, and, when `threshold` is 0 (a full refresh
        is due: exact), every tile kept within the movement threshold before
        (`contents.pending`). The others keep their markers. A first update, or one with
        other contents than the last, rebuilds everything.

        Args:
            scene: What to draw (its `noted` says which moved patches it shows).
            contents: The markers (updated in place).
            threshold: Movement threshold [m] (`marker_tiles.compare`); 0 = exact.
        """
        memo = contents.memo
        fresh = memo.get('builder') is not self or memo.get('upto') is None \
            or memo.get('anchor') != self._anchors     # the window moved: all rebuilt
        if fresh:
            memo.clear()
            memo['builder'] = self
            memo['anchor'] = self._anchors
        moved = None if fresh else self._moved_at > memo['upto']
        memo['upto'] = scene.noted
        self._update_blades(scene, contents, memo, moved, threshold)
        self._update_billboards(scene, contents, memo, threshold)
        self._update_ground(scene, contents, memo)

    def _dirty(self, contents: TileContents, ns: str, tiles: np.ndarray, everything: bool,
               drawn: np.ndarray, exact: bool) -> np.ndarray:
        """Tiles to rebuild: `tiles`, the lagging ones when `exact` (a full refresh), and
        (`everything`) all drawn and held.

        A lagging tile that did not change again since it was last compared stays within the
        movement threshold of what the viewers hold, so between full refreshes it is looked
        at again only when it changes (then against what the viewers hold)."""
        parts = [tiles, contents.pending_of(ns) if exact else np.zeros(0, np.int64)]
        if everything:
            parts += [drawn, contents.tiles_of(ns)]
        return np.unique(np.concatenate([np.asarray(p, np.int64) for p in parts]))

    def _put(self, contents: TileContents, ns: str, dirty: np.ndarray,
             built: dict[int, dict[tuple[str, int], TileMarker]], threshold: float) -> None:
        for tile in dirty.tolist():
            contents.put_tile((ns, tile), built.get(tile, {}), threshold)

    def _update_blades(self, scene: MarkerScene, contents: TileContents, memo: dict,
                       moved: np.ndarray | None, threshold: float) -> None:
        """Blades per (tile, colour band, alpha step): one LINE_LIST with one colour each
        (`blade_band`)."""
        sel = scene.selection
        count = len(self.centers)
        k = np.zeros(count, np.int64)
        k[sel.patches] = sel.counts
        steps = np.zeros(count, np.int8)
        steps[sel.patches] = alpha_steps(scene.levels.blade_alpha.ravel()[sel.patches],
                                         BLADE_ALPHA_STEPS)
        old = memo.get('blades')
        memo['blades'] = (k, steps)
        drawn_tiles = self.patch_tile[sel.patches]
        if old is None or moved is None:
            dirty = self._dirty(contents, 'blades', drawn_tiles, True, drawn_tiles, True)
        else:
            changed = (k != old[0]) | (steps != old[1]) | (moved & ((k > 0) | (old[0] > 0)))
            dirty = self._dirty(contents, 'blades', self.patch_tile[np.flatnonzero(changed)],
                                False, drawn_tiles, threshold <= 0.0)
        if not len(dirty):
            return
        blade_tile = np.repeat(drawn_tiles, sel.counts)
        pick = np.flatnonzero(np.isin(blade_tile, dirty))
        nodes = scene.blade_nodes[:, pick]
        finite = np.isfinite(nodes).all(axis=(0, 2))
        if not finite.all():
            pick, nodes = pick[finite], nodes[:, finite]
        step = np.repeat(steps[sel.patches], sel.counts)[pick].astype(np.int64)
        band = color_level(scene.blade_flat[pick]) * BLADE_BANDS // COLOR_LEVELS
        tiles = blade_tile[pick]
        ids = tiles * BLADE_MARKERS_PER_TILE + step * BLADE_BANDS + band
        order = np.argsort(ids, kind='stable')          # selection order within a marker
        nodes = nodes[drawn_nodes(nodes.shape[0] - 1)]
        pairs = np.empty((len(pick), nodes.shape[0] - 1, 2, 3), np.float64)
        pairs[:, :, 0] = nodes[:-1].transpose(1, 0, 2)
        pairs[:, :, 1] = nodes[1:].transpose(1, 0, 2)
        pairs = pairs[order].reshape(-1, 3)
        # Blades named by grid patch and local index: a window move keeps them.
        bpp = self.blades_per_patch
        named = self._grid_patches(sel.ids[pick] // bpp) * bpp + sel.ids[pick] % bpp
        ids, blades = ids[order], named[order]
        per = 2 * (nodes.shape[0] - 1)
        line = (self.line_width, 0.0, 0.0)
        built: dict[int, dict[tuple[str, int], TileMarker]] = {}
        for marker_id, part in split_by_tile(ids, per):
            tile, rest = divmod(marker_id, BLADE_MARKERS_PER_TILE)
            items = blades[part.start // per:part.stop // per]
            built.setdefault(tile, {})[('blades', marker_id)] = TileMarker(
                cdr.LINE_LIST, line, pairs[part], None,
                blade_band_color(rest % BLADE_BANDS, rest // BLADE_BANDS), items)
        self._put(contents, 'blades', dirty, built, threshold)

    def _update_billboards(self, scene: MarkerScene, contents: TileContents, memo: dict,
                           threshold: float) -> None:
        """Billboards per tile (id = tile), every quad of a tile facing the tile's rounded
        direction to the viewpoint (FACING_STEP): one quad per patch, or, in a tile of
        untouched grass beyond the blade level (`_coarse_tiles`), COARSE_QUADS x COARSE_QUADS
        quads at one alpha for the tile (COARSE_ALPHA_STEPS)."""
        levels = scene.levels
        alpha = levels.billboard_alpha.ravel().copy()
        alpha[scene.selection.cut] = 1.0
        ids = np.flatnonzero(alpha > 0.0)
        known = billboard_slopes(levels, scene, ids, alpha.shape)
        if known is None:
            slope = np.zeros((len(ids), 3), np.float32)
            slope[:, 2] = np.nan     # no slope known: upright, lowered as the patch flattens
        else:
            slope = known.astype(np.float32)
        # One facing direction per tile: from its centre towards the viewpoint, rounded.
        offset = self.tiles.tile_center(self._tile_ids) - np.asarray(scene.viewpoint[:2])
        tile_facing = np.round(np.arctan2(offset[:, 1], offset[:, 0]) / FACING_STEP)
        coarse, tile_step = self._coarse_tiles(scene, alpha, ids, slope)
        # A coarse tile is drawn from all its patches (whichever of them have an alpha > 0),
        # so that it changes only with its alpha step and facing.
        in_coarse = (coarse & (tile_step > 0))[self._tile_local]
        keep = ~in_coarse[ids]
        ids, slope = ids[keep], slope[keep]
        rough = np.flatnonzero(in_coarse)
        local = self._tile_local[ids]
        sig = np.zeros((len(self.centers), 6), np.float32)
        sig[ids, 0] = alpha_steps(alpha[ids])
        sig[ids, 1] = tile_facing[local]
        sig[ids, 2] = scene.patch_flat[ids]
        sig[ids, 3:] = np.nan_to_num(slope, nan=-7.0, posinf=-8.0, neginf=-9.0)
        sig[rough, 0] = COARSE_SIG + tile_step[self._tile_local[rough]]
        sig[rough, 1] = tile_facing[self._tile_local[rough]]
        tiles = self.patch_tile[ids]
        drawn = np.concatenate([tiles, self.patch_tile[rough]])
        old = memo.get('billboards')
        memo['billboards'] = sig
        if old is None:
            dirty = self._dirty(contents, 'billboards', drawn, True, drawn, True)
        else:
            changed = np.flatnonzero((sig != old).any(axis=1))
            dirty = self._dirty(contents, 'billboards', self.patch_tile[changed], False, drawn,
                                threshold <= 0.0)
        if not len(dirty):
            return
        pick = np.flatnonzero(np.isin(tiles, dirty))
        pick = pick[np.argsort(tiles[pick], kind='stable')]      # tile by tile
        built: dict[int, dict[tuple[str, int], TileMarker]] = {}
        self._fine_billboards(scene, built, ids[pick], tiles[pick],
                              tile_facing[local[pick]], slope[pick], alpha)
        rough = rough[np.isin(self.patch_tile[rough], dirty)]
        self._coarse_billboards(built, rough, tile_facing[self._tile_local[rough]], tile_step)
        self._put(contents, 'billboards', dirty, built, threshold)

    def _coarse_tiles(self, scene: MarkerScene, alpha: np.ndarray, ids: np.ndarray,
                      slope: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(coarse, step) per drawn tile (`_tile_ids`): whether the tile is drawn coarse, and
        its alpha in COARSE_ALPHA_STEPS (the mean billboard alpha of its patches, rounded up;
        at least one step where a patch has an alpha > 0, 0 where none has).

        A tile is coarse when it holds no patch of the blade level (level 0: blades or the
        opaque billboards `max_blades` cut) and each of its billboards is untouched grass: the
        colour step of upright grass and a slope within REST_SLOPE of upright (or none known).
        Its one-quad-per-patch form would then differ from upright grass at rest by less than
        the movement threshold, and such grass is a pure function of the seed: the coarse
        form is resent only when its alpha step or facing changes, not at every alpha step of
        each patch as the viewpoint moves through the far band (eqs. 4-5)."""
        local = self._tile_local
        count = len(self._tile_ids)
        at_rest = color_level(scene.patch_flat[ids]) == 0
        with np.errstate(invalid='ignore'):
            upright = (np.abs(slope[:, 0]) <= REST_SLOPE) & (np.abs(slope[:, 1]) <= REST_SLOPE) \
                & (np.abs(slope[:, 2] - 1.0) <= REST_SLOPE)
        upright |= np.isnan(slope[:, 2])                  # none known (`_update_billboards`)
        bad = np.bincount(local[ids], ~(at_rest & upright), minlength=count) > 0
        bad |= np.bincount(local, scene.levels.level.ravel() == 0, minlength=count) > 0
        mean = np.bincount(local, alpha, minlength=count) / np.maximum(self._tile_patches, 1)
        step = alpha_steps(mean, COARSE_ALPHA_STEPS).astype(np.float32)
        drawn = np.bincount(local[ids], minlength=count) > 0      # a billboard with alpha > 0
        return ~bad, np.where(drawn, np.maximum(step, 1.0), 0.0).astype(np.float32)

    def _fine_billboards(self, scene: MarkerScene, built: dict, ids: np.ndarray,
                         tiles: np.ndarray, facing: np.ndarray, slope: np.ndarray,
                         alpha: np.ndarray) -> None:
        """One quad per patch `ids` (tile by tile) into `built`."""
        if not len(ids):
            return
        levels = scene.levels
        angle = facing * FACING_STEP
        centers = self.centers[ids]
        view = centers - np.stack([np.cos(angle), np.sin(angle)], axis=1)
        given = None if levels.slope is None else slope
        points, colors = billboard_quads(centers, self.patch_size, self.heights[ids],
                                         scene.patch_flat[ids], quantized_alpha(alpha[ids]),
                                         view, given)
        if len(points) != 6 * len(ids):         # quads with a non-finite corner left out
            finite = np.isfinite(slope).all(axis=1) if given is not None else \
                np.ones(len(ids), bool)
            ids, tiles = ids[finite], tiles[finite]
        grid = self._grid_patches(ids)      # named by grid patch: a window move keeps them
        for tile, part in split_by_tile(tiles, 6):
            built[tile] = {('billboards', tile): TileMarker(
                cdr.TRIANGLE_LIST, (1.0, 1.0, 1.0), points[part], colors[part],
                items=grid[part.start // 6:part.stop // 6])}

    def _coarse_billboards(self, built: dict, ids: np.ndarray, facing: np.ndarray,
                           tile_step: np.ndarray) -> None:
        """The coarse tiles' quads into `built`: the patches `ids` of each tile grouped in
        COARSE_QUADS x COARSE_QUADS squares of their tile (one square, the whole tile, while
        it fades into the ground: its alpha step below COARSE_ALPHA_STEPS, so the change of
        form comes with a change of alpha, which resends the tile anyway), one upright quad per
        square at the mean centre and rest height of its patches, as wide as the square,
        facing the tile's direction (`facing`, in FACING_STEP), alpha the tile's step."""
        full = self.full_field
        per = self.tiles.tile_cells * full.patches_per_cell     # patches along a tile edge
        step = tile_step[self._tile_local[ids]]
        for fading in (False, True):
            part = (step < COARSE_ALPHA_STEPS) == fading
            if part.any():
                self._coarse_quads(built, ids[part], facing[part], tile_step,
                                   1 if fading else min(COARSE_QUADS, per))

    def _coarse_quads(self, built: dict, ids: np.ndarray, facing: np.ndarray,
                      tile_step: np.ndarray, quads_per: int) -> None:
        """`_coarse_billboards` of tiles drawn as `quads_per` x `quads_per` squares."""
        full = self.full_field
        per = self.tiles.tile_cells * full.patches_per_cell
        grid = self._grid_patches(ids)
        px = full.cells[0] * full.patches_per_cell
        gx, gy = (grid % px) % per * quads_per // per, (grid // px) % per * quads_per // per
        local = self._tile_local[ids]
        key = (local * quads_per + gy) * quads_per + gx
        groups, inverse, size = np.unique(key, return_inverse=True, return_counts=True)
        centers = np.stack([np.bincount(inverse, self.centers[ids, 0]),
                            np.bincount(inverse, self.centers[ids, 1])], axis=1) / size[:, None]
        heights = (np.bincount(inverse, self.heights[ids]) / size).astype(np.float32)
        angle = np.empty(len(groups))
        angle[inverse] = facing * FACING_STEP        # one facing per tile, so per square
        view = centers - np.stack([np.cos(angle), np.sin(angle)], axis=1)
        tile_local = groups // (quads_per * quads_per)
        alpha = tile_step[tile_local] / np.float32(COARSE_ALPHA_STEPS)
        points, _ = billboard_quads(centers, self.tiles.tile_size / quads_per, heights,
                                    np.zeros(len(groups), np.float32), alpha, view, None)
        for tile, part in split_by_tile(self._tile_ids[tile_local], 6):
            built[tile] = {('billboards', tile): TileMarker(
                cdr.TRIANGLE_LIST, (1.0, 1.0, 1.0), points[part], None,
                coarse_color(float(alpha[part.start // 6])))}

    def _update_ground(self, scene: MarkerScene, contents: TileContents, memo: dict) -> None:
        """Ground blocks per tile (id = tile), alphas in COARSE_ALPHA_STEPS: exact (blocks do
        not move; their colours and alphas are already in steps)."""
        lod, grid = scene.lod, scene.grid
        fade = GroundFade(scene.viewpoint[:2], lod.ground_near, lod.ground_far,
                          scene.levels.cell_visible, tuple(self.field.origin),
                          self.field.cell_size)
        points, colors = ground(grid.data, grid.origin, grid.resolution, fade=fade)
        colors = colors.copy()
        # The ground fades in over the far band, where the coarse billboards fade out in
        # COARSE_ALPHA_STEPS: as coarse, so that its tiles are resent as seldom.
        colors[:, 3] = quantized_alpha(colors[:, 3], COARSE_ALPHA_STEPS)
        quads6 = points.reshape(-1, 6, 3)
        middle = 0.5 * (quads6[:, 0] + quads6[:, 2])          # bottom left + top right
        tiles = self.tiles.tile_of_point(middle[:, 0], middle[:, 1])
        # Each block by the map cell under its middle: (row, col) -> one flat key.
        rows, cols = grid.data.shape
        r = np.clip(np.floor((middle[:, 1] - grid.origin[1]) / grid.resolution), 0, rows - 1)
        c = np.clip(np.floor((middle[:, 0] - grid.origin[0]) / grid.resolution), 0, cols - 1)
        block = (r * cols + c).astype(np.int64)
        # Each block's colours and alphas (its signature), sorted by key: compared with the
        # last update's by key (a block per key; the map has up to GROUND_CELLS^2 blocks,
        # far fewer than cells).
        order = np.argsort(block, kind='stable')
        keys, sig, key_tile = block[order], colors.reshape(-1, 24)[order], tiles[order]
        old = memo.get('ground')
        memo['ground'] = ((rows, cols), keys, sig, key_tile)
        if old is None or old[0] != (rows, cols):
            dirty = self._dirty(contents, 'ground', tiles, True, tiles, True)
        else:
            _, old_keys, old_sig, old_tile = old
            at = np.minimum(np.searchsorted(old_keys, keys), max(len(old_keys) - 1, 0))
            found = (old_keys[at] == keys) if len(old_keys) else np.zeros(len(keys), bool)
            changed = ~found
            changed[found] = (old_sig[at[found]] != sig[found]).any(axis=1)
            gone = ~np.isin(old_keys, keys)
            dirty = self._dirty(contents, 'ground', np.concatenate(
                [key_tile[changed], old_tile[gone]]), False, tiles, True)
        if not len(dirty):
            return
        pick = np.flatnonzero(np.isin(tiles, dirty))
        pick = pick[np.argsort(tiles[pick], kind='stable')]
        points = quads6[pick].reshape(-1, 3)
        colors = colors.reshape(-1, 6, 4)[pick].reshape(-1, 4)
        built: dict[int, dict[tuple[str, int], TileMarker]] = {}
        for tile, part in split_by_tile(tiles[pick], 6):
            built[tile] = {('ground', tile): TileMarker(
                cdr.TRIANGLE_LIST, (1.0, 1.0, 1.0), points[part], colors[part])}
        self._put(contents, 'ground', dirty, built, 0.0)


def billboard_slopes(levels, scene, ids: np.ndarray, shape: tuple) -> np.ndarray | None:
    """The drawn slope (eq. 18) of the listed patches `ids`, (K, 3), or None when the levels
    carry none. A patch of the selection's cut is simulated as blades near the viewpoint and has
    no billboard state: it stands upright, lowered as it flattens. `shape` is the patch
    arrays' flat shape."""
    if levels.slope is None:
        return None
    slope = levels.slope.reshape(-1, 3)[ids]
    is_cut = np.zeros(shape, dtype=bool)
    is_cut[scene.selection.cut] = True
    cut = is_cut[ids]
    if cut.any():
        f = np.clip(scene.patch_flat[ids[cut]], 0.0, 1.0)
        slope[cut] = 0.0
        slope[cut, 2] = 1.0 - 0.9 * f
    return slope
