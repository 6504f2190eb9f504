# SPDX-License-Identifier: Apache-2.0
"""Colours and geometry of the grass markers, as numpy arrays (no rclpy).

The primitives `grass_sim.ros.markers` assembles into MarkerSpecs, by level of detail
(`grass_sim.core.lod`, paper §2.2, eqs. 1-5):

* `blade_lines`: LINE_LIST segments of blade polylines, shaded from the root colour to a tip
  colour by flattening (in COLOR_LEVELS steps), vertex alpha Kp (eq. 2);
* `billboard_quads`: TRIANGLE_LIST of one quad per patch facing the viewpoint, vertex alpha Kb
  (eqs. 1, 5);
* `ground`: TRIANGLE_LIST of blocks of the trampling map at z = 0 coloured by it, vertex alpha
  Kt (eq. 4) by distance (`GroundFade`), culled cells left out.

All coordinates are in the map frame [m]; colours are (r, g, b, a) float32 in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass
import functools
import math
from typing import Sequence

import numpy as np

from grass_sim.core.lod import texture_weight

# Colours (r, g, b, a) of the markers.
ROOT_COLOR = np.array([0.10, 0.28, 0.05, 1.0], np.float32)
UPRIGHT_COLOR = np.array([0.35, 0.75, 0.20, 1.0], np.float32)
FLATTENED_COLOR = np.array([0.80, 0.72, 0.38, 1.0], np.float32)
VEHICLE_COLOR = (0.33, 0.38, 0.24, 1.0)
COLOR_LEVELS = 64
"""Steps of the flattening colour scale of the blades."""
GROUND_CELLS = 64
"""Most ground quads along each axis."""
GROUND_SHADE = 0.75
"""The ground is the grass colour darkened by this factor."""


_QUAD_ORDER = np.array([0, 1, 2, 0, 2, 3])
"""Two triangles (bl, br, tr) and (bl, tr, tl) per quad of corners (bl, br, tr, tl)."""
_QUAD_EDGE = np.array([0, 0, 1, 0, 1, 1])
"""Bottom (0) or top (1) edge of each vertex of `_QUAD_ORDER`."""
_EMPTY = (np.zeros((0, 3), np.float64), np.zeros((0, 4), np.float32))

# ---- colours and primitives ------------------------------------------------------------------

def _tip_colors() -> np.ndarray:
    f = np.linspace(0.0, 1.0, COLOR_LEVELS, dtype=np.float32)[:, None]
    table = (1.0 - f) * UPRIGHT_COLOR + f * FLATTENED_COLOR
    table.flags.writeable = False
    return table


_TIP_COLORS = _tip_colors()
"""(COLOR_LEVELS, 4) float32 tip colours from upright to flattened."""


def color_level(flattened: np.ndarray) -> np.ndarray:
    """Index into the COLOR_LEVELS colour steps of flattened fractions in [0, 1] (intp);
    NaN counts as 0 (upright), infinities are clamped."""
    f = np.clip(np.nan_to_num(np.asarray(flattened, np.float32), nan=0.0), 0.0, 1.0)
    return (f * (COLOR_LEVELS - 1) + 0.5).astype(np.intp)


def grass_color(flattened: np.ndarray) -> np.ndarray:
    """Tip colour of grass by flattened fraction: (..., 4) float32 from (...,) in [0, 1].

    In COLOR_LEVELS steps: a table look-up is much faster than blending per element.
    """
    return np.take(_TIP_COLORS, color_level(flattened), axis=0)


@functools.lru_cache(maxsize=4)
def _blade_color_table(nodes: int) -> np.ndarray:
    """LINE_LIST vertex colours per flattening level, root colour to the level's tip colour.

    Returns:
        (COLOR_LEVELS, 2 (nodes - 1), 4) float32, read-only.
    """
    order = np.repeat(np.arange(nodes), 2)[1:-1]
    s = np.linspace(0.0, 1.0, nodes, dtype=np.float32)[None, :, None]
    table = (1.0 - s) * ROOT_COLOR + s * _TIP_COLORS[:, None, :]
    table = np.ascontiguousarray(table[:, order], dtype=np.float32)
    table.flags.writeable = False
    return table


def all_finite(values: np.ndarray) -> bool:
    """Whether every value is finite, by one sum: a NaN or an infinity anywhere makes it
    non-finite (coordinates in metres are far from float32 overflow), so the exact per-item
    test runs only when something is wrong."""
    with np.errstate(over='ignore', invalid='ignore'):
        return bool(np.isfinite(np.sum(values)))


def blade_lines(points: np.ndarray, flattened: np.ndarray, alpha: np.ndarray | None = None,
                node_major: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """LINE_LIST vertices and colours of blade polylines.

    Args:
        points: Blade vertices, root first, map frame [m]: (k, n + 1, 3), or (n + 1, k, 3)
            with `node_major` (the layout of `GrassState.nodes`).
        flattened: (k,) flattened fraction per blade in [0, 1].
        alpha: (k,) vertex alpha per blade in [0, 1]; None = opaque.
        node_major: `points` is (n + 1, k, 3).

    Returns:
        (2 k n, 3) float64 segment end points and (2 k n, 4) float32 colours, shading from the
        root colour to the tip colour (flattening in COLOR_LEVELS steps). Blades with a
        non-finite vertex are left out (k counts the others).
    """
    nodes_first = np.asarray(points)
    if not node_major:
        nodes_first = nodes_first.transpose(1, 0, 2)
    if not all_finite(nodes_first):
        finite = np.isfinite(nodes_first).all(axis=(0, 2))
        nodes_first = nodes_first[:, finite]
        flattened = np.asarray(flattened)[finite]
        alpha = None if alpha is None else np.asarray(alpha)[finite]
    nodes, k, _ = nodes_first.shape
    if k == 0 or nodes < 2:
        return _EMPTY
    pairs = np.empty((k, nodes - 1, 2, 3), np.float64)
    pairs[:, :, 0] = nodes_first[:-1].transpose(1, 0, 2)
    pairs[:, :, 1] = nodes_first[1:].transpose(1, 0, 2)
    colors = np.take(_blade_color_table(nodes), color_level(flattened), axis=0)
    if alpha is not None:
        faded = np.flatnonzero(alpha < 1.0)
        colors[faded, :, 3] = alpha[faded, None]
    return pairs.reshape(-1, 3), colors.reshape(-1, 4)


def quads(corners: np.ndarray, corner_colors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """TRIANGLE_LIST of quads, two triangles each.

    Args:
        corners: (q, 4, 3) corners (bottom left, bottom right, top right, top left) [m].
        corner_colors: (q, 4, 4) their colours.

    Returns:
        (6 q, 3) float64 vertices and (6 q, 4) float32 colours.
    """
    return (np.take(corners, _QUAD_ORDER, axis=1).reshape(-1, 3).astype(np.float64),
            np.take(corner_colors, _QUAD_ORDER, axis=1).reshape(-1, 4).astype(np.float32))


def billboard_quads(centers: np.ndarray, size: float, heights: np.ndarray,
                    flattened: np.ndarray, alpha: np.ndarray, view_xy: Sequence[float],
                    slope: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """TRIANGLE_LIST of one quad per patch, facing the viewpoint.

    Args:
        centers: (B, 2) patch centres, map frame [m].
        size: Patch edge [m]: the quad's width.
        heights: (B,) mean rest height per patch [m].
        flattened: (B,) flattened fraction per patch in [0, 1] (the top colour).
        alpha: (B,) vertex alpha per patch in [0, 1].
        view_xy: Viewpoint (x, y), map frame [m], or one per quad ((B, 2)); the quads are
            perpendicular to the line from it (a patch at the viewpoint faces +y).
        slope: (B, 3) billboard slope in units of the height (top edge = bottom edge +
            height * slope, rest (0, 0, 1)); None: upright, lowered as the patch flattens.

    Returns:
        (6 B, 3) float64 vertices and (6 B, 4) float32 colours; a quad with a non-finite
        corner (a non-finite slope) is left out.
    """
    count = len(centers)
    if count == 0:
        return _EMPTY
    # float32 until the last copy (a few micrometres at 100 m): this runs at 10 Hz on
    # ~20,000 quads, and every pass over the arrays counts; float64 centres (map-frame
    # positions far from the origin, `Simulation.local_origin`) stay float64.
    dt = np.float64 if np.asarray(centers).dtype == np.float64 else np.float32
    c = np.asarray(centers, dt)
    offset = c - np.asarray(view_xy, dt)[..., :2]
    d2 = np.einsum('ij,ij->i', offset, offset)
    away = d2 > 1e-18
    scale = np.where(away, 0.5 * size / np.sqrt(np.where(away, d2, 1.0)), 0.0)
    half = np.zeros((count, 3), dt)    # half the bottom edge, across the view line
    half[:, 0] = -offset[:, 1] * scale
    half[:, 1] = offset[:, 0] * scale
    half[~away, 0] = -0.5 * size
    base = np.zeros((count, 3), dt)
    base[:, :2] = c
    h = np.asarray(heights, dt)
    f = np.clip(np.asarray(flattened, np.float32), 0.0, 1.0)
    if slope is None:
        top = np.zeros((count, 3), dt)
        top[:, 2] = h * (1.0 - 0.9 * f)
    else:
        top = np.asarray(slope, dt) * h[:, None]
    corners = np.empty((count, 4, 3), dt)
    np.subtract(base, half, out=corners[:, 0])
    np.add(base, half, out=corners[:, 1])
    np.add(corners[:, 1], top, out=corners[:, 2])
    np.add(corners[:, 0], top, out=corners[:, 3])
    edges = np.empty((count, 2, 4), np.float32)    # bottom and top colour of each quad
    edges[:, 0] = ROOT_COLOR
    edges[:, 1] = grass_color(f)
    edges[:, :, 3] = np.asarray(alpha, np.float32)[:, None]
    if not all_finite(corners):
        finite = np.isfinite(corners).all(axis=(1, 2))
        corners, edges = corners[finite], edges[finite]
    return (np.take(corners, _QUAD_ORDER, axis=1).reshape(-1, 3).astype(np.float64),
            np.take(edges, _QUAD_EDGE, axis=1).reshape(-1, 4))


@dataclass(frozen=True)
class GroundFade:
    """How the ground fades in with distance (eq. 4) and where the field of view culls it."""

    view_xy: tuple[float, float]
    """Viewpoint (x, y), map frame [m]."""
    near: float
    """d1' [m]: the ground's alpha Kt is 0 up to here ..."""
    far: float
    """d2' [m]: ... and 1 from here."""
    cell_visible: np.ndarray
    """(cells_y, cells_x) bool, False for culled cells."""
    field_origin: tuple[float, float]
    """Map-frame (x, y) of the field's lower-left corner [m]."""
    cell_size: float
    """Edge of a culling cell [m]."""

    def visible(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Whether map-frame points (x, y) [m] lie in a visible cell (outside the field: no)."""
        rows, cols = self.cell_visible.shape
        col = np.floor((np.asarray(x) - self.field_origin[0]) / self.cell_size).astype(np.intp)
        row = np.floor((np.asarray(y) - self.field_origin[1]) / self.cell_size).astype(np.intp)
        inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
        out = np.zeros(np.shape(col), dtype=bool)
        out[inside] = self.cell_visible[row[inside], col[inside]]
        return out


def _map_blocks(data: np.ndarray, max_cells: int) -> tuple[int, np.ndarray, np.ndarray]:
    """Block edge (in map cells), mean value and count of valid cells per block."""
    rows, cols = data.shape
    block = max(1, math.ceil(max(rows, cols) / max_cells))
    br, bc = math.ceil(rows / block), math.ceil(cols / block)
    padded = np.full((br * block, bc * block), -1, np.int16)
    padded[:rows, :cols] = data
    blocks = padded.reshape(br, block, bc, block).transpose(0, 2, 1, 3).reshape(br, bc, -1)
    valid = blocks >= 0
    count = valid.sum(axis=2)
    mean = np.where(valid, blocks, 0).sum(axis=2) / np.maximum(count, 1)
    return block, mean, count


def ground(data: np.ndarray, origin: Sequence[float], resolution: float,
           max_cells: int = GROUND_CELLS, fade: GroundFade | None = None
           ) -> tuple[np.ndarray, np.ndarray]:
    """TRIANGLE_LIST of a coarse ground coloured by the trampling map, at z = 0.

    Args:
        data: (height, width) int8 map, row = y, 0..100 flattened, -1 no grass.
        origin: Map-frame (x, y) of the lower-left corner of cell (0, 0) [m].
        resolution: Map cell edge [m].
        max_cells: Most ground quads along each axis; map cells are averaged in blocks.
        fade: Alpha by distance and field-of-view culling; None = opaque everywhere.

    Returns:
        (6 q, 3) float64 vertices and (6 q, 4) float32 colours, one quad per block that holds
        grass (and, with `fade`, lies in a visible cell and is not fully transparent).
    """
    rows, cols = data.shape
    if rows == 0 or cols == 0:
        return _EMPTY
    block, mean, count = _map_blocks(data, max_cells)
    r, c = np.nonzero(count > 0)
    edge = block * resolution
    x0, y0 = origin[0] + c * edge, origin[1] + r * edge
    x1 = np.minimum(x0 + edge, origin[0] + cols * resolution)
    y1 = np.minimum(y0 + edge, origin[1] + rows * resolution)
    xs = np.stack([x0, x1, x1, x0], axis=1)
    ys = np.stack([y0, y0, y1, y1], axis=1)
    alpha = np.ones(xs.shape, np.float32)
    if fade is not None:
        dx, dy = xs - fade.view_xy[0], ys - fade.view_xy[1]
        distance = np.sqrt(dx * dx + dy * dy)
        alpha = texture_weight(distance, fade.near, fade.far).astype(np.float32)
        keep = (alpha.max(axis=1) > 0.0) & fade.visible(0.5 * (x0 + x1), 0.5 * (y0 + y1))
        xs, ys, alpha, r, c = xs[keep], ys[keep], alpha[keep], r[keep], c[keep]
    corners = np.zeros(xs.shape + (3,))
    corners[..., 0], corners[..., 1] = xs, ys
    colors = np.empty(xs.shape + (4,), np.float32)
    colors[:] = (GROUND_SHADE * grass_color(mean[r, c] / 100.0))[:, None, :]
    colors[..., 3] = alpha
    return quads(corners, colors)
