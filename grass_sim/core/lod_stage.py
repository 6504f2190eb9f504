"""The level-of-detail stage of a step: billboards and the state moves (paper §3.3.2 (2),
§3.3.3; eqs. 14-19).

`LodStage` keeps what the levels carry from step to step: the viewpoint (an input), the
blade-level mask of the last step and the billboard arrays (`BillboardState`). Per step the
simulation plans the levels (`LodStage.plan`, what `grass_sim.core.lod.plan_levels` gives on
the grid), calls `LodStage.begin` with the plan before the solver and `LodStage.finish` after
it: with the host-culled step (the CPU default). With the device-resident step (the CUDA
default) it calls `LodStage.begin_resident` and `LodStage.finish_resident` instead, which do the
same on the device with no host round trip in the common step (`grass_sim.core.lod_device`
says what runs where); the stage's host flags are brought down from the device only when read
(`_pull`). A billboard
patch is simulated through its tufts (`grass_sim.kernels.billboard` documents the model and the
readings of eqs. 14-19): `billboard_step` tests them against the vehicles at the solver's
precision, spreads the force (§3.3.1), records a pressed tuft's pass in its blades' slow state
(damage, contact time, passes, lodging: the maps see it), re-erects the tufts with their blades
(`sync_recovery`) and springs them back with the solver's plasticity and spring_tau;
`to_billboard` and `to_blades` move the state between blades and tufts. They launch kernels on
the arrays they are handed: the field's model (read only), the grass state and the billboards;
nothing is kept on the solver. Positions are in the map frame [m]; slopes in units of a patch's
mean rest height.

The billboards are indexed by a `PatchIndex`: on a wholly resident field by grid patch (flat,
row-major, row = y), on a lazily resident one (`grass_sim.core.residency`) by resident patch,
so that nothing of the levels is the size of the field there: a patch of a tile not resident
is untouched grass at rest (a billboard of upright tufts, or ground) and needs no storage; the
transfers between the levels touch resident patches only, and the tiles the blade level needs
(near the viewpoint and the vehicles, `LodStage.blade_windows`) are made resident before a step
plans its levels (`Simulation.step`). A tile planted after the first step starts as a billboard
of its blades at rest, as it would be on the wholly resident field (where it left blade level
at the first step and stayed untouched since), so both give the same results patch by patch.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import math
from typing import Sequence
import weakref

import numpy as np
import warp as wp

from grass_sim.config import EXACT_DEPTH, FieldConfig, SolverConfig
from grass_sim.core.control import control_row, VehicleControl
from grass_sim.core.culling import descent_terminal
from grass_sim.core.field import FieldLayout
from grass_sim.core.lod import (
    compute_levels,
    drawn_cells,
    LEVELS_WINDOW_FROM,
    LodConfig,
    LodPlan,
    near_vehicles,
    PatchLevels,
)
from grass_sim.core.lod_device import DeviceLevels, HOST_BAND, HOST_BLADE, LaunchBatch
from grass_sim.core.model import GrassModel
from grass_sim.core.residency import Slot
from grass_sim.core.state import GrassState, kernel_time
from grass_sim.errors import ParameterError
from grass_sim.kernels.billboard import (
    blades_to_tufts,
    press_tufts,
    push_tufts,
    settle_tufts,
    sync_tuft_lodges,
    tuft_slopes,
    tufts_to_blades,
)
from grass_sim.kernels.collide import place_boxes
from grass_sim.kernels.lod_lists import (
    ENTER,
    LEAVE,
    list_moved,
    list_springing,
    MOVED,
    plan_blade_level,
    SPRING,
    take_moving,
)
from grass_sim.kernels.recovery import CONTACT_FLOOR, RecoveryParams
from grass_sim.kernels.types import CONTROL_WIDTH, ObbTreeArrays
from grass_sim.solver.solver import vehicle_floors
from grass_sim.solver.state_cache import slow_of
from grass_sim.tolerances import SETTLE_EPS


@dataclass
class BillboardState:
    """Per-patch billboard arrays and their tufts on the model's device (module docstring of
    `grass_sim.kernels.billboard`): patches (P,) in the order of the stage's `PatchIndex`,
    tufts (P * T^2,) with tuft t of patch p at p * T^2 + ty * T + tx."""

    slope: wp.array
    """Drawn billboard slope (eq. 18), vec3 in units of the patch's mean rest height (rest
    (0, 0, 1)): the weighted mean of its tufts' directions."""
    height: wp.array
    """Mean rest height of the patch's blades, float32 [m]."""
    base: wp.array
    """Patch centre on the ground, vec3 map frame [m] (z = 0)."""
    tufts: int
    """Tufts per patch, T^2."""
    tuft_nodes: wp.array2d
    """(2, P * T^2) vec3 map frame [m]: row 0 each tuft's base (the
    mean root of its blades, z = 0), row 1 scratch."""
    tuft_len: wp.array
    """Tuft length: the mean rest tip height of its blades [m], float32."""
    weight: wp.array
    """Share of the patch's blades in each tuft, float32 (a patch's weights sum to 1)."""
    blade_tuft: wp.array
    """Tuft (0 .. T^2 - 1) of each local blade index of a patch, int32 (blades_per_patch,)."""
    tuft_dir: wp.array
    """Unit direction of each tuft, vec3 map frame (upright (0, 0, 1))."""
    tuft_shear: wp.array
    """Mean rest lean of each tuft's blades, vec3 (rest_dir's horizontal part over its height,
    z = 0): where the tuft meets a vehicle (`billboard.tuft_tip`)."""
    tuft_lodge: wp.array
    """Unit direction of each tuft's lodged rest pose (its spring-back target), vec3."""
    dir_switch: wp.array
    """tuft_dir when the patch last left blade level, vec3 (eq. 19)."""
    lodge_switch: wp.array
    """tuft_lodge when the patch last left blade level, vec3 (eq. 19)."""
    hit: wp.array
    """Tufts pressed (1) or reached by the propagation (2) this step, int32 scratch (0 between
    steps)."""
    tuft_force: wp.array
    """Contact force of the pressed tufts this step (eq. 7) [m/s], vec3 scratch (0 between)."""
    tuft_vehicle: wp.array
    """Vehicle that pressed each tuft this step, int32 scratch (read where hit == 1)."""
    tuft_load: wp.array
    """Each pressed tuft's (severity per unit ground pressure [1/Pa], |sin slip angle|), vec2
    scratch (`billboard.press_tufts`)."""
    moving: wp.array
    """Patches whose tufts changed this step, int32 (P,) scratch."""
    unsettled: np.ndarray
    """Host: billboard patches whose tufts still spring back, bool (P,)."""
    store: np.ndarray
    """The resident patch of every billboard patch, int32 (P,) (`PatchIndex.store`)."""
    synced_at: float = -math.inf
    """Simulation time [s] of the solver's recovery run the tufts last took their blades'
    re-erected lodges after (`sync_recovery`)."""
    recovering: np.ndarray | None = None
    """Host: billboard patches whose blades were recovering at that time, bool (P,)."""


def _tufts(model: GrassModel, per_edge: int) -> tuple[int, np.ndarray]:
    """(T, tuft of each local blade index): T = min(per_edge, blades per patch side); a
    blade's tuft is the sub-square of its planting slot (`FieldLayout`: local = ly side + lx)."""
    side = model.layout.side
    t = max(1, min(per_edge, side))
    local = np.arange(side * side)
    tx, ty = (local % side) * t // side, (local // side) * t // side
    return t, (ty * t + tx).astype(np.int32)


class PatchIndex:
    """The patch index of the billboards and the stage's masks: grid patches (py * patches_x
    + px, `FieldLayout`) on a wholly resident field, resident patches (`TilePool`, its
    capacity) on a lazily resident one. Masks and ids of the stage are over this index."""

    def __init__(self, model: GrassModel, lazy: bool):
        self.pool = model.pool
        self.layout = model.layout
        self.lazy = bool(lazy)
        """Whether the index is the resident patch (else the grid patch)."""
        self._grid_store = None if self.lazy else _store(model)
        self._centers: tuple | None = None

    @property
    def size(self) -> int:
        """Patches of the index: the pool's capacity (lazy), else the grid's."""
        return self.pool.capacity if self.lazy else self.layout.patch_count

    def store(self) -> np.ndarray:
        """(size,) int32: the resident patch of each index."""
        if self.lazy:
            return np.arange(self.pool.capacity, dtype=np.int32)
        return self._grid_store

    def live(self) -> np.ndarray:
        """(size,) bool: the indices of resident patches."""
        return self.pool.live() if self.lazy else np.ones(self.size, dtype=bool)

    def from_resident(self, values: np.ndarray) -> np.ndarray:
        """Per resident patch values (capacity,) over the index."""
        values = np.asarray(values)
        return values[:self.pool.capacity] if self.lazy else values[self._grid_store]

    def to_resident(self, mask: np.ndarray) -> np.ndarray:
        """A bool mask over the index as a (capacity,) mask of resident patches."""
        return np.asarray(mask, dtype=bool) if self.lazy else self.pool.from_grid(mask)

    def window_ids(self, x0: int, x1: int, y0: int, y1: int) -> np.ndarray:
        """(y1 - y0, x1 - x0) int: the index of each grid patch of the window (inside the
        field), -1 not resident."""
        if self.lazy:
            return self.pool.window(x0, x1, y0, y1).astype(np.int64)
        px = self.layout.patches[0]
        gy, gx = np.mgrid[y0:y1, x0:x1]
        return (gy * px + gx).astype(np.int64)

    def window_mask(self, window: tuple[int, int, int, int],
                    flags: np.ndarray | None = None) -> np.ndarray:
        """(size,) bool: the patches of a grid patch window (x0, x1, y0, y1) (those flagged
        True in a (y1 - y0, x1 - x0) `flags`, when given)."""
        x0, x1, y0, y1 = window
        if self.lazy:
            return self.pool.window_mask(x0, x1, y0, y1, flags)
        px, py = self.layout.patches
        mask = np.zeros((py, px), dtype=bool)
        mask[y0:y1, x0:x1] = True if flags is None else flags
        return mask.ravel()

    def window_all(self, window: tuple[int, int, int, int], flags: np.ndarray) -> bool:
        """Is `flags` ((size,) bool) True on every patch of the grid patch window (x0, x1, y0,
        y1) (`window_mask`'s patches)?"""
        if self.lazy:
            return not (self.window_mask(window) & ~flags).any()
        x0, x1, y0, y1 = window
        px, py = self.layout.patches
        return bool(flags.reshape(py, px)[y0:y1, x0:x1].all())

    def centers(self) -> np.ndarray:
        """(size, 2) float64: each patch's centre, map frame [m] (the float32 centres of
        `FieldLayout.patch_centers`); garbage where not resident."""
        key = (self.pool.version, self.pool.capacity)
        if self._centers is None or self._centers[0] != key:
            if self.lazy:
                c = _centers_of(self.pool.config, self.pool.patch_xy)
            else:
                c = self.layout.patch_centers().astype(np.float64)
            self._centers = (key, c)
        return self._centers[1]

    def dilate(self, mask: np.ndarray, r: int) -> np.ndarray:
        """mask grown by r patches along each axis (a square window)."""
        if self.lazy:
            return self.pool.dilate(mask, r)
        return _dilate(mask.reshape(self.layout.patches[::-1]), r).ravel()


def _near_in_windows(layout: FieldLayout, centers: np.ndarray,
                     controls: Sequence[VehicleControl], radius: float) -> np.ndarray:
    """`lod.near_vehicles` over the grid's patches ((P, 2) centres [m], grid order), each
    vehicle tested only on the patch window around [position - radius, position + radius]
    grown by a patch (a patch centre within the radius lies in it): the same sums and
    comparisons on the patches that can pass, not on every patch for every vehicle."""
    px, py = layout.patches
    near = np.zeros((py, px), dtype=bool)
    grid = centers.reshape(py, px, 2)
    r2 = radius ** 2
    grow = radius + layout.config.patch_size
    for c in controls:
        xy = c.position[:2]
        x0, x1, y0, y1 = layout.patch_range(xy - grow, xy + grow)
        if x0 < x1 and y0 < y1:
            near[y0:y1, x0:x1] |= ((grid[y0:y1, x0:x1] - xy) ** 2).sum(axis=-1) <= r2
    return near.ravel()


def _centers_of(field: FieldConfig, xy: np.ndarray) -> np.ndarray:
    """(k, 2) float64 centres [m] of the grid patches (px, py) `xy` (k, 2): the float32 values
    of `FieldLayout.patch_centers`, so that both indices see the same centres."""
    xy = np.asarray(xy, dtype=np.float64)
    ox, oy = field.origin
    ps = field.patch_size
    c = np.stack([ox + (xy[:, 0] + 0.5) * ps, oy + (xy[:, 1] + 0.5) * ps], axis=1)
    return c.astype(np.float32).astype(np.float64)


def _tuft_sums(blade_tuft: np.ndarray, tufts: int, values: np.ndarray) -> np.ndarray:
    """(p, tufts, k) float64: per patch the sum of `values` (p, blades per patch, k) over
    the blades of each tuft, added in blade order from 0 (what `einsum('jb,pbk->pjk')` of
    the 0/1 membership gave, bit for bit, at a tenth of its time: a lazily resident field
    computes this for every tile it plants). A loop over a patch's local blade slots (64),
    each one add over all patches."""
    out = np.zeros((values.shape[0], tufts, values.shape[2]))
    for b, j in enumerate(np.asarray(blade_tuft).tolist()):
        out[:, j] += values[:, b]
    return out


def _statics(model: GrassModel, store: np.ndarray, centers: np.ndarray, per_edge: int
             ) -> dict[str, np.ndarray]:
    """What the billboards of the resident patches `store` (patch centres `centers` (k, 2)
    [m]) keep and never change: mean rest heights, tufts' feet, lengths, shares and rest lean
    (`BillboardState`)."""
    layout = model.layout
    count, bpp = len(store), layout.blades_per_patch
    # Index the pool's arrays before converting them: a lazily resident field plants a tile
    # at a time, and converting every resident blade for it took ~0.1 s a tile on a 2 km field.
    rest = model.rest_tip_z.numpy().reshape(-1, bpp)[store].astype(np.float64)
    heights = rest.mean(axis=1)
    t, blade_tuft = _tufts(model, per_edge)
    tufts = t * t
    members = np.zeros((tufts, bpp))
    members[blade_tuft, np.arange(bpp)] = 1.0
    n = members.sum(axis=1)
    weight = np.tile(n / bpp, count)
    lengths = (rest @ members.T) / np.maximum(n, 1.0)
    lengths = np.where(n[None, :] > 0, lengths, heights[:, None]).ravel()
    r0 = model.rest_dir.numpy().reshape(-1, bpp, 3)[store].astype(np.float64)
    lean = r0[..., :2] / np.maximum(r0[..., 2:], 1e-6)
    shear = np.zeros((count, tufts, 3), np.float32)
    shear[..., :2] = _tuft_sums(blade_tuft, tufts, lean) / np.maximum(n, 1.0)[None, :, None]
    centers = np.asarray(centers, dtype=np.float64)
    roots = model.root.numpy()[:, :2].reshape(-1, bpp, 2)[store].astype(np.float64)
    feet = _tuft_sums(blade_tuft, tufts, roots) / np.maximum(n, 1.0)[None, :, None]
    j = np.arange(tufts)
    ps = model.config.patch_size
    offs = np.stack([((j % t) + 0.5) / t - 0.5, ((j // t) + 0.5) / t - 0.5], axis=1) * ps
    feet = np.where(n[None, :, None] > 0, feet, centers[:, None, :] + offs[None, :, :])
    nodes = np.zeros((count * tufts, 3), np.float32)
    nodes[:, :2] = feet.reshape(-1, 2)
    base = np.zeros((count, 3), np.float32)
    base[:, :2] = centers
    return {'height': heights.astype(np.float32), 'base': base, 'feet': nodes,
            'tuft_len': lengths.astype(np.float32), 'weight': weight.astype(np.float32),
            'tuft_shear': shear.reshape(-1, 3)}


def new_billboards(model: GrassModel, per_edge: int = 4,
                   index: PatchIndex | None = None) -> BillboardState:
    """Upright billboards (and tufts of `per_edge`^2 per patch) for every patch of `index`
    (default: every grid patch of a wholly resident field) that is resident; loads the
    billboard kernels."""
    index = index or PatchIndex(model, lazy=False)
    count = index.size
    store = index.store()
    live = np.flatnonzero(index.live())
    t, blade_tuft = _tufts(model, per_edge)
    tufts = t * t
    values = {'height': np.zeros(count, np.float32), 'base': np.zeros((count, 3), np.float32),
              'feet': np.zeros((count * tufts, 3), np.float32),
              'tuft_len': np.zeros(count * tufts, np.float32),
              'weight': np.zeros(count * tufts, np.float32),
              'tuft_shear': np.zeros((count * tufts, 3), np.float32)}
    if index.lazy:
        if live.size:
            got = _statics(model, store[live], index.centers()[live], per_edge)
            tl = (live[:, None] * tufts + np.arange(tufts)[None, :]).ravel()
            for key, v in got.items():
                values[key][tl if len(v) == live.size * tufts else live] = v
    else:
        values = _statics(model, store, index.centers(), per_edge)
    nodes = np.zeros((2, count * tufts, 3), np.float32)
    nodes[0] = values['feet']
    d = model.device
    wp.load_module('grass_sim.kernels.billboard', device=d)

    def up(k: int) -> wp.array:
        return wp.array(np.tile(np.float32([0.0, 0.0, 1.0]), (k, 1)), dtype=wp.vec3, device=d)

    return BillboardState(
        slope=up(count),
        height=wp.array(values['height'], dtype=wp.float32, device=d),
        base=wp.array(values['base'], dtype=wp.vec3, device=d), tufts=tufts,
        tuft_nodes=wp.array(nodes, dtype=wp.vec3, device=d),
        tuft_len=wp.array(values['tuft_len'], dtype=wp.float32, device=d),
        weight=wp.array(values['weight'], dtype=wp.float32, device=d),
        blade_tuft=wp.array(blade_tuft, dtype=wp.int32, device=d),
        tuft_dir=up(count * tufts), tuft_lodge=up(count * tufts),
        tuft_shear=wp.array(values['tuft_shear'], dtype=wp.vec3, device=d),
        dir_switch=up(count * tufts), lodge_switch=up(count * tufts),
        hit=wp.zeros(count * tufts, dtype=wp.int32, device=d),
        tuft_force=wp.zeros(count * tufts, dtype=wp.vec3, device=d),
        tuft_vehicle=wp.zeros(count * tufts, dtype=wp.int32, device=d),
        tuft_load=wp.zeros(count * tufts, dtype=wp.vec2, device=d),
        moving=wp.zeros(count, dtype=wp.int32, device=d),
        unsettled=np.zeros(count, dtype=bool), store=store,
        recovering=np.zeros(count, dtype=bool))


_PER_PATCH = ('slope', 'height', 'base', 'moving')
_PER_TUFT = ('tuft_len', 'weight', 'tuft_dir', 'tuft_shear', 'tuft_lodge', 'dir_switch',
             'lodge_switch', 'hit', 'tuft_force', 'tuft_vehicle', 'tuft_load')
_UPRIGHT = ('slope', 'tuft_dir', 'tuft_lodge', 'dir_switch', 'lodge_switch')


def grow_billboards(billboards: BillboardState, capacity: int, device: str) -> None:
    """Lengthen a lazily resident field's billboards to `capacity` patches (the pool grew),
    keeping the first ones; the new patches are upright with no blades."""
    bb = billboards
    old = bb.height.shape[0]
    if capacity <= old:
        return
    t = bb.tufts
    for names, k in ((_PER_PATCH, 1), (_PER_TUFT, t)):
        for name in names:
            a = getattr(bb, name)
            new = wp.zeros(capacity * k, dtype=a.dtype, device=device)
            if name in _UPRIGHT:
                new.fill_(wp.vec3(0.0, 0.0, 1.0))
            if old:
                wp.copy(new, a, count=old * k)
            setattr(bb, name, new)
    nodes = np.zeros((2, capacity * t, 3), np.float32)
    nodes[:, :old * t] = bb.tuft_nodes.numpy()
    bb.tuft_nodes = wp.array(nodes, dtype=wp.vec3, device=device)
    for name in ('unsettled', 'recovering'):
        a = np.zeros(capacity, dtype=bool)
        a[:old] = getattr(bb, name)
        setattr(bb, name, a)
    bb.store = np.arange(capacity, dtype=np.int32)


def _put(a: wp.array, offset: int, values: np.ndarray) -> None:
    """values written into a at element `offset` (a 1-D array, or row 0 of a 2-D one)."""
    if len(values) == 0:
        return
    src = wp.array(values, dtype=a.dtype, device=a.device)
    wp.copy(a, src, dest_offset=offset, count=len(values))


def plant_billboards(model: GrassModel, billboards: BillboardState, slot: Slot,
                     per_edge: int) -> None:
    """A lazily resident field's billboards of the tile just planted into `slot` (its
    resident patches [base, base + count)): their statics, upright tufts, not springing
    back."""
    bb, t = billboards, billboards.tufts
    ids = np.arange(slot.base, slot.base + slot.count)
    centers = _centers_of(model.config, model.pool.patch_xy[ids])
    got = _statics(model, ids.astype(np.int32), centers, per_edge)
    b0, n = slot.base, slot.count
    for name in ('height', 'base'):
        _put(getattr(bb, name), b0, got[name])
    for name in ('tuft_len', 'weight', 'tuft_shear'):
        _put(getattr(bb, name), b0 * t, got[name])
    _put(bb.tuft_nodes, b0 * t, got['feet'])         # row 0 of (2, P T^2): its first P T^2
    up = np.tile(np.float32([0.0, 0.0, 1.0]), (n * t, 1))
    _put(bb.slope, b0, up[:n])
    for name in _UPRIGHT[1:]:
        _put(getattr(bb, name), b0 * t, up)
    bb.hit[b0 * t:(b0 + n) * t].zero_()
    bb.tuft_force[b0 * t:(b0 + n) * t].zero_()
    bb.unsettled[b0:b0 + n] = False
    bb.recovering[b0:b0 + n] = False


def reset_billboards(billboards: BillboardState) -> None:
    """Every billboard and tuft back upright, none springing back."""
    for a in (billboards.slope, billboards.tuft_dir, billboards.tuft_lodge,
              billboards.dir_switch, billboards.lodge_switch):
        a.assign(np.tile(np.float32([0.0, 0.0, 1.0]), (a.shape[0], 1)))
    billboards.hit.zero_()
    billboards.tuft_force.zero_()
    billboards.unsettled[:] = False
    billboards.synced_at = -math.inf
    billboards.recovering[:] = False


def _tuft_area(model: GrassModel, billboards: BillboardState) -> float:
    """Ground area of one tuft [m^2]: its patch's area over the tufts (the blades' area per
    blade, `cell_size^2 / blades_per_cell`, times blades per patch)."""
    field = model.config
    return (field.cell_size ** 2 / field.blades_per_cell * model.layout.blades_per_patch
            / billboards.tufts)


def _ids(ids: np.ndarray, device: str) -> wp.array:
    return wp.array(ids.astype(np.int32), dtype=wp.int32, device=device)


def _store(model: GrassModel) -> np.ndarray:
    """(patches_y * patches_x,) int32: the resident patch of every grid patch of a wholly
    resident field (its billboards are indexed by grid patch, the blades by resident patch;
    a lazily resident field's billboards are indexed by resident patch, `PatchIndex`)."""
    store = model.pool.resident_of_grid()
    if (store < 0).any():
        raise RuntimeError('billboards by grid patch need the whole field resident')
    return store


def to_billboard(model: GrassModel, state: GrassState, billboards: BillboardState,
                 ids: np.ndarray) -> None:
    """Eqs. 15-18: the listed patches' tufts (and their switch copies) from their blades, and
    the drawn slope from the tufts (blades left as they are)."""
    d, bb = model.device, billboards
    listed = _ids(ids, d)
    wp.launch(blades_to_tufts, dim=ids.size * bb.tufts,
              inputs=[listed, _ids(bb.store[ids], d), model.layout.blades_per_patch,
                      model.layout.side,
                      math.isqrt(bb.tufts), state.nodes, model.segments, model.rest_tip_z,
                      model.rest_dir, state.lodge, bb.tuft_dir, bb.tuft_lodge, bb.dir_switch,
                      bb.lodge_switch],
              device=d)
    wp.launch(tuft_slopes, dim=ids.size, inputs=[listed, bb.tufts, bb.weight, bb.tuft_dir,
                                                 bb.slope], device=d)


def to_blades(model: GrassModel, state: GrassState, billboards: BillboardState,
              ids: np.ndarray, clearance: float) -> None:
    """Eq. 19: the listed patches' blades follow their tufts' change since they left blade
    level (writes `state.nodes` and `state.lodge` of those blades).

    Args:
        clearance: Lowest height of a blade vertex over the ground [m].
    """
    bpp, bb = model.layout.blades_per_patch, billboards
    wp.launch(tufts_to_blades, dim=ids.size * bpp,
              inputs=[_ids(ids, model.device), _ids(bb.store[ids], model.device), bpp,
                      bb.tufts, bb.blade_tuft, state.nodes,
                      model.segments, model.length, model.rest_tip_z, state.lodge,
                      bb.tuft_dir, bb.tuft_lodge, bb.dir_switch, bb.lodge_switch, clearance],
              device=model.device)


def vehicle_boxes(model: GrassModel, control: VehicleControl, depth: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The vehicle's OBB-tree cut at `depth`, map frame: centres [m], axes (rows), halves [m]."""
    center, axes, half = _cut_boxes(model.vehicles[control.index].tree, depth)
    rot = control.rotation
    return center @ rot.T + control.position, axes @ rot.T, half


_CUTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""Per OBB tree, its cuts by depth (`_cut_boxes`); a tree's entry goes with the tree."""


def _cut_boxes(tree, depth: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tree's cut at `depth` (vehicle frame, float64): centres [m], axes, halves [m];
    kept per tree (static: a step poses it, `vehicle_boxes`)."""
    cuts = _CUTS.setdefault(tree, {})
    boxes = cuts.get(depth)
    if boxes is None:
        nodes = tree.cut(depth)
        boxes = cuts[depth] = (tree.center[nodes].astype(np.float64),
                               tree.axes[nodes].astype(np.float64),
                               tree.half[nodes].astype(np.float64))
    return boxes


def reach_windows(model: GrassModel, control: VehicleControl) -> list[tuple[int, int, int, int]]:
    """The grid patch windows (x0, x1, y0, y1), none empty, of the patches whose tufts may meet
    the vehicle: its root box's map-frame AABB widened by the longest blade [m]; none if the
    box is above the grass."""
    reach = model.max_length
    center, axes, half = vehicle_boxes(model, control, 0)
    ext = (np.abs(axes) * half[:, :, None]).sum(axis=1)
    lo, hi = center - ext, center + ext
    out = []
    for a, b in zip(lo, hi):
        if a[2] <= reach and b[2] >= 0.0:
            window = model.layout.patch_range(a[:2] - reach, b[:2] + reach)
            if window[0] < window[1] and window[2] < window[3]:
                out.append(window)
    return out


def reach_mask(model: GrassModel, control: VehicleControl,
               index: PatchIndex | None = None) -> np.ndarray:
    """(index.size,) bool over the patch index (default the grid's, `PatchIndex`): the
    patches of `reach_windows`."""
    index = index or PatchIndex(model, lazy=False)
    mask = np.zeros(index.size, dtype=bool)
    for window in reach_windows(model, control):
        mask |= index.window_mask(window)
    return mask




class TuftContact:
    """What the tufts' contact test needs per vehicle: the vehicles' OBB trees placed in the
    map frame for this step (the model's static tree arrays with their own placed copies, so
    the solver's are left alone) and a control array (`core.control.control_row`)."""

    def __init__(self, model: GrassModel):
        d = model.device
        self.trees = []
        for veh in model.vehicles:
            src, tree = veh.arrays, ObbTreeArrays()
            for name in ('vehicle_center', 'vehicle_axes', 'vehicle_eqn', 'half', 'left',
                         'right', 'depth', 'children_inside', 'mesh'):
                setattr(tree, name, getattr(src, name))
            n = src.half.shape[0]
            tree.center = wp.zeros(n, dtype=wp.vec3, device=d)
            tree.axes = wp.zeros(n, dtype=wp.mat33, device=d)
            tree.eqn = wp.zeros(n, dtype=wp.vec3, device=d)
            tree.lo = wp.zeros(n, dtype=wp.vec3, device=d)
            tree.hi = wp.zeros(n, dtype=wp.vec3, device=d)
            self.trees.append(tree)
        self._trees = [veh.tree for veh in model.vehicles]
        self._terminal: dict[tuple, list[wp.array]] = {}
        self.rows = np.zeros((len(model.vehicles) + 1, CONTROL_WIDTH), np.float32)
        self.control = wp.zeros(self.rows.shape, dtype=wp.float32, device=d)
        self.device = d
        # The tufts' lodging severity, as the solver's blades take it (`kernels.recovery`):
        # per vehicle (mass [kg], tracked, floor area [m^2]) and this step's pressed tufts.
        self.vehicle_load = wp.array(
            [(m.mass_kg, float(m.tracked),
              CONTACT_FLOOR * float((m.hi[0] - m.lo[0]) * (m.hi[1] - m.lo[1])))
             for m in model.vehicles] or [(1.0, 0.0, 1.0)], dtype=wp.vec3, device=d)
        self.hit_count = wp.zeros(len(model.vehicles) + 1, dtype=wp.int32, device=d)
        # The meshes' inside test of `penetration.press_out`, as the solver takes it.
        v = model.vehicles
        self.mesh_ids = wp.array([m.mesh.id for m in v] or [0], dtype=wp.uint64, device=d)
        self.mesh_lo = wp.array([m.lo for m in v] or [[0, 0, 0]], dtype=wp.vec3, device=d)
        self.mesh_hi = wp.array([m.hi for m in v] or [[0, 0, 0]], dtype=wp.vec3, device=d)
        self.floors = vehicle_floors([m.triangles for m in v], d)
        self._profiles: dict = {}

    def recovery_params(self, config: SolverConfig) -> RecoveryParams:
        """The solver's recovery profile as the kernels take it (kept per profile)."""
        params = self._profiles.get(config.recovery)
        if params is None:
            params = RecoveryParams()
            for key, value in config.recovery.kernel_values().items():
                setattr(params, key, float(value))
            self._profiles[config.recovery] = params
        return params

    def use_precision(self, config: SolverConfig) -> None:
        """Give the trees the terminal flags of the solver's precision (`descent_terminal`:
        where a blade's descent stops), so a tuft meets what a blade segment would; kept per
        (precision, precision_size)."""
        key = (config.precision, config.precision_size)
        flags = self._terminal.get(key)
        if flags is None:
            flags = self._terminal[key] = [
                wp.array(descent_terminal(t, config.precision, config.precision_size)
                         .astype(np.int32), dtype=wp.int32, device=self.device)
                for t in self._trees]
        for tree, f in zip(self.trees, flags):
            tree.terminal = f

    def place(self, controls: Sequence[VehicleControl]) -> None:
        """This step's control rows, and each listed vehicle's tree in the map frame."""
        self.rows[:] = 0.0
        for c in controls:
            self.rows[c.index] = control_row(c)
        self.control.assign(self.rows)
        for c in controls:
            tree = self.trees[c.index]
            wp.launch(place_boxes, dim=tree.half.shape[0], inputs=[tree, self.control, c.index],
                      device=self.device)


def generations(config: SolverConfig, speeds: Sequence[float]) -> int:
    """Generations the propagated force can live, as the solver counts them (att^(g-1) F_max
    > L, at most max_generations; `SolverTrample.generations`)."""
    f_max = float(sum(speeds))
    att, life = config.attenuation, config.life_threshold
    if config.max_generations == 0 or att == 0.0 or f_max <= life:
        return 0
    if att >= 1.0 or life == 0.0:
        return config.max_generations
    g = math.ceil(math.log(life / f_max) / math.log(att))
    return int(min(config.max_generations, max(1, g)))


def tip_weight(config: SolverConfig) -> float:
    """P(1) of eq. 12: the share of eq. 10's base offset a blade's tip moves by."""
    return config.weight_m / 6.0 + config.weight_a + config.weight_b + config.weight_c


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    """mask grown by r patches along each axis (a square window), bool."""
    out = mask.copy()
    for _ in range(r):
        grown = out.copy()
        grown[1:] |= out[:-1]
        grown[:-1] |= out[1:]
        wide = grown.copy()
        wide[:, 1:] |= grown[:, :-1]
        wide[:, :-1] |= grown[:, 1:]
        out = wide
    return out


def _propagate(model: GrassModel, state: GrassState, billboards: BillboardState, jobs: list,
               billboard: np.ndarray, listed: np.ndarray, config: SolverConfig,
               recovery: RecoveryParams, index: PatchIndex) -> None:
    """The pressed tufts' force spread over the tuft grid (`billboard.push_tufts`) to the
    billboard patches within reach of the pressed ones; adds those to `listed`."""
    g = generations(config, [math.hypot(*c.velocity[:2].tolist()) for c, _ in jobs])
    if g == 0:
        return
    bb, layout = billboards, model.layout
    t = math.isqrt(bb.tufts)
    ratio = layout.side / t                       # blade steps per tuft step
    pressed = np.zeros(index.size, dtype=bool)
    for _, ids in jobs:
        pressed[ids] = True
    grown = index.dilate(pressed, math.ceil(g / layout.side))
    ids = np.flatnonzero(grown & billboard)
    if ids.size == 0:
        return
    listed[ids] = True
    cfg = config
    tip = tip_weight(cfg)
    wp.launch(push_tufts, dim=ids.size * bb.tufts, inputs=[
        _ids(ids, model.device), t, layout.patches[0], layout.patches[1],
        int(math.floor(g / ratio)), float(ratio), float(g), cfg.attenuation,
        cfg.life_threshold, cfg.bend_gain, tip, cfg.ground_clearance, bb.tuft_len,
        bb.tuft_dir, bb.tuft_nodes, bb.hit, bb.tuft_force, _ids(bb.store[ids], model.device),
        layout.blades_per_patch, layout.side, model.stiffness, slow_of(state),
        recovery, kernel_time(state), int(not index.lazy), model.tables.patch_xy,
        model.pool.ppt, model.pool.tiles_x, model.tables.tile_base], device=model.device)


def sync_recovery(model: GrassModel, state: GrassState, billboards: BillboardState,
                  billboard: np.ndarray) -> None:
    """Re-erection at billboard level: the tufts of billboard patches (`billboard`, bool per
    grid patch) whose blades recover (or did at the last sync) take their blades' lodges again
    (`billboard.sync_tuft_lodges`; the solver's `recover` raises those by the closed-form
    curve at any level) and spring back to them: once after each time the solver's recovery
    ran (every `update_interval_s` of simulation time, and every time warp,
    `Simulation.advance`; its time is kept on the state's solver cache)."""
    bb = billboards
    ran = getattr(state.solver_cache, 'recovered_at', -math.inf)
    if ran == bb.synced_at:
        return
    bb.synced_at = ran
    recovering = state.recovering.numpy()[bb.store] != 0
    ids = np.flatnonzero((recovering | bb.recovering) & billboard)
    bb.recovering = recovering
    if ids.size == 0:
        return
    d, layout = model.device, model.layout
    wp.launch(sync_tuft_lodges, dim=ids.size * bb.tufts, inputs=[
        _ids(ids, d), _ids(bb.store[ids], d), layout.blades_per_patch, layout.side,
        math.isqrt(bb.tufts), model.rest_dir, state.lodge, bb.tuft_lodge, bb.lodge_switch],
        device=d)
    bb.unsettled[ids] = True


def billboard_step(model: GrassModel, state: GrassState, billboards: BillboardState,
                   contact: TuftContact, blade_level: np.ndarray,
                   controls: Sequence[VehicleControl], config: SolverConfig,
                   dt: float, index: PatchIndex | None = None) -> None:
    """Re-erection (`sync_recovery`), eq. 14 as a blade's contact, then lodging and
    spring-back, for every billboard patch (not at `blade_level`) a vehicle may reach or
    whose tufts still spring back (writes the tufts, `billboards.slope`, `state.patch_flat`
    of those patches and the slow state and lodges of the pressed tufts' blades).

    Args:
        blade_level: bool over `index` (any shape), the patches simulated as blades this
            step.
        config: The solver's precision, eqn_min, spring_tau, plasticity and ground clearance.
        dt: Step [s] (`state.time` is the time at its end).
        index: The billboards' patch index (default the grid's, `PatchIndex`); patches not
            resident are no billboards to simulate (grass at rest).
    """
    bb, d, layout = billboards, model.device, model.layout
    index = index or PatchIndex(model, lazy=False)
    billboard = ~np.asarray(blade_level).ravel()
    if index.lazy:
        billboard &= index.live()
    sync_recovery(model, state, bb, billboard)
    slow, now = slow_of(state), kernel_time(state)
    jobs = []
    for c in controls:
        ids = np.flatnonzero(reach_mask(model, c, index) & billboard)
        if ids.size:
            jobs.append((c, ids))
    listed = bb.unsettled & billboard
    if jobs:
        contact.use_precision(config)
        contact.place([c for c, _ in jobs])
        exact = int(config.precision >= EXACT_DEPTH)
        contact.hit_count.zero_()
        for c, ids in jobs:
            listed[ids] = True
            wp.launch(press_tufts, dim=ids.size * bb.tufts, inputs=[
                _ids(ids, d), _ids(bb.store[ids], d), bb.tufts, layout.blades_per_patch,
                layout.side, bb.tuft_len, bb.tuft_dir, bb.tuft_shear, bb.tuft_nodes,
                contact.control, c.index, contact.trees[c.index], exact, config.eqn_min,
                config.ground_clearance, bb.hit, bb.tuft_force, contact.recovery_params(config),
                contact.vehicle_load, bb.tuft_vehicle, bb.tuft_load, contact.hit_count,
                config.bend_gain, tip_weight(config), model.stiffness, slow, now,
                len(model.vehicles), contact.mesh_ids, contact.mesh_lo, contact.mesh_hi,
                1.5 * model.max_length, contact.floors], device=d)
        _propagate(model, state, billboards, jobs, billboard, listed, config,
                   contact.recovery_params(config), index)
    ids = np.flatnonzero(listed)
    if ids.size == 0:
        return
    alpha = 1.0 - math.exp(-dt / config.spring_tau)
    wp.launch(settle_tufts, dim=ids.size, inputs=[
        _ids(ids, d), _ids(bb.store[ids], d), bb.tufts, layout.blades_per_patch, layout.side,
        bb.tuft_len, bb.weight, bb.tuft_dir, bb.tuft_lodge, bb.lodge_switch, bb.hit,
        bb.tuft_force, alpha, config.plasticity, SETTLE_EPS, bb.slope, state.patch_flat,
        bb.moving, contact.recovery_params(config), contact.vehicle_load, bb.tuft_vehicle,
        bb.tuft_load, contact.hit_count, _tuft_area(model, bb), model.rest_dir, state.lodge,
        slow, now, state.nodes, model.segments, model.length,
        model.rest_tip_z, bb.dir_switch, config.ground_clearance, contact.control[0], 0],
        device=d)
    bb.unsettled[ids] = bb.moving.numpy()[ids] != 0


# -- the stage -------------------------------------------------------------------------------

class LodStage:
    """The level-of-detail stage of a step: its viewpoint, blade-level mask and billboards.

    Per step the simulation calls `plan`, `begin` (before the solver) and `finish` (after it);
    these write only the state they are handed and the stage's own arrays. Masks and patch
    ids are over `index` (grid patches, or resident patches on a lazily resident field).
    """

    def __init__(self, model: GrassModel, config: LodConfig, lazy: bool = False):
        """Allocate the billboards of `model`'s field (of its resident patches when `lazy`:
        the field is lazily resident); viewpoint at the field centre."""
        if not isinstance(config, LodConfig):
            raise ParameterError('lod must be a LodConfig')
        self.config = config
        self.field = model.config
        self.index = PatchIndex(model, lazy)
        """The patch index of the billboards and masks (`PatchIndex`)."""
        self.windowed = self.index.lazy and model.layout.patch_count > LEVELS_WINDOW_FROM
        """Whether the levels cover the cells drawn around the viewpoint only
        (`PatchLevels.cells`), not the whole field."""
        self._shape = model.layout.patches[::-1]
        self.billboards = new_billboards(model, config.billboard_tufts, self.index)
        """Per-patch billboard arrays and their tufts (`BillboardState`)."""
        self._contact = TuftContact(model)
        self._blade = self.index.live().copy()
        self._before = np.zeros(self.index.size, dtype=bool)
        self._planned = False
        self._levels: PatchLevels | None = None
        self._window: tuple[int, int, int, int] = (0, 0, 0, 0)
        self.viewpoint = tuple(float(c) for c in model.config.center) + (0.0,)
        """(x [m], y [m], yaw [rad]) in the map frame."""
        self.draw_order = np.random.default_rng(model.config.seed).permutation(
            model.layout.blades_per_patch).astype(np.int32)
        """A fixed order of a patch's local blade indices: draw its first K (eq. 3), spread
        over the patch."""
        self._area: tuple | None = None
        """(billboards, their `_tuft_area`), see `_tuft_area`."""
        self._device: DeviceLevels | None = None
        """The flags on the device, for the device-resident step (`begin_resident`); None
        until its first step."""
        self._bits_of: tuple | None = None      # (levels, level 0 and band bits over index)
        self._window_ids: tuple | None = None   # ((pool version, window), its index ids)
        self._boxes: tuple | None = None        # ((pool version, capacity), `_slot_boxes`)

    # -- the flags on the host or on the device -------------------------------------------------

    def _pull(self) -> None:
        """Bring the flags the device-resident steps left on the device (`begin_resident`) to
        the host arrays (blade level, unsettled before the solver, billboards springing back),
        before anything reads or writes those; the device takes them again at its next step."""
        dev = self._device
        if dev is None or not dev.host_stale:
            return
        self._blade, self._before, self.billboards.unsettled = dev.pull()

    def _host_writes(self) -> None:
        """The host arrays are about to change (`_pull` first): the device takes them at its
        next step."""
        self._pull()
        if self._device is not None:
            self._device.device_stale = True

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
        """Drawn levels for the current viewpoint (cached until it moves): of the whole field,
        or of the cells drawn around the viewpoint when `windowed` (`PatchLevels.cells`)."""
        if self._levels is None:
            p = self.field.patches_per_cell
            if self.windowed:
                cells = drawn_cells(self.field, self.config, *self.viewpoint[:2])
                levels = dataclasses.replace(
                    compute_levels(self.field, self.config, *self.viewpoint, cells=cells),
                    cells=cells)
            else:
                cx, cy = self.field.cells
                cells = (0, cx, 0, cy)
                levels = compute_levels(self.field, self.config, *self.viewpoint)
            self._window = (cells[0] * p, cells[1] * p, cells[2] * p, cells[3] * p)
            self._levels = levels
        return self._levels

    def patch_levels(self) -> PatchLevels:
        """`levels()` plus the billboard slopes and the blade-level mask of the last step (a
        patch not resident: upright, not simulated)."""
        self._pull()
        levels = self.levels()
        slope_all = self.billboards.slope.numpy()
        if not self.index.lazy:
            slope = slope_all.reshape(self._shape + (3,)).astype(np.float32)
            return dataclasses.replace(levels, slope=slope,
                                       simulated=self._blade.reshape(self._shape).copy())
        key = (self.index.pool.version, self._window)
        if self._window_ids is None or self._window_ids[0] != key:
            self._window_ids = (key, self.index.window_ids(*self._window))
        ids = self._window_ids[1]
        # One gather each, a patch not resident (-1) taking the appended last row: upright,
        # not simulated (a step's snapshot does this over the whole window).
        upright = np.float32([[0.0, 0.0, 1.0]])
        slope = np.concatenate([np.asarray(slope_all, np.float32).reshape(-1, 3), upright])[ids]
        simulated = np.append(self._blade[:slope_all.shape[0]], False)[ids]
        return dataclasses.replace(levels, slope=slope, simulated=simulated)

    def reset(self) -> None:
        """Billboards upright, every resident patch back at blade level (after the state's
        reset)."""
        reset_billboards(self.billboards)
        self._blade = self.index.live().copy()
        self._planned = False
        if self._device is not None:
            self._device.host_stale, self._device.device_stale = False, True

    # -- residency (a lazily resident field) ---------------------------------------------------

    def blade_windows(self, controls: Sequence[VehicleControl]) -> list[tuple[int, int, int, int]]:
        """Grid patch windows (x0, x1, y0, y1) whose tiles the blade level may need this step:
        around the viewpoint out to `billboard_far` (the drawn level 0) and, with
        `blades_near_vehicles`, around each vehicle out to `vehicle_radius` (map frame)."""
        layout, cfg = self.index.layout, self.config
        out = []
        x, y = self.viewpoint[:2]
        r = cfg.billboard_far
        out.append(layout.patch_range(np.array([x - r, y - r]), np.array([x + r, y + r])))
        if cfg.blades_near_vehicles:
            r = cfg.vehicle_radius
            for c in controls:
                p = c.position[:2]
                out.append(layout.patch_range(p - r, p + r))
        return [w for w in out if w[0] < w[1] and w[2] < w[3]]

    def planted(self, model: GrassModel, state: GrassState, slots: Sequence[Slot]) -> None:
        """Tiles were just planted into `slots` (at rest) of a lazily resident field: the
        billboards follow the pool's capacity, the new patches get their billboards and start
        at blade level before the first plan (as a wholly resident field starts), else as
        billboards of their blades at rest (eqs. 15-18: where they have been on the wholly
        resident field since its first step, untouched)."""
        if not self.index.lazy or not slots:
            return
        self._host_writes()
        cap = self.index.size
        grow_billboards(self.billboards, cap, model.device)
        for name in ('_blade', '_before'):
            a = np.zeros(cap, dtype=bool)
            old = getattr(self, name)
            a[:old.size] = old[:cap]
            setattr(self, name, a)
        ids = []
        for slot in slots:
            plant_billboards(model, self.billboards, slot, self.config.billboard_tufts)
            ids.append(np.arange(slot.base, slot.base + slot.count))
        new = np.concatenate(ids)
        self._blade[new] = not self._planned
        if self._planned:
            to_billboard(model, state, self.billboards, new)

    def released(self, slots: Sequence[Slot]) -> None:
        """Tiles of a lazily resident field left storage (`slots`): their patches are no
        billboards any more (not at blade level, nothing springing back)."""
        self._host_writes()
        for slot in slots:
            r = slice(slot.base, slot.base + slot.count)
            self._blade[r] = False
            self.billboards.unsettled[r] = False
            self.billboards.recovering[r] = False

    def unsettled_resident(self) -> np.ndarray:
        """(capacity,) bool: resident patches whose billboard still springs back (their tile
        must stay resident)."""
        self._pull()
        return self.index.to_resident(self.billboards.unsettled)

    # -- the step ------------------------------------------------------------------------------

    def plan(self, controls: Sequence[VehicleControl], unsettled: np.ndarray) -> LodPlan:
        """One step's plan for the current viewpoint and the last step's blade level (as
        `lod.plan_levels`, over `index`: `blade_level` (index.size,) bool, `leave` and `enter`
        indices; `unsettled`: the state's, per resident patch). Blade level is the drawn level
        0 and, with `blades_near_vehicles`, every patch within `vehicle_radius` of a vehicle
        and every unsettled patch; a patch not resident is none of these (grass at rest, not
        near a vehicle: `blade_windows` made those resident)."""
        self._pull()
        levels = self.levels()
        index, cfg = self.index, self.config
        blade = index.window_mask(self._window, levels.level == 0)
        if cfg.blades_near_vehicles:
            blade |= self._near_vehicles(controls) | index.from_resident(unsettled)
        previous = self._blade
        self._planned = True
        return LodPlan(levels, blade, np.flatnonzero(previous & ~blade),
                       np.flatnonzero(~previous & blade))

    def _near_vehicles(self, controls: Sequence[VehicleControl]) -> np.ndarray:
        """(index.size,) bool: the patches within `vehicle_radius` of a vehicle
        (`lod.near_vehicles`; on a lazily resident field only resident patches). On a lazily
        resident field the test runs on the storage blocks whose patch centres' bounding box
        comes within the radius (plus a micrometre) of a vehicle: the same test on the patches
        that can pass it, not on every resident patch for every vehicle (ten vehicles over a
        2 km field's resident tiles took about 30 ms a step)."""
        index, r = self.index, self.config.vehicle_radius
        centers = index.centers()
        if not index.lazy:
            return _near_in_windows(index.layout, centers, controls, r)
        near = np.zeros(len(centers), dtype=bool)
        boxes = self._slot_boxes(centers)
        reach = r + 1e-6
        for c in controls:
            x, y = float(c.position[0]), float(c.position[1])
            hit = np.flatnonzero((boxes[:, 2] <= x + reach) & (boxes[:, 3] >= x - reach)
                                 & (boxes[:, 4] <= y + reach) & (boxes[:, 5] >= y - reach))
            for base, count in boxes[hit, :2].astype(np.int64).tolist():
                part = slice(base, base + count)
                near[part] |= near_vehicles(centers[part], [c], r)
        return near & index.live()

    def _slot_boxes(self, centers: np.ndarray) -> np.ndarray:
        """(k, 6) float64 per resident storage block: base, count and the bounding box
        (x0, x1, y0, y1) of its patch centres [m], kept per pool version and capacity."""
        pool = self.index.pool
        key = (pool.version, pool.capacity)
        if self._boxes is None or self._boxes[0] != key:
            rows = []
            for slot in pool.slots:
                if slot.tile >= 0 and slot.count:
                    c = centers[slot.base:slot.base + slot.count]
                    rows.append((slot.base, slot.count, c[:, 0].min(), c[:, 0].max(),
                                 c[:, 1].min(), c[:, 1].max()))
            self._boxes = (key, np.array(rows, dtype=np.float64).reshape(-1, 6))
        return self._boxes[1]

    def to_resident(self, mask: np.ndarray) -> np.ndarray:
        """A mask over `index` as a (capacity,) mask of resident patches (what the solver
        takes as its blade level)."""
        return self.index.to_resident(mask)

    def begin(self, plan: LodPlan, model: GrassModel, state: GrassState,
              clearance: float) -> None:
        """Before the solver: the switches of `plan` (eqs. 15-19) on `state`; billboard
        patches are frozen as blades (not unsettled), patches coming back resume (unsettled).

        Args:
            clearance: Lowest height of a blade vertex over the ground [m].
        """
        self._host_writes()
        bb = self.billboards
        store = bb.store                          # index -> resident patch
        if plan.leave.size:
            to_billboard(model, state, bb, plan.leave)
            # a patch left springing back goes on springing back as a billboard
            bb.unsettled[plan.leave] = state.unsettled[store[plan.leave]]
        if plan.enter.size:
            to_blades(model, state, bb, plan.enter, clearance)
            bb.unsettled[plan.enter] = False
            state.unsettled[store[plan.enter]] = True   # the solver sums their patch_flat again
        self._blade = np.asarray(plan.blade_level, dtype=bool).ravel()
        state.unsettled[store[~self._blade]] = False
        self._before = state.unsettled[store]

    def finish(self, plan: LodPlan, model: GrassModel, state: GrassState,
               controls: Sequence[VehicleControl], config: SolverConfig, dt: float) -> None:
        """After the solver (and `state.patch_flat` brought up to date): the billboards' contact,
        lodging and spring-back (`billboard_step`), eqs. 15-18 on drawn blade patches that moved
        (their billboard follows them).

        Args:
            config: The solver's configuration (precision, spring_tau, plasticity, clearance).
            dt: Step [s].
        """
        self._host_writes()
        blade = np.asarray(plan.blade_level, dtype=bool).ravel()
        billboard_step(model, state, self.billboards, self._contact, blade,
                       controls, config, dt, self.index)
        unsettled = state.unsettled[self.billboards.store]
        moved = (self._before | unsettled) & blade
        moved &= self.index.window_mask(self._window, plan.levels.billboard_alpha > 0.0)
        if moved.any():
            to_billboard(model, state, self.billboards, np.flatnonzero(moved))

    # -- the step on the device (`grass_sim.core.lod_device`) ------------------------------------

    def _host_bits(self, controls: Sequence[VehicleControl]) -> np.ndarray:
        """(index.size,) int32: `HOST_BLADE` where the plan puts a patch at blade level from
        the viewpoint and the poses alone (the drawn level 0, and with `blades_near_vehicles`
        the patches near a vehicle: `plan` without the unsettled ones), `HOST_BAND` where its
        billboard is drawn (`finish`'s band)."""
        levels = self.levels()
        index, cfg = self.index, self.config
        key = (index.pool.version, index.size)
        if self._bits_of is None or self._bits_of[0][0] is not levels \
                or self._bits_of[0][1:] != key:
            key = (levels, *key)
            level0 = index.window_mask(self._window, levels.level == 0)
            band = index.window_mask(self._window, levels.billboard_alpha > 0.0)
            self._bits_of = (key, np.where(level0, HOST_BLADE, 0).astype(np.int32)
                             | np.where(band, HOST_BAND, 0).astype(np.int32))
        bits = self._bits_of[1]
        if cfg.blades_near_vehicles and len(controls):
            near = self._near_vehicles(controls)
            bits = bits | np.where(near, HOST_BLADE, 0).astype(np.int32)
        return bits

    def begin_resident(self, controls: Sequence[VehicleControl], model: GrassModel,
                       state: GrassState, clearance: float) -> wp.array:
        """`plan` and `begin` for the device-resident step, with no host round trip
        (`grass_sim.core.lod_device`): the host-known part of the blade level goes up when it
        changed, the device plans the blade level (adding the patches still moving,
        `GrassState.unsettled_dev`), lists the switches and runs them (eqs. 15-19) over the
        lists' capacity.

        Args:
            controls: The step's vehicles (map frame).
            clearance: Lowest height of a blade vertex over the ground [m].

        Returns:
            The solver's blade-level mask: (patch_count,) int32 on the device, written by the
            device (the same array from step to step while the storage does not grow).
        """
        dev = self._device
        if dev is None:
            wp.load_module('grass_sim.kernels.lod_lists', device=model.device)
            dev = self._device = DeviceLevels(model.device)
        if dev.size != self.billboards.store.size or dev.capacity != model.patch_count:
            self._pull()                # the storage grew: the flags go up again, resized
        if dev.ensure(self.billboards.store, model.patch_count) or dev.device_stale:
            dev.push(self._blade, self._before, self.billboards.unsettled,
                     self.billboards.store)
        dev.upload_bits(self._host_bits(controls))
        bb, layout, n = self.billboards, model.layout, dev.size
        launch = dev.batch()
        launch.fill(dev.lists, -1)
        launch.fill(dev.counts, 0)
        if n:
            launch(plan_blade_level, 'plan', n, [
                dev.store, dev.bits, int(self.config.blades_near_vehicles),
                state.unsettled_dev, dev.blade, dev.level, dev.before, dev.bb_unsettled,
                dev.counts, dev.lists])
            self._to_billboard_listed(model, state, LEAVE, launch)
            launch(tufts_to_blades, 'enter', n * layout.blades_per_patch, [
                dev.row(ENTER), dev.row(ENTER, True), layout.blades_per_patch, bb.tufts,
                bb.blade_tuft, state.nodes, model.segments, model.length, model.rest_tip_z,
                state.lodge, bb.tuft_dir, bb.tuft_lodge, bb.dir_switch, bb.lodge_switch,
                clearance])
        launch.run()
        self._planned = True
        dev.host_stale = True
        return dev.level

    def _to_billboard_listed(self, model: GrassModel, state: GrassState, slot: int,
                             launch: LaunchBatch) -> None:
        """`to_billboard` over device list `slot` (its capacity, idle past its length)."""
        dev, bb, layout = self._device, self.billboards, model.layout
        launch(blades_to_tufts, _TUFTS_SLOTS[slot], dev.size * bb.tufts, [
            dev.row(slot), dev.row(slot, True), layout.blades_per_patch, layout.side,
            math.isqrt(bb.tufts), state.nodes, model.segments, model.rest_tip_z,
            model.rest_dir, state.lodge, bb.tuft_dir, bb.tuft_lodge, bb.dir_switch,
            bb.lodge_switch])
        launch(tuft_slopes, _SLOPES_SLOTS[slot], dev.size,
               [dev.row(slot), bb.tufts, bb.weight, bb.tuft_dir, bb.slope])

    def _needs_host_finish(self, model: GrassModel, state: GrassState,
                           controls: Sequence[VehicleControl]) -> bool:
        """Whether this step's `finish` needs the host (`grass_sim.core.lod_device`): the
        solver's recovery ran since the billboards took it (`sync_recovery`), or a vehicle can
        reach a patch the host does not know to be at blade level (its tufts may be pressed)."""
        ran = getattr(state.solver_cache, 'recovered_at', -math.inf)
        if ran != self.billboards.synced_at:
            return True
        host_blade = (self._device._bits & HOST_BLADE) != 0
        return any(not self.index.window_all(w, host_blade)
                   for c in controls for w in reach_windows(model, c))

    def finish_resident(self, model: GrassModel, state: GrassState,
                        controls: Sequence[VehicleControl], config: SolverConfig,
                        dt: float, step_scalars: wp.array | None = None) -> None:
        """`finish` after the device-resident step (and `state.patch_flat` brought up to date):
        in the common step on the device (the billboards springing back, the drawn blade
        patches that moved handing their billboards their blades), else on the host with the
        flags brought down (`_needs_host_finish`).

        Args:
            config: The solver's configuration (spring_tau, plasticity, ...).
            dt: Step [s].
            step_scalars: The solver's step scalars on the device (`SolverTrample.step_scalars`,
                this step's spring factor and clock), read by the billboards' spring-back in
                place of dt and the state's clock, so that its CUDA graph takes each step's;
                None: from dt and the state.
        """
        dev, bb = self._device, self.billboards
        if self._needs_host_finish(model, state, controls):
            self._pull()
            kept = state.unsettled.copy()
            state.unsettled[:] = state.unsettled_dev.numpy() != 0
            plan = LodPlan(self.levels(), self._blade.copy(), np.zeros(0, np.int64),
                           np.zeros(0, np.int64))
            self.finish(plan, model, state, controls, config, dt)
            state.unsettled[:] = kept   # the device's flags are the resident step's
            return
        n = dev.size
        if n == 0:
            return
        layout, contact = model.layout, self._contact
        launch = dev.batch()
        launch(list_springing, 'spring', n,
               [dev.store, dev.blade, dev.bb_unsettled, dev.counts, dev.lists])
        if step_scalars is None:
            alpha, now, scalars = 1.0 - math.exp(-dt / config.spring_tau), kernel_time(state), 0
            step_scalars = contact.control[0]
        else:
            alpha, now, scalars = 0.0, 0.0, 1
        # (the inputs of pressed tufts, hit == 1, are not read: a press takes the host finish)
        launch(settle_tufts, 'settle', n, [
            dev.row(SPRING), dev.row(SPRING, True), bb.tufts, layout.blades_per_patch,
            layout.side, bb.tuft_len, bb.weight, bb.tuft_dir, bb.tuft_lodge, bb.lodge_switch,
            bb.hit, bb.tuft_force, alpha, config.plasticity, SETTLE_EPS, bb.slope,
            state.patch_flat, bb.moving, contact.recovery_params(config), contact.vehicle_load,
            bb.tuft_vehicle, bb.tuft_load, contact.hit_count, self._tuft_area(model),
            model.rest_dir, state.lodge, _slow(state), now, state.nodes,
            model.segments, model.length, model.rest_tip_z, bb.dir_switch,
            config.ground_clearance, step_scalars, scalars])
        launch(take_moving, 'take', n, [dev.row(SPRING), bb.moving, dev.bb_unsettled])
        launch(list_moved, 'moved', n, [dev.store, dev.blade, dev.bits, dev.before,
                                        state.unsettled_dev, dev.counts, dev.lists])
        self._to_billboard_listed(model, state, MOVED, launch)
        launch.run()
        dev.host_stale = True

    def _tuft_area(self, model: GrassModel) -> float:
        """`_tuft_area` of the billboards, the same float object while they are the same (a
        `LaunchBatch` knows its inputs by identity)."""
        bb = self.billboards
        if self._area is None or self._area[0] is not bb:
            self._area = (bb, _tuft_area(model, bb))
        return self._area[1]


_TUFTS_SLOTS = [f'tufts{k}' for k in range(4)]
_SLOPES_SLOTS = [f'slopes{k}' for k in range(4)]
"""The recorded-launch slots of `_to_billboard_listed` per device list (`lod_lists.LEAVE`...)."""


def _slow(state: GrassState):
    """The state's slow arrays as one struct: the solver cache's (one instance from step to
    step, so a recorded launch keeps it), else a new one (`slow_of`)."""
    cache = state.solver_cache
    if cache is not None and cache.owner() is state:
        return cache.slow
    return slow_of(state)
