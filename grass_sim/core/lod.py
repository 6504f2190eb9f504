"""Hybrid level of detail (paper §2.2, §3.3.2 (2), §3.3.3): blades, billboards, ground.

Distances d [m] are horizontal, from the viewpoint to a patch centre in the `map` frame. Near the
viewpoint a patch is geometric blades, further out one billboard (a tussock with a slope vector),
far away flat ground, with the transition bands [d1, d2] = [blade_far, billboard_far] and
[d1', d2'] = [ground_near, ground_far] of eqs. 1-5. Cells outside the viewpoint's horizontal field
of view are culled as a whole (drawn nothing, simulated as billboards).

Simulation follows the levels: only blade-level patches (the drawn level 0, i.e. d < d2 where
eq. 3 still draws blades, plus, with `blades_near_vehicles`, every patch within `vehicle_radius`
of a vehicle and every patch whose blades are still moving) are collided, propagated and bent;
the others are billboards, simulated through a few straight tufts per patch that meet the vehicle
as blade segments do (at the solver's precision), spring back and lodge like blades
(kernels/billboard.py, which documents the readings of eqs. 14-19). A billboard's flattened
fraction (the tufts' weighted mean, = 1 - slope.z) is written into the trampling map's source,
so the map stays correct at every level and agrees with what blades would give. Blade state is
kept while a patch is a billboard (its patch is frozen: a patch left springing back resumes on
return).

This module is pure NumPy: the equations, `compute_levels` and `plan_levels` (one step's plan
from the viewpoint, the vehicles and the last step's levels). What the levels carry from step to
step and the state moves live in `grass_sim.core.lod_stage`; for the device-resident step (the
CUDA default) the plan and the moves run on the device (`grass_sim.core.lod_device`: the host
part of the plan is this module's from the viewpoint and the poses, the unsettled patches are
added on the device).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import math
from typing import Any, Sequence

import numpy as np

from grass_sim.config import FieldConfig
from grass_sim.core.control import VehicleControl
from grass_sim.core.field import FieldLayout
from grass_sim.errors import ParameterError

TWO_PI = 2.0 * math.pi
LEVELS_WINDOW_FROM = 1 << 20
"""Patches beyond which a lazily resident field's levels (`lod_stage.LodStage.levels`) cover
the cells drawn around the viewpoint (`drawn_cells`) only, not the whole grid
(`grass_sim.ros.markers` draws such a field from a window too)."""
ROUNDING = 1.0e-9
"""Added to n_max * Kp before the floor of eq. 3, so that 0.3 * 10 counts as 3 blades."""


def _finite(name: str, value: Any, lo: float = 0.0) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value) or value < lo:
        raise ParameterError(f'{name} must be a finite number >= {lo:g}, got {value!r}')


@dataclass(frozen=True)
class LodConfig:
    """Levels of detail by distance from the viewpoint (paper §2.2); validated on construction."""

    blade_far: float = 10.0
    """d1 [m]: blades fade out (and thin out by eq. 3) from here ..."""
    billboard_far: float = 15.0
    """d2 [m]: ... to here, where only the billboard is left (band [d1, d2], eqs. 1-3)."""
    ground_near: float = 30.0
    """d1' [m]: billboards fade into the ground from here ..."""
    ground_far: float = 40.0
    """d2' [m]: ... to here, where only the ground is left (band [d1', d2'], eqs. 4-5)."""
    fov: float = TWO_PI
    """Horizontal field of view [rad], centred on the viewpoint's heading; cells wholly outside
    it are culled; 2 pi = no culling."""
    blades_near_vehicles: bool = True
    """Keep patches within vehicle_radius of any vehicle (and patches still moving) at blade
    level whatever the viewpoint, so the trampling map does not depend on the viewer; False is
    the paper's pure viewpoint LOD."""
    vehicle_radius: float = 6.0
    """Radius around a vehicle's map-frame origin kept at blade level [m]; it should exceed the
    vehicle's half diagonal plus the blades' and the propagation's reach (tank: 3.9 + 0.6)."""
    billboard_tufts: int = 4
    """Tufts along a patch edge that simulate a billboard patch (T x T straight skeleton lines
    tested against the vehicle like blade segments, at the solver's precision; see
    `grass_sim.kernels.billboard`); at most the blades along a patch edge are used."""

    def __post_init__(self) -> None:
        names = ('lod.blade_far', 'lod.billboard_far', 'lod.ground_near', 'lod.ground_far')
        values = (self.blade_far, self.billboard_far, self.ground_near, self.ground_far)
        for name, value in zip(names, values):
            _finite(name, value)
        for (n0, v0), (n1, v1) in zip(zip(names, values), zip(names[1:], values[1:])):
            if v1 < v0 or (v1 == v0 and n1 != 'lod.ground_near'):
                rel = '>=' if n1 == 'lod.ground_near' else '>'
                raise ParameterError(f'{n1} must be {rel} {n0} ({v0!r} m), got {v1!r}')
        _finite('lod.fov', self.fov)
        if not 0.0 < self.fov <= TWO_PI + 1e-9:
            raise ParameterError(f'lod.fov must be in (0, 2 pi] rad, got {self.fov!r}')
        if not isinstance(self.blades_near_vehicles, bool):
            raise ParameterError(
                'lod.blades_near_vehicles must be true or false, '
                f'got {self.blades_near_vehicles!r}')
        _finite('lod.vehicle_radius', self.vehicle_radius)
        if isinstance(self.billboard_tufts, bool) or not isinstance(self.billboard_tufts, int) \
                or not 1 <= self.billboard_tufts <= 16:
            raise ParameterError(
                f'lod.billboard_tufts must be an integer in [1, 16], got {self.billboard_tufts!r}')

    def replace(self, **changes: Any) -> 'LodConfig':
        """Return a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


# -- eqs. 1-5 -------------------------------------------------------------------------------------

def _ramp(d: Any, lo: float, hi: float) -> np.ndarray:
    """(d - lo) / (hi - lo) clamped to [0, 1], float64; a step at hi when hi <= lo."""
    d = np.asarray(d, dtype=np.float64)
    if hi <= lo:
        return (d >= hi).astype(np.float64)
    return np.clip((d - lo) / (hi - lo), 0.0, 1.0)


def billboard_weight(d: Any, d1: float, d2: float) -> np.ndarray:
    """Eq. 1: Kb(d) = (d - d1) / (d2 - d1), clamped to [0, 1] (0 nearer than d1, 1 beyond d2)."""
    return _ramp(d, d1, d2)


def polygon_weight(d: Any, d1: float, d2: float) -> np.ndarray:
    """Eq. 2: Kp(d) = 1 - Kb(d), the blades' weight (vertex alpha)."""
    return 1.0 - billboard_weight(d, d1, d2)


def texture_weight(d: Any, d1p: float, d2p: float) -> np.ndarray:
    """Eq. 4: Kt(d) = (d - d1') / (d2' - d1'), clamped to [0, 1], the ground texture's weight."""
    return _ramp(d, d1p, d2p)


def far_billboard_weight(d: Any, d1p: float, d2p: float) -> np.ndarray:
    """Eq. 5: Kb'(d) = 1 - Kt(d), the billboard's weight in the billboard/ground band."""
    return 1.0 - texture_weight(d, d1p, d2p)


def blade_count(n_max: Any, d: Any, d1: float, d2: float) -> np.ndarray:
    """Eq. 3: K = floor(n_max * Kp(d)) blades drawn in a patch of n_max blades, int64."""
    n = np.asarray(n_max, dtype=np.float64)
    return np.floor(n * polygon_weight(d, d1, d2) + ROUNDING).astype(np.int64)


# -- levels ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PatchLevels:
    """What each patch is and how to draw it, for one viewpoint.

    Patch arrays are (patches_y, patches_x), row index = y, like `Simulation.patch_flattened`.
    Drawing weights are zero in culled cells (draw nothing there).
    """

    distance: np.ndarray
    """Horizontal distance from the viewpoint to the patch centre, float32 [m]."""
    level: np.ndarray
    """Drawn level, int8: 0 blades (d < d2: blades drawn, thinned by eq. 3 in [d1, d2]),
    1 billboard (d2 <= d < d2'), 2 ground only (d >= d2'); culled cells are at least 1."""
    blade_alpha: np.ndarray
    """Blades' vertex alpha Kp (eq. 2), float32 [0, 1]."""
    billboard_alpha: np.ndarray
    """Billboard's vertex alpha, float32 [0, 1]: Kb (eq. 1) in [d1, d2], 1 between the bands,
    Kb' = 1 - Kt (eq. 5) in [d1', d2']."""
    ground_alpha: np.ndarray
    """Ground texture's alpha Kt (eq. 4), float32 [0, 1]."""
    blade_count: np.ndarray
    """K of eq. 3, blades to draw in the patch, int32 (of blades_per_patch)."""
    cell_visible: np.ndarray
    """(cells_y, cells_x) bool: False for a cell culled by the field of view."""
    slope: np.ndarray | None = None
    """(patches_y, patches_x, 3) float32 billboard slope in units of the patch's mean rest
    height (top edge at centre + height * slope, map frame; rest (0, 0, 1)); None when not
    simulated."""
    simulated: np.ndarray | None = None
    """bool: patches simulated as blades in the last step (level 0, or kept near a vehicle);
    None when not simulated."""
    cells: tuple[int, int, int, int] | None = None
    """The cells [cx0, cx1) x [cy0, cy1) the arrays cover (`compute_levels(cells=...)`, e.g.
    `drawn_cells` of a lazily resident field's viewpoint: beyond them every patch is ground
    only); None: the whole field."""

    @property
    def visible(self) -> np.ndarray:
        """Per-patch visibility (its cell's flag), (patches_y, patches_x) bool."""
        k = self.level.shape[0] // self.cell_visible.shape[0]
        return np.repeat(np.repeat(self.cell_visible, k, axis=0), k, axis=1)


CellWindow = tuple[int, int, int, int]
"""Cells [cx0, cx1) x [cy0, cy1) of a field (cell (0, 0) at its lower-left corner)."""


def _cell_window(field: FieldConfig, cells: CellWindow | None) -> CellWindow:
    """`cells` clipped to the field (the whole field when None)."""
    cx, cy = field.cells
    if cells is None:
        return 0, cx, 0, cy
    x0, x1, y0, y1 = (int(v) for v in cells)
    x0, x1 = min(max(x0, 0), cx), min(max(x1, 0), cx)
    y0, y1 = min(max(y0, 0), cy), min(max(y1, 0), cy)
    return x0, max(x0, x1), y0, max(y0, y1)


def drawn_cells(field: FieldConfig, config: LodConfig, x: float, y: float) -> CellWindow:
    """The cells holding every patch nearer than `ground_far` (d2') to the viewpoint (x, y)
    (map frame [m]), clipped to the field: beyond it every patch is ground only (level 2,
    no blade or billboard drawn, K = 0; its ground alpha is 1 where the field of view sees
    it, `cell_visibility`), so levels of this window (`compute_levels(cells=...)`) are all the
    blades and billboards a viewer needs, whatever the field's size."""
    ox, oy = field.origin
    s = field.cell_size
    r = config.ground_far
    return _cell_window(field, (math.floor((x - r - ox) / s), math.floor((x + r - ox) / s) + 1,
                                math.floor((y - r - oy) / s), math.floor((y + r - oy) / s) + 1))


def cell_visibility(field: FieldConfig, x: float, y: float, yaw: float,
                    fov: float, cells: CellWindow | None = None) -> np.ndarray:
    """(cells_y, cells_x) bool: cells that meet the horizontal wedge of half angle fov / 2
    (of the window `cells` [cx0, cx1) x [cy0, cy1) when given: (cy1 - cy0, cx1 - cx0)).

    A cell is tested by its circumscribed circle (conservative: never culls a visible cell);
    the cell holding the viewpoint is always visible.
    """
    x0, x1, y0, y1 = _cell_window(field, cells)
    if fov >= TWO_PI - 1e-9:
        return np.ones((y1 - y0, x1 - x0), dtype=bool)
    ox, oy = field.origin
    s = field.cell_size
    gx, gy = np.meshgrid(ox + (np.arange(x0, x1) + 0.5) * s, oy + (np.arange(y0, y1) + 0.5) * s)
    dx, dy = gx - x, gy - y
    dist = np.hypot(dx, dy)
    r = s * math.sqrt(0.5)
    off = np.abs((np.arctan2(dy, dx) - yaw + math.pi) % TWO_PI - math.pi)
    spread = np.arcsin(np.clip(r / np.maximum(dist, 1e-12), 0.0, 1.0))
    return (dist <= r) | (off <= 0.5 * fov + spread)


def compute_levels(field: FieldConfig, config: LodConfig, x: float, y: float,
                   yaw: float = 0.0, cells: CellWindow | None = None) -> PatchLevels:
    """Levels, weights (eqs. 1-5) and field-of-view culling for a viewpoint.

    Args:
        field: The field's layout.
        config: Bands and field of view.
        x: Viewpoint x in the map frame [m].
        y: Viewpoint y in the map frame [m].
        yaw: Viewpoint heading in the map frame [rad] (the centre of the field of view).
        cells: Only the patches of these cells [cx0, cx1) x [cy0, cy1) (clipped to the
            field; e.g. `drawn_cells`): patch arrays ((cy1 - cy0) p, (cx1 - cx0) p) for p
            patches per cell edge, `cell_visible` (cy1 - cy0, cx1 - cx0), the values those
            patches have in the whole field's levels. None: the whole field.
    """
    p = field.patches_per_cell
    x0, x1, y0, y1 = window = _cell_window(field, cells)
    ox, oy = field.origin
    ps = field.patch_size
    # Patch centres' offsets from the viewpoint by broadcasting a row and a column (the same
    # values as a meshgrid's, without its two full arrays).
    dx = ox + (np.arange(x0 * p, x1 * p) + 0.5) * ps - x
    dy = (oy + (np.arange(y0 * p, y1 * p) + 0.5) * ps - y)[:, None]
    d = np.hypot(dx, dy)
    cells = cell_visibility(field, x, y, yaw, config.fov, window)
    everywhere = bool(cells.all())
    seen = None if everywhere else np.repeat(np.repeat(cells, p, axis=0), p, axis=1)
    d1, d2, d1p, d2p = (config.blade_far, config.billboard_far, config.ground_near,
                        config.ground_far)
    level = np.add(d >= d2, d >= d2p, dtype=np.int8)       # 0 / 1 / 2 (d2 < d2')
    n_max = field.blades_per_patch_side ** 2
    # Kb (eq. 1) and K (eq. 3) only where a patch can be nearer than d2: beyond, Kb is 1 and
    # K is 0, so the blades' alpha 1 - Kb is 0 and the billboards' min(Kb, 1 - Kt) is
    # 1 - Kt (the same values as the formulas give there); over a level-of-detail window of
    # 80 m around the viewpoint that box is a few percent of the patches. Float64 as the
    # formulas, float32 only for what is returned, and few whole-window temporaries (this
    # runs every step: about 2 ms over that window on a CPU with one temporary per term).
    kt = d - d1p                                  # eq. 4, as `texture_weight`
    if d2p <= d1p:
        kt = (d >= d2p).astype(np.float64)
    else:
        kt /= d2p - d1p
        np.clip(kt, 0.0, 1.0, out=kt)
    one_minus_kt = np.subtract(1.0, kt)
    billboard_alpha = one_minus_kt.astype(np.float32)
    blade_alpha = np.zeros(d.shape, np.float32)
    count = np.zeros(d.shape, np.int32)
    cols = np.flatnonzero(np.abs(dx) < d2)
    rows = np.flatnonzero(np.abs(dy[:, 0]) < d2)
    if len(cols) and len(rows):
        box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
        kb = billboard_weight(d[box], d1, d2)
        blade_alpha[box] = 1.0 - kb
        billboard_alpha[box] = np.minimum(kb, one_minus_kt[box])
        count[box] = blade_count(n_max, d[box], d1, d2)
    ground_alpha = kt.astype(np.float32)
    if not everywhere:
        level[~seen] = np.maximum(level[~seen], 1)
        for a in (blade_alpha, billboard_alpha, ground_alpha, count):
            a[~seen] = 0
    return PatchLevels(
        distance=d.astype(np.float32), level=level,
        blade_alpha=blade_alpha, billboard_alpha=billboard_alpha, ground_alpha=ground_alpha,
        blade_count=count, cell_visible=cells)


# -- the plan -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LodPlan:
    """Which patches one step simulates as blades, and the switches it makes (eqs. 15-19).

    Masks are (patches_y, patches_x) bool, row = y; ids are flat patch indices (row-major).
    (`LodStage.plan` makes them over its patch index instead, `lod_stage.PatchIndex`: grid
    patches flat, or resident patches.)
    """

    levels: PatchLevels
    """Drawn levels for the step's viewpoint (`compute_levels`)."""
    blade_level: np.ndarray
    """Patches simulated as blades this step; the others are billboards (eq. 14)."""
    leave: np.ndarray
    """Patches leaving blade level (blades -> billboard, eqs. 15-18), int64."""
    enter: np.ndarray
    """Patches coming back to blade level (billboard -> blades, eq. 19), int64."""


def near_vehicles(centers: np.ndarray, controls: Sequence[VehicleControl],
                  radius: float) -> np.ndarray:
    """(P,) bool: patch centres ((P, 2) map frame [m]) within radius [m] of a vehicle's origin."""
    near = np.zeros(centers.shape[0], dtype=bool)
    r2 = radius ** 2
    for c in controls:
        near |= ((centers - c.position[:2]) ** 2).sum(axis=1) <= r2
    return near


def plan_levels(field: FieldConfig, config: LodConfig, viewpoint: Sequence[float],
                controls: Sequence[VehicleControl], unsettled: np.ndarray,
                previous: np.ndarray, *, levels: PatchLevels | None = None,
                centers: np.ndarray | None = None) -> LodPlan:
    """Plan one step's levels: a pure function of its arguments (nothing is written).

    Blade level is the drawn level 0 and, with `blades_near_vehicles`, every patch within
    `vehicle_radius` of a vehicle and every unsettled patch (its blades still move).

    Args:
        field: The field's layout.
        config: Bands, field of view and the blade-level rules.
        viewpoint: (x [m], y [m], yaw [rad]) in the map frame.
        controls: The vehicles of the step (map-frame positions).
        unsettled: (P,) bool, patches whose blades still move (`GrassState.unsettled`).
        previous: (patches_y, patches_x) bool, the blade level of the previous step.
        levels: `compute_levels(field, config, *viewpoint)` when the caller has it.
        centers: Patch centres (P, 2) float64 map frame [m] when the caller has them.
    """
    if levels is None:
        levels = compute_levels(field, config, *viewpoint)
    shape = levels.level.shape
    blade = levels.level == 0
    if config.blades_near_vehicles:
        if centers is None:
            centers = FieldLayout(field).patch_centers().astype(np.float64)
        near = near_vehicles(centers, controls, config.vehicle_radius)
        blade = blade | near.reshape(shape) | np.asarray(unsettled).reshape(shape)
    return LodPlan(levels, blade, np.flatnonzero((previous & ~blade).ravel()),
                   np.flatnonzero((~previous & blade).ravel()))
