"""The level-of-detail stage of a step: billboards and the state moves (paper §3.3.2 (2),
§3.3.3; eqs. 14-19).

`LodStage` keeps what the levels carry from step to step: the viewpoint (an input), the
blade-level mask of the last step and the billboard arrays (`BillboardState`). Per step the
simulation plans the levels (`grass_sim.core.lod.plan_levels`, a pure function), calls
`LodStage.begin` with the plan before the solver and `LodStage.finish` after it. The transfer
functions each launch one kernel of `grass_sim.kernels.billboard` (which documents the readings
of eqs. 14-19) on the arrays they are handed: the field's model (read only), the grass state and
the billboards. Patch ids are flat (row-major, row = y). Positions are in the map frame [m];
slopes in units of a patch's mean rest height.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import math
from typing import Sequence

import numpy as np
import warp as wp

from grass_sim.core.control import VehicleControl
from grass_sim.core.lod import compute_levels, LodConfig, LodPlan, PatchLevels, plan_levels
from grass_sim.core.model import GrassModel
from grass_sim.core.state import GrassState
from grass_sim.errors import ParameterError
from grass_sim.kernels.billboard import billboard_tilt, billboard_to_blades, blades_to_billboard


@dataclass
class BillboardState:
    """Per-patch billboard arrays on the model's device, (P,) in flat patch order."""

    slope: wp.array
    """Billboard slope, vec3 in units of the patch's mean rest height (rest (0, 0, 1))."""
    slope_switch: wp.array
    """The slope the patch had when it last left blade level, vec3."""
    height: wp.array
    """Mean rest height of the patch's blades, float32 [m]."""
    base: wp.array
    """Patch centre on the ground, vec3 map frame [m] (z = 0)."""


def new_billboards(model: GrassModel) -> BillboardState:
    """Upright billboards for every patch of `model`; loads the billboard kernels."""
    layout = model.layout
    count, bpp = layout.patch_count, layout.blades_per_patch
    heights = model.rest_tip_z.numpy().reshape(count, bpp).mean(axis=1)
    up = np.tile(np.float32([0.0, 0.0, 1.0]), (count, 1))
    base = np.zeros((count, 3), np.float32)
    base[:, :2] = layout.patch_centers()
    d = model.device
    wp.load_module('grass_sim.kernels.billboard', device=d)
    return BillboardState(
        slope=wp.array(up, dtype=wp.vec3, device=d),
        slope_switch=wp.array(up, dtype=wp.vec3, device=d),
        height=wp.array(heights.astype(np.float32), dtype=wp.float32, device=d),
        base=wp.array(base, dtype=wp.vec3, device=d))


def reset_billboards(billboards: BillboardState) -> None:
    """Every billboard back upright."""
    up = np.tile(np.float32([0.0, 0.0, 1.0]), (billboards.slope.shape[0], 1))
    billboards.slope.assign(up)
    billboards.slope_switch.assign(up)


def _ids(ids: np.ndarray, device: str) -> wp.array:
    return wp.array(ids.astype(np.int32), dtype=wp.int32, device=device)


def to_billboard(model: GrassModel, state: GrassState, billboards: BillboardState,
                 ids: np.ndarray) -> None:
    """Eqs. 15-18: the listed patches' slopes from their blades (blades left as they are)."""
    wp.launch(blades_to_billboard, dim=ids.size,
              inputs=[_ids(ids, model.device), model.layout.blades_per_patch, state.nodes,
                      model.segments, model.rest_dir, billboards.slope,
                      billboards.slope_switch], device=model.device)


def to_blades(model: GrassModel, state: GrassState, billboards: BillboardState,
              ids: np.ndarray, clearance: float) -> None:
    """Eq. 19: the listed patches' blades follow their billboard's change since they left
    blade level (writes `state.nodes` and `state.lodge` of those blades).

    Args:
        clearance: Lowest height of a blade vertex over the ground [m].
    """
    bpp = model.layout.blades_per_patch
    wp.launch(billboard_to_blades, dim=ids.size * bpp,
              inputs=[_ids(ids, model.device), 0, bpp, state.nodes, model.segments,
                      model.length, state.lodge, billboards.slope, billboards.slope_switch,
                      clearance], device=model.device)


def vehicle_boxes(model: GrassModel, control: VehicleControl, depth: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The vehicle's OBB-tree cut at `depth`, map frame: centres [m], axes (rows), halves [m]."""
    tree = model.vehicles[control.index].tree
    nodes = tree.cut(depth)
    rot = control.rotation
    center = tree.center[nodes].astype(np.float64) @ rot.T + control.position
    axes = tree.axes[nodes].astype(np.float64) @ rot.T
    return center, axes, tree.half[nodes].astype(np.float64)


def tilt(model: GrassModel, state: GrassState, billboards: BillboardState,
         blade_level: np.ndarray, controls: Sequence[VehicleControl], depth: int,
         gain: float, clearance: float) -> None:
    """Eq. 14: every billboard patch (not at `blade_level`) whose skeleton line meets a box of
    a vehicle's tree cut at `depth` tilts (writes `billboards.slope`, and `state.patch_flat`
    of those patches).

    Args:
        blade_level: (patches_y, patches_x) bool, the patches simulated as blades this step.
        gain: Scale of eq. 14's tilt per step.
        clearance: Lowest height of a billboard's top over the ground [m].
    """
    if blade_level.all() or not controls:
        return
    reach = model.max_length
    mask = np.zeros(blade_level.shape, dtype=bool)
    boxes = []
    for c in controls:
        center, axes, half = vehicle_boxes(model, c, depth)
        ext = (np.abs(axes) * half[:, :, None]).sum(axis=1)
        lo, hi = center - ext, center + ext
        keep = (lo[:, 2] <= reach) & (hi[:, 2] >= 0.0)
        for a, b in zip(lo[keep], hi[keep]):
            x0, x1, y0, y1 = model.layout.patch_range(a[:2] - reach, b[:2] + reach)
            mask[y0:y1, x0:x1] = True
        boxes.append((center[keep], axes[keep], half[keep]))
    ids = np.flatnonzero((mask & ~blade_level).ravel())
    if ids.size == 0:
        return
    center, axes, half = (np.concatenate(parts).astype(np.float32) for parts in zip(*boxes))
    d = model.device
    wp.launch(billboard_tilt, dim=ids.size, inputs=[
        _ids(ids, d), billboards.base, billboards.height,
        wp.array(center, dtype=wp.vec3, device=d), wp.array(axes, dtype=wp.mat33, device=d),
        wp.array(half, dtype=wp.vec3, device=d), len(center), gain, clearance,
        billboards.slope, state.patch_flat], device=d)


# -- the stage -------------------------------------------------------------------------------

class LodStage:
    """The level-of-detail stage of a step: its viewpoint, blade-level mask and billboards.

    Per step the simulation calls `plan`, `begin` (before the solver) and `finish` (after it);
    these write only the state they are handed and the stage's own arrays.
    """

    def __init__(self, model: GrassModel, config: LodConfig):
        """Allocate the billboards of `model`'s field; viewpoint at the field centre."""
        if not isinstance(config, LodConfig):
            raise ParameterError('lod must be a LodConfig')
        self.config = config
        self.field = model.config
        self._shape = model.layout.patches[::-1]
        self._centers = model.layout.patch_centers().astype(np.float64)
        self.billboards = new_billboards(model)
        """Per-patch billboard arrays (`grass_sim.core.lod_transfer.BillboardState`)."""
        self._blade = np.ones(self._shape, dtype=bool)
        self._before = np.zeros(model.layout.patch_count, dtype=bool)
        self._levels: PatchLevels | None = None
        self.viewpoint = tuple(float(c) for c in model.config.center) + (0.0,)
        """(x [m], y [m], yaw [rad]) in the map frame."""
        self.draw_order = np.random.default_rng(model.config.seed).permutation(
            model.layout.blades_per_patch).astype(np.int32)
        """A fixed order of a patch's local blade indices: draw its first K (eq. 3), spread
        over the patch."""

    # -- viewpoint and levels ------------------------------------------------------------------

    def set_viewpoint(self, x: float, y: float, yaw: float = 0.0) -> bool:
        """Move the viewpoint (map frame x, y [m], heading yaw [rad]); used from the next step.

        Returns:
            Whether it moved.
        """
        for name, v in (('x', x), ('y', y), ('yaw', yaw)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ParameterError(f'viewpoint {name} must be a finite number, got {v!r}')
        vp = (float(x), float(y), float(yaw))
        if vp == self.viewpoint:
            return False
        self.viewpoint = vp
        self._levels = None
        return True

    def levels(self) -> PatchLevels:
        """Drawn levels for the current viewpoint (cached until it moves)."""
        if self._levels is None:
            self._levels = compute_levels(self.field, self.config, *self.viewpoint)
        return self._levels

    def patch_levels(self) -> PatchLevels:
        """`levels()` plus the billboard slopes and the blade-level mask of the last step."""
        slope = self.billboards.slope.numpy().reshape(self._shape + (3,)).astype(np.float32)
        return dataclasses.replace(self.levels(), slope=slope, simulated=self._blade.copy())

    def reset(self) -> None:
        """Billboards upright, every patch back at blade level (after the state's reset)."""
        reset_billboards(self.billboards)
        self._blade[:] = True

    # -- the step ------------------------------------------------------------------------------

    def plan(self, controls: Sequence[VehicleControl], unsettled: np.ndarray) -> LodPlan:
        """`plan_levels` for the current viewpoint and the last step's blade level."""
        return plan_levels(self.field, self.config, self.viewpoint, controls, unsettled,
                           self._blade, levels=self.levels(), centers=self._centers)

    def begin(self, plan: LodPlan, model: GrassModel, state: GrassState,
              clearance: float) -> None:
        """Before the solver: the switches of `plan` (eqs. 15-19) on `state`; billboard
        patches are frozen as blades (not unsettled), patches coming back resume (unsettled).

        Args:
            clearance: Lowest height of a blade vertex over the ground [m].
        """
        if plan.leave.size:
            to_billboard(model, state, self.billboards, plan.leave)
        if plan.enter.size:
            to_blades(model, state, self.billboards, plan.enter, clearance)
            state.unsettled[plan.enter] = True   # the solver sums their patch_flat again
        self._blade = plan.blade_level
        state.unsettled[~plan.blade_level.ravel()] = False
        self._before = state.unsettled.copy()

    def finish(self, plan: LodPlan, model: GrassModel, state: GrassState,
               controls: Sequence[VehicleControl], clearance: float) -> None:
        """After the solver (and `state.patch_flat` brought up to date): eq. 14 on billboards,
        eqs. 15-18 on drawn blade patches that moved (their billboard follows them).

        Args:
            clearance: Lowest height over the ground [m] of a blade vertex or billboard top.
        """
        tilt(model, state, self.billboards, plan.blade_level, controls,
             self.config.billboard_depth, self.config.billboard_gain, clearance)
        moved = (self._before | state.unsettled).reshape(self._shape) & plan.blade_level
        moved &= plan.levels.billboard_alpha > 0.0
        if moved.any():
            to_billboard(model, state, self.billboards, np.flatnonzero(moved.ravel()))
