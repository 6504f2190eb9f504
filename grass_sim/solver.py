"""SolverTrample: one step of collision, propagation and deformation (paper §3).

`step(state, controls, dt)` culls on the host (a few small NumPy operations on the patch grid),
then launches kernels only over the patches that can be touched:
  1. cells whose blades can reach the vehicle's root box (paper §3.2 step 2), refined to patches
     that can reach a node of the tree cut at depth <= CULL_DEPTH that comes down to grass height;
  2. those patches dilated by the propagation reach, for propagation;
  3. plus patches still springing back from an earlier contact, for deformation.
Nothing per step loops over blades in Python.
"""

from __future__ import annotations

import math
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from typing import Callable

import numpy as np
import warp as wp

from grass_sim.config import EXACT_DEPTH, SolverConfig
from grass_sim.control import VehicleControl
from grass_sim.kernels.collide import (CONTROL_WIDTH, clear_contacts, collide_segments,
                                       place_boxes)
from grass_sim.kernels.deform import deform_blades
from grass_sim.kernels.geometry import GATE_COUNT, GATE_MASK, GATE_NONE
from grass_sim.kernels.propagate import propagate_generation, propagate_serial
from grass_sim.kernels.resident import finish_patches, gate_vehicle, mark_domain
from grass_sim.kernels.trampling import patch_flattened
from grass_sim.model import GrassModel
from grass_sim.state import GrassState

CULL_DEPTH = 6
"""Deepest tree cut whose boxes refine the cell culling to patches (never deeper than the
precision, so culling stays conservative)."""
SETTLE_EPS = 1.0e-3
"""A blade whose tip is this close to its lodged rest pose [m] snaps onto it and stops moving."""
Gate = wp.array | tuple[wp.array, int] | None
"""Which listed patches a launch covers: all (None), those of a per-patch mask, or the first
n of a device-built list (`SolverTrample._listed`)."""

RECORDED_LAUNCHES = 256
"""Recorded launches kept (`SolverTrample._replay_launch`); more are dropped and re-recorded."""

SPLIT_MIN = 16384
"""Launches over fewer blades run on one CPU thread (splitting costs more than it saves)."""
KERNEL_MODULES = ('grass_sim.kernels.collide', 'grass_sim.kernels.propagate',
                  'grass_sim.kernels.deform', 'grass_sim.kernels.trampling',
                  'grass_sim.kernels.resident')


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


def _box_corners(tree, nodes: np.ndarray) -> np.ndarray:
    """Corners of the tree's boxes `nodes`, (K, 8, 3) vehicle frame [m]."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                     dtype=np.float64)
    half = tree.half[nodes].astype(np.float64)            # (K, 3)
    axes = tree.axes[nodes].astype(np.float64)            # (K, 3, 3) rows u v w
    offs = np.einsum('ci,ki,kij->kcj', signs, half, axes)
    return tree.center[nodes][:, None, :].astype(np.float64) + offs


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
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


def _footprints(axes: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rectangles holding boxes' shadows on the ground: unit directions u (K, 2), extents (K, 2).

    u is the horizontal direction of each box's axis with the longest horizontal part; the
    extents along u and its perpendicular sum the axes' projections (the shadow is their
    Minkowski sum). axes: (K, 3, 3) rows u v w in the map frame; half: (K, 3) [m].
    """
    flat = axes[:, :, :2]                                               # (K, 3, 2)
    pick = np.argmax(np.linalg.norm(flat, axis=2), axis=1)
    u = flat[np.arange(len(flat)), pick]
    u = u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)
    ext_u = np.sum(half * np.abs(np.einsum('kij,kj->ki', flat, u)), axis=1)
    ext_v = np.sum(half * np.abs(np.einsum('kij,kj->ki', flat, v)), axis=1)
    return u, np.stack([ext_u, ext_v], axis=1)


def quat_from_rotation(r) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix (3 x 3, nested sequences or array)."""
    # Plain floats: this runs per vehicle per step on the host (NumPy on 3 x 3 costs more).
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = (
        (float(a), float(b), float(c)) for a, b, c in r)
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s]
    else:
        m = ((m00, m01, m02), (m10, m11, m12), (m20, m21, m22))
        diag = (m00, m11, m22)
        i = diag.index(max(diag))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i][i] - m[j][j] - m[k][k])
        q = [0.0, 0.0, 0.0, (m[k][j] - m[j][k]) / s]
        q[i] = 0.25 * s
        q[j] = (m[j][i] + m[i][j]) / s
        q[k] = (m[k][i] + m[i][k]) / s
    n = math.sqrt(sum(c * c for c in q))
    return q[0] / n, q[1] / n, q[2] / n, q[3] / n


def world_to_vehicle(control: VehicleControl) -> list[float]:
    """The inverse of the vehicle's pose as Warp transform components (px py pz qx qy qz qw)."""
    r = control.rotation.tolist()
    p = control.position.tolist()
    rt = [[r[0][i], r[1][i], r[2][i]] for i in range(3)]
    t = [-(rt[i][0] * p[0] + rt[i][1] * p[1] + rt[i][2] * p[2]) for i in range(3)]
    return t + list(quat_from_rotation(rt))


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
        self._reached = wp.zeros((2, model.layout.patch_count), dtype=wp.int32, device=d)
        self._lists: dict[str, wp.array] = {}
        self._recorded: dict[tuple, tuple] = {}
        self._masks: dict[int, tuple] = {}
        self._no_gate = wp.zeros(1, dtype=wp.int32, device=d)
        rows = max(1, len(v))
        # Rows 0..V-1: vehicles (see CONTROL_WIDTH); last row: step scalars (spring factor).
        self._control = wp.zeros((rows + 1, CONTROL_WIDTH), dtype=wp.float32, device=d)
        cuda = d.startswith('cuda')
        self._control_host = wp.zeros((rows + 1, CONTROL_WIDTH), dtype=wp.float32,
                                      device='cpu', pinned=True) if cuda else self._control
        self._control_rows = self._control_host.numpy()
        self._scalars = self._control[rows]
        self._root_corners = [_box_corners(m.tree, np.array([0]))[0] for m in v]
        self._graphs: dict[tuple, object] = {}
        count = model.layout.patch_count
        self._all_patches = wp.array(np.arange(count, dtype=np.int32), device=d)
        # Resident step: per-step patch lists built on the device (one per vehicle, the
        # propagation domain, the active patches) and their lengths (vehicles, domain, active).
        self._lists_dev = wp.zeros((len(v) + 2, count), dtype=wp.int32, device=d)
        self._counts = wp.zeros(len(v) + 2, dtype=wp.int32, device=d)
        self._active = wp.zeros(count, dtype=wp.int32, device=d)
        # Launches over a device list's capacity run as this many blocks striding over it
        # (idle past the list's length), not one thread per listed blade (0: no cap).
        self._max_blocks = 4 * wp.get_device(d).sm_count if cuda else 0
        self.blade_level: np.ndarray | None = None
        """Optional (patches_y, patches_x) bool mask of patches simulated as blades; None = all.
        Patches outside it are left to the level-of-detail layer (billboards)."""
        self.last_stats = StepStats()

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
              flatten: list | None = None) -> list[Callable[[], None]]:
        """Launches over the blades of the listed patches, in up to `shares` interleaved shares
        (patches alternate between shares, so their costs match; small lists stay whole).
        With `flatten` (`patch_flattened`'s inputs after the list), each share then updates
        its patches' flattened fractions."""
        bpp = self.model.layout.blades_per_patch
        shares = max(1, min(shares, ids.size * bpp // 1024))
        jobs = []
        for i in range(shares):
            part = ids[i::shares]
            if part.size:
                patches = self._upload(part, f'{slot}.{i}')
                job = partial(self._replay_launch, kernel, f'{slot}.{i}', part.size * bpp,
                              [patches, 0, bpp], inputs)
                if flatten is not None:
                    job = partial(_in_turn, job, partial(
                        self._replay_launch, patch_flattened, f'{slot}.{i}', part.size,
                        [patches, bpp], flatten))
                jobs.append(job)
        return jobs

    def _replay_launch(self, kernel, slot: str, dim: int, head: list, inputs: list) -> None:
        """`wp.launch(kernel, dim, head + inputs)` from a recorded launch: packing a kernel's
        thirty arguments costs ~40 us of Python (holding the GIL) per launch, updating the
        changed ones ~10. One record per kernel, slot (so threads never share one) and inputs."""
        key = (kernel.key, slot, tuple(id(x) if isinstance(x, wp.array) else x for x in inputs))
        entry = self._recorded.get(key)
        if entry is None:
            if len(self._recorded) > RECORDED_LAUNCHES:
                self._recorded.clear()
            cmd = wp.launch(kernel, dim=dim, inputs=head + inputs, device=self.model.device,
                            record_cmd=True)
            # The inputs stay referenced, so no array in the key is freed and its id reused.
            self._recorded[key] = (cmd, inputs, list(head))
        else:
            cmd, last = entry[0], entry[2]
            for i, value in enumerate(head):
                if value is not last[i]:
                    cmd.set_param_at_index(i, value)
                    last[i] = value
            cmd.set_dim(dim)
        cmd.launch()

    def _share(self, jobs: list[Callable[[], None]]) -> tuple[list, list]:
        """Hand all but every n-th job (n threads) to the pool: (jobs left to run here, futures)."""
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
        """Patches whose blades can reach the vehicle, and the count of cells culled in.

        A vehicle standing still gets its last mask again (it depends on the pose alone).

        Returns:
            (mask, cells): mask is a read-only (patches_y, patches_x) bool array; cells counts
            the cells whose blade bounding box overlaps the vehicle's root box (§3.2 step 2).
        """
        key = (control.rotation.tobytes(), control.position.tobytes(), self.config.precision,
               self.cull)
        last = self._masks.get(control.index)
        if last is not None and last[0] == key:
            return last[1], last[2]
        mask, cells = self._contact_mask(control)
        mask.flags.writeable = False
        self._masks[control.index] = (key, mask, cells)
        return mask, cells

    def _contact_mask(self, control: VehicleControl) -> tuple[np.ndarray, int]:
        model = self.model
        tree = model.vehicles[control.index].tree
        reach = model.max_length
        mask = np.zeros(self._patch_shape, dtype=bool)
        if not self.cull:
            cx, cy = model.config.cells
            return ~mask, cx * cy
        root = self._root_corners[control.index] @ control.rotation.T + control.position
        lo, hi = root.min(axis=0), root.max(axis=0)
        if lo[2] > reach or hi[2] < 0.0:
            return mask, 0
        cfg = model.config
        ox, oy = cfg.origin
        cx, cy = cfg.cells
        c0 = np.clip(np.floor((lo[:2] - reach - (ox, oy)) / cfg.cell_size), 0, (cx, cy))
        c1 = np.clip(np.floor((hi[:2] + reach - (ox, oy)) / cfg.cell_size) + 1, 0, (cx, cy))
        cells = int(max(0, c1[0] - c0[0]) * max(0, c1[1] - c0[1]))
        if cells == 0:
            return mask, 0
        depth = min(self.config.precision, CULL_DEPTH)
        nodes = tree.cut(depth)
        corners = _box_corners(tree, nodes) @ control.rotation.T + control.position
        nlo, nhi = corners.min(axis=1), corners.max(axis=1)
        keep = np.flatnonzero((nlo[:, 2] <= reach) & (nhi[:, 2] >= 0.0))
        if keep.size == 0:
            return mask, cells
        lo, hi = nlo[keep, :2] - reach, nhi[keep, :2] + reach           # (K, 2) each
        x0, x1, y0, y1 = model.layout.patch_range(lo.min(axis=0), hi.max(axis=0))
        if x0 >= x1 or y0 >= y1:
            return mask, cells
        u, ext = _footprints(tree.axes[nodes[keep]].astype(np.float64) @ control.rotation.T,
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
        margin = reach + ps * math.sqrt(0.5)
        shadow = ((np.abs(dx * ux + dy * uy) <= ext[:, 0, None, None] + margin)
                  & (np.abs(dy * ux - dx * uy) <= ext[:, 1, None, None] + margin))
        mask[y0:y1, x0:x1] = (shadow & near_x[:, None, :] & near_y[:, :, None]).any(axis=0)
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
        """Advance `state` in place by dt [s] with the vehicles in `controls` (map frame)."""
        if self.resident and self.blade_level is None and self.cull:
            return self.step_resident(state, controls, dt)
        stats = StepStats()
        contact = np.zeros(self._patch_shape, dtype=bool)
        moving, masks = [], []
        for c in controls:
            mask, cells = self.contact_mask(c)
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
        self.write_controls(moving, dt)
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
        near = None
        if contact_ids.size:
            near = _dilate(contact, math.ceil(stats.generations / model.layout.side)).ravel()
        self._moving.zero_()
        inputs = self._deform_inputs(state)
        flatten = [state.nodes, model.segments, model.rest_tip_z, state.patch_flat,
                   self._no_gate, 0]
        far = deque(self._jobs(deform_blades, np.flatnonzero(active & ~near), 'far', inputs,
                               2 * self._threads, flatten) if near is not None else [])
        here, futures = self._share(self._collide_jobs(state, moving, masks, contact_ids))
        far_done = self._pool.submit(_drain, far) if far and self._pool is not None else None
        for job in here:
            job()
        for f in futures:
            f.result()
        if near is not None:
            hit = self._patch_hit.numpy().reshape(self._patch_shape) != 0
            self._patch_hit.zero_()
            domain = _dilate(hit, math.ceil(stats.generations / model.layout.side))
            if self.blade_level is not None:
                domain &= self.blade_level
            domain_ids = np.flatnonzero(domain.ravel())
            self.propagate(state, self._upload(domain_ids, 'domain'), domain_ids.size,
                           stats.generations, domain=domain)
            state.unsettled[domain_ids] = True
            active = state.unsettled if level is None else state.unsettled & level
        _drain(far)                     # what the pool thread has not taken yet
        rest = np.flatnonzero(active if near is None else active & near)
        here, futures = self._share(self._jobs(deform_blades, rest, 'near', inputs,
                                               self._threads, flatten))
        for job in here:
            job()
        for f in futures + ([far_done] if far_done is not None else []):
            f.result()
        active_ids = np.flatnonzero(active)
        stats.active_blades = active_ids.size * bpp
        if active_ids.size:
            state.unsettled[active_ids] = self._moving.numpy()[active_ids] != 0

    def _collide_jobs(self, state: GrassState, moving: list[VehicleControl],
                      masks: list[np.ndarray], contact_ids: np.ndarray
                      ) -> list[Callable[[], None]]:
        """The collision launches, each vehicle over its own patches (`masks`), in shares.

        Vehicles whose patches do not overlap each overwrite their own blades' contacts and run
        in any order. Overlapping ones clear the union first and add their forces in vehicle
        order (a float sum's bits depend on it), so they are run here, not returned.
        """
        if contact_ids.size == 0:
            return []
        for c in moving:
            self.place(c, recorded=True)
        if sum(int(np.count_nonzero(m)) for m in masks) > contact_ids.size:
            self.clear(state, self._upload(contact_ids, 'contact'), contact_ids.size)
            for k, (c, mask) in enumerate(zip(moving, masks)):
                ids = np.flatnonzero(mask.ravel())
                self.collide(state, c, self._upload(ids, f'vehicle{k}'), ids.size,
                             accumulate=True, placed=True)
            return []
        jobs = []
        for k, (c, mask) in enumerate(zip(moving, masks)):
            ids = contact_ids if len(moving) == 1 else np.flatnonzero(mask.ravel())
            jobs += self._jobs(collide_segments, ids, f'vehicle{k}',
                               self._collide_inputs(state, c.index, False), self._threads)
        return jobs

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
        state.time += dt
        moving = [c for c in controls if self._root_reaches_field(c)]
        stats.generations = self.generations([math.hypot(*c.velocity.tolist())
                                              for c in moving])
        self.write_controls(moving, dt)
        if not model.device.startswith('cuda'):
            self._resident_launches(state, stats.generations)
        else:
            # One graph per configuration and generation count: inputs come from the control
            # array, so a replay costs one small copy and one launch.
            key = (id(state), cfg, stats.generations)
            graph = self._graphs.get(key)
            if graph is None:
                with wp.ScopedCapture(device=model.device) as capture:
                    self._resident_launches(state, stats.generations)
                graph = self._graphs[key] = capture.graph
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
        wp.launch(patch_flattened, dim=count, inputs=[
            active, layout.blades_per_patch, state.nodes, model.segments, model.rest_tip_z,
            state.patch_flat, counts[nveh + 1:nveh + 2], GATE_COUNT], device=model.device)
        wp.launch(finish_patches, dim=count, inputs=[self._moving, self._active,
                                                     state.unsettled_dev, self._patch_hit],
                  device=model.device)

    def _listed(self, slot: int) -> tuple[wp.array, int]:
        """Gate for a launch over device list `slot`: its length on the device."""
        return self._counts[slot:slot + 1], GATE_COUNT

    def _root_reaches_field(self, control: VehicleControl) -> bool:
        """Can the vehicle's root box meet any blade (a few host flops, no device work)?"""
        corners = self._root_corners[control.index] @ control.rotation.T + control.position
        lo, hi = corners.min(axis=0).tolist(), corners.max(axis=0).tolist()
        reach = self.model.max_length
        cfg = self.model.config
        ox, oy = cfg.origin
        cx, cy = cfg.cells
        return bool(lo[2] <= reach and hi[2] >= 0.0 and hi[0] >= ox - reach
                    and lo[0] <= ox + cx * cfg.cell_size + reach and hi[1] >= oy - reach
                    and lo[1] <= oy + cy * cfg.cell_size + reach)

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
            rows[c.index] = _control_row(c)
        rows[-1, 0] = 1.0 - math.exp(-dt / self.config.spring_tau)
        self._copy_controls()

    def _set_row(self, control: VehicleControl) -> None:
        """Write one vehicle's control row, the others as they were."""
        self._control_rows[control.index] = _control_row(control)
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
            self._replay_launch(place_boxes, 'place', dim, [], params)
        else:
            wp.launch(place_boxes, dim=dim, inputs=params, device=self.model.device)

    def _placed_nodes(self, tree) -> int:
        """Nodes a descent to this precision can visit: those of depth <= precision, a prefix
        of the breadth-first node order (exact precision tests only the root box)."""
        if self.config.precision >= EXACT_DEPTH:
            return 1
        return int(np.searchsorted(tree.depth, self.config.precision, side='right'))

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
        generations then run in one launch (`propagate_serial`), with the same result.
        """
        model, cfg = self.model, self.config
        px, py = model.layout.patches
        if domain is not None and not model.device.startswith('cuda'):
            if generations > 0:
                self._replay_launch(propagate_serial, 'propagate', 1, [patches, count], [
                    model.layout.blades_per_patch, model.layout.side, px, py,
                    generations, cfg.attenuation, cfg.life_threshold, state.gen, state.force,
                    state.num, state.travel_dir, self._reached])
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
            ids = np.flatnonzero((_dilate(reached, 1) & domain).ravel())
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


def _in_turn(*jobs: Callable[[], None]) -> None:
    for job in jobs:
        job()


def _drain(jobs: deque) -> None:
    """Run jobs from the left of a deque until none is left (several threads may drain it)."""
    while True:
        try:
            job = jobs.popleft()
        except IndexError:
            return
        job()


def _control_row(c: VehicleControl) -> list[float]:
    """A vehicle's row of the control array (layout: kernels.collide.CONTROL_WIDTH)."""
    vx, vy, vz = (float(v) for v in c.velocity)
    norm = math.hypot(vx, vy)
    flat = [vx / norm, vy / norm, 0.0] if norm > 1e-9 else [vx, vy, 0.0]
    return (c.rotation.ravel().tolist() + c.position.tolist() + world_to_vehicle(c)
            + [math.sqrt(vx * vx + vy * vy + vz * vz)] + flat + [1.0])


def _cpu_affinity() -> set:
    import os
    try:
        return os.sched_getaffinity(0)
    except AttributeError:
        return set(range(os.cpu_count() or 1))
