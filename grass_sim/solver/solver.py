"""SolverTrample: one step of collision, propagation and deformation (paper §3).

`step(state, controls, dt)` culls on the host (`grass_sim.core.culling`), then launches kernels
only over the patches that can be touched:
  1. the patches whose blades can reach a vehicle, for collision;
  2. the patches hit, dilated by the propagation reach, for propagation;
  3. those plus the patches still springing back from an earlier contact, for deformation.
On a GPU the same patch sets are built on the device instead (`step_resident`). Nothing per
step loops over blades in Python.
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
import math
from typing import Callable

import numpy as np
import warp as wp

from grass_sim.config import EXACT_DEPTH, SolverConfig
from grass_sim.core.control import control_row, VehicleControl
from grass_sim.core.culling import ContactCuller, CULL_DEPTH, dilate
from grass_sim.core.model import GrassModel
from grass_sim.core.state import GrassState
from grass_sim.kernels.collide import (
    clear_contacts,
    collide_patches,
    collide_segments,
    CONTROL_WIDTH,
    place_boxes,
    rearm_contacts,
)
from grass_sim.kernels.culling import cull_window
from grass_sim.kernels.deform import deform_blades
from grass_sim.kernels.geometry import GATE_COUNT, GATE_MASK, GATE_NONE
from grass_sim.kernels.guard import find_nonfinite, restore_blades
from grass_sim.kernels.propagate import propagate_frontier, propagate_generation
from grass_sim.kernels.resident import finish_patches, gate_vehicle, mark_domain
from grass_sim.kernels.trampling import mark_listed, patch_flattened
from grass_sim.solver.launching import drain, RecordedLaunches
from grass_sim.solver.state_cache import cache_of, SolverCache

SETTLE_EPS = 1.0e-3
"""A blade whose tip is this close to its lodged rest pose [m] snaps onto it (and is settled
from the next step on)."""
Gate = wp.array | tuple[wp.array, int] | None
"""Which listed patches a launch covers: all (None), those of a per-patch mask, or the first
n of a device-built list (`SolverTrample._listed`)."""

CULL_SLACK = 1.0e-4
"""Added to the kernel contact mask's margin [m]: float32 rounding never drops a patch that
the float64 reference (`ContactCuller.contact_mask`) keeps."""
SHARE_MIN = 1024
"""Fewest blades in one share of a host step's launch (`SolverTrample._jobs`)."""
SPLIT_MIN = 16384
"""Launches over fewer blades run on one CPU thread (splitting costs more than it saves)."""
KERNEL_MODULES = ('grass_sim.kernels.collide', 'grass_sim.kernels.culling',
                  'grass_sim.kernels.propagate', 'grass_sim.kernels.deform',
                  'grass_sim.kernels.trampling', 'grass_sim.kernels.resident',
                  'grass_sim.kernels.guard')


@dataclass
class StepStats:
    """What a step touched."""

    cells: int = 0
    """Cells whose blades can reach a vehicle's root box."""
    contact_blades: int = 0
    """Blades tested for collision."""
    active_blades: int = 0
    """Blades deformed or springing back."""
    generations: int = 0
    """Propagation generations launched."""


class SolverTrample:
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
        cores = threads or min(4, max(1, len(_cpu_affinity())))
        self._threads = 1 if model.device.startswith('cuda') else cores
        # The calling thread runs one share of every split launch: a pool thread needs ~0.1 ms
        # to wake up, so a share handed to it starts late.
        self._pool = ThreadPoolExecutor(self._threads - 1) if self._threads > 1 else None
        for name in KERNEL_MODULES:
            wp.load_module(name, device=model.device)
        px, py = model.layout.patches
        self._patch_shape = (py, px)
        v = model.vehicles
        d = model.device
        self._mesh_ids = wp.array([m.mesh.id for m in v] or [0], dtype=wp.uint64, device=d)
        self._mesh_lo = wp.array([m.lo for m in v] or [[0, 0, 0]], dtype=wp.vec3, device=d)
        self._mesh_hi = wp.array([m.hi for m in v] or [[0, 0, 0]], dtype=wp.vec3, device=d)
        self._moving = wp.zeros(model.layout.patch_count, dtype=wp.int32, device=d)
        self._patch_hit = wp.zeros(model.layout.patch_count, dtype=wp.int32, device=d)
        self._frontier = wp.zeros(model.layout.patch_count, dtype=wp.int32, device=d)
        # CPU propagation (`propagate_frontier`): the domain's patches, the blade frontiers.
        cpu = self._cpu = not d.startswith('cuda')
        self._in_domain = wp.zeros(model.layout.patch_count if cpu else 1, dtype=wp.int32,
                                   device=d)
        self._frontier_blades = wp.zeros((2, model.blade_count if cpu else 1),
                                         dtype=wp.int32, device=d)
        self._lists: dict[str, wp.array] = {}
        self._launches = RecordedLaunches(d)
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
        count = model.layout.patch_count
        # Resident step: per-step patch lists built on the device (one per vehicle, the
        # propagation domain, the active patches) and their lengths (vehicles, domain, active).
        self._lists_dev = wp.zeros((len(v) + 2, count), dtype=wp.int32, device=d)
        self._counts = wp.zeros(len(v) + 2, dtype=wp.int32, device=d)
        self._active = wp.zeros(count, dtype=wp.int32, device=d)
        self._mask_flags = wp.zeros(count, dtype=wp.int32, device=d)
        self._cuts: dict[tuple, wp.array] = {}
        self._placed: set[int] = set()
        """Vehicles whose boxes this host step has placed already."""
        # Launches over a device list's capacity run as this many blocks striding over it
        # (idle past the list's length), not one thread per listed blade (0: no cap).
        self._max_blocks = 4 * wp.get_device(d).sm_count if cuda else 0
        self.blade_level: np.ndarray | None = None
        """Optional (patches_y, patches_x) bool mask of patches simulated as blades; None = all.
        Patches outside it are left to the level-of-detail layer (billboards)."""
        self.last_stats = StepStats()
        # The state guard (`repair`): per-patch flags and a count of the patches found with
        # non-finite blades.
        self._touched_count = wp.zeros(1, dtype=wp.int32, device=d)
        self._bad = wp.zeros(count, dtype=wp.int32, device=d)
        self._bad_count = wp.zeros(1, dtype=wp.int32, device=d)

    # -- launching ---------------------------------------------------------------------------

    def _launch(self, kernel, patches: wp.array, count: int, inputs: list,
                gate: Gate = None) -> None:
        """Launch `kernel` over the blades of `count` listed patches, split over CPU threads.

        With a device-list gate (`_listed`) the launch is mostly idle capacity: on a GPU it
        runs as a capped number of blocks striding over it.
        """
        bpp = self.model.layout.blades_per_patch
        dim = count * bpp
        if dim == 0:
            return
        if self._pool is None or dim < SPLIT_MIN:
            strided = self._max_blocks if isinstance(gate, tuple) else 0
            wp.launch(kernel, dim=dim, inputs=[patches, 0, bpp] + inputs,
                      device=self.model.device, max_blocks=strided)
            return
        bounds = np.linspace(0, dim, self._threads + 1).astype(int)
        jobs = [self._pool.submit(wp.launch, kernel, dim=int(b - a),
                                  inputs=[patches, int(a), bpp] + inputs,
                                  device=self.model.device)
                for a, b in zip(bounds[1:-1], bounds[2:]) if b > a]
        wp.launch(kernel, dim=int(bounds[1]), inputs=[patches, 0, bpp] + inputs,
                  device=self.model.device)
        for j in jobs:
            j.result()

    def _jobs(self, kernel, ids: np.ndarray, slot: str, inputs: list, shares: int,
              per_patch: bool = False) -> list[Callable[[], None]]:
        """Launches over the blades of the listed patches, in up to `shares` interleaved shares
        (patches alternate between shares, so their costs match; small lists stay whole).
        A `per_patch` kernel runs a thread per patch."""
        bpp = self.model.layout.blades_per_patch
        shares = max(1, min(shares, ids.size * bpp // SHARE_MIN))
        jobs = []
        for i in range(shares):
            part = ids[i::shares]
            if part.size:
                patches = self._upload(part, f'{slot}.{i}')
                dim = part.size if per_patch else part.size * bpp
                job = partial(self._launches.launch, kernel, f'{slot}.{i}', dim,
                              [patches, 0, bpp], inputs)
                jobs.append(job)
        return jobs

    def _share(self, jobs: list[Callable[[], None]]) -> tuple[list, list]:
        """Keep every n-th job (n threads) to run here, hand the rest to the pool.

        Returns:
            (jobs to run on this thread, futures of the pool's).
        """
        if self._pool is None:
            return jobs, []
        n = self._threads
        return jobs[::n], [self._pool.submit(j) for k, j in enumerate(jobs) if k % n]

    def _upload(self, patch_ids: np.ndarray, slot: str) -> wp.array:
        """A device list of patch ids (at least patch_ids.size long: pass the count along).

        On CPU it is written into a buffer kept per slot (lists alive at the same time use
        different slots).
        """
        if self.model.device.startswith('cuda'):
            return wp.array(patch_ids.astype(np.int32), dtype=wp.int32, device=self.model.device)
        buf = self._lists.get(slot)
        if buf is None:
            buf = self._lists[slot] = wp.empty(self.model.layout.patch_count, dtype=wp.int32,
                                               device=self.model.device)
        buf.numpy()[:patch_ids.size] = patch_ids
        return buf          # the whole buffer: launches take the count (a slice costs ~20 us)

    # -- culling -----------------------------------------------------------------------------

    def contact_mask(self, control: VehicleControl) -> tuple[np.ndarray, int]:
        """Patches whose blades can reach the vehicle, and the cells culled in
        (`ContactCuller.contact_mask` at the current precision)."""
        return self._culler.contact_mask(control, self.config.precision)

    def cache(self, state: GrassState) -> SolverCache:
        """What this solver keeps of `state` between steps (made on first use)."""
        return cache_of(state, self.model, self)

    def _keep_bounds(self, state: GrassState) -> None:
        """Drop the kept patch boxes (`collide_patches`) that may no longer hold their blades:
        all of them for a state other than the one they were taken of, else those of every
        unsettled patch (whatever moved its blades: the last step, which marks the patches it
        moved unsettled, a level-of-detail transfer, a caller that wrote the state and marked
        it unsettled)."""
        cache = self.cache(state)
        if not cache.bounds_kept:
            cache.bounds_kept = True
            cache.bounds_valid.zero_()
        elif self._cpu:
            cache.bounds_valid.numpy()[state.unsettled] = 0

    def _step_mask(self, control: VehicleControl) -> tuple[np.ndarray, int]:
        """`contact_mask` for the host step: on CPU from this step's placed boxes by a kernel
        (`cull_window`, ~0.2 ms less NumPy per driving vehicle), the same test; the control
        row must be written. A vehicle standing still gets its last mask."""
        culler, precision = self._culler, self.config.precision
        last = culler.cached(control, precision)
        if last is not None:
            return last
        if not self.cull or not self._cpu:
            return self.contact_mask(control)
        self.place(control, recorded=True)
        self._placed.add(control.index)
        cells, window, cut = culler.contact_window(control, precision)
        mask = np.zeros(self._patch_shape, dtype=bool)
        if window is not None:
            x0, x1, y0, y1 = window
            key = (control.index, cut.tobytes())
            cut_dev = self._cuts.get(key)
            if cut_dev is None:
                cut_dev = self._cuts[key] = wp.array(cut, dtype=wp.int32,
                                                     device=self.model.device)
            a = self.model.vehicles[control.index].arrays
            cfg, ps = self.model.config, self.model.config.patch_size
            px = self.model.layout.patches[0]
            self._launches.launch(cull_window, f'mask{control.index}',
                                  (x1 - x0) * (y1 - y0), [x0, y0, x1 - x0], [
                px, cfg.origin[0], cfg.origin[1], ps, self.model.max_length,
                culler.shadow_margin + CULL_SLACK, cut_dev, cut.size,
                a['world_center'], a['world_axes'], a['half'], a['world_lo'], a['world_hi'],
                self._mask_flags])
            flags = self._mask_flags.numpy().reshape(self._patch_shape)
            mask[y0:y1, x0:x1] = flags[y0:y1, x0:x1] != 0
        culler.remember(control, precision, mask, cells)
        return mask, cells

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
        date by `refresh`, not here (`Simulation.state` calls it).
        """
        resident = self.resident and self.blade_level is None and self.cull
        self.cache(state).last_resident = resident
        if resident:
            return self.step_resident(state, controls, dt)
        stats = StepStats()
        # Rows for every vehicle that can reach the grass (a vehicle whose mask turns out
        # empty touches no blade either), so the masks can come from the placed boxes.
        reaching = [c for c in controls
                    if not self.cull or self._culler.root_reaches_field(c)]
        self.write_controls(reaching, dt)
        self._placed.clear()
        self._keep_bounds(state)
        contact = np.zeros(self._patch_shape, dtype=bool)
        moving, masks = [], []
        for c in reaching:
            mask, cells = self._step_mask(c)
            stats.cells += cells
            if self.blade_level is not None:
                mask = mask & self.blade_level
            if mask.any():
                contact |= mask
                moving.append(c)
                masks.append(mask)
        state.time += dt
        stats.generations = self.generations([math.hypot(*c.velocity.tolist())
                                              for c in moving])
        self.cache(state).host_steps += 1
        self._host_stages(state, moving, masks, contact, stats)
        self.last_stats = stats
        return stats

    def _host_stages(self, state: GrassState, moving: list[VehicleControl],
                     masks: list[np.ndarray], contact: np.ndarray, stats: StepStats) -> None:
        """Collide, propagate and deform over host-culled patch lists, on all CPU threads.

        Patches out of the vehicles' reach this step (further than the propagation can carry
        from any contact patch) only spring back: a pool thread deforms them while this one
        collides and propagates (serial), so no core idles. Every blade's result is its own,
        so the schedule changes no bit of the state.
        """
        model, bpp = self.model, self.model.layout.blades_per_patch
        level = None if self.blade_level is None else self.blade_level.ravel()
        contact_ids = np.flatnonzero(contact.ravel())
        stats.contact_blades = contact_ids.size * bpp
        active = state.unsettled if level is None else state.unsettled & level
        reach = math.ceil(stats.generations / model.layout.side)
        # Vehicles whose patches overlap add up their forces there (see `_collide_jobs`).
        overlap = sum(int(np.count_nonzero(m)) for m in masks) > contact_ids.size
        near = dilate(contact, reach).ravel() if contact_ids.size else None
        self._moving.zero_()
        inputs = self._deform_inputs(state)
        far = deque(self._jobs(deform_blades, np.flatnonzero(active & ~near), 'far', inputs,
                               2 * self._threads) if near is not None else [])
        here, futures = self._share(self._collide_jobs(state, moving, masks, contact_ids,
                                                       overlap))
        far_done = self._pool.submit(drain, far) if far and self._pool is not None else None
        for job in here:
            job()
        for f in futures:
            f.result()
        if near is not None:
            hit = self._patch_hit.numpy().reshape(self._patch_shape) != 0
            self._patch_hit.zero_()
            domain = dilate(hit if overlap else _pushing(hit, moving, masks), reach)
            if self.blade_level is not None:
                domain &= self.blade_level
            domain_ids = np.flatnonzero(domain.ravel())
            self.propagate(state, self._upload(domain_ids, 'domain'), domain_ids.size,
                           stats.generations, domain=domain)
            state.unsettled[domain_ids] = True
            state.unsettled[hit.ravel() if level is None else hit.ravel() & level] = True
            active = state.unsettled if level is None else state.unsettled & level
        # The rest in a queue too: each thread takes the next chunk when free, so neither
        # waits long for the other at the end.
        rest = deque(self._jobs(deform_blades,
                                np.flatnonzero(active if near is None else active & near),
                                'near', inputs, 2 * self._threads))
        rest_done = self._pool.submit(drain, rest) if self._pool is not None else None
        drain(far)                     # what the pool thread has not taken yet
        drain(rest)
        for f in (far_done, rest_done):
            if f is not None:
                f.result()
        active_ids = np.flatnonzero(active)
        self.cache(state).touched = active_ids
        stats.active_blades = active_ids.size * bpp
        if active_ids.size:
            state.unsettled[active_ids] = self._moving.numpy()[active_ids] != 0
            self._mark_stale(state, active_ids)

    def repair(self, state: GrassState) -> np.ndarray:
        """The state guard: restore non-finite blades in the patches the last step deformed.

        Checks only those patches (the host step's active patches, or the resident step's
        device-built active list): on CPU by NumPy in place (`_nonfinite_host`), on a GPU one
        Warp thread per patch (`kernels.guard.find_nonfinite`). A blade with a non-finite
        vertex or lodging direction goes back onto its lodged rest pose (a straight blade along
        `lodge`) when that is a finite direction, else upright at rest, with its contacts
        cleared (`kernels.guard`); its patch is marked unsettled and its flattened fraction
        stale. Call right after `step`, on the same state.

        Returns:
            The flat indices of the patches repaired (usually none).
        """
        model, bpp = self.model, self.model.layout.blades_per_patch
        cache = self.cache(state)
        if cache.last_resident:
            slot = len(model.vehicles) + 1
            patches, capacity = self._lists_dev[slot], model.layout.patch_count
            count, slot_index = self._counts, slot
        else:
            ids = cache.touched
            if ids.size == 0:
                return ids
            if self._cpu:
                bad = self._nonfinite_host(state, ids)
                if bad.size == 0:
                    return bad
            else:
                patches, capacity = self._upload(ids, 'guard'), ids.size
                self._touched_count.fill_(int(ids.size))
                count, slot_index = self._touched_count, 0
        if not (self._cpu and not cache.last_resident):
            self._bad_count.zero_()
            wp.launch(find_nonfinite, dim=capacity, inputs=[
                patches, count, slot_index, bpp, model.segments, state.nodes, state.lodge,
                self._bad, self._bad_count], device=model.device)
            if int(self._bad_count.numpy()[0]) == 0:
                return np.zeros(0, dtype=np.int64)
            bad = np.flatnonzero(self._bad.numpy())
            self._bad.zero_()
        listed = self._upload(bad, 'repair')
        wp.launch(restore_blades, dim=bad.size * bpp, inputs=[
            listed, bpp, model.segments, model.root, model.length, model.rest_dir,
            state.nodes, state.lodge, state.gen, state.force, state.num], device=model.device)
        state.unsettled[bad] = True
        if state.unsettled_dev is not None:
            wp.launch(mark_listed, dim=bad.size, inputs=[listed, state.unsettled_dev],
                      device=model.device)
        cache.forget_blades()
        self._mark_stale(state, bad)
        return bad

    def _nonfinite_host(self, state: GrassState, ids: np.ndarray) -> np.ndarray:
        """The listed patches with a non-finite blade vertex or lodging direction (CPU: the
        arrays are read in place). One float32 sum per patch finds candidates (any NaN or
        infinity makes it non-finite; ~0.2 ms for 400 patches of 64 blades, a fifth of the
        one-thread-per-patch kernel's time on one core), an exact test confirms them."""
        count, bpp = self.model.layout.patch_count, self.model.layout.blades_per_patch
        nodes = state.nodes.numpy().reshape(self.model.segments + 1, count, bpp * 3)
        lodge = state.lodge.numpy().reshape(count, bpp * 3)
        with np.errstate(over='ignore', invalid='ignore'):
            total = nodes[:, ids].sum(axis=(0, 2)) + lodge[ids].sum(axis=1)
        suspect = ids[~np.isfinite(total)]
        if suspect.size == 0:
            return suspect
        finite = np.isfinite(nodes[:, suspect]).all(axis=(0, 2)) \
            & np.isfinite(lodge[suspect]).all(axis=1)
        return suspect[~finite]

    def refresh(self, state: GrassState | None) -> None:
        """Bring `state.patch_flat` up to date: the steps leave the flattened fractions of the
        patches they deformed to this call (the map is read at a few hertz, the blades move at
        50), so a patch is summed once however many steps it moved in. The host step marks
        them (`_mark_stale`), the resident step on the device (`finish_patches`; on the GPU
        the per-step sum had cost 25 us of the 136 us of a step's kernels, H200)."""
        cache = None if state is None else state.solver_cache
        if cache is None or cache.owner() is not state or not cache.stale_any:
            return
        cache.stale_any = False
        model = self.model
        wp.launch(patch_flattened, dim=model.layout.patch_count, inputs=[
            model.layout.blades_per_patch, state.nodes, model.segments, model.rest_tip_z,
            cache.stale, state.patch_flat], device=model.device)

    def _mark_stale(self, state: GrassState, patch_ids: np.ndarray) -> None:
        """Mark the listed patches' flattened fractions stale (host step)."""
        cache = self.cache(state)
        cache.stale_any = True
        if self._cpu:
            cache.stale.numpy()[patch_ids] = 1
        else:
            wp.launch(mark_listed, dim=patch_ids.size, device=self.model.device,
                      inputs=[self._upload(patch_ids, 'stale'), cache.stale])

    def _collide_jobs(self, state: GrassState, moving: list[VehicleControl],
                      masks: list[np.ndarray], contact_ids: np.ndarray, overlap: bool
                      ) -> list[Callable[[], None]]:
        """The collision launches, each vehicle over its own patches (`masks`), in shares.

        Vehicles whose patches do not overlap each overwrite their own blades' contacts and run
        in any order. Where they `overlap`, they clear the union (`contact_ids`) first and add
        their forces in vehicle order (a float sum's bits depend on it), so they are run here,
        not returned.
        """
        if contact_ids.size == 0:
            return []
        cache = self.cache(state)
        for c in moving:
            if c.index not in self._placed:
                self.place(c, recorded=True)
        if overlap:
            cache.collided.clear()
            self.clear(state, self._upload(contact_ids, 'contact'), contact_ids.size)
            for k, (c, mask) in enumerate(zip(moving, masks)):
                ids = np.flatnonzero(mask.ravel())
                self.collide(state, c, self._upload(ids, f'vehicle{k}'), ids.size,
                             accumulate=True, placed=True)
            return []
        jobs = []
        for k, (c, mask) in enumerate(zip(moving, masks)):
            ids = contact_ids if len(moving) == 1 else np.flatnonzero(mask.ravel())
            if self._holds_still(state, c, ids):
                jobs += self._jobs(rearm_contacts, ids, f'vehicle{k}', [
                    c.index, state.num, state.hit_vehicle, state.gen, self._patch_hit,
                    self._no_gate, GATE_NONE], self._threads)
            elif self._cpu and self.cull:
                # The dense baseline (cull off) takes the per-blade kernel below: every blade's
                # segments against the tree, without the patch box test or kept boxes.
                jobs += self._jobs(collide_patches, ids, f'vehicle{k}',
                                   self._collide_inputs(state, c.index, False)[:-2] + [
                                       cache.bounds_lo, cache.bounds_hi, cache.bounds_valid],
                                   self._threads, per_patch=True)
            else:
                jobs += self._jobs(collide_segments, ids, f'vehicle{k}',
                                   self._collide_inputs(state, c.index, False), self._threads)
        return jobs

    def _holds_still(self, state: GrassState, control: VehicleControl,
                     ids: np.ndarray) -> bool:
        """Would this vehicle's collision write exactly what its last one did? Then it need not
        run again (`rearm_contacts` restores its hits), and it is recorded as run now.

        True when the vehicle stands still (zero velocity: its contacts are held, see
        `deform_blades`, not exact precision), it collided in the last step alone on its
        patches from the same pose with the same tuning, and no blade of its patches has
        moved since (none of them is unsettled: a patch is unsettled after a step in which any
        of its blades changed). The collision reads only those blades and the pose.
        """
        cache = self.cache(state)
        row = self._control_rows[control.index].tobytes()
        last = cache.collided.get(control.index)
        cache.collided[control.index] = (row, cache.host_steps, self.config)
        return bool(last == (row, cache.host_steps - 1, self.config)
                    and self.config.precision < EXACT_DEPTH and self.blade_level is None
                    and not np.any(control.velocity) and not state.unsettled[ids].any())

    def step_resident(self, state: GrassState, controls: list[VehicleControl],
                      dt: float) -> StepStats:
        """The step with culling on the device (`_resident_launches`).

        The device-built lists hold the host step's patch sets (root box reach, hit patches
        dilated by the propagation reach, unsettled patches), so results are the same; no patch
        list goes up and no flag comes down, which is what a GPU needs. Blade counts are not
        reported (-1).
        """
        model, cfg = self.model, self.config
        stats = StepStats(contact_blades=-1, active_blades=-1)
        cache = self.cache(state)
        cache.stale_any = True          # `finish_patches` marks them
        cache.bounds_kept = False       # it moves blades without keeping the host step's boxes
        state.time += dt
        moving = [c for c in controls if self._culler.root_reaches_field(c)]
        stats.generations = self.generations([math.hypot(*c.velocity.tolist())
                                              for c in moving])
        self.write_controls(moving, dt)
        if not model.device.startswith('cuda'):
            self._resident_launches(state, stats.generations)
        else:
            # One graph per configuration and generation count: inputs come from the control
            # array, so a replay costs one small copy and one launch.
            key = (cfg, stats.generations)
            graph = cache.graphs.get(key)
            if graph is None:
                with wp.ScopedCapture(device=model.device) as capture:
                    self._resident_launches(state, stats.generations)
                graph = cache.graphs[key] = capture.graph
            wp.capture_launch(graph)
        self.last_stats = stats
        return stats

    def _resident_launches(self, state: GrassState, generations: int) -> None:
        """The resident step's launches: patch lists built and used on the device.

        Each vehicle lists the patches its root box can reach (`gate_vehicle`), collides over
        them; the hit patches give the propagation domain and, with the unsettled ones, the
        active patches (`mark_domain`). The per-blade launches cover a list's capacity and
        idle past its length, so one captured graph serves every step.
        """
        model, layout = self.model, self.model.layout
        count = layout.patch_count
        ox, oy = model.config.origin
        px, py = layout.patches
        nveh = len(model.vehicles)
        lists, counts = self._lists_dev, self._counts
        counts.zero_()
        vehicles = [VehicleControl(i, np.eye(3), np.zeros(3), np.zeros(3)) for i in range(nveh)]
        for c in vehicles:          # inactive vehicles return at once (control flag 0)
            self.place(c)
            a = model.vehicles[c.index].arrays
            wp.launch(gate_vehicle, dim=count, inputs=[
                a['world_lo'], a['world_hi'], ox, oy, model.config.patch_size, px,
                model.max_length, self._control, c.index, counts, lists[c.index]],
                device=model.device)
        accumulate = nveh > 1
        if accumulate:              # clearing a patch listed twice is harmless
            for c in vehicles:
                self.clear(state, lists[c.index], count, gate=self._listed(c.index))
        for c in vehicles:
            self.collide(state, c, lists[c.index], count, accumulate=accumulate,
                         gate=self._listed(c.index), placed=True)
        radius = math.ceil(generations / layout.side)
        domain, active = lists[nveh], lists[nveh + 1]
        wp.launch(mark_domain, dim=count, inputs=[
            self._patch_hit, radius, px, py, state.unsettled_dev, self._active, counts, nveh,
            domain, active], device=model.device)
        self.propagate(state, domain, count, generations, gate=self._listed(nveh))
        self.deform(state, active, count, 0.0, gate=self._listed(nveh + 1))
        wp.launch(finish_patches, dim=count, inputs=[self._moving, self._active,
                                                     state.unsettled_dev, self._patch_hit,
                                                     self.cache(state).stale],
                   device=model.device)

    def _listed(self, slot: int) -> tuple[wp.array, int]:
        """Gate for a launch over device list `slot`: its length on the device."""
        return self._counts[slot:slot + 1], GATE_COUNT

    def clear(self, state: GrassState, patches: wp.array, count: int,
              gate: Gate = None) -> None:
        """Reset the contact buffers of the listed patches (only gated ones, with a gate)."""
        self._launch(clear_contacts, patches, count,
                     [state.force, state.gen, state.num, state.hit_vehicle, state.travel_dir,
                      *self._gate_args(gate)], gate)

    def _gate_args(self, gate: Gate) -> list:
        """Kernel gate inputs: none, a per-patch mask, or (array, mode) as from `_listed`."""
        if gate is None:
            return [self._no_gate, GATE_NONE]
        if isinstance(gate, tuple):
            return list(gate)
        return [gate, GATE_MASK]

    def write_controls(self, active: list[VehicleControl], dt: float) -> None:
        """Put this step's vehicle inputs and dt into the device control array."""
        rows = self._control_rows
        rows[:] = 0.0
        for c in active:
            rows[c.index] = control_row(c)
        rows[-1, 0] = 1.0 - math.exp(-dt / self.config.spring_tau)
        self._copy_controls()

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
        a = veh.arrays
        params = [a['center'], a['axes'], a['half'], a['eqn'], self._control, control.index,
                  a['world_center'], a['world_axes'], a['world_eqn'], a['world_lo'],
                  a['world_hi']]
        dim = self._placed_nodes(veh.tree)
        if recorded:
            self._launches.launch(place_boxes, 'place', dim, [], params)
        else:
            wp.launch(place_boxes, dim=dim, inputs=params, device=self.model.device)

    def _placed_nodes(self, tree) -> int:
        """Nodes a descent to this precision can visit: those of depth <= precision, a prefix
        of the breadth-first node order (exact precision tests only the root box, and the
        contact mask's cut, `_step_mask`, goes to CULL_DEPTH)."""
        depth = CULL_DEPTH if self.config.precision >= EXACT_DEPTH else self.config.precision
        return int(np.searchsorted(tree.depth, depth, side='right'))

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
                     self._collide_inputs(state, control.index, accumulate, gate), gate)

    def _collide_inputs(self, state: GrassState, index: int, accumulate: bool,
                        gate: Gate = None) -> list:
        """`collide_segments` inputs after the patch list (see `collide`)."""
        model, cfg = self.model, self.config
        veh = model.vehicles[index]
        a = veh.arrays
        return [state.nodes, model.segments, self._control, index,
                a['world_center'], a['world_axes'], a['half'], a['world_eqn'], a['world_lo'],
                a['world_hi'], a['left'], a['right'], a['depth'], a['children_inside'],
                veh.mesh.id, min(cfg.precision, EXACT_DEPTH), int(cfg.precision >= EXACT_DEPTH),
                cfg.eqn_min, int(accumulate),
                state.force, state.gen, state.num, state.normal, state.hit_vehicle,
                state.travel_dir, self._patch_hit, *self._gate_args(gate)]

    def propagate(self, state: GrassState, patches: wp.array, count: int,
                  generations: int, gate: Gate = None,
                  domain: np.ndarray | None = None) -> None:
        """Spread the direct forces for `generations` generations over the listed patches.

        With `domain` (the listed patches as a (patches_y, patches_x) mask, host path), each
        generation after the first runs only on the patches next to those the previous one
        reached, and propagation stops as soon as a generation reaches nothing; on CPU all
        generations then run in one launch that visits only the neighbours of the blades the
        previous generation reached (`propagate_frontier`), with the same result.
        """
        model, cfg = self.model, self.config
        px, py = model.layout.patches
        if domain is not None and not model.device.startswith('cuda'):
            if generations > 0:
                flags = self._in_domain.numpy()
                ids = np.flatnonzero(domain.ravel())
                flags[ids] = 1
                self._launches.launch(propagate_frontier, 'propagate', 1, [patches, count], [
                    model.layout.blades_per_patch, model.layout.side, px, py,
                    generations, cfg.attenuation, cfg.life_threshold, state.gen, state.force,
                    state.num, state.travel_dir, self._in_domain, self._frontier_blades])
                flags[ids] = 0
            return
        for g in range(1, generations + 1):
            self._launch(propagate_generation, patches, count, [
                model.layout.side, px, py, g, cfg.attenuation, cfg.life_threshold,
                state.gen, state.force, state.num, state.travel_dir, *self._gate_args(gate),
                self._frontier], gate)
            if domain is None or g == generations:
                continue
            reached = self._frontier.numpy().reshape(self._patch_shape) != 0
            self._frontier.zero_()
            ids = np.flatnonzero((dilate(reached, 1) & domain).ravel())
            if ids.size == 0:
                break
            patches, count = self._upload(ids, 'frontier'), ids.size
        if domain is not None:
            self._frontier.zero_()

    def deform(self, state: GrassState, patches: wp.array, count: int, dt: float,
               gate: Gate = None) -> None:
        """Bend, spring back and lodge the listed patches' blades (eqs. 10-13)."""
        self._moving.zero_()
        self._launch(deform_blades, patches, count, self._deform_inputs(state, gate), gate)

    def _deform_inputs(self, state: GrassState, gate: Gate = None) -> list:
        """`deform_blades` inputs after the patch list (see `deform`)."""
        model, cfg = self.model, self.config
        return [state.nodes, model.segments, model.length, model.rest_dir, model.stiffness,
                state.gen, state.force, state.num, state.travel_dir, state.lodge,
                cfg.bend_gain, cfg.weight_m, cfg.weight_a, cfg.weight_b, cfg.weight_c,
                self._scalars, cfg.plasticity, cfg.ground_clearance,
                int(cfg.precision >= EXACT_DEPTH), len(model.vehicles),
                self._mesh_ids, self._control, self._mesh_lo, self._mesh_hi,
                1.5 * model.max_length, SETTLE_EPS, self._moving, *self._gate_args(gate)]


def _pushing(hit: np.ndarray, moving: list[VehicleControl], masks: list[np.ndarray]
             ) -> np.ndarray:
    """The hit patches whose blades can push their neighbours (§3.3.1): not those of a
    vehicle standing still, whose contacts have zero force (below any life threshold). For
    vehicles on patches of their own (where they overlap, their forces add up)."""
    out = hit
    for c, m in zip(moving, masks):
        if not np.any(c.velocity):
            out = out & ~m
    return out


def _cpu_affinity() -> set:
    import os
    try:
        return os.sched_getaffinity(0)
    except AttributeError:
        return set(range(os.cpu_count() or 1))
