"""Model: the static arrays of a simulation, the resident blades and the vehicles' OBB trees.

Built once (`build_model`), on one Warp device; nothing here changes during a step. The blade
arrays hold the resident tiles (`grass_sim.core.residency`) in storage order; a tile made
resident (`GrassModel.make_resident`) is planted from the seed (`field.plant_tile`) into its
storage block, and the arrays grow by doubling when the pool's capacity does.
"""

from __future__ import annotations

from dataclasses import dataclass
import os

import numpy as np
import warp as wp

from grass_sim.config import FieldConfig, VehicleSpec
from grass_sim.core.field import (
    all_tiles,
    bytes_per_blade,
    FieldLayout,
    max_blade_length,
    plant_tile,
)
from grass_sim.core.residency import DeviceTables, Slot, TilePool
from grass_sim.errors import FieldTooLargeError
from grass_sim.kernels.types import ObbTreeArrays
from grass_sim.vehicle import load_vehicle_mesh, ObbTree


@dataclass
class VehicleModel:
    """A vehicle's mesh and OBB tree (vehicle frame: x forward, y left, z up) on the device."""

    name: str
    tree: ObbTree
    """Host copy of the tree (NumPy), used for culling."""
    arrays: ObbTreeArrays
    """Device arrays of the tree and the mesh id, as the collide kernels take them (one
    instance per vehicle: recorded launches replay it; the solver's copies per precision
    share its arrays but for `terminal`, see `with_terminal`)."""
    mesh: wp.Mesh
    """Warp mesh of the triangles (vehicle frame): exact-mode collision and the inside test
    (`kernels.penetration`)."""
    lo: np.ndarray
    """Lower corner of the mesh's bounding box, (3,) vehicle frame [m]."""
    hi: np.ndarray
    """Upper corner of the mesh's bounding box, (3,) vehicle frame [m]."""
    triangles: np.ndarray
    """Triangle vertices, (T, 3, 3) float32, vehicle frame [m] (drawing)."""
    mass_kg: float = 60_000.0
    """Mass [kg] (`VehicleSpec.resolved_mass_kg`): the ground pressure of the slow model."""
    tracked: bool = True
    """Tracked (True) or wheeled running gear (`VehicleSpec.running_gear`)."""


def with_terminal(arrays: ObbTreeArrays, terminal: np.ndarray, device: str) -> ObbTreeArrays:
    """A new instance holding `arrays`' arrays (the same ones: boxes placed into either are
    placed into both) but for `terminal`, (N,) bool flags of the nodes a descent stops at."""
    out = ObbTreeArrays()
    for name in ObbTreeArrays.vars:
        setattr(out, name, getattr(arrays, name))
    out.terminal = wp.array(np.asarray(terminal).astype(np.int32), dtype=wp.int32, device=device)
    return out


_TREES: dict[tuple, tuple] = {}
"""Loaded built-in meshes and their trees by (source, scale, offset, leaf size): several
vehicles with the same mesh, or a second Simulation in one process, build the tree once. Mesh
files go through `vehicle.tree_cache` (this process, keyed by the file's content, and disk)."""


def _mesh_and_tree(spec: VehicleSpec) -> tuple:
    scale = tuple(spec.scale) if np.ndim(spec.scale) else (spec.scale,) * 3
    if not str(spec.mesh).startswith('builtin:'):
        from grass_sim.vehicle.tree_cache import file_mesh_and_tree

        return file_mesh_and_tree(spec.mesh, scale=scale, offset=tuple(spec.offset),
                                  leaf_size=spec.leaf_size)
    key = (str(spec.mesh), scale, tuple(spec.offset), spec.leaf_size)
    if key not in _TREES:
        mesh = load_vehicle_mesh(spec.mesh, scale=scale, offset=tuple(spec.offset))
        _TREES[key] = (mesh, ObbTree.build(mesh.vertices, mesh.faces, leaf_size=spec.leaf_size))
    return _TREES[key]


def _vehicle_model(spec: VehicleSpec, device: str) -> VehicleModel:
    mesh, tree = _mesh_and_tree(spec)
    axes = np.ascontiguousarray(tree.axes, dtype=np.float32)
    points = wp.array(np.asarray(mesh.vertices, np.float32), dtype=wp.vec3, device=device)
    indices = wp.array(np.asarray(mesh.faces, np.int32).ravel(), dtype=wp.int32, device=device)
    wmesh = wp.Mesh(points=points, indices=indices)
    arrays = ObbTreeArrays()
    arrays.vehicle_center = wp.array(tree.center, dtype=wp.vec3, device=device)
    arrays.vehicle_axes = wp.array(axes, dtype=wp.mat33, device=device)
    arrays.vehicle_eqn = wp.array(tree.eqn, dtype=wp.vec3, device=device)
    arrays.half = wp.array(tree.half, dtype=wp.vec3, device=device)
    arrays.left = wp.array(tree.left, dtype=wp.int32, device=device)
    arrays.right = wp.array(tree.right, dtype=wp.int32, device=device)
    arrays.depth = wp.array(tree.depth, dtype=wp.int32, device=device)
    arrays.children_inside = wp.array(tree.children_inside().astype(np.int32),
                                      dtype=wp.int32, device=device)
    arrays.terminal = wp.array(tree.is_leaf.astype(np.int32), dtype=wp.int32, device=device)
    count = tree.node_count
    arrays.center = wp.zeros(count, dtype=wp.vec3, device=device)    # this step's map frame
    arrays.axes = wp.zeros(count, dtype=wp.mat33, device=device)
    arrays.eqn = wp.zeros(count, dtype=wp.vec3, device=device)
    arrays.lo = wp.zeros(count, dtype=wp.vec3, device=device)
    arrays.hi = wp.zeros(count, dtype=wp.vec3, device=device)
    arrays.mesh = wmesh.id
    lo, hi = np.asarray(mesh.bounds, dtype=np.float64)
    return VehicleModel(spec.name, tree, arrays, wmesh, lo, hi,
                        np.asarray(mesh.triangles, dtype=np.float32),
                        spec.resolved_mass_kg, spec.tracked)


def _available_bytes(device: str) -> int:
    """Free memory of the device [bytes]: MemAvailable on CPU, the card's free memory on CUDA."""
    if device.startswith('cuda'):
        return int(wp.get_device(device).free_memory)
    try:
        with open('/proc/meminfo') as f:
            for line in f:
                if line.startswith('MemAvailable:'):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_AVPHYS_PAGES'))


def check_field_fits(config: FieldConfig, device: str, blades: int | None = None) -> int:
    """Raise FieldTooLargeError unless the arrays of `blades` blades (default: the whole
    field; else the resident storage about to be allocated) fit on `device`; return the
    bytes they need."""
    # Host staging of the planted arrays roughly doubles the peak on CPU.
    n = config.blade_count if blades is None else blades
    need = n * bytes_per_blade(config.segments) * 2
    have = _available_bytes(device)
    if need > 0.8 * have:
        what = 'field' if blades is None else 'resident tiles'
        raise FieldTooLargeError(
            f'{what} of {n:,} blades needs about {need:,} bytes on {device}, '
            f'only {have:,} available; shrink field.size or field.blades_per_cell'
            + ('' if blades is None else ', or drive over less of the field'))
    return need


_BLADE_ARRAYS = (('root', wp.vec3), ('length', wp.float32), ('rest_dir', wp.vec3),
                 ('stiffness', wp.float32), ('rest_tip_z', wp.float32))


@dataclass
class GrassModel:
    """Static blade arrays of the resident tiles plus the vehicles, on `device`.

    Blade arrays are indexed in storage order (`grass_sim.core.residency`); their length is
    `blade_count` (the pool's capacity in blades; storage not in use holds zero-length blades
    that no list ever names).
    """

    config: FieldConfig
    layout: FieldLayout
    device: str
    root: wp.array
    """Blade roots, vec3 map frame [m]."""
    length: wp.array
    """Blade lengths, float32 [m]."""
    rest_dir: wp.array
    """Unit rest directions, vec3."""
    stiffness: wp.array
    """Relative stiffness, float32."""
    rest_tip_z: wp.array
    """Rest tip heights, float32 [m] (the flattened fraction's reference)."""
    host_root: np.ndarray
    """Host copy of the roots, (N, 3) float32."""
    host_width: np.ndarray
    """Blade widths, (N,) float32 [m] (drawing only)."""
    max_length: float
    """Longest a blade can be [m] (`field.max_blade_length`): how far a blade can reach from
    its root."""
    vehicles: list[VehicleModel]
    pool: TilePool | None = None
    """Which tiles are resident, and where (`grass_sim.core.residency`)."""
    tables: DeviceTables | None = None
    """Device copies of the pool's tables."""

    @property
    def blade_count(self) -> int:
        """Blades in storage (resident capacity)."""
        return self.pool.capacity * self.layout.blades_per_patch

    @property
    def patch_count(self) -> int:
        """Patches in storage (resident capacity)."""
        return self.pool.capacity

    @property
    def resident_blades(self) -> int:
        """Blades of the resident tiles."""
        return int(self.pool.live().sum()) * self.layout.blades_per_patch

    @property
    def segments(self) -> int:
        """Segments per blade."""
        return self.config.segments

    def vehicle_index(self, name: str) -> int:
        """Index of the vehicle called `name` (KeyError if none)."""
        for i, v in enumerate(self.vehicles):
            if v.name == name:
                return i
        raise KeyError(name)

    def make_resident(self, tiles: list[tuple[int, int]]) -> tuple[list[Slot], int]:
        """Plant the listed tiles (tx, ty) that are not resident into storage blocks.

        Returns:
            (slots, old_capacity): the blocks filled, and the capacity [patches] before (the
            arrays were reallocated, copied and lengthened when it differs from
            `patch_count`; the caller then grows the state and the solver's buffers).
        """
        old = self.pool.capacity
        todo = [t for t in tiles if not self.pool.is_resident(*t)]
        if not todo:
            return [], old
        bpp = self.layout.blades_per_patch
        grown = self.pool.capacity_after(todo)
        if grown != old:        # the new arrays are allocated while the old ones still exist
            check_field_fits(self.config, self.device, grown * bpp)
        slots = self.pool.add(todo)
        if self.pool.capacity != old:
            self._grow(old)
        for slot in slots:
            self._plant(slot)
        self.tables.update()
        return slots, old

    def release(self, tiles: list[int]) -> None:
        """Free the storage blocks of the listed flat tile indices (their blades go back to
        the procedural pool; the block's blades are left as they are, no list names them)."""
        self.pool.release(tiles)
        self.tables.update()

    def _grow(self, old_patches: int) -> None:
        """Reallocate the blade arrays at the pool's capacity, keeping the first
        `old_patches` patches' blades; the new storage holds zero-length upright blades."""
        bpp = self.layout.blades_per_patch
        n_old, n = old_patches * bpp, self.pool.capacity * bpp
        for name, dtype in _BLADE_ARRAYS:
            new = wp.zeros(n, dtype=dtype, device=self.device)
            if name == 'rest_dir':
                new.fill_(wp.vec3(0.0, 0.0, 1.0))
            if n_old:
                wp.copy(new, getattr(self, name), count=n_old)
            setattr(self, name, new)
        root = np.zeros((n, 3), np.float32)
        root[:n_old] = self.host_root[:n_old]
        width = np.zeros(n, np.float32)
        width[:n_old] = self.host_width[:n_old]
        self.host_root, self.host_width = root, width

    def _plant(self, slot: Slot) -> None:
        """Plant one block's tile and write its blades into storage."""
        bpp = self.layout.blades_per_patch
        blades = plant_tile(self.config, *self.pool.tile_xy(slot.tile))
        b0 = slot.base * bpp
        values = {'root': blades.root, 'length': blades.length, 'rest_dir': blades.rest_dir,
                  'stiffness': blades.stiffness,
                  'rest_tip_z': (blades.length * blades.rest_dir[:, 2]).astype(np.float32)}
        for name, dtype in _BLADE_ARRAYS:
            src = wp.array(values[name], dtype=dtype, device=self.device)
            wp.copy(getattr(self, name), src, dest_offset=b0, count=src.shape[0])
        self.host_root[b0:b0 + len(blades.root)] = blades.root
        self.host_width[b0:b0 + len(blades.width)] = blades.width


def build_model(config: FieldConfig, vehicles: list[VehicleSpec], device: str,
                resident: str = 'all') -> GrassModel:
    """Load the vehicles and upload them to `device`; with resident='all' plant every tile
    of the field now (storage in `field.all_tiles` order), with 'lazy' none (tiles become
    resident when first needed, `GrassModel.make_resident`)."""
    if resident not in ('all', 'lazy'):
        raise ValueError(f"resident must be 'all' or 'lazy', got {resident!r}")
    if resident == 'all':
        check_field_fits(config, device)
    empty = {name: wp.zeros(0, dtype=dtype, device=device) for name, dtype in _BLADE_ARRAYS}
    pool = TilePool(config)
    model = GrassModel(
        config=config, layout=FieldLayout(config), device=device, **empty,
        host_root=np.zeros((0, 3), np.float32), host_width=np.zeros(0, np.float32),
        max_length=max_blade_length(config),
        vehicles=[_vehicle_model(v, device) for v in vehicles], pool=pool,
        tables=DeviceTables(pool, device))
    if resident == 'all':
        pool.reserve(config.blade_count // model.layout.blades_per_patch)
        model._grow(0)
        model.make_resident(all_tiles(config))
    return model
