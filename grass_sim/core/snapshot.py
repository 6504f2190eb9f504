"""What the outputs read: one immutable snapshot of a simulation, taken at most once per step.

`Simulation.snapshot()` takes it (and returns the same object until the next step, reset,
state replacement or viewpoint move); the trampling map, the markers and the replay's marker
writer read only from it. Positions are in the map frame [m], times in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

import numpy as np
import warp as wp

from grass_sim.core.control import VehiclePose
from grass_sim.core.lod import LodConfig, PatchLevels
from grass_sim.core.trampling_map import TramplingMap


@wp.kernel
def _gather_nodes(nodes: wp.array2d(dtype=wp.vec3), ids: wp.array(dtype=wp.int32),
                  out: wp.array2d(dtype=wp.vec3)):
    row, j = wp.tid()
    out[row, j] = nodes[row, ids[j]]


def gather_nodes(nodes: wp.array2d, ids: np.ndarray) -> np.ndarray:
    """Vertices of some blades, (segments + 1, k, 3) float32 on the host (a copy).

    On the CPU `nodes` is read in place; on a GPU only the selected blades are copied back.
    """
    if len(ids) == 0:
        return np.zeros((nodes.shape[0], 0, 3), np.float32)
    if nodes.device.is_cpu:
        return np.take(nodes.numpy(), ids, axis=1)     # faster than fancy indexing
    device = nodes.device
    index = wp.array(np.asarray(ids, np.int32), dtype=wp.int32, device=device)
    out = wp.empty((nodes.shape[0], len(ids)), dtype=wp.vec3, device=device)
    wp.launch(_gather_nodes, dim=out.shape, inputs=[nodes, index], outputs=[out],
              device=device)
    return out.numpy()


class SnapshotValidity:
    """Whether a snapshot is still the simulation's current one (cleared when it advances)."""

    __slots__ = ('current',)

    def __init__(self) -> None:
        self.current = True


class StaleSnapshot(RuntimeError):
    """Blade vertices asked of a snapshot after the simulation moved on."""


def frozen(array: np.ndarray) -> np.ndarray:
    """`array`, marked read-only."""
    array.setflags(write=False)
    return array


def frozen_levels(levels: PatchLevels | None) -> PatchLevels | None:
    """`levels` with every array marked read-only (in place)."""
    if levels is not None:
        for name in ('distance', 'level', 'blade_alpha', 'billboard_alpha', 'ground_alpha',
                     'blade_count', 'cell_visible', 'slope', 'simulated'):
            value = getattr(levels, name)
            if value is not None:
                frozen(value)
    return levels


@dataclass(frozen=True)
class Snapshot:
    """The simulation's outputs after one step, as host copies (arrays read-only)."""

    version: int
    """Increases with every step, reset, state replacement and viewpoint move."""
    step: int
    """Steps since construction or the last reset."""
    time: float
    """Simulated time [s]."""
    _field_map: object = field(repr=False, compare=False)
    patch_flat: np.ndarray
    """(P,) float32 mean flattened fraction per patch, flat grid patch order, in [0, 1]: an
    array, or for a lazily resident field a `grass_sim.core.residency.PatchGrid` (windows and
    flat indices read from the resident patches; the whole grid only on request)."""
    poses: Mapping[str, VehiclePose | None]
    """Last applied pose per vehicle (model order; None before the first)."""
    lod: LodConfig | None
    """The levels' bands and field of view; None without level of detail."""
    viewpoint: tuple[float, float, float] | None
    """(x [m], y [m], yaw [rad]) the levels are for; None without level of detail."""
    _levels: object = field(repr=False, compare=False)
    _nodes: wp.array2d = field(repr=False, compare=False)
    _validity: SnapshotValidity = field(repr=False, compare=False)

    @property
    def levels(self) -> PatchLevels | None:
        """Levels, weights, billboard slopes and blade-level mask (`LodStage.patch_levels`);
        None without level of detail. Gathered on first read (only the markers read them,
        at their own rate, not every step), so that first read must come while this
        snapshot is the current one.

        Raises:
            StaleSnapshot: First read after the simulation moved on.
        """
        value = self._levels
        if callable(value):
            if not self._validity.current:
                raise StaleSnapshot('the levels of a snapshot are read first after the '
                                    'simulation moved on')
            value = frozen_levels(value())
            object.__setattr__(self, '_levels', value)
        return value

    @property
    def trampling_map(self) -> TramplingMap:
        """The trampling map of the whole field at the map resolution (its own version
        increases when its content changes); `Simulation.trampling_map()` gives the published
        global map (the trampled tiles) and `local_trampling_map` the rolling window. For a
        lazily resident field it is built on first use, and for one whose whole map would
        hold more than `map.max_cells` cells it is the global map as of this snapshot (the
        trampled tiles' window: nothing the size of the nominal field)."""
        value = self._field_map
        if callable(value):
            value = value()
            object.__setattr__(self, '_field_map', value)
        return value

    def blade_nodes(self, ids: np.ndarray | None = None) -> np.ndarray:
        """Vertices of the blades `ids` (all when None), (segments + 1, k, 3) float32 [m],
        a host copy; only while this snapshot is the current one.

        Raises:
            StaleSnapshot: The simulation stepped (or was reset or written) since.
        """
        if not self._validity.current:
            raise StaleSnapshot('the simulation moved on since this snapshot was taken')
        if ids is None:
            return self._nodes.numpy().copy()
        return gather_nodes(self._nodes, np.asarray(ids))


def make_snapshot(version: int, step: int, time: float, grid: object,
                  patch_flat: np.ndarray, poses: Mapping[str, VehiclePose | None],
                  lod: LodConfig | None, viewpoint: tuple[float, float, float] | None,
                  levels: object, nodes: wp.array2d,
                  validity: SnapshotValidity) -> Snapshot:
    """A `Snapshot` of copies made by the caller; arrays and mapping made read-only. `grid` is
    the field's `TramplingMap` or a callable that builds it; `levels` the `PatchLevels`, None,
    or a callable that gathers them from the simulation as it is (called at most once, while
    the snapshot is current)."""
    if isinstance(patch_flat, np.ndarray):
        frozen(patch_flat)
    return Snapshot(version, step, float(time), grid, patch_flat,
                    MappingProxyType(dict(poses)), lod, viewpoint,
                    levels if callable(levels) else frozen_levels(levels),
                    nodes, validity)
