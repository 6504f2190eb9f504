"""Field layout: where every blade stands and how blades, patches and cells are indexed.

NumPy in, NumPy out, no Warp. The field is a global grid of blades (`blade_grid` columns along x,
rows along y) tiled into square patches and cells (paper §2). Blades are stored patch-major:
blade index = patch * blades_per_patch + local, with patch = py * patches_x + px and
local = ly * side + lx, so that a patch's blades are contiguous (a later change can allocate
patches lazily) while the 4-neighbourhood of the global grid stays an index computation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grass_sim.config import FieldConfig


@dataclass(frozen=True)
class FieldLayout:
    """Index arithmetic of a field: patches, cells and the global blade grid."""

    config: FieldConfig

    @property
    def side(self) -> int:
        """Blades along a patch edge."""
        return self.config.blades_per_patch_side

    @property
    def blades_per_patch(self) -> int:
        """Blades in one patch."""
        return self.side * self.side

    @property
    def patches(self) -> tuple[int, int]:
        """Patches along x and y."""
        cx, cy = self.config.cells
        p = self.config.patches_per_cell
        return cx * p, cy * p

    @property
    def patch_count(self) -> int:
        """Patches in the field."""
        px, py = self.patches
        return px * py

    @property
    def blade_grid(self) -> tuple[int, int]:
        """Blades along x and y of the global grid."""
        px, py = self.patches
        return px * self.side, py * self.side

    @property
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
        x0 = int(np.clip(np.floor((lo_xy[0] - ox) / ps), 0, px))
        x1 = int(np.clip(np.floor((hi_xy[0] - ox) / ps) + 1, 0, px))
        y0 = int(np.clip(np.floor((lo_xy[1] - oy) / ps), 0, py))
        y1 = int(np.clip(np.floor((hi_xy[1] - oy) / ps) + 1, 0, py))
        return x0, x1, y0, y1

    def patch_centers(self) -> np.ndarray:
        """Centres of all patches in index order, (P, 2) float32, map frame [m]."""
        px, py = self.patches
        ox, oy = self.config.origin
        ps = self.config.patch_size
        gx, gy = np.meshgrid(np.arange(px), np.arange(py))
        c = np.stack([ox + (gx.ravel() + 0.5) * ps, oy + (gy.ravel() + 0.5) * ps], axis=1)
        return c.astype(np.float32)

    def grid_coords(self) -> tuple[np.ndarray, np.ndarray]:
        """Global grid coordinates (gx, gy) of every blade in storage order, int64 (N,)."""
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


def plant_blades(config: FieldConfig) -> BladeArrays:
    """Plant one blade per grid slot, jittered inside its slot, from `config.seed`.

    Blade heights, widths and stiffnesses are uniform in their configured ranges; the rest
    direction leans by a uniform angle in [0, lean_max] toward a uniform azimuth. The blade's
    length is its rest height divided by cos(lean), so `height_range` bounds the rest tip height.
    """
    layout = FieldLayout(config)
    rng = np.random.default_rng(config.seed)
    gx, gy = layout.grid_coords()
    n = gx.size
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


def bytes_per_blade(segments: int) -> int:
    """Device bytes one blade needs across model and state arrays (see model.py, state.py)."""
    vec3 = 12
    model = 3 * vec3 + 3 * 4            # root, rest_dir, (spare) + length, stiffness, width
    state = (segments + 1) * vec3 + 4 * vec3 + 3 * 4   # nodes; lodge, force, normal, travel; ints
    return model + state
