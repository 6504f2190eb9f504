"""The device-resident step of `SolverTrample` (the CUDA default): the patch sets built on the
device, every launch over a list's capacity, replayed as one CUDA graph.

The device-built lists hold the host step's patch sets (root box reach, hit patches dilated by
the propagation reach, unsettled patches), so the results are bit for bit the host step's.
With levels of detail the solver's `blade_level` is a device mask (int32 per resident patch,
written on the device by `grass_sim.core.lod_device`): every list keeps only patches at blade
level, as the host step masks its sets with its host `blade_level`.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from grass_sim.core.control import VehicleControl
from grass_sim.core.state import GrassState, kernel_time
from grass_sim.kernels.geometry import GATE_COUNT
from grass_sim.kernels.resident import finish_patches, gate_vehicle, mark_domain
from grass_sim.solver.stats import StepStats

APART_SLACK = 0.01
"""Slack [m] of `ContactCuller.apart` for the resident step: the device places the boxes in
float32, the host tests in float64."""


class ResidentStep:
    """The device-resident path of `SolverTrample` (a mixin: it uses the solver's stages and
    scratch buffers)."""

    def step_resident(self, state: GrassState, controls: list[VehicleControl],
                      dt: float, level: wp.array | None = None) -> StepStats:
        """The step with culling on the device (`_resident_launches`).

        The device-built lists hold the host step's patch sets (root box reach, hit patches
        dilated by the propagation reach, unsettled patches), so results are the same; no patch
        list goes up and no flag comes down, which is what a GPU needs. Blade counts are not
        reported (-1).

        Args:
            level: Levels of detail: (patch_count,) int32 device mask of the patches simulated
                as blades (nonzero), read on the device by the launches (so a captured graph
                stays valid while its values change; a new array is a new graph); None: all.
        """
        model, cfg = self.model, self.config
        stats = StepStats(contact_blades=-1, active_blades=-1)
        cache = self.cache(state)
        cache.stale_any = True          # `finish_patches` marks them (and `cache.moved`)
        cache.bounds_kept = False       # it moves blades without keeping the host step's boxes
        state.time += dt
        moving = [c for c in controls if self._culler.root_reaches_field(c)]
        stats.generations = self.generations(self.contact_speeds(moving))
        self.write_controls(moving, dt, kernel_time(state))
        apart = len(model.vehicles) > 1 and self._culler.apart(
            moving, APART_SLACK + math.sqrt(2.0) * model.config.patch_size)
        self._before_launches(state)
        if not model.device.startswith('cuda'):
            self._resident_launches(state, stats.generations, level, apart)
        else:
            # One graph per configuration, generation count, level mask and whether the
            # vehicles are apart: inputs come from the control array, so a replay costs one
            # small copy and one launch.
            key = (cfg, stats.generations, None if level is None else level.ptr, apart)
            graph = cache.graphs.get(key)
            if graph is None:
                with wp.ScopedCapture(device=model.device) as capture:
                    self._resident_launches(state, stats.generations, level, apart)
                graph = cache.graphs[key] = capture.graph
            wp.capture_launch(graph)
        self.last_stats = stats
        return stats

    def _resident_launches(self, state: GrassState, generations: int,
                           level: wp.array | None = None, apart: bool = False) -> None:
        """The resident step's launches: patch lists built and used on the device.

        Each vehicle lists the patches its root box can reach (`gate_vehicle`), collides over
        them; the hit patches give the propagation domain and, with the unsettled ones, the
        active patches (`mark_domain`); with a `level` mask only patches at blade level are
        listed. The per-blade launches cover a list's capacity and idle past its length, so
        one captured graph serves every step.

        Several vehicles clear their listed blades' contacts, then add their forces in vehicle
        order (a float sum's bits depend on it). With `apart` (`ContactCuller.apart`: no patch
        can be listed by two vehicles) each vehicle's place, list, clear and collide touch only
        its own blades, so they run as one chain per vehicle: on CUDA each chain on its own
        stream, the chains side by side in the graph (a fleet's collisions are each bound by
        the latency of their tree descents, not by the GPU's width), with the same bits.
        """
        model, layout = self.model, self.model.layout
        count = model.patch_count
        ox, oy = model.config.origin
        px, py = layout.patches
        pool, tables = model.pool, model.tables
        nveh = len(model.vehicles)
        lists, counts = self._lists_dev, self._counts
        counts.zero_()
        gate_level = [self._no_gate, 0] if level is None else [level, 1]
        vehicles = [VehicleControl(i, np.eye(3), np.zeros(3), np.zeros(3)) for i in range(nveh)]
        accumulate = nveh > 1

        def gate(c: VehicleControl) -> None:    # inactive vehicles return at once (flag 0)
            self.place(c)
            a = model.vehicles[c.index].arrays
            wp.launch(gate_vehicle, dim=count, inputs=[
                a.lo, a.hi, ox, oy, model.config.patch_size, tables.patch_xy,
                model.max_length, self._control, c.index, *gate_level, counts,
                lists[c.index]],
                device=model.device)

        def clear(c: VehicleControl) -> None:   # clearing a patch listed twice is harmless
            if accumulate:
                self.clear(state, lists[c.index], count, gate=self._listed(c.index))

        def collide(c: VehicleControl) -> None:
            self.collide(state, c, lists[c.index], count, accumulate=accumulate,
                         gate=self._listed(c.index), placed=True)

        if apart:
            self._side_by_side([lambda c=c: (gate(c), clear(c), collide(c)) for c in vehicles])
        else:
            for stage in (gate, clear, collide):
                for c in vehicles:
                    stage(c)
        radius = math.ceil(generations / layout.side)
        domain, active = lists[nveh], lists[nveh + 1]
        wp.launch(mark_domain, dim=count, inputs=[
            self._patch_hit, radius, tables.patch_xy, px, py, pool.ppt, pool.tiles_x,
            tables.tile_base, state.unsettled_dev, *gate_level, self._active, counts, nveh,
            domain, active], device=model.device)
        self.count_hits(state, domain, count, counts, nveh)
        self.propagate(state, domain, count, generations, gate=self._listed(nveh))
        self.deform(state, active, count, 0.0, gate=self._listed(nveh + 1))
        cache = self.cache(state)
        wp.launch(finish_patches, dim=count, inputs=[self._moving, self._active,
                                                     state.unsettled_dev, self._patch_hit,
                                                     cache.stale, cache.moved],
                  device=model.device)
        # The state guard's check of the active patches, its count sent to the host buffer:
        # inside the graph, so a step costs no launch or read for it (`repair`).
        self.check_blades(state, active, count, counts, nveh + 1)

    def _before_launches(self, state: GrassState) -> None:
        """Make now what the launches would otherwise make on first use: each vehicle's tree
        arrays at this precision (`_tree_entry`), the state's cache, the recovery parameters.

        Inside a CUDA graph capture nothing may be allocated or copied up from host memory: a
        capture records a host-to-device copy as a node that reads the host buffer again at
        every replay, and that buffer (a temporary NumPy array) is gone by then. The first
        resident step on CUDA made the terminal flags of the tree descent that way, so every
        later replay descended with garbage flags and over-flattened the grass (measured on an
        H100: 2-3x the CPU's flattened fraction, 2026-12-21).
        """
        nveh = len(self.model.vehicles)
        for index in range(nveh):
            self._tree_entry(index)
        self.cache(state)
        self.recovery_params()
        device = self.model.device
        if nveh > 1 and device.startswith('cuda'):    # `_side_by_side`'s streams and events
            for stream in [wp.get_stream(device), *self._branch_streams(nveh)]:
                stream.cached_event  # noqa: B018 (made on first use)

    def _side_by_side(self, chains: list) -> None:
        """Run each chain of launches on its own stream (CUDA: forked from the current stream
        and joined back, so a graph capture holds them as parallel branches); on the CPU one
        after the other."""
        device = self.model.device
        if not device.startswith('cuda'):
            for chain in chains:
                chain()
            return
        main = wp.get_stream(device)
        streams = self._branch_streams(len(chains))
        for chain, stream in zip(chains, streams):
            stream.wait_stream(main)
            with wp.ScopedStream(stream, sync_enter=False):
                chain()
        for stream in streams:
            main.wait_stream(stream)

    def _branch_streams(self, count: int) -> list:
        """`count` CUDA streams for `_side_by_side`, made once (a stream is a device resource
        like the scratch buffers, not state)."""
        streams = self._streams
        while len(streams) < count:
            streams.append(wp.Stream(self.model.device))
        return streams[:count]

    def _listed(self, slot: int) -> tuple[wp.array, int]:
        """Gate for a launch over device list `slot`: its length on the device."""
        return self._counts[slot:slot + 1], GATE_COUNT
