"""Field layout: where every blade stands and how blades, patches and cells are indexed.

NumPy in, NumPy out, no Warp. The field is a global grid of blades (`blade_grid` columns along x,
rows along y) tiled into square patches and cells (paper §2). A grid patch (px, py) has the flat
grid index py * patches_x + px (the order of every per-patch output). Blades are planted per
tile (`grass_sim.core.tiles`, 8 x 8 cells): `plant_tile` draws a tile's blades from a random
stream seeded by (seed, tx, ty), so a blade's rest state is a pure function of the seed and its
place, whatever else was planted. Storage is tile-major (`grass_sim.core.residency`): a resident
tile's patches are contiguous, patch-major inside the tile (local patch = lpy * w + lpx for a
tile w patches wide), and a patch's blades are contiguous: blade = resident patch *
blades_per_patch + ly * side + lx.
"""

from __future__ import annotations

from dataclasses import dataclass
import functools
import math

import numpy as np

from grass_sim.config import FieldConfig
from grass_sim.core.tiles import TileGrid


@dataclass(frozen=True)
class FieldLayout:
    """Index arithmetic of a field: patches, cells and the global blade grid."""

    config: FieldConfig

    @functools.cached_property
    def side(self) -> int:
        """Blades along a patch edge."""
        return self.config.blades_per_patch_side

    @functools.cached_property
    def blades_per_patch(self) -> int:
        """Blades in one patch."""
        return self.side * self.side

    @functools.cached_property
    def patches(self) -> tuple[int, int]:
        """Patches along x and y."""
        cx, cy = self.config.cells
        p = self.config.patches_per_cell
        return cx * p, cy * p

    @functools.cached_property
    def patch_count(self) -> int:
        """Patches in the field."""
        px, py = self.patches
        return px * py

    @functools.cached_property
    def blade_grid(self) -> tuple[int, int]:
        """Blades along x and y of the global grid."""
        px, py = self.patches
        return px * self.side, py * self.side

    @functools.cached_property
    def blade_spacing(self) -> float:
        """Distance between neighbouring grid slots [m]."""
        return self.config.patch_size / self.side

    def patch_range(self, lo_xy: np.ndarray, hi_xy: np.ndarray) -> tuple[int, int, int, int]:
        """Patch index window [x0, x1) x [y0, y1) overlapping a map-frame rectangle [m].

        The window is clipped to the field and may be empty (x0 >= x1 or y0 >= y1).
        """
        ox, oy = self.config.origin
        ps = self.config.patch_size
        px, py = self.patches
        return (_floor_clip(float((lo_xy[0] - ox) / ps), 0, px),
                _floor_clip(float((hi_xy[0] - ox) / ps), 1, px),
                _floor_clip(float((lo_xy[1] - oy) / ps), 0, py),
                _floor_clip(float((hi_xy[1] - oy) / ps), 1, py))

    def patch_centers(self) -> np.ndarray:
        """Centres of all patches in grid order (py * patches_x + px), (P, 2) float32, map
        frame [m] (the whole field: small fields)."""
        px, py = self.patches
        ox, oy = self.config.origin
        ps = self.config.patch_size
        gx, gy = np.meshgrid(np.arange(px), np.arange(py))
        c = np.stack([ox + (gx.ravel() + 0.5) * ps, oy + (gy.ravel() + 0.5) * ps], axis=1)
        return c.astype(np.float32)

    def grid_coords(self) -> tuple[np.ndarray, np.ndarray]:
        """Global grid coordinates (gx, gy) of every blade, int64 (N,), in grid patch order
        (blade = grid patch * blades_per_patch + local; storage is tile-major, see
        `grass_sim.core.residency`)."""
        px, py = self.patches
        s = self.side
        local = np.arange(s * s)
        patch = np.arange(px * py)
        gx = (patch[:, None] % px) * s + local[None, :] % s
        gy = (patch[:, None] // px) * s + local[None, :] // s
        return gx.ravel(), gy.ravel()


@dataclass
class BladeArrays:
    """Static per-blade data planted from the seed; every array has length `blade_count`."""

    root: np.ndarray
    """Root positions on the ground, (N, 3) float32, map frame [m]."""
    length: np.ndarray
    """Blade lengths, (N,) float32 [m]."""
    rest_dir: np.ndarray
    """Unit rest directions root to tip, (N, 3) float32 (up, leaning by at most lean_max)."""
    stiffness: np.ndarray
    """Relative stiffness, (N,) float32."""
    width: np.ndarray
    """Blade widths, (N,) float32 [m] (drawing only)."""


def tile_patches(config: FieldConfig, tx: int, ty: int) -> tuple[int, int, int, int]:
    """(gx0, gy0, w, h): the first grid patch of tile (tx, ty) and its width and height in
    patches (the last tiles along an axis are cut by the field's edge)."""
    ppt = TileGrid(config).patches_per_tile
    px, py = FieldLayout(config).patches
    gx0, gy0 = tx * ppt, ty * ppt
    return gx0, gy0, min(ppt, px - gx0), min(ppt, py - gy0)


def max_blade_length(config: FieldConfig) -> float:
    """The longest a blade of this field can be [m]: the top of `height_range` over
    cos(lean_max), a bound of the planted lengths that does not depend on which tiles are
    planted (culling and contact reach use it)."""
    return float(np.float32(config.height_range[1] / np.cos(config.lean_max)))


def plant_tile(config: FieldConfig, tx: int, ty: int) -> BladeArrays:
    """Plant tile (tx, ty)'s blades, one per grid slot jittered inside it, in storage order
    (patch-major inside the tile), from a random stream seeded by (seed, tx, ty).

    Blade heights, widths and stiffnesses are uniform in their configured ranges; the rest
    direction leans by a uniform angle in [0, lean_max] toward a uniform azimuth. The blade's
    length is its rest height divided by cos(lean), so `height_range` bounds the rest tip height.
    """
    layout = FieldLayout(config)
    s = layout.side
    gx0, gy0, w, h = tile_patches(config, tx, ty)
    local = np.arange(s * s)
    patch = np.arange(w * h)
    gx = (gx0 + patch[:, None] % w) * s + local[None, :] % s
    gy = (gy0 + patch[:, None] // w) * s + local[None, :] // s
    gx, gy = gx.ravel(), gy.ravel()
    n = gx.size
    rng = np.random.default_rng([config.seed, tx, ty])
    spacing = layout.blade_spacing
    ox, oy = config.origin
    jitter = rng.uniform(0.05, 0.95, size=(n, 2))
    root = np.zeros((n, 3), np.float32)
    root[:, 0] = ox + (gx + jitter[:, 0]) * spacing
    root[:, 1] = oy + (gy + jitter[:, 1]) * spacing
    height = rng.uniform(*config.height_range, size=n)
    lean = rng.uniform(0.0, config.lean_max, size=n)
    azimuth = rng.uniform(0.0, 2.0 * np.pi, size=n)
    rest_dir = np.stack([np.sin(lean) * np.cos(azimuth), np.sin(lean) * np.sin(azimuth),
                         np.cos(lean)], axis=1)
    return BladeArrays(
        root=root,
        length=(height / np.cos(lean)).astype(np.float32),
        rest_dir=rest_dir.astype(np.float32),
        stiffness=rng.uniform(*config.stiffness_range, size=n).astype(np.float32),
        width=rng.uniform(*config.width_range, size=n).astype(np.float32),
    )


def plant_tiles(config: FieldConfig, tiles: list[tuple[int, int]]) -> BladeArrays:
    """`plant_tile` of each listed (tx, ty), concatenated in that order."""
    parts = [plant_tile(config, tx, ty) for tx, ty in tiles]
    if not parts:
        z3, z1 = np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
        return BladeArrays(z3, z1, z3.copy(), z1.copy(), z1.copy())
    return BladeArrays(*(np.concatenate([getattr(p, name) for p in parts])
                         for name in ('root', 'length', 'rest_dir', 'stiffness', 'width')))


def all_tiles(config: FieldConfig) -> list[tuple[int, int]]:
    """Every tile (tx, ty) of the field, row by row (ty, then tx): the storage order of a
    field made resident whole."""
    tx, ty = TileGrid(config).tiles
    return [(x, y) for y in range(ty) for x in range(tx)]


def plant_blades(config: FieldConfig) -> BladeArrays:
    """Every blade of the field (`plant_tile` of every tile, in `all_tiles` order: the
    storage order of a field made resident whole). Small fields only."""
    return plant_tiles(config, all_tiles(config))


def bytes_per_blade(segments: int) -> int:
    """Device bytes one blade needs across model and state arrays (see model.py, state.py)."""
    vec3 = 12
    model = 3 * vec3 + 3 * 4            # root, rest_dir, (spare) + length, stiffness, width
    state = (segments + 1) * vec3 + 4 * vec3 + 3 * 4   # nodes; lodge, force, normal, travel; ints
    return model + state


def _floor_clip(v: float, add: int, n: int) -> int:
    """floor(v) + add clipped to [0, n] (an infinite v clips; NaN raises ValueError), in plain
    Python floats: NumPy's scalar clip costs microseconds a call."""
    if v != v:
        raise ValueError('cannot convert float NaN to integer')
    if v == math.inf:
        return n
    if v == -math.inf:
        return 0
    return min(max(math.floor(v) + add, 0), n)
