"""Host culling (paper §3.2 step 2): which patches' blades can reach a vehicle this step.

A few small NumPy operations on the patch grid per vehicle: the cells whose blades can reach
the vehicle's root box, refined to the patches that can reach a node of the tree cut at depth
<= CULL_DEPTH that comes down to grass height. Conservative: a blade that a vehicle can touch
is always in its mask. The CPU host step computes the same mask with a kernel from the boxes
it has placed (`kernels.culling.cull_window`, `SolverTrample._step_mask`); this NumPy
statement is its reference and serves every other caller.
"""

from __future__ import annotations

import math

import numpy as np

from grass_sim.config import AUTO_DEPTH, EXACT_DEPTH, PRECISION_SIZE
from grass_sim.core.control import VehicleControl
from grass_sim.core.model import GrassModel
from grass_sim.kernels.collide import MAX_DESCENT_DEPTH
from grass_sim.tolerances import DIRECTION_MIN
from grass_sim.vehicle import ObbTree

CULL_DEPTH = 6
"""Deepest tree cut whose boxes refine the cell culling to patches (never below the nodes where
the descent stops, so culling stays conservative)."""


def descent_terminal(tree: ObbTree, precision: int, size: float = PRECISION_SIZE) -> np.ndarray:
    """(N,) bool: where `descend_tree` stops at `precision` (`config.parse_precision`'s value).

    A depth d: leaves and depth >= d. `auto`: leaves, boxes whose largest edge is <= `size`
    [m], and depth MAX_DESCENT_DEPTH (the kernels' stack bound). `exact` tests the triangles,
    not the tree; its patch pre-test (`tree_may_touch`) stops at the root box.
    """
    if precision == AUTO_DEPTH:
        return tree.terminal(MAX_DESCENT_DEPTH, size)
    if precision >= EXACT_DEPTH:
        return tree.terminal(0)
    return tree.terminal(min(precision, MAX_DESCENT_DEPTH))


def cull_cut(tree: ObbTree, precision: int, size: float = PRECISION_SIZE) -> np.ndarray:
    """The nodes whose boxes refine the culling to patches: the cut at min(precision,
    CULL_DEPTH) (at `exact`, CULL_DEPTH: the triangles lie in every box above them); at `auto`
    the nodes where a descent stops that also stops at depth CULL_DEPTH. A segment that meets
    a terminal node met every box above it, so each of these holds what the descent can hit."""
    if precision == AUTO_DEPTH:
        return tree.frontier(tree.terminal(CULL_DEPTH, size))
    return tree.cut(min(precision, CULL_DEPTH))


def dilate(mask: np.ndarray, r: int) -> np.ndarray:
    """Boolean (rows, cols) mask grown by r cells in x and y (a square structuring element)."""
    out = mask
    for _ in range(max(0, r) if mask.any() else 0):
        rows = out.copy()
        rows[1:, :] |= out[:-1, :]
        rows[:-1, :] |= out[1:, :]
        out = rows.copy()
        out[:, 1:] |= rows[:, :-1]
        out[:, :-1] |= rows[:, 1:]
    return out


def footprints(axes: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rectangles holding boxes' shadows on the ground: unit directions u (K, 2), extents (K, 2).

    u is the horizontal direction of each box's axis with the longest horizontal part; the
    extents along u and its perpendicular sum the axes' projections (the shadow is their
    Minkowski sum). axes: (K, 3, 3) rows u v w in the map frame; half: (K, 3) [m].
    """
    flat = axes[:, :, :2]                                               # (K, 3, 2)
    pick = np.argmax(np.linalg.norm(flat, axis=2), axis=1)
    u = flat[np.arange(len(flat)), pick]
    u = u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), DIRECTION_MIN)
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)
    ext_u = np.sum(half * np.abs(np.einsum('kij,kj->ki', flat, u)), axis=1)
    ext_v = np.sum(half * np.abs(np.einsum('kij,kj->ki', flat, v)), axis=1)
    return u, np.stack([ext_u, ext_v], axis=1)


class ContactCuller:
    """Per vehicle, the patches whose blades can reach it (map frame)."""

    def __init__(self, model: GrassModel, cull: bool = True) -> None:
        """Culling for `model`'s field and vehicles; cull=False lets every patch through."""
        self.model = model
        self.cull = cull
        # Every box's corners (vehicle frame), computed once: the poses only move them.
        self._corners = [m.tree.node_corners() for m in model.vehicles]
        self._reach_corners = [_box_corners(*m.tree.all_boxes_aabb()) for m in model.vehicles]
        # `reach_window`'s corners: those of the box around all the tree's boxes and the root's.
        self._reach_all = [np.concatenate([r, c[0]])
                           for c, r in zip(self._corners, self._reach_corners)]
        self._radius = [float(max(np.linalg.norm(c[0], axis=-1).max(),
                                  np.linalg.norm(r, axis=-1).max()))
                        for c, r in zip(self._corners, self._reach_corners)]
        self._masks: dict[int, tuple] = {}
        self._cuts: dict[tuple, np.ndarray] = {}

    def contact_mask(self, control: VehicleControl, precision: int,
                     size: float = PRECISION_SIZE) -> tuple[np.ndarray, int]:
        """Patches whose blades can reach the vehicle at `precision` (with `size`, the
        `precision_size` [m] of `auto`), and the cells culled in.

        A vehicle standing still gets its last mask again (it depends on the pose alone).

        Returns:
            (mask, cells): mask is a read-only (patch_count,) bool array over the resident
            patches (`grass_sim.core.residency`; the caller has made the vehicle's reach
            resident); cells counts
            the cells whose blade bounding box overlaps the vehicle's root box (§3.2 step 2).
        """
        last = self.cached(control, precision, size)
        if last is not None:
            return last
        mask, cells = self._contact_mask(control, precision, size)
        self.remember(control, precision, mask, cells, size)
        return mask, cells

    def cached(self, control: VehicleControl, precision: int,
               size: float = PRECISION_SIZE) -> tuple[np.ndarray, int] | None:
        """The mask `contact_mask` gave for this very pose and precision last, else None.

        The mask is geometry alone (where the boxes lie), so the key is the pose, not the
        velocities: a vehicle turning on the spot changes its rotation every step and never
        finds its mask here; one whose pose stays while a twist is given still gets the right
        mask (its contact points move, `collide_blade` gives them force)."""
        last = self._masks.get(control.index)
        if last is not None and last[0] == self._key(control, precision, size):
            return last[1], last[2]
        return None

    def remember(self, control: VehicleControl, precision: int, mask: np.ndarray,
                 cells: int, size: float = PRECISION_SIZE) -> None:
        """Keep a mask computed elsewhere (`contact_window`) as this pose's (made read-only)."""
        mask.flags.writeable = False
        self._masks[control.index] = (self._key(control, precision, size), mask, cells)

    def forget(self) -> None:
        """Drop the remembered masks (the resident patches changed: they index storage)."""
        self._masks.clear()

    def _key(self, control: VehicleControl, precision: int, size: float) -> tuple:
        return (control.rotation.tobytes(), control.position.tobytes(), precision,
                size if precision == AUTO_DEPTH else None, self.cull)

    def cut(self, index: int, precision: int, size: float = PRECISION_SIZE) -> np.ndarray:
        """`cull_cut` of vehicle `index`'s tree, computed once per precision."""
        key = (index, precision, size if precision == AUTO_DEPTH else None)
        cut = self._cuts.get(key)
        if cut is None:
            cut = self._cuts[key] = cull_cut(self.model.vehicles[index].tree, precision, size)
            cut.flags.writeable = False
        return cut

    def contact_window(self, control: VehicleControl, precision: int,
                       size: float = PRECISION_SIZE
                       ) -> tuple[int, tuple[int, int, int, int] | None, np.ndarray]:
        """What a kernel needs to compute `contact_mask` (`kernels.culling.cull_window`).

        Returns:
            (cells, window, cut): the cells count of `contact_mask`; the patch window
            [x0, x1) x [y0, y1) holding the mask (the patches near the box around all of the
            tree's boxes), or None where it is empty; the tree nodes whose boxes decide it
            (`cull_cut`).
        """
        cut = self.cut(control.index, precision, size)
        cells = self._root_cells(control)
        if cells == 0:
            return 0, None, cut
        corners = self._reach_corners[control.index] @ control.rotation.T + control.position
        reach = self.model.max_length
        x0, x1, y0, y1 = self.model.layout.patch_range(corners.min(axis=0)[:2] - reach,
                                                        corners.max(axis=0)[:2] + reach)
        return cells, ((x0, x1, y0, y1) if x0 < x1 and y0 < y1 else None), cut

    def reach_window(self, control: VehicleControl, margin: int
                     ) -> tuple[int, int, int, int] | None:
        """The grid patch window [x0, x1) x [y0, y1) whose blades the vehicle can touch at
        this pose, whatever the precision (the box around its root box and all its tree's
        boxes, grown by the longest blade [m]), grown by `margin` patches (the propagation's
        reach) and clipped to the field; None when it is above the grass, below the ground or
        off the field. The tiles under it must be resident before the step
        (`Simulation`)."""
        corners = self._reach_all[control.index] @ control.rotation.T + control.position
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        reach = self.model.max_length
        if lo[2] > reach or hi[2] < 0.0:
            return None
        layout = self.model.layout
        px, py = layout.patches
        x0, x1, y0, y1 = layout.patch_range(lo[:2] - reach, hi[:2] + reach)
        if x0 >= x1 or y0 >= y1:
            return None
        return (max(0, x0 - margin), min(px, x1 + margin), max(0, y0 - margin),
                min(py, y1 + margin))

    @property
    def shadow_margin(self) -> float:
        """How far [m] a patch's centre may lie outside a box's shadow rectangle with a blade
        of it still reaching the box: the longest blade plus half the patch's diagonal."""
        return self.model.max_length + self.model.config.patch_size * math.sqrt(0.5)

    def _root_cells(self, control: VehicleControl) -> int:
        """Cells whose blades' bounding box overlaps the vehicle's root box (§3.2 step 2); 0
        for a root box above the grass or below the ground."""
        reach = self.model.max_length
        root = self._corners[control.index][0] @ control.rotation.T + control.position
        lo, hi = root.min(axis=0).tolist(), root.max(axis=0).tolist()
        if lo[2] > reach or hi[2] < 0.0:
            return 0
        cfg = self.model.config
        ox, oy = cfg.origin
        cx, cy = cfg.cells
        size = cfg.cell_size
        c0 = [min(max(math.floor((lo[k] - reach - o) / size), 0), n)
              for k, o, n in ((0, ox, cx), (1, oy, cy))]
        c1 = [min(max(math.floor((hi[k] + reach - o) / size) + 1, 0), n)
              for k, o, n in ((0, ox, cx), (1, oy, cy))]
        return max(0, c1[0] - c0[0]) * max(0, c1[1] - c0[1])

    def _contact_mask(self, control: VehicleControl, precision: int,
                      size: float = PRECISION_SIZE) -> tuple[np.ndarray, int]:
        """`contact_mask` computed afresh (a writable mask)."""
        model = self.model
        tree = model.vehicles[control.index].tree
        reach = model.max_length
        pool = model.pool
        mask = np.zeros(pool.capacity, dtype=bool)
        if not self.cull:
            cx, cy = model.config.cells
            return pool.live(), cx * cy
        cells = self._root_cells(control)
        if cells == 0:
            return mask, 0
        cfg = model.config
        ox, oy = cfg.origin
        nodes = self.cut(control.index, precision, size)
        corners = self._corners[control.index][nodes] @ control.rotation.T + control.position
        nlo, nhi = corners.min(axis=1), corners.max(axis=1)
        keep = np.flatnonzero((nlo[:, 2] <= reach) & (nhi[:, 2] >= 0.0))
        if keep.size == 0:
            return mask, cells
        lo, hi = nlo[keep, :2] - reach, nhi[keep, :2] + reach           # (K, 2) each
        x0, x1, y0, y1 = model.layout.patch_range(lo.min(axis=0), hi.max(axis=0))
        if x0 >= x1 or y0 >= y1:
            return mask, cells
        u, ext = footprints(tree.axes[nodes[keep]].astype(np.float64) @ control.rotation.T,
                            tree.half[nodes[keep]].astype(np.float64))
        ps = cfg.patch_size
        px0 = ox + np.arange(x0, x1) * ps                                  # patch corners
        py0 = oy + np.arange(y0, y1) * ps
        near_x = (px0[None, :] <= hi[:, 0:1]) & (px0[None, :] + ps >= lo[:, 0:1])   # (K, W)
        near_y = (py0[None, :] <= hi[:, 1:2]) & (py0[None, :] + ps >= lo[:, 1:2])   # (K, H)
        center = corners[keep].mean(axis=1)
        dx = (px0 + 0.5 * ps)[None, None, :] - center[:, 0, None, None]   # (K, 1, W)
        dy = (py0 + 0.5 * ps)[None, :, None] - center[:, 1, None, None]   # (K, H, 1)
        ux, uy = u[:, 0, None, None], u[:, 1, None, None]
        margin = self.shadow_margin
        shadow = ((np.abs(dx * ux + dy * uy) <= ext[:, 0, None, None] + margin)
                  & (np.abs(dy * ux - dx * uy) <= ext[:, 1, None, None] + margin))
        flags = (shadow & near_x[:, None, :] & near_y[:, :, None]).any(axis=0)
        return pool.window_mask(x0, x1, y0, y1, flags), cells

    def apart(self, controls: list[VehicleControl], margin: float) -> bool:
        """Are the vehicles so far apart that no patch can list two of them: no blade within
        reach of two vehicles' boxes (map frame, whatever their rotations)?

        Each vehicle reaches at most its `_radius` (the furthest corner of its root box and
        tree boxes from its origin, vehicle frame [m]) plus the longest blade plus `margin` [m]
        from its origin in the horizontal plane, so two vehicles whose origins are further
        apart than the sum of theirs cannot share a patch. A few host flops for the whole
        fleet (no per-vehicle windows)."""
        # Plain floats: this runs every step on the host's critical path, mostly for 2 to 16
        # vehicles, where NumPy's per-call cost is most of the work.
        grow = self.model.max_length + margin
        disks = [(float(c.position[0]), float(c.position[1]), self._radius[c.index] + grow)
                 for c in controls]
        for i, (xi, yi, ri) in enumerate(disks):
            for xj, yj, rj in disks[i + 1:]:
                if math.hypot(xi - xj, yi - yj) <= ri + rj:
                    return False
        return True

    def root_reaches_field(self, control: VehicleControl) -> bool:
        """Can the vehicle's root box meet any blade (a few host flops, no device work)?"""
        corners = self._corners[control.index][0] @ control.rotation.T + control.position
        lo, hi = corners.min(axis=0).tolist(), corners.max(axis=0).tolist()
        reach = self.model.max_length
        cfg = self.model.config
        ox, oy = cfg.origin
        cx, cy = cfg.cells
        return bool(lo[2] <= reach and hi[2] >= 0.0 and hi[0] >= ox - reach
                    and lo[0] <= ox + cx * cfg.cell_size + reach and hi[1] >= oy - reach
                    and lo[1] <= oy + cy * cfg.cell_size + reach)


def _box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the axis-aligned box [lo, hi]."""
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])], dtype=np.float64)
