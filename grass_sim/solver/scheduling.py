"""CPU scheduling of the solver's launches: a launch split over threads, job shares for the
thread pool, the per-slot patch-list buffers (`Scheduler`).

Warp runs a CPU launch as a serial loop on one core, with the GIL released; the solver splits
its launches over Python threads to use every core. Every blade's result is its own, so no
schedule changes a bit of the state.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from functools import partial
import os
from typing import Callable

import numpy as np
import warp as wp

from grass_sim.solver.launching import drain, RecordedLaunches

__all__ = ['cpu_cores', 'drain', 'RecordedLaunches', 'Scheduler', 'SHARE_MIN', 'SPLIT_MIN']

SHARE_MIN = 1024
"""Fewest blades in one share of a host step's launch (`Scheduler.jobs`)."""
SPLIT_MIN = 16384
"""Launches over fewer blades run on one CPU thread (splitting costs more than it saves)."""


def cpu_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


class Scheduler:
    """Runs per-blade launches over listed patches on `threads` CPU threads (one on CUDA)."""

    def __init__(self, device: str, patch_count: int, blades_per_patch: int,
                 threads: int | None = None) -> None:
        """Launches on `device` over a field of `patch_count` patches of `blades_per_patch`.

        Args:
            threads: CPU threads (Warp's CPU kernels are serial); default: the machine's core
                count, at most 4. Always 1 on CUDA.
        """
        self.device = device
        self.patch_count = patch_count
        self.blades_per_patch = blades_per_patch
        cuda = device.startswith('cuda')
        cores = threads or min(4, max(1, cpu_cores()))
        self.threads = 1 if cuda else cores
        """Threads a split launch runs on (this one included)."""
        # The calling thread runs one share of every split launch: a pool thread takes a
        # while to wake up, so a share handed to it starts late.
        self.pool = ThreadPoolExecutor(self.threads - 1) if self.threads > 1 else None
        """The other threads, or None for one thread."""
        self.launches = RecordedLaunches(device)
        """Recorded launches, replayed with new leading arguments."""
        self._lists: dict[str, wp.array] = {}
        # NumPy views of the CPU buffers, made once (`wp.array.numpy()` costs microseconds).
        self._views: dict[str, np.ndarray] = {}
        # Launches over a device list's capacity run as this many blocks striding over it
        # (idle past the list's length), not one thread per listed blade (0: no cap).
        self._max_blocks = 4 * wp.get_device(device).sm_count if cuda else 0

    def resize(self, patch_count: int) -> None:
        """Storage grew to `patch_count` patches: lists and recorded launches start anew (they
        hold the old arrays)."""
        self.patch_count = patch_count
        self._lists.clear()
        self.launches = RecordedLaunches(self.device)

    def launch(self, kernel, patches: wp.array, count: int, inputs: list,
               strided: bool = False) -> None:
        """Launch `kernel` over the blades of `count` listed patches, split over CPU threads.

        With `strided` (a launch over a device list's capacity, mostly idle) a GPU runs it as
        a capped number of blocks striding over it.
        """
        bpp = self.blades_per_patch
        dim = count * bpp
        if dim == 0:
            return
        if self.pool is None or dim < SPLIT_MIN:
            wp.launch(kernel, dim=dim, inputs=[patches, 0, bpp] + inputs, device=self.device,
                      max_blocks=self._max_blocks if strided else 0)
            return
        bounds = np.linspace(0, dim, self.threads + 1).astype(int)
        jobs = [self.pool.submit(wp.launch, kernel, dim=int(b - a),
                                 inputs=[patches, int(a), bpp] + inputs, device=self.device)
                for a, b in zip(bounds[1:-1], bounds[2:]) if b > a]
        wp.launch(kernel, dim=int(bounds[1]), inputs=[patches, 0, bpp] + inputs,
                  device=self.device)
        for j in jobs:
            j.result()

    def jobs(self, kernel, ids: np.ndarray, slot: str, inputs: list, shares: int,
             per_patch: bool = False) -> list[Callable[[], None]]:
        """Launches over the blades of the listed patches, in up to `shares` interleaved shares
        (patches alternate between shares, so their costs match; small lists stay whole).
        A `per_patch` kernel runs a thread per patch."""
        bpp = self.blades_per_patch
        shares = max(1, min(shares, ids.size * bpp // SHARE_MIN))
        jobs = []
        for i in range(shares):
            part = ids[i::shares]
            if part.size:
                patches = self.upload(part, f'{slot}.{i}')
                dim = part.size if per_patch else part.size * bpp
                job = partial(self.launches.launch, kernel, f'{slot}.{i}', dim,
                              [patches, 0, bpp], inputs)
                jobs.append(job)
        return jobs

    def upload(self, patch_ids: np.ndarray, slot: str) -> wp.array:
        """A device list of patch ids (at least patch_ids.size long: pass the count along).

        On CPU it is written into a buffer kept per slot (lists alive at the same time use
        different slots); the whole buffer is returned, as launches take the count.
        """
        if self.device.startswith('cuda'):
            return wp.array(patch_ids.astype(np.int32), dtype=wp.int32, device=self.device)
        buf = self._lists.get(slot)
        if buf is None:
            buf = self._lists[slot] = wp.empty(self.patch_count, dtype=wp.int32,
                                               device=self.device)
            self._views[slot] = buf.numpy()
        self._views[slot][:patch_ids.size] = patch_ids
        return buf
