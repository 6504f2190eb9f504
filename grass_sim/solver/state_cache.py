"""What the solver keeps of one state between steps, owned by it (`GrassState.solver_cache`).

A state that is new, reset (`reset_state`) or copied carries no cache of its own, so nothing a
solver kept of another state, or of this state's earlier blades, can leak into its steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import weakref

import numpy as np
import warp as wp

from grass_sim.core.model import GrassModel
from grass_sim.core.state import GrassState
from grass_sim.kernels.recovery import SlowBlades
from grass_sim.kernels.types import BladeContacts


@dataclass(eq=False)
class SolverCache:
    """The per-state memo of one solver: kept patch boxes, stale flags, the last collisions.

    Every per-patch array has length `GrassModel.patch_count` (resident patch index).
    """

    owner: weakref.ref
    """The state this cache belongs to (a copied state's reference does not match it)."""
    solver: weakref.ref
    """The solver that keeps it (another solver stepping the state starts a cache of its own)."""
    bounds_lo: wp.array
    """Per patch: min corner of the box around its blades' vertices, map frame [m], vec3."""
    bounds_hi: wp.array
    """Per patch: max corner of that box, map frame [m], vec3."""
    bounds_valid: wp.array
    """Per patch: 1 while the box holds the patch's blades as they are (`collide_patches`)."""
    stale: wp.array
    """Per patch: 1 while its flattened fraction waits for `SolverTrample.refresh`, int32."""
    moved: wp.array
    """Per patch: 1 once a resident step deformed it (its active list, `finish_patches`),
    until the markers take the flags (`take_moved`), int32; the host step lists its patches
    in `touched` instead. One array for the cache's lifetime: captured graphs write it."""
    contacts: BladeContacts
    """The state's contact buffers as the kernels take them, one instance for the state's
    lifetime (recorded launches replay it; a new one would be recorded anew)."""
    slow: SlowBlades | None = None
    """The state's slow arrays as the kernels take them (one instance for its lifetime)."""
    recovered_at: float = -math.inf
    """Simulation time [s] up to which the re-erection was last brought (`recover`)."""
    bounds_kept: bool = False
    """False until the host step first keeps boxes (and after a step that moved blades
    without keeping them): then every box is dropped before use."""
    stale_any: bool = False
    """Whether any stale flag may be set."""
    host_steps: int = 0
    """Host steps taken on this state."""
    collided: dict[int, tuple] = field(default_factory=dict)
    """Per vehicle: (control row bytes, host step, solver config) of its last collision."""
    held: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    """CPU host step, per vehicle holding still: the blades its last collision hit and their
    patches (`HostStep._rearm_on_host`), while it holds still."""
    graphs: dict[tuple, object] = field(default_factory=dict)
    """Resident step on CUDA: one captured graph per (config, generation count)."""
    touched: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """The patches the last host step deformed (flat ids), for the state guard."""
    last_resident: bool = False
    """Whether the last step of this state was the resident one."""
    guard_pending: object | None = None
    """CUDA, steps not waited for: the event after the state guard's count of the last step
    was queued for copying to the host (`SolverTrample.repair` with `defer`), None when no
    count waits to be read."""

    def take_moved(self) -> np.ndarray:
        """The patches (flat resident ids, int64) resident steps deformed since the last call,
        and clear their flags: one download of the per-patch flags (call at marker rate, not
        per step)."""
        flags = self.moved.numpy()
        ids = np.flatnonzero(flags)
        if ids.size:
            self.moved.zero_()
        return ids

    def forget_blades(self) -> None:
        """Drop what depends on the blades' positions (kept boxes, reusable collisions)."""
        self.bounds_valid.zero_()
        self.collided.clear()
        self.held.clear()


def cache_of(state: GrassState, model: GrassModel, solver: object) -> SolverCache:
    """`state`'s cache for `solver`, made (empty) if it has none of its own yet."""
    cache = state.solver_cache
    if cache is not None and cache.owner() is state and cache.solver() is solver:
        return cache
    count, d = model.patch_count, model.device
    # Another solver's cache of this very state hands on its stale flags (they describe the
    # state's patch_flat, whoever stepped it); everything else starts empty.
    inherit = cache is not None and cache.owner() is state
    new = SolverCache(
        owner=weakref.ref(state), solver=weakref.ref(solver),
        bounds_lo=wp.zeros(count, dtype=wp.vec3, device=d),
        bounds_hi=wp.zeros(count, dtype=wp.vec3, device=d),
        bounds_valid=wp.zeros(count, dtype=wp.int32, device=d),
        stale=cache.stale if inherit else wp.zeros(count, dtype=wp.int32, device=d),
        moved=cache.moved if inherit else wp.zeros(count, dtype=wp.int32, device=d),
        contacts=contacts_of(state), slow=slow_of(state),
        stale_any=inherit and cache.stale_any)
    state.solver_cache = new
    return new


def grow_cache(state: GrassState, model: GrassModel, old: SolverCache,
               old_patches: int) -> SolverCache:
    """A cache of `state` (whose arrays grew, `state.grow_state`) that keeps what `old` knew
    of its first `old_patches` patches: kept boxes, stale and moved flags, the last collisions
    and the recovery clock; the new patches start with no box and nothing stale or moved.
    Captured graphs are not kept (they hold the old arrays)."""
    solver = old.solver()
    new = cache_of(state, model, solver)
    for name in ('bounds_lo', 'bounds_hi', 'bounds_valid', 'stale', 'moved'):
        if old_patches:
            wp.copy(getattr(new, name), getattr(old, name), count=old_patches)
    new.recovered_at = old.recovered_at
    new.bounds_kept = old.bounds_kept
    new.stale_any = old.stale_any
    new.host_steps = old.host_steps
    new.collided = dict(old.collided)
    new.last_resident = old.last_resident
    return new


def contacts_of(state: GrassState) -> BladeContacts:
    """A struct of `state`'s contact buffers (the arrays themselves, not copies)."""
    contacts = BladeContacts()
    contacts.force = state.force
    contacts.gen = state.gen
    contacts.num = state.num
    contacts.normal = state.normal
    contacts.hit_vehicle = state.hit_vehicle
    contacts.travel_dir = state.travel_dir
    return contacts


def slow_of(state: GrassState) -> SlowBlades:
    """A struct of `state`'s slow arrays (the arrays themselves, not copies)."""
    slow = SlowBlades()
    slow.lodged = state.lodged
    slow.damage = state.damage
    slow.contact_time = state.contact_time
    slow.passes = state.passes
    slow.pass_peak = state.pass_peak
    slow.recovering = state.recovering
    return slow
