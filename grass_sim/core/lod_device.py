"""The level-of-detail stage on the device, for the device-resident step (CUDA default): what
`LodStage.plan`, `begin` and `finish` do, with the blade level, the switches and the billboards'
spring-back kept and listed on the device, so that a step reads nothing back to the host.

What runs where, per step (`LodStage.begin_resident` / `finish_resident`):
- host: the part of the blade level the host knows without the device, from the viewpoint and
  the vehicle poses (the drawn level 0 and, with `blades_near_vehicles`, the patches within
  `vehicle_radius` of a vehicle), and the drawn billboard band (`kernels.lod_lists.HOST_BLADE`,
  `HOST_BAND`): uploaded only when they change (a vehicle crossed a patch, the viewpoint moved);
  whether a vehicle can reach a patch the host does not know to be at blade level, and whether
  the solver's recovery ran since the billboards last took it (`sync_recovery`).
- device: the blade level (the host's part, or the patch still moves: `GrassState.unsettled_dev`),
  the patches leaving and entering it and the flags of `LodStage.begin`
  (`lod_lists.plan_blade_level`), the solver's blade-level mask (`level`, per resident patch,
  read by the resident step's launches: its CUDA graph stays valid), the transfers (eqs. 15-19,
  `billboard.blades_to_tufts`, `tuft_slopes`, `tufts_to_blades`) and the spring-back of the
  billboards (`settle_tufts`), each launched over its list's capacity and idle past its length.
- host round trip, only in the uncommon step: a vehicle can reach a patch the host does not
  know to be at blade level (a billboard's tufts may be pressed, `billboard_step`; with
  `blades_near_vehicles` and a `vehicle_radius` beyond the vehicle's reach, never), or the
  solver's recovery ran (every `update_interval_s` of simulation time, and after `advance`):
  the stage's flags come down, `LodStage.finish` runs as on the host path, and they go up
  again at the next step. The state guard's count of bad patches (`SolverTrample.repair`) is
  read every step, as without levels of detail.
  Reading the stage's host arrays (`patch_levels`, a lazily resident field's tiles planted or
  released) brings them down too (`LodStage._pull`).

Results are bit for bit those of the host path (`test_resident_lod.py`).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from grass_sim.kernels.lod_lists import HOST_BAND, HOST_BLADE

__all__ = ['DeviceLevels', 'HOST_BAND', 'HOST_BLADE', 'LaunchBatch', 'Relaunch']

GRAPHS_KEPT = 16
"""Captured graphs a `DeviceLevels` keeps (one per distinct list of launches); more clear them
(a new list comes when the storage grows or the state is replaced, not from step to step)."""


class Relaunch:
    """Warp launches recorded once per kernel and slot and replayed with only the arguments
    that changed updated (arrays and structs by identity, scalars by value): packing every
    argument of a launch is most of its host cost (the billboard kernels take 15 to 35)."""

    def __init__(self, device: str):
        self.device = device
        self._recorded: dict[tuple, tuple] = {}

    def __call__(self, kernel, slot: str, dim: int, inputs: list) -> None:
        """`wp.launch(kernel, dim, inputs)` on the device."""
        key = (kernel.key, slot)
        entry = self._recorded.get(key)
        if entry is None:
            cmd = wp.launch(kernel, dim=dim, inputs=inputs, device=self.device,
                            record_cmd=True)
            # The inputs stay referenced: no array compared by identity is freed and reused.
            self._recorded[key] = (cmd, list(inputs), [dim])
            cmd.launch()
            return
        cmd, last, last_dim = entry
        for i, value in enumerate(inputs):
            old = last[i]
            if value is old or (type(value) in (int, float) and type(old) is type(value)
                                and value == old):
                continue
            cmd.set_param_at_index(i, value)
            last[i] = value
        if dim != last_dim[0]:
            cmd.set_dim(dim)
            last_dim[0] = dim
        cmd.launch()


class LaunchBatch:
    """One part of the stage's step (`LodStage.begin_resident`, `finish_resident`): its launches
    and fills, run at `run()` on CUDA as one CUDA graph, captured on the first step with this
    list of launches and replayed after; on the CPU (no graphs) each runs at once through
    `Relaunch`.

    A list of launches is known by each launch's kernel, dimension and inputs by identity (the
    graph holds what they were at capture: arrays, structs, scalars). The list is kept with its
    graph, so no object of a key is freed while the key stands and its identity cannot come
    back with another value. A launch whose inputs change from step to step therefore takes
    them from device memory (`billboard.settle_tufts`' step scalars).
    """

    def __init__(self, relaunch: Relaunch, graphs: dict | None):
        self._relaunch = relaunch
        self._graphs = graphs
        self._ops: list[tuple] = []

    def __call__(self, kernel, slot: str, dim: int, inputs: list) -> None:
        """Launch `kernel` over `dim` threads (recorded per `slot` on the CPU)."""
        if self._graphs is None:
            self._relaunch(kernel, slot, dim, inputs)
        else:
            self._ops.append((kernel, dim, inputs))

    def fill(self, array: wp.array, value: int) -> None:
        """Set every element of `array` to `value`."""
        if self._graphs is None:
            array.fill_(value)
        else:
            self._ops.append((None, array, value))

    def run(self) -> None:
        """Run what was listed (CUDA: the graph of this list, captured on first use)."""
        if self._graphs is None or not self._ops:
            return
        key = tuple(('fill', id(a), v) if k is None else (k.key, a, tuple(map(id, v)))
                    for k, a, v in self._ops)
        entry = self._graphs.get(key)
        if entry is None:
            if len(self._graphs) >= GRAPHS_KEPT:
                self._graphs.clear()
            device = self._relaunch.device
            with wp.ScopedCapture(device=device) as capture:
                for kernel, a, v in self._ops:
                    if kernel is None:
                        a.fill_(v)
                    else:
                        wp.launch(kernel, dim=a, inputs=v, device=device)
            entry = self._graphs[key] = (capture.graph, self._ops)
        wp.capture_launch(entry[0])


class DeviceLevels:
    """The device copy of a `LodStage`'s per-patch flags (over its patch index, size N) and its
    device-built patch lists; which side holds the newest flags is tracked (`host_stale`,
    `device_stale`)."""

    def __init__(self, device: str):
        self.device = device
        self.size = -1
        """Patches of the index the arrays are sized for (N)."""
        self.capacity = -1
        """Resident patches the solver's mask is sized for."""
        self.host_stale = False
        """The device holds newer flags than the stage's host arrays (after a device step)."""
        self.device_stale = True
        """The stage's host arrays hold newer flags than the device (after a host operation)."""
        self._bits: np.ndarray | None = None
        self.launch = Relaunch(device)
        """The stage's launches on the device (`Relaunch`)."""
        self._graphs: dict | None = {} if str(device).startswith('cuda') else None

    def batch(self) -> LaunchBatch:
        """A new `LaunchBatch` of this device (graphs on CUDA, kept here)."""
        return LaunchBatch(self.launch, self._graphs)

    def ensure(self, store: np.ndarray, capacity: int) -> bool:
        """Arrays for an index of `store.size` patches and a solver of `capacity` resident
        patches; True when (re)allocated (the flags must then be pushed)."""
        n = int(store.size)
        if n == self.size and capacity == self.capacity:
            return False
        d = self.device
        self.size, self.capacity = n, int(capacity)
        self.store = wp.array(store.astype(np.int32), dtype=wp.int32, device=d)
        """(N,) resident patch of each index."""
        self.bits = wp.zeros(max(1, n), dtype=wp.int32, device=d)
        """(N,) the host-known bits (`HOST_BLADE`, `HOST_BAND`)."""
        self.blade = wp.zeros(max(1, n), dtype=wp.int32, device=d)
        """(N,) blade level of the last plan."""
        self.before = wp.zeros(max(1, n), dtype=wp.int32, device=d)
        """(N,) unsettled after `begin` (what `finish` compares with)."""
        self.bb_unsettled = wp.zeros(max(1, n), dtype=wp.int32, device=d)
        """(N,) billboards whose tufts still spring back."""
        self.level = wp.zeros(max(1, capacity), dtype=wp.int32, device=d)
        """(capacity,) the solver's blade-level mask, per resident patch."""
        self.lists = wp.full((8, max(1, n)), -1, dtype=wp.int32, device=d)
        """Rows 2k, 2k + 1: list k (`lod_lists.LEAVE` ...) as (index, resident patch), -1 past
        its length."""
        self.counts = wp.zeros(4, dtype=wp.int32, device=d)
        """Lengths of the lists."""
        self._rows = [self.lists[k] for k in range(8)]
        self._bits = None
        return True

    def upload_bits(self, bits: np.ndarray) -> bool:
        """The host-known bits, copied up only when they differ from the last ones; True when
        copied."""
        if self._bits is not None and np.array_equal(bits, self._bits):
            return False
        self._bits = bits.copy()
        if bits.size:
            self.bits.assign(bits)
        return True

    def push(self, blade: np.ndarray, before: np.ndarray, bb_unsettled: np.ndarray,
             store: np.ndarray) -> None:
        """The stage's host flags (over the index) up to the device."""
        if self.size:
            self.blade.assign(blade.astype(np.int32))
            self.before.assign(before.astype(np.int32))
            self.bb_unsettled.assign(bb_unsettled.astype(np.int32))
        level = np.zeros(max(1, self.capacity), np.int32)
        level[store] = blade
        self.level.assign(level)
        self.device_stale = False

    def pull(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(blade, before, billboards springing back), bool over the index, from the device
        (a host round trip)."""
        n = self.size
        self.host_stale = False
        return (self.blade.numpy()[:n] != 0, self.before.numpy()[:n] != 0,
                self.bb_unsettled.numpy()[:n] != 0)

    def row(self, slot: int, store: bool = False) -> wp.array:
        """List `slot` (`lod_lists.LEAVE` ...): its index row, or its resident patch row."""
        return self._rows[2 * slot + int(store)]
