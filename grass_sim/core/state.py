"""State: the time-varying arrays of a field (blade vertices, lodging, contact buffers) and the
slow per-blade variables of the recovery model (`grass_sim.core.recovery`)."""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
import warp as wp

from grass_sim.core.model import GrassModel
from grass_sim.kernels.deform import reset_blades
from grass_sim.kernels.recovery import LONG_AGO, NEVER_TOUCHED, rebase_contacts

CLOCK_REBASE_S = 16384.0
"""Largest lead of the simulation time over the state's clock origin [s] (2^14 s, ~4.6 h)
before the origin moves on (`rebase_clock`): below 2^14 s float32 resolves 2^-10 s (~1 ms),
a twentieth of a 0.02 s step and far below the pass gap (5 s), so the kernels' float32 times
keep successive steps, passes and onsets apart however long the simulation ran; the rebase
costs one thread per resident blade every 4.6 h of simulated time (a lead of 2^16 s would
leave 4 ms, a fifth of a step)."""
MAX_SIM_TIME_S = 1.0e12
"""Longest total simulated time [s] (~31,700 years; `Simulation.step` / `advance` refuse
more): float64 still resolves it to 0.1 ms, and every kept contact time stays within float32's
exact shifting range (`kernels.recovery.LONG_AGO`)."""


@dataclass
class GrassState:
    """Per-blade arrays (length `GrassModel.blade_count`, storage order) and per-patch results
    (length `GrassModel.patch_count`, resident patch order: `grass_sim.core.residency`).

    The solver updates a state in place: each kernel reads and writes its own blade only, except
    propagation, which reads generation g - 1 and writes blades of generation -1, so no second
    buffer is needed for deterministic results.
    """

    nodes: wp.array2d
    """Skeleton vertices, vec3 shape (segments + 1, blade_count), map frame [m]; row k holds
    vertex k of every blade (eq. 6 layout)."""
    lodge: wp.array
    """Unit direction of the lodged rest pose (the spring-back target), vec3."""
    force: wp.array
    """Force of this step (eq. 7, or propagated) [m/s], vec3."""
    gen: wp.array
    """Generation: 0 directly hit, g > 0 reached by propagation, -1 untouched, int32."""
    num: wp.array
    """Number of collided segments, int32; valid for the blades of this step's contact patches
    (elsewhere it keeps the value of the last step that tested the blade)."""
    normal: wp.array
    """Mean equivalent normal of the contact, map frame, vec3 (valid where num > 0)."""
    hit_vehicle: wp.array
    """Index of the last vehicle that hit the blade this step, -1 none, int32."""
    travel_dir: wp.array
    """Unit horizontal direction of travel of that vehicle, vec3."""
    patch_flat: wp.array
    """Mean flattened fraction per patch, float32 [0, 1]."""
    unsettled: np.ndarray
    """Host: patches with blades still moving (springing back or in contact), bool (P,)."""
    unsettled_dev: wp.array | None = None
    """Device copy of `unsettled` kept by the resident step, int32 (P,)."""
    lodged: wp.array | None = None
    """Slow state: lodged angle from the rest direction left by the last contact, theta_c
    [rad], float32 (the current angle is closed form in time: `kernels.recovery.lodged_at`)."""
    damage: wp.array | None = None
    """Slow state: damage (broken fraction) left by the last contact, D_c in [0, 1], float32
    (regrowing since: `kernels.recovery.damage_at`)."""
    contact_time: wp.array | None = None
    """Slow state: time of the last direct contact since `clock_origin` [s], float32
    (negative: before the origin); `kernels.recovery.NEVER_TOUCHED` never (absolute times:
    `contact_times`)."""
    passes: wp.array | None = None
    """Slow state: passes past the yield severity so far, int32."""
    pass_peak: wp.array | None = None
    """Slow state: peak severity of the last pass (dimensionless), float32."""
    recovering: wp.array | None = None
    """Per patch: 1 while a blade is lodged or damaged (re-erection or regrowth to do), int32
    (P,); the recovery kernels visit only these patches."""
    time: float = 0.0
    """Simulation time [s]."""
    clock_origin: float = 0.0
    """Epoch of the kernels' float32 clock [s] (float64, a multiple of CLOCK_REBASE_S):
    they take `time - clock_origin` and keep `contact_time` since it (`rebase_clock`)."""
    solver_cache: object | None = None
    """What a solver keeps of this state between steps (`grass_sim.solver.state_cache`),
    made by the solver on first use; None on a new or reset state."""


def new_state(model: GrassModel) -> GrassState:
    """Allocate a state with every blade at rest."""
    n = model.blade_count
    d = model.device
    state = GrassState(
        nodes=wp.zeros((model.segments + 1, n), dtype=wp.vec3, device=d),
        lodge=wp.zeros(n, dtype=wp.vec3, device=d),
        force=wp.zeros(n, dtype=wp.vec3, device=d),
        gen=wp.zeros(n, dtype=wp.int32, device=d),
        num=wp.zeros(n, dtype=wp.int32, device=d),
        normal=wp.zeros(n, dtype=wp.vec3, device=d),
        hit_vehicle=wp.full(n, -1, dtype=wp.int32, device=d),
        travel_dir=wp.zeros(n, dtype=wp.vec3, device=d),
        patch_flat=wp.zeros(model.patch_count, dtype=wp.float32, device=d),
        unsettled=np.zeros(model.patch_count, dtype=bool),
        unsettled_dev=wp.zeros(model.patch_count, dtype=wp.int32, device=d),
        lodged=wp.zeros(n, dtype=wp.float32, device=d),
        damage=wp.zeros(n, dtype=wp.float32, device=d),
        contact_time=wp.zeros(n, dtype=wp.float32, device=d),
        passes=wp.zeros(n, dtype=wp.int32, device=d),
        pass_peak=wp.zeros(n, dtype=wp.float32, device=d),
        recovering=wp.zeros(model.patch_count, dtype=wp.int32, device=d),
    )
    reset_state(model, state)
    return state


def reset_state(model: GrassModel, state: GrassState) -> None:
    """Every blade back upright at rest, no lodging, no damage, never touched, map cleared,
    time 0."""
    reset_blade_range(model, state, 0, model.blade_count)
    state.patch_flat.zero_()
    state.unsettled[:] = False
    state.unsettled_dev.zero_()
    state.recovering.zero_()
    state.time = 0.0
    state.clock_origin = 0.0
    state.solver_cache = None


def kernel_time(state: GrassState, t: float | None = None) -> float:
    """Simulation time t [s] (default the state's) on the kernels' clock: since
    `state.clock_origin` (float32 in the kernels)."""
    return float((state.time if t is None else t) - state.clock_origin)


def rebase_clock(model: GrassModel, state: GrassState, t: float) -> bool:
    """Move the state's clock origin on once the time t [s] the kernels are about to take
    (the end of a step, a recovery's target) leads it by CLOCK_REBASE_S or more: by the whole
    multiples of CLOCK_REBASE_S in the lead, every resident blade's contact time shifted
    alike (`kernels.recovery.rebase_contacts`; never-touched blades stay so, contacts older
    than `LONG_AGO` clamped to it). Nothing changes for t within CLOCK_REBASE_S of the origin
    (or before it). Returns whether the origin moved."""
    lead = float(t) - state.clock_origin
    if not lead >= CLOCK_REBASE_S:
        return False
    delta = math.floor(lead / CLOCK_REBASE_S) * CLOCK_REBASE_S
    if model.blade_count:
        wp.launch(rebase_contacts, dim=model.blade_count, inputs=[state.contact_time, delta],
                  device=model.device)
    state.clock_origin += delta
    return True


def contact_times(state: GrassState) -> np.ndarray:
    """Host copy of the blades' last direct contact times as simulation times [s] (float64,
    storage order), NaN for a blade never touched (`contact_time` + `clock_origin`)."""
    tc = state.contact_time.numpy().astype(np.float64)
    return np.where(tc >= float(LONG_AGO), tc + state.clock_origin, np.nan)


def reset_blade_range(model: GrassModel, state: GrassState, b0: int, b1: int) -> None:
    """Blades [b0, b1) of storage upright at rest, no lodging, no damage, never touched."""
    if b1 <= b0:
        return
    d = model.device
    wp.launch(reset_blades, dim=b1 - b0,
              inputs=[model.root[b0:b1], model.length[b0:b1], model.rest_dir[b0:b1],
                      model.segments],
              outputs=[state.nodes[:, b0:b1], state.lodge[b0:b1], state.gen[b0:b1],
                       state.force[b0:b1], state.num[b0:b1]],
              device=d)
    state.normal[b0:b1].zero_()
    state.hit_vehicle[b0:b1].fill_(-1)
    state.travel_dir[b0:b1].zero_()
    state.lodged[b0:b1].zero_()
    state.damage[b0:b1].zero_()
    state.contact_time[b0:b1].fill_(float(NEVER_TOUCHED))
    state.passes[b0:b1].zero_()
    state.pass_peak[b0:b1].zero_()


def reset_patches(model: GrassModel, state: GrassState, p0: int, p1: int) -> None:
    """Resident patches [p0, p1) (a tile just planted into storage) at rest: their blades
    (`reset_blade_range`), flattened fractions, flags, and what the solver's cache keeps of
    them (no kept box, nothing stale)."""
    bpp = model.layout.blades_per_patch
    reset_blade_range(model, state, p0 * bpp, p1 * bpp)
    state.patch_flat[p0:p1].zero_()
    state.unsettled[p0:p1] = False
    state.unsettled_dev[p0:p1].zero_()
    state.recovering[p0:p1].zero_()
    cache = state.solver_cache
    if cache is not None:
        cache.bounds_valid[p0:p1].zero_()
        cache.stale[p0:p1].zero_()


_BLADE_FIELDS = ('lodge', 'force', 'gen', 'num', 'normal', 'hit_vehicle', 'travel_dir',
                 'lodged', 'damage', 'contact_time', 'passes', 'pass_peak')
_PATCH_FIELDS = ('patch_flat', 'unsettled_dev', 'recovering')


def grow_state(model: GrassModel, state: GrassState, old_patches: int) -> None:
    """Reallocate `state`'s arrays at the model's (grown) capacity, keeping the first
    `old_patches` patches' values; the new storage is at rest. The solver's cache of the state
    is dropped (it holds the old arrays; `SolverTrample.grow` hands on what it must keep)."""
    d = model.device
    bpp = model.layout.blades_per_patch
    n_old, n = old_patches * bpp, model.blade_count
    nodes = wp.zeros((model.segments + 1, n), dtype=wp.vec3, device=d)
    for k in range(model.segments + 1):
        if n_old:
            wp.copy(nodes[k], state.nodes[k], count=n_old)
    state.nodes = nodes
    for name in _BLADE_FIELDS:
        old = getattr(state, name)
        new = wp.zeros(n, dtype=old.dtype, device=d)
        if n_old:
            wp.copy(new, old, count=n_old)
        setattr(state, name, new)
    for name in _PATCH_FIELDS:
        old = getattr(state, name)
        new = wp.zeros(model.patch_count, dtype=old.dtype, device=d)
        if old_patches:
            wp.copy(new, old, count=old_patches)
        setattr(state, name, new)
    unsettled = np.zeros(model.patch_count, dtype=bool)
    unsettled[:old_patches] = state.unsettled[:old_patches]
    state.unsettled = unsettled
    reset_blade_range(model, state, n_old, n)
