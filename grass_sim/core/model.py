"""Model: the static arrays of a simulation, the field's blades and the vehicles' OBB trees.

Built once (`build_model`), on one Warp device; nothing here changes during a step.
"""

from __future__ import annotations

from dataclasses import dataclass
import os

import numpy as np
import warp as wp

from grass_sim.config import FieldConfig, VehicleSpec
from grass_sim.core.field import bytes_per_blade, FieldLayout, plant_blades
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


def check_field_fits(config: FieldConfig, device: str) -> int:
    """Raise FieldTooLargeError unless the field's arrays fit; return the bytes it needs."""
    # Host staging of the planted arrays roughly doubles the peak on CPU.
    need = config.blade_count * bytes_per_blade(config.segments) * 2
    have = _available_bytes(device)
    if need > 0.8 * have:
        raise FieldTooLargeError(
            f'field of {config.blade_count:,} blades needs about {need:,} bytes on {device}, '
            f'only {have:,} available; shrink field.size or field.blades_per_cell')
    return need


@dataclass
class GrassModel:
    """Static blade arrays of a field plus its vehicles, on `device`.

    Blade arrays are indexed in storage order (see `FieldLayout`); lengths are blade_count.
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
    """Longest blade [m]: how far a blade can reach from its root."""
    vehicles: list[VehicleModel]

    @property
    def blade_count(self) -> int:
        """Blades in the field."""
        return self.config.blade_count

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


def build_model(config: FieldConfig, vehicles: list[VehicleSpec], device: str) -> GrassModel:
    """Plant the field, load the vehicles and upload everything to `device`."""
    check_field_fits(config, device)
    blades = plant_blades(config)
    rest_tip_z = blades.length * blades.rest_dir[:, 2]
    return GrassModel(
        config=config,
        layout=FieldLayout(config),
        device=device,
        root=wp.array(blades.root, dtype=wp.vec3, device=device),
        length=wp.array(blades.length, dtype=wp.float32, device=device),
        rest_dir=wp.array(blades.rest_dir, dtype=wp.vec3, device=device),
        stiffness=wp.array(blades.stiffness, dtype=wp.float32, device=device),
        rest_tip_z=wp.array(rest_tip_z.astype(np.float32), dtype=wp.float32, device=device),
        host_root=blades.root,
        host_width=blades.width,
        max_length=float(blades.length.max()),
        vehicles=[_vehicle_model(v, device) for v in vehicles],
    )
