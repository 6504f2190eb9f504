"""The host-culled step of `SolverTrample` (the CPU default): culling on the host, kernels
over listed patches, split over CPU threads.

Per step: the patches whose blades can reach a vehicle (`_step_mask`, map frame), collision
over them, propagation over the hit patches dilated by its reach, deformation over those and
the patches still springing back (`GrassState.unsettled`). What it keeps between steps lives
on the state (`SolverCache`). Nothing per step loops over blades in Python.
"""

from __future__ import annotations

from collections import deque
from functools import partial
import math
from typing import Callable

import numpy as np
import warp as wp

from grass_sim.config import EXACT_DEPTH
from grass_sim.core.control import VehicleControl
from grass_sim.core.state import GrassState, kernel_time
from grass_sim.kernels.collide import collide_patches, collide_segments, rearm_contacts
from grass_sim.kernels.culling import cull_window
from grass_sim.kernels.deform import deform_blades
from grass_sim.kernels.geometry import GATE_NONE
from grass_sim.solver.scheduling import drain
from grass_sim.solver.stats import StepStats
from grass_sim.tolerances import CULL_SLACK

DEFORM_SHARES = 2
"""Shares per CPU thread of a deformation launch: taken from a queue by whichever thread is
free, so neither waits long for the other at the end."""


class HostStep:
    """The host-culled path of `SolverTrample` (a mixin: it uses the solver's stages and
    scratch buffers)."""

    def _host_step(self, state: GrassState, controls: list[VehicleControl],
                   dt: float) -> StepStats:
        """The host-culled step (see `SolverTrample.step`): NumPy culling on the patch grid,
        kernels over the listed patches, split over CPU threads."""
        stats = StepStats()
        # Rows for every vehicle that can reach the grass (a vehicle whose mask turns out
        # empty touches no blade either), so the masks can come from the placed boxes.
        reaching = [c for c in controls
                    if not self.cull or self._culler.root_reaches_field(c)]
        self.write_controls(reaching, dt, kernel_time(state, state.time + dt))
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
        stats.generations = self.generations(self.contact_speeds(moving))
        self.cache(state).host_steps += 1
        self._host_stages(state, moving, masks, contact, stats)
        self.last_stats = stats
        return stats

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
        (`cull_window`), the same test; the control
        row must be written. A vehicle standing still gets its last mask."""
        culler, precision = self._culler, self.config.precision
        size = self.config.precision_size
        last = culler.cached(control, precision, size)
        if last is not None:
            return last
        if not self.cull or not self._cpu:
            return self.contact_mask(control)
        self.place(control, recorded=True)
        self._placed.add(control.index)
        cells, window, cut = culler.contact_window(control, precision, size)
        mask = np.zeros(self._patch_shape, dtype=bool)
        if window is not None:
            x0, x1, y0, y1 = window
            key = (control.index, cut.tobytes())
            cut_dev = self._cuts.get(key)
            if cut_dev is None:
                cut_dev = self._cuts[key] = wp.array(cut, dtype=wp.int32,
                                                     device=self.model.device)
            cfg, ps = self.model.config, self.model.config.patch_size
            size = (x1 - x0) * (y1 - y0)
            if self._mask_flags.shape[0] < size:
                self._mask_flags = wp.zeros(2 * size, dtype=wp.int32, device=self.model.device)
            self._sched.launches.launch(cull_window, f'mask{control.index}',
                                        size, [x0, y0, x1 - x0], [
                cfg.origin[0], cfg.origin[1], ps, self.model.max_length,
                culler.shadow_margin + CULL_SLACK, cut_dev, cut.size,
                self.model.vehicles[control.index].arrays, self._mask_flags])
            flags = self._mask_flags.numpy()[:size].reshape(y1 - y0, x1 - x0) != 0
            mask = self.model.pool.window_mask(x0, x1, y0, y1, flags)
        culler.remember(control, precision, mask, cells, size)
        return mask, cells

    def _host_stages(self, state: GrassState, moving: list[VehicleControl],
                     masks: list[np.ndarray], contact: np.ndarray, stats: StepStats) -> None:
        """Collide, propagate and deform over host-culled patch lists, on all CPU threads.

        Patches out of the vehicles' reach this step (further than the propagation can carry
        from any contact patch) only spring back: a pool thread deforms them while this one
        collides and propagates (serial), so no core idles. Every blade's result is its own,
        so the schedule changes no bit of the state.
        """
        model, bpp = self.model, self.model.layout.blades_per_patch
        dilate = model.pool.dilate
        level = None if self.blade_level is None else self.blade_level.ravel()
        contact_ids = np.flatnonzero(contact.ravel())
        stats.contact_blades = contact_ids.size * bpp
        active = state.unsettled if level is None else state.unsettled & level
        reach = math.ceil(stats.generations / model.layout.side)
        # Vehicles whose patches overlap add up their forces there (see `_collide_jobs`).
        overlap = sum(int(np.count_nonzero(m)) for m in masks) > contact_ids.size
        near = dilate(contact, reach).ravel() if contact_ids.size else None
        self._moving.zero_()
        sched, pool = self._sched, self._sched.pool
        inputs = self._deform_inputs(state, per_patch=True)
        shares = DEFORM_SHARES * sched.threads
        far = deque(sched.jobs(deform_blades, np.flatnonzero(active & ~near), 'far', inputs,
                               shares, per_patch=True) if near is not None else [])
        # Collision shares in a queue too, taken by whichever thread is free: handed out
        # half and half, the pool thread's half (started late: it wakes up) kept this one
        # waiting for it.
        collide = deque(self._collide_jobs(state, moving, masks, contact_ids, overlap))
        collide_done = pool.submit(drain, collide) if collide and pool is not None else None
        far_done = [pool.submit(drain, far)] if far and pool is not None else []
        drain(collide)
        if collide_done is not None:
            collide_done.result()
        if near is not None:
            hit = self._patch_hit.numpy() != 0
            self._patch_hit.zero_()
            hit_ids = np.flatnonzero(hit.ravel())
            self._hit_listed.fill_(int(hit_ids.size))
            self.count_hits(state, sched.upload(hit_ids, 'hits'), hit_ids.size,
                            self._hit_listed, 0)
            domain = dilate(hit if overlap else _pushing(hit, moving, masks), reach)
            if self.blade_level is not None:
                domain &= self.blade_level
            domain_ids = np.flatnonzero(domain.ravel())
            # The patches in reach that nothing hit nor can push this step (outside the
            # propagation's domain) only spring back: the pool thread deforms them while
            # this one propagates (it writes only blades of its domain).
            early = active & near & ~domain.ravel() & ~hit.ravel()
            far.extend(sched.jobs(deform_blades, np.flatnonzero(early), 'early', inputs,
                                  shares, per_patch=True))
            if far and pool is not None:
                far_done.append(pool.submit(drain, far))
            self.propagate(state, sched.upload(domain_ids, 'domain'), domain_ids.size,
                           stats.generations, domain=domain)
            state.unsettled[domain_ids] = True
            state.unsettled[hit.ravel() if level is None else hit.ravel() & level] = True
            active = state.unsettled if level is None else state.unsettled & level
            near = near & ~early
        # The rest in a queue too: each thread takes the next chunk when free, so neither
        # waits long for the other at the end.
        rest = deque(sched.jobs(deform_blades,
                                np.flatnonzero(active if near is None else active & near),
                                'near', inputs, shares, per_patch=True))
        rest_done = pool.submit(drain, rest) if pool is not None else None
        drain(far)                     # what the pool thread has not taken yet
        drain(rest)
        for f in (*far_done, rest_done):
            if f is not None:
                f.result()
        active_ids = np.flatnonzero(active)
        self.cache(state).touched = active_ids
        stats.active_blades = active_ids.size * bpp
        if active_ids.size:
            state.unsettled[active_ids] = self._moving.numpy()[active_ids] != 0
            self._mark_stale(state, active_ids)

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
        cache, sched = self.cache(state), self._sched
        for c in moving:
            if c.index not in self._placed:
                self.place(c, recorded=True)
        if overlap:
            cache.collided.clear()
            cache.held.clear()
            self.clear(state, sched.upload(contact_ids, 'contact'), contact_ids.size)
            for k, (c, mask) in enumerate(zip(moving, masks)):
                ids = np.flatnonzero(mask.ravel())
                if self._cpu and self.cull:
                    # The per-patch kernel with its box test and kept boxes, as without overlap
                    # (the per-blade one took about 4 ms a launch in the demo's crossing), each
                    # vehicle's shares on both threads before the next vehicle adds its forces.
                    _run_all(sched, sched.jobs(collide_patches, ids, f'vehicle{k}', [
                        *self._collide_inputs(state, c.index, True), cache.bounds_lo,
                        cache.bounds_hi, cache.bounds_valid], sched.threads, per_patch=True))
                else:
                    self.collide(state, c, sched.upload(ids, f'vehicle{k}'), ids.size,
                                 accumulate=True, placed=True)
            return []
        jobs = []
        for k, (c, mask) in enumerate(zip(moving, masks)):
            ids = contact_ids if len(moving) == 1 else np.flatnonzero(mask.ravel())
            if self._holds_still(state, c, ids):
                if self._cpu:
                    jobs.append(partial(self._rearm_on_host, state, c.index, ids))
                else:
                    jobs += sched.jobs(rearm_contacts, ids, f'vehicle{k}', [
                        c.index, cache.contacts, self._patch_hit], sched.threads,
                        per_patch=True)
            elif self._cpu and self.cull:
                # The dense baseline (cull off) takes the per-blade kernel below: every blade's
                # segments against the tree, without the patch box test or kept boxes.
                jobs += sched.jobs(collide_patches, ids, f'vehicle{k}', [
                    *self._collide_inputs(state, c.index, False), cache.bounds_lo,
                    cache.bounds_hi, cache.bounds_valid], sched.threads,
                    per_patch=True)
            else:
                jobs += sched.jobs(collide_segments, ids, f'vehicle{k}', [
                    *self._collide_inputs(state, c.index, False), self._no_gate, GATE_NONE],
                    sched.threads)
        return jobs

    def _holds_still(self, state: GrassState, control: VehicleControl,
                     ids: np.ndarray) -> bool:
        """Would this vehicle's collision write exactly what its last one did? Then it need not
        run again (`rearm_contacts` restores its hits), and it is recorded as run now.

        True when the vehicle stands still (v = 0 and w = 0: its contacts are held, see
        `deform_blades`, not exact precision), it collided in the last step alone on its
        patches from the same pose with the same tuning, and no blade of its patches has
        moved since (none of them is unsettled: a patch is unsettled after a step in which any
        of its blades changed). The collision reads only those blades and the pose.
        """
        cache = self.cache(state)
        row = self._control_rows[control.index].tobytes()
        last = cache.collided.get(control.index)
        cache.collided[control.index] = (row, cache.host_steps, self.config)
        still = bool(last == (row, cache.host_steps - 1, self.config)
                     and self.config.precision < EXACT_DEPTH and self.blade_level is None
                     and control.stands_still() and not state.unsettled[ids].any())
        if not still:
            cache.held.pop(control.index, None)     # it collides now: new hits
        return still

    def _rearm_on_host(self, state: GrassState, vehicle: int, ids: np.ndarray) -> None:
        """`rearm_contacts` on the CPU by NumPy on the arrays in place: the blades the
        vehicle's last collision hit (found once while it holds still, kept in
        `SolverCache.held`) get gen = 0, their patches patch_hit = 1. The kernel tests every
        blade of the patches every step (about 0.4 ms a launch for the demo's parked rover
        on one thread); the hits cannot change while the vehicle holds still."""
        cache, bpp = self.cache(state), self.model.layout.blades_per_patch
        held = cache.held.get(vehicle)
        if held is None:
            blades = (ids[:, None] * bpp + np.arange(bpp)).ravel()
            hit = blades[(state.hit_vehicle.numpy()[blades] == vehicle)
                         & (state.num.numpy()[blades] > 0)]
            held = cache.held[vehicle] = (hit, np.unique(hit // bpp))
        state.gen.numpy()[held[0]] = 0
        self._patch_hit.numpy()[held[1]] = 1

    def _nonfinite_host(self, state: GrassState, ids: np.ndarray) -> np.ndarray:
        """The listed patches with a non-finite blade vertex or lodging direction (CPU: the
        arrays are read in place). One float32 sum per patch of the tips and the lodging
        directions finds candidates (any NaN or infinity makes it non-finite; the bending
        places each vertex from the one below, so a non-finite vertex the step wrote reaches
        the tip; a sum that merely overflows makes a candidate too), an exact test of every
        vertex confirms them. The sums are products with a vector of ones (a matrix-vector
        product: a few times faster than `sum(axis=1)` over rows this short)."""
        count, bpp = self.model.patch_count, self.model.layout.blades_per_patch
        nodes = state.nodes.numpy().reshape(self.model.segments + 1, count, bpp * 3)
        lodge = state.lodge.numpy().reshape(count, bpp * 3)
        ones = np.ones(bpp * 3, dtype=np.float32)
        with np.errstate(over='ignore', invalid='ignore'):
            total = np.take(nodes[-1], ids, axis=0) @ ones + np.take(lodge, ids, axis=0) @ ones
        suspect = ids[~np.isfinite(total)]
        if suspect.size == 0:
            return suspect
        finite = np.isfinite(nodes[:, suspect]).all(axis=(0, 2)) \
            & np.isfinite(lodge[suspect]).all(axis=1)
        return suspect[~finite]


def _pushing(hit: np.ndarray, moving: list[VehicleControl], masks: list[np.ndarray]
             ) -> np.ndarray:
    """The hit patches whose blades can push their neighbours (§3.3.1): not those of a
    vehicle standing still (v = 0 and w = 0), whose contacts have zero force (below any life
    threshold). For vehicles on patches of their own (where they overlap, their forces add
    up)."""
    out = hit
    for c, m in zip(moving, masks):
        if c.stands_still():
            out = out & ~m
    return out


def _run_all(sched, jobs: list[Callable[[], None]]) -> None:
    """Run the jobs on this thread and the scheduler's pool thread; return when all are done."""
    queue = deque(jobs)
    helper = sched.pool.submit(drain, queue) if sched.pool is not None and len(queue) > 1 \
        else None
    drain(queue)
    if helper is not None:
        helper.result()
