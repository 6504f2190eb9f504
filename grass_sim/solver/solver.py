"""SolverTrample: one step of collision, propagation and deformation (paper §3).

`step(state, controls, dt)` dispatches to one of two paths with bit-identical results, each
launching kernels only over the patches that can be touched:
  1. the patches whose blades can reach a vehicle, for collision;
  2. the patches hit, dilated by the propagation reach, for propagation;
  3. those plus the patches still springing back from an earlier contact, for deformation.
The host-culled path (`host_step`, CPU default) builds these sets with NumPy on the host; the
device-resident one (`resident_step`, CUDA default) builds them on the device. With levels of
detail (`blade_level`) both keep only the patches at blade level: a host mask on the host path,
a device mask the level-of-detail stage writes on the device on the resident one
(`grass_sim.core.lod_device`), so levels of detail need no host round trip there. The stages
(`clear`, `collide`, `place`, `propagate`, `deform`) are shared; CPU threading is in
`scheduling`. The solver holds the model, its tuning and scratch buffers; what it keeps of a
state lives on that state (`state_cache`).
"""

from __future__ import annotations

from collections.abc import Sequence
import math

import numpy as np
import warp as wp

from grass_sim.config import AUTO_DEPTH, EXACT_DEPTH, SolverConfig
from grass_sim.core.control import control_row, VehicleControl
from grass_sim.core.culling import ContactCuller, CULL_DEPTH, descent_terminal
from grass_sim.core.model import GrassModel, with_terminal
from grass_sim.core.state import GrassState, grow_state, kernel_time, rebase_clock
from grass_sim.kernels.collide import clear_contacts, collide_segments, place_boxes
from grass_sim.kernels.deform import deform_blades
from grass_sim.kernels.geometry import GATE_MASK, GATE_NONE
from grass_sim.kernels.guard import find_nonfinite, restore_blades
from grass_sim.kernels.penetration import VehicleFloors
from grass_sim.kernels.propagate import propagate_frontier, propagate_generation
from grass_sim.kernels.recovery import (
    CONTACT_FLOOR,
    count_hits,
    patch_slow_maps,
    recover_patches,
    RecoveryParams,
)
from grass_sim.kernels.resident import patch_at_rest
from grass_sim.kernels.trampling import mark_listed, patch_flattened
from grass_sim.kernels.types import (
    CATCH_UP,
    CONTROL_WIDTH,
    MAX_STEP,
    ObbTreeArrays,
    SCALAR_BEND,
    SCALAR_SPRING,
    SCALAR_TIME,
)
from grass_sim.solver.host_step import HostStep
from grass_sim.solver.resident_step import ResidentStep
from grass_sim.solver.scheduling import Scheduler
from grass_sim.solver.state_cache import cache_of, grow_cache, SolverCache
from grass_sim.solver.stats import StepStats
from grass_sim.tolerances import SETTLE_EPS
from grass_sim.vehicle import ObbTree
from grass_sim.vehicle.floor_grid import floor_grid

__all__ = ['SolverTrample', 'StepStats']

REST_TOLERANCE = 1.0e-6
"""How far [m] a blade vertex may lie from its planted rest pose for its tile to count as
settled (`settled_patches`): float32 rounding of the rest pose, far below SETTLE_EPS."""

Gate = wp.array | tuple[wp.array, int] | None
"""Which listed patches a launch covers: all (None), those of a per-patch mask, or the first
n of a device-built list (`SolverTrample._listed`)."""

KERNEL_MODULES = ('grass_sim.kernels.collide', 'grass_sim.kernels.culling',
                  'grass_sim.kernels.propagate', 'grass_sim.kernels.deform',
                  'grass_sim.kernels.trampling', 'grass_sim.kernels.resident',
                  'grass_sim.kernels.guard', 'grass_sim.kernels.recovery')


class SolverTrample(HostStep, ResidentStep):
    """Steps a GrassState for any number of vehicles; holds the model and tuning, no state."""

    def __init__(self, model: GrassModel, config: SolverConfig | None = None, *,
                 threads: int | None = None, cull: bool = True, resident: bool | None = None):
        """Load the kernels on the model's device now, not in the first step.

        Args:
            model: The static field and vehicles.
            config: Tuning; defaults to `SolverConfig()`.
            threads: CPU launches split over this many threads (Warp's CPU kernels are serial);
                default: the machine's core count, at most 4. Ignored on CUDA.
            cull: False tests every blade every step (the dense baseline of the benchmark).
            resident: True culls on the device with no host round trip (`step_resident`);
                default: on CUDA. Same results as the host-culled step.
        """
        self.resident = model.device.startswith('cuda') if resident is None else resident
        self.cull = cull
        self.model = model
        self.config = config or SolverConfig()
        self._sched = Scheduler(model.device, model.patch_count,
                                model.layout.blades_per_patch, threads)
        for name in KERNEL_MODULES:
            wp.load_module(name, device=model.device)
        v = model.vehicles
        d = model.device
        self._mesh_ids = wp.array([m.mesh.id for m in v] or [0], dtype=wp.uint64, device=d)
        self._mesh_lo = wp.array([m.lo for m in v] or [[0, 0, 0]], dtype=wp.vec3, device=d)
        self._mesh_hi = wp.array([m.hi for m in v] or [[0, 0, 0]], dtype=wp.vec3, device=d)
        self._floors = vehicle_floors([m.triangles for m in v], d)
        # How far from its origin a vehicle can meet a blade [m]: the farthest corner of its
        # mesh box plus the longest blade (bounds |r| of a contact point, see `contact_speeds`).
        self._contact_radius = [
            float(np.linalg.norm(np.maximum(np.abs(m.lo), np.abs(m.hi)))) + model.max_length
            for m in v]
        self._cpu = not d.startswith('cuda')
        self._alloc_patch_buffers()
        self._culler = ContactCuller(model, cull)
        self._no_gate = wp.zeros(1, dtype=wp.int32, device=d)
        rows = max(1, len(v))
        # Rows 0..V-1: vehicles (see CONTROL_WIDTH); last row: step scalars (spring factor).
        self._control = wp.zeros((rows + 1, CONTROL_WIDTH), dtype=wp.float32, device=d)
        cuda = d.startswith('cuda')
        self._control_host = wp.zeros((rows + 1, CONTROL_WIDTH), dtype=wp.float32,
                                      device='cpu', pinned=True) if cuda else self._control
        self._control_rows = self._control_host.numpy()
        self._scalars = self._control[rows]
        self._mask_flags = wp.zeros(1, dtype=wp.int32, device=d)
        """The host step's window flags (`cull_window`), grown to the largest window."""
        self._cuts: dict[tuple, wp.array] = {}
        self._trees: dict[tuple, tuple[ObbTreeArrays, int]] = {}
        self._streams: list = []
        """CUDA streams of the resident step's vehicle chains (`_side_by_side`)."""
        """Per vehicle and precision: its `ObbTreeArrays` with that precision's terminal flags
        (`tree_arrays`)."""
        self._placed: set[int] = set()
        """Vehicles whose boxes this host step has placed already."""
        self.blade_level: np.ndarray | wp.array | None = None
        """Optional (patch_count,) mask of the resident patches simulated as blades; None =
        all. Patches outside it are left to the level-of-detail layer (billboards). A host bool
        array for the host step; for the resident step (`takes_resident`) an int32 device
        array written on the device (`grass_sim.core.lod_device`, no host round trip; the
        host step, if it runs instead, reads it back)."""
        self.last_stats = StepStats()
        self.press_out = True
        """Press blades out of the vehicle meshes after the bending (`kernels.penetration`);
        False only to compare against a step without it (tests)."""
        # The state guard (`repair`): per-patch flags and a count of the non-finite blades
        # found.
        self._touched_count = wp.zeros(1, dtype=wp.int32, device=d)
        self._bad_count = wp.zeros(1, dtype=wp.int32, device=d)
        # The deferred state guard's count on the host (`repair(defer=True)`).
        self._bad_host = wp.zeros(1, dtype=wp.int32, device='cpu', pinned=not self._cpu)
        # The slow model (`kernels.recovery`): per vehicle (mass, tracked, floor area) and this
        # step's count of directly hit blades (the contact area), the ground area per blade.
        self._vehicle_load = wp.array(
            [(m.mass_kg, float(m.tracked),
              CONTACT_FLOOR * float((m.hi[0] - m.lo[0]) * (m.hi[1] - m.lo[1]))) for m in v]
            or [(1.0, 0.0, 1.0)], dtype=wp.vec3, device=d)
        self._hit_count = wp.zeros(rows, dtype=wp.int32, device=d)
        self._hit_listed = wp.zeros(1, dtype=wp.int32, device=d)
        self._blade_area = model.config.cell_size ** 2 / model.config.blades_per_cell
        self._profiles: dict = {}

    def _alloc_patch_buffers(self) -> None:
        """The per-patch and per-blade scratch buffers, at the model's storage capacity
        (`grass_sim.core.residency`); again after it grew (`grow`)."""
        model, d = self.model, self.model.device
        count, cpu = model.patch_count, self._cpu
        self._patch_shape = (count,)
        self._moving = wp.zeros(count, dtype=wp.int32, device=d)
        self._patch_hit = wp.zeros(count, dtype=wp.int32, device=d)
        self._frontier = wp.zeros(count, dtype=wp.int32, device=d)
        # CPU propagation (`propagate_frontier`): the domain's patches, the blade frontiers.
        self._in_domain = wp.zeros(count if cpu else 1, dtype=wp.int32, device=d)
        self._frontier_blades = wp.zeros((2, model.blade_count if cpu else 1),
                                         dtype=wp.int32, device=d)
        # Resident step: per-step patch lists built on the device (one per vehicle, the
        # propagation domain, the active patches) and their lengths (vehicles, domain, active).
        nveh = len(model.vehicles)
        self._lists_dev = wp.zeros((nveh + 2, max(1, count)), dtype=wp.int32, device=d)
        self._counts = wp.zeros(nveh + 2, dtype=wp.int32, device=d)
        self._active = wp.zeros(count, dtype=wp.int32, device=d)
        self._bad = wp.zeros(count, dtype=wp.int32, device=d)
        self._capacity = count

    def grow(self, state: GrassState, old_patches: int) -> None:
        """The model's storage grew from `old_patches` patches (`GrassModel.make_resident`):
        reallocate the scratch buffers and `state`'s arrays (`state.grow_state`), and hand
        the state's cache (kept patch boxes, stale flags, the last collisions) on at the new
        capacity (captured graphs and recorded launches, which hold the old arrays, are
        dropped)."""
        old = state.solver_cache
        self._culler.forget()
        if state.nodes.shape[1] != self.model.blade_count:
            grow_state(self.model, state, old_patches)
        if self._capacity != self.model.patch_count:
            self._sched.resize(self.model.patch_count)
            self._alloc_patch_buffers()
        state.solver_cache = None
        if old is not None and old.owner() is state:
            grow_cache(state, self.model, old, old_patches)

    def forget_patches(self, state: GrassState) -> None:
        """Tiles left storage (`GrassModel.release`): drop what names their patches (the
        remembered contact masks, the state's reusable collisions); their flags are cleared
        (they were settled)."""
        self._culler.forget()
        cache = self.cache(state)
        cache.collided.clear()
        live = self.model.pool.live()
        state.unsettled &= live
        state.recovering.assign(state.recovering.numpy() * live.astype(np.int32))

    def reach_windows(self, controls: list[VehicleControl]) -> list[tuple[int, int, int, int]]:
        """The grid patch windows the vehicles can touch this step, propagation included
        (`ContactCuller.reach_window` grown by the most generations' reach, in patches): the
        tiles under them must be resident before `step`."""
        margin = math.ceil(self.config.max_generations / self.model.layout.side) + 1
        out = []
        for c in controls:
            w = self._culler.reach_window(c, margin)
            if w is not None:
                out.append(w)
        return out

    def _launch(self, kernel, patches: wp.array, count: int, inputs: list,
                gate: Gate = None) -> None:
        """`Scheduler.launch` (strided over a device list's capacity, with a `_listed` gate)."""
        self._sched.launch(kernel, patches, count, inputs, strided=isinstance(gate, tuple))

    # -- culling -----------------------------------------------------------------------------

    def contact_mask(self, control: VehicleControl) -> tuple[np.ndarray, int]:
        """Patches whose blades can reach the vehicle, and the cells culled in
        (`ContactCuller.contact_mask` at the current precision)."""
        return self._culler.contact_mask(control, self.config.precision,
                                         self.config.precision_size)

    def cache(self, state: GrassState) -> SolverCache:
        """What this solver keeps of `state` between steps (made on first use)."""
        return cache_of(state, self.model, self)

    def contact_speeds(self, controls: list[VehicleControl]) -> list[float]:
        """The largest contact-point speed of each vehicle [m/s]: |v + w x r| <= |v| + |w| |r|
        over the points r it can touch (`_contact_radius`); |v| for one that does not turn."""
        return [c.speed_bound(self._contact_radius[c.index]) for c in controls]

    def generations(self, speeds: list[float]) -> int:
        """Generations the force can live: att^g * F_max > L bounds g (|EqN| <= 1)."""
        cfg = self.config
        f_max = sum(speeds)
        if cfg.max_generations == 0 or cfg.attenuation == 0.0 or f_max <= cfg.life_threshold:
            return 0
        if cfg.attenuation >= 1.0 or cfg.life_threshold == 0.0:
            return cfg.max_generations
        # Generation g exists only if generation g - 1 was alive: att^(g-1) * F_max > L.
        g = math.ceil(math.log(cfg.life_threshold / f_max) / math.log(cfg.attenuation))
        return int(min(cfg.max_generations, max(1, g)))

    # -- the step ----------------------------------------------------------------------------

    def step(self, state: GrassState, controls: list[VehicleControl], dt: float) -> StepStats:
        """Advance `state` in place by dt [s] with the vehicles in `controls` (map frame).

        The flattened fractions (`state.patch_flat`) of the patches it moved are brought up to
        date by `refresh`, not here (`Simulation.snapshot` calls it).
        """
        level = self.blade_level
        device_level = isinstance(level, wp.array)
        resident = self.takes_resident and (level is None or device_level)
        if device_level and not resident:       # the host step masks with a host copy
            self.blade_level = level.numpy() != 0
        self.cache(state).last_resident = resident
        self.recover(state, state.time + dt)     # moves the clock origin on where due
        try:
            if resident:
                return self.step_resident(state, controls, dt, level if device_level else None)
            return self._host_step(state, controls, dt)
        finally:
            self.blade_level = level

    @property
    def takes_resident(self) -> bool:
        """Whether `step` takes the device-resident path (`resident` and culling on): with
        levels of detail it then wants `blade_level` as a device mask (`lod_device`)."""
        return bool(self.resident and self.cull)


    def repair(self, state: GrassState, defer: bool = False) -> np.ndarray:
        """The state guard: restore non-finite blades in the patches the last step deformed.

        Checks only those patches (the host step's active patches, or the resident step's
        device-built active list): on CPU by NumPy in place (`_nonfinite_host`), else one
        Warp thread per blade (`check_blades`; the resident step runs it as its last launch,
        inside its graph on CUDA, and this reads its count). A blade with a non-finite
        vertex or lodging direction goes back onto its lodged rest pose (a straight blade along
        `lodge`) when that is a finite direction, else upright at rest, with its contacts
        cleared (`kernels.guard`); its patch is marked unsettled and its flattened fraction
        stale. Call right after `step`, on the same state.

        Args:
            defer: Do not wait for the check (steps not waited for, `Simulation.step(...,
                wait=False)`): its count goes to the host in the background and is read by the
                next call or by `flush_guard`, which restore what it found then. Reading the
                count at once would make the host wait for the whole step to finish, every
                step, so that it could not queue the next one meanwhile. Used where the check
                runs as a kernel (CUDA, or the resident step on CPU).

        Returns:
            The flat indices of the patches repaired (usually none); with `defer`, those an
            earlier deferred check found.
        """
        cache = self.cache(state)
        if not cache.last_resident:     # the resident step ran the check itself (`check_blades`)
            ids = cache.touched
            if self._cpu:               # nothing to defer: the check is NumPy on the host
                bad = self._nonfinite_host(state, ids) if ids.size else ids
                return self._restore(state, bad) if bad.size else bad
            if ids.size:
                self._touched_count.fill_(int(ids.size))
                self.check_blades(state, self._sched.upload(ids, 'guard'), ids.size,
                                  self._touched_count, 0)
        if defer:
            found = self._pending_bad(cache)
            cache.guard_pending = True if self._cpu else wp.record_event()
            if not found:
                return np.zeros(0, dtype=np.int64)
        else:
            cache.guard_pending = None
            if not self._cpu:
                wp.synchronize_stream()
            if int(self._bad_host.numpy()[0]) == 0:
                return np.zeros(0, dtype=np.int64)
        return self._restore(state, self._take_bad())

    def check_blades(self, state: GrassState, patches: wp.array, capacity: int,
                     count: wp.array, slot: int) -> None:
        """The state guard's check (`kernels.guard.find_nonfinite`) of the first count[slot]
        listed patches, its count copied to the host buffer `_bad_host`: launches only, no
        host read (the resident step runs it inside its graph). The count is not cleared
        between checks, only once their finds are restored (`_take_bad`), so a read of the host
        buffer that a later check has already overwritten still sees an earlier find."""
        bpp = self.model.layout.blades_per_patch
        wp.launch(find_nonfinite, dim=capacity * bpp, inputs=[
            patches, count, slot, bpp, self.model.segments, state.nodes, state.lodge,
            self._bad, self._bad_count], device=self.model.device)
        wp.copy(self._bad_host, self._bad_count)

    def flush_guard(self, state: GrassState) -> np.ndarray:
        """Read the count a deferred state guard check left (`repair` with `defer`), waiting for
        its step, and restore what it found: the flat indices of the patches repaired."""
        cache = state.solver_cache
        if cache is None or cache.owner() is not state or cache.guard_pending is None \
                or not self._pending_bad(cache):
            return np.zeros(0, dtype=np.int64)
        return self._restore(state, self._take_bad())

    def _pending_bad(self, cache: SolverCache) -> bool:
        """Whether the deferred check waiting on `cache` (if any) found a bad blade; it is
        read (waiting for its copy) and no longer waits."""
        event = cache.guard_pending
        if event is None:
            return False
        cache.guard_pending = None
        if event is not True:
            wp.synchronize_event(event)
        return int(self._bad_host.numpy()[0]) > 0

    def _take_bad(self) -> np.ndarray:
        """The patches the kernel checks flagged since the last call (flags and counts
        cleared; reading the flags waits for the device)."""
        bad = np.flatnonzero(self._bad.numpy())
        self._bad.zero_()
        self._bad_count.zero_()
        self._bad_host.numpy()[0] = 0
        return bad

    def _restore(self, state: GrassState, bad: np.ndarray) -> np.ndarray:
        """Restore the non-finite blades of patches `bad` (flat ids; see `repair`)."""
        if bad.size == 0:
            return bad.astype(np.int64)
        model, bpp = self.model, self.model.layout.blades_per_patch
        cache = self.cache(state)
        listed = self._sched.upload(bad, 'repair')
        wp.launch(restore_blades, dim=bad.size * bpp, inputs=[
            listed, bpp, model.segments, model.root, model.length, model.rest_dir,
            state.nodes, state.lodge, cache.contacts], device=model.device)
        state.unsettled[bad] = True
        if state.unsettled_dev is not None:
            wp.launch(mark_listed, dim=bad.size, inputs=[listed, state.unsettled_dev],
                      device=model.device)
        cache.forget_blades()
        self._mark_stale(state, bad)
        return bad

    def refresh(self, state: GrassState | None) -> None:
        """Bring `state.patch_flat` up to date: the steps leave the flattened fractions of the
        patches they deformed to this call (the map is read at a few hertz, the blades move at
        50), so a patch is summed once however many steps it moved in. The host step marks
        them (`_mark_stale`), the resident step on the device (`finish_patches`)."""
        cache = None if state is None else state.solver_cache
        if cache is None or cache.owner() is not state or not cache.stale_any:
            return
        cache.stale_any = False
        model = self.model
        # A recorded launch: with levels of detail on the device this runs every step, and
        # packing the arguments anew cost about 3x the launch (measured on the H200's host).
        self._sched.launches.launch(patch_flattened, 'flat', model.patch_count, [], [
            model.layout.blades_per_patch, state.nodes, model.segments, model.rest_tip_z,
            cache.stale, state.patch_flat])

    def _mark_stale(self, state: GrassState, patch_ids: np.ndarray) -> None:
        """Mark the listed patches' flattened fractions stale (host step)."""
        cache = self.cache(state)
        cache.stale_any = True
        if self._cpu:
            cache.stale.numpy()[patch_ids] = 1
        else:
            wp.launch(mark_listed, dim=patch_ids.size, device=self.model.device,
                      inputs=[self._sched.upload(patch_ids, 'stale'), cache.stale])

    def clear(self, state: GrassState, patches: wp.array, count: int,
              gate: Gate = None) -> None:
        """Reset the contact buffers of the listed patches (only gated ones, with a gate)."""
        self._launch(clear_contacts, patches, count,
                     [self.cache(state).contacts, *self._gate_args(gate)], gate)

    def _gate_args(self, gate: Gate) -> list:
        """Kernel gate inputs: none, a per-patch mask, or (array, mode) as from `_listed`."""
        if gate is None:
            return [self._no_gate, GATE_NONE]
        if isinstance(gate, tuple):
            return list(gate)
        return [gate, GATE_MASK]

    def write_controls(self, active: list[VehicleControl], dt: float, now: float = 0.0) -> None:
        """Put this step's vehicle inputs, dt and the time at its end (now [s] on the slow
        model's clock: `state.kernel_time` of the stepped state) into the device control
        array: the step scalars are the spring-back factor 1 - exp(-dt / spring_tau) (exact
        for any dt), now (`SCALAR_TIME`), and the bend's catch-up
        CATCH_UP * (min(dt, MAX_STEP) - MAX_STEP) [s] (`SCALAR_BEND`: 0 from MAX_STEP up)."""
        rows = self._control_rows
        rows[:] = 0.0
        for c in active:
            rows[c.index] = control_row(c)
        rows[-1, SCALAR_SPRING] = 1.0 - math.exp(-dt / self.config.spring_tau)
        rows[-1, SCALAR_TIME] = now
        rows[-1, SCALAR_BEND] = CATCH_UP * (min(dt, MAX_STEP) - MAX_STEP)
        self._copy_controls()

    @property
    def step_scalars(self) -> wp.array:
        """The last `write_controls`' step scalars on the device, float32 (`types.SCALAR_SPRING`:
        the spring-back factor 1 - exp(-dt / spring_tau); `SCALAR_TIME`: the slow model's clock
        at the end of the step [s]; `SCALAR_BEND`): read by kernels captured into CUDA graphs."""
        return self._scalars

    def _set_row(self, control: VehicleControl) -> None:
        """Write one vehicle's control row, the others as they were."""
        self._control_rows[control.index] = control_row(control)
        self._copy_controls()

    def _copy_controls(self) -> None:
        if self._control_host is not self._control:
            wp.copy(self._control, self._control_host)

    def place(self, control: VehicleControl, recorded: bool = False) -> None:
        """Move the vehicle's tree boxes into the map frame for this step (with `recorded`,
        by a recorded launch: not while a CUDA graph is being captured)."""
        veh = self.model.vehicles[control.index]
        params = [veh.arrays, self._control, control.index]
        dim = self._tree_entry(control.index)[1]
        if recorded:
            self._sched.launches.launch(place_boxes, 'place', dim, [], params)
        else:
            wp.launch(place_boxes, dim=dim, inputs=params, device=self.model.device)

    def _placed_nodes(self, tree: ObbTree) -> int:
        """Nodes a descent at this precision can visit: those of depth <= precision (at `auto`
        <= the deepest node it stops at), a prefix of the breadth-first node order (exact
        precision tests only the root box, and the contact mask's cut, `_step_mask`, goes to
        CULL_DEPTH; at `auto` that cut is never below the descent's nodes)."""
        cfg = self.config
        if cfg.precision == AUTO_DEPTH:
            stops = tree.frontier(descent_terminal(tree, cfg.precision, cfg.precision_size))
            depth = int(tree.depth[stops].max())
        else:
            depth = CULL_DEPTH if cfg.precision >= EXACT_DEPTH else cfg.precision
        return int(np.searchsorted(tree.depth, depth, side='right'))

    def tree_arrays(self, index: int) -> ObbTreeArrays:
        """Vehicle `index`'s `ObbTreeArrays` for this precision: the model's arrays, with the
        terminal flags of `descent_terminal` (one instance per precision, kept: recorded
        launches and captured graphs hold it)."""
        return self._tree_entry(index)[0]

    def _tree_entry(self, index: int) -> tuple[ObbTreeArrays, int]:
        """(`tree_arrays`, `_placed_nodes`) of vehicle `index` at this precision."""
        cfg = self.config
        key = (index, cfg.precision,
               cfg.precision_size if cfg.precision == AUTO_DEPTH else None)
        hit = self._trees.get(key)
        if hit is None:
            veh = self.model.vehicles[index]
            terminal = descent_terminal(veh.tree, cfg.precision, cfg.precision_size)
            hit = self._trees[key] = (with_terminal(veh.arrays, terminal, self.model.device),
                                      self._placed_nodes(veh.tree))
        return hit

    def collide(self, state: GrassState, control: VehicleControl, patches: wp.array,
                count: int, *, accumulate: bool = False, gate: Gate = None,
                placed: bool = False) -> None:
        """Collision and direct force (eq. 7) of one vehicle over the listed patches.

        Without `accumulate` every listed blade's contact buffers are overwritten (no clear
        needed); with it, hits add to what earlier vehicles wrote (after `clear`).
        """
        if not placed:                  # called as a stage on its own: use this control
            self._set_row(control)
            self.place(control)
        self._launch(collide_segments, patches, count,
                     [*self._collide_inputs(state, control.index, accumulate),
                      *self._gate_args(gate)], gate)

    def _collide_inputs(self, state: GrassState, index: int, accumulate: bool) -> list:
        """The inputs `collide_segments` and `collide_patches` share after the patch list
        (see `collide`); the first adds the gate, the second the kept patch boxes."""
        model, cfg = self.model, self.config
        return [state.nodes, model.segments, self._control, index,
                self.tree_arrays(index), int(cfg.precision >= EXACT_DEPTH), cfg.eqn_min,
                int(accumulate),
                self.cache(state).contacts, self._patch_hit]

    def propagate(self, state: GrassState, patches: wp.array, count: int,
                  generations: int, gate: Gate = None,
                  domain: np.ndarray | None = None) -> None:
        """Spread the direct forces for `generations` generations over the listed patches.

        With `domain` (the listed patches as a (patch_count,) mask, host path), each
        generation after the first runs only on the patches next to those the previous one
        reached, and propagation stops as soon as a generation reaches nothing; on CPU all
        generations then run in one launch that visits only the neighbours of the blades the
        previous generation reached (`propagate_frontier`), with the same result.
        """
        model, cfg = self.model, self.config
        neighbours = model.tables.neighbours
        contacts = self.cache(state).contacts
        if domain is not None and not model.device.startswith('cuda'):
            if generations > 0:
                flags = self._in_domain.numpy()
                ids = np.flatnonzero(domain.ravel())
                flags[ids] = 1
                self._sched.launches.launch(propagate_frontier, 'propagate', 1, [patches, count], [
                    model.layout.blades_per_patch, model.layout.side, neighbours,
                    generations, cfg.attenuation, cfg.life_threshold, contacts, self._in_domain,
                    self._frontier_blades])
                flags[ids] = 0
            return
        for g in range(1, generations + 1):
            self._launch(propagate_generation, patches, count, [
                model.layout.side, neighbours, g, cfg.attenuation, cfg.life_threshold,
                contacts, *self._gate_args(gate), self._frontier], gate)
            if domain is None or g == generations:
                continue
            reached = self._frontier.numpy() != 0
            self._frontier.zero_()
            ids = np.flatnonzero(model.pool.dilate(reached, 1) & domain)
            if ids.size == 0:
                break
            patches, count = self._sched.upload(ids, 'frontier'), ids.size
        if domain is not None:
            self._frontier.zero_()

    def deform(self, state: GrassState, patches: wp.array, count: int, dt: float,
               gate: Gate = None) -> None:
        """Bend, spring back and lodge the listed patches' blades (eqs. 10-13)."""
        self._moving.zero_()
        self._launch(deform_blades, patches, count, self._deform_inputs(state, gate), gate)

    def _deform_inputs(self, state: GrassState, gate: Gate = None,
                       per_patch: bool = False) -> list:
        """`deform_blades` inputs after the patch list (see `deform`); `per_patch`: a thread
        per listed patch (`Scheduler.jobs(per_patch=True)`), else a thread per blade."""
        model, cfg = self.model, self.config
        return [state.nodes, model.segments, model.length, model.rest_dir, model.stiffness,
                self.cache(state).contacts, state.lodge,
                cfg.bend_gain, cfg.weight_m, cfg.weight_a, cfg.weight_b, cfg.weight_c,
                self._scalars, cfg.plasticity, cfg.ground_clearance,
                int(cfg.precision >= EXACT_DEPTH), len(model.vehicles) if self.press_out else 0,
                self._mesh_ids, self._control, self._mesh_lo, self._mesh_hi, self._floors,
                1.5 * model.max_length, SETTLE_EPS, self._moving, *self._gate_args(gate),
                self.cache(state).slow, self.recovery_params(), self._vehicle_load,
                self._hit_count, self._blade_area, int(per_patch)]

    # -- the slow model ----------------------------------------------------------------------

    def recovery_params(self) -> RecoveryParams:
        """The current profile as the kernels take it (one struct per profile)."""
        profile = self.config.recovery
        params = self._profiles.get(profile)
        if params is None:
            params = RecoveryParams()
            for key, value in profile.kernel_values().items():
                setattr(params, key, float(value))
            params = self._profiles[profile] = params
        return params

    def count_hits(self, state: GrassState, patches: wp.array, capacity: int,
                   count: wp.array, slot: int) -> None:
        """Count each vehicle's directly hit blades in the first count[slot] listed patches
        (after the collision, before the deformation): the contact area of its ground
        pressure. One thread a patch, in one launch on the calling thread."""
        self._hit_count.zero_()
        if not capacity:
            return
        rest = [self.model.layout.blades_per_patch, self.cache(state).contacts, self._hit_count]
        if self._cpu:                   # a recorded launch: little Python work per step
            self._sched.launches.launch(count_hits, 'hits', capacity, [patches, count, slot],
                                        rest)
        else:
            wp.launch(count_hits, dim=capacity, inputs=[patches, count, slot, *rest],
                      device=self.model.device)

    def recover(self, state: GrassState, now: float, *, force: bool = False) -> None:
        """Bring re-erection up to simulation time now [s] on the recovering patches
        (`kernels.recovery.recover_patches`); without `force` only once `update_interval_s`
        has passed since the last time. Upright untouched patches are not visited. First the
        state's clock origin moves on if now leads it by `CLOCK_REBASE_S` or more
        (`core.state.rebase_clock`), so the kernels' float32 clock stays fine."""
        rebase_clock(self.model, state, now)
        cache = self.cache(state)
        if not force and now - cache.recovered_at < self.config.recovery.update_interval_s:
            return
        cache.recovered_at = now
        model = self.model
        if self._cpu:
            ids = np.flatnonzero(state.recovering.numpy())
            if ids.size == 0:
                return
            patches, dim, use_list = self._sched.upload(ids, 'recover'), ids.size, 1
        else:
            patches, dim, use_list = self._no_gate, model.patch_count, 0
        wp.launch(recover_patches, dim=dim, inputs=[
            patches, use_list, model.layout.blades_per_patch, model.segments, state.nodes,
            model.length, model.rest_dir, state.lodge, cache.slow, self.recovery_params(),
            kernel_time(state, now), cache.stale, cache.bounds_valid], device=model.device)
        cache.stale_any = True
        cache.collided.clear()          # blades may have moved: no collision is reused

    def settled_patches(self, state: GrassState,
                        blocks: Sequence[tuple[int, int]] | None = None) -> np.ndarray:
        """(patch_count,) bool: the resident patches whose blades are all as planted at the
        state's time (`kernels.resident.patch_at_rest`: at rest upright, re-erected and
        regrown) and not marked moving on either path; one thread a patch. With `blocks`
        ((first patch, patches) each) only those patches are tested, the others are False."""
        model = self.model
        count = model.patch_count
        if count == 0:
            return np.zeros(0, dtype=bool)
        flags = wp.zeros(count, dtype=wp.int32, device=model.device)
        for first, n in ((0, count),) if blocks is None else blocks:
            wp.launch(patch_at_rest, dim=n, inputs=[
                model.layout.blades_per_patch, model.segments, state.nodes, model.root,
                model.length, model.rest_dir, state.lodge, self.cache(state).slow,
                self.recovery_params(), kernel_time(state), REST_TOLERANCE, first, flags],
                device=model.device)
        moving = state.unsettled | (state.unsettled_dev.numpy() != 0)
        return (flags.numpy() != 0) & ~moving

    def slow_maps(self, state: GrassState) -> tuple[np.ndarray, np.ndarray]:
        """Per resident patch at the state's time: (mean damage D in [0, 1], hours since the
        latest direct contact or -1 never), each (patch_count,) float32 (one thread a patch)."""
        model = self.model
        count = model.patch_count
        damage = wp.empty(count, dtype=wp.float32, device=model.device)
        age = wp.empty(count, dtype=wp.float32, device=model.device)
        wp.launch(patch_slow_maps, dim=count, inputs=[
            model.layout.blades_per_patch, self.cache(state).slow, self.recovery_params(),
            kernel_time(state), damage, age], device=model.device)
        return damage.numpy(), age.numpy()


def vehicle_floors(triangles: list[np.ndarray], device: str) -> VehicleFloors:
    """The vehicles' floor grids (`vehicle.floor_grid`) as the penetration pass takes them:
    one struct for all vehicles (a grid of one cell for none)."""
    grids, meta, dims, offset = [], [], [], 0
    for tri in triangles:
        z, (x0, y0, cell) = floor_grid(tri)
        grids.append(z.ravel())
        meta.append((x0, y0, 1.0 / cell))
        dims.append((z.shape[1], z.shape[0], offset))
        offset += z.size
    out = VehicleFloors()
    out.z = wp.array(np.concatenate(grids) if grids else np.zeros(1, np.float32),
                     dtype=wp.float32, device=device)
    out.grid = wp.array(meta or [(0.0, 0.0, 1.0)], dtype=wp.vec3, device=device)
    out.dims = wp.array(dims or [(1, 1, 0)], dtype=wp.vec3i, device=device)
    out.clear = 0 if str(device).startswith('cuda') else 1
    return out
