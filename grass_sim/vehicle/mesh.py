"""Loading of vehicle meshes: built-in ones or files (STL, OBJ, PLY, OFF, GLB, GLTF).

Every mesh comes out in the vehicle frame (x forward, y left, z up, metres) as a
`trimesh.Trimesh` with float64 vertices and integer faces. Every bad input raises
`MeshError` with one line that names the file (or the `builtin:` name).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from grass_sim.errors import MeshError
from grass_sim.vehicle.tank import build_tank_mesh
from grass_sim.vehicle.wheeled import build_rover_mesh, build_tractor_mesh

BUILTIN_PREFIX = 'builtin:'
"""Prefix of a built-in mesh source, e.g. `builtin:tank`."""

BUILTIN_MESHES: dict[str, Callable[[], trimesh.Trimesh]] = {
    'tank': build_tank_mesh, 'rover': build_rover_mesh, 'tractor': build_tractor_mesh}
"""Built-in meshes by name (`vehicle.tank`, `vehicle.wheeled`)."""

SUPPORTED_FORMATS = ('stl', 'obj', 'ply', 'off', 'glb', 'gltf')
"""File extensions (lower case, no dot) that `load_vehicle_mesh` reads."""

_MAX_REASON = 200
"""Longest quoted reason from a failing reader [characters]."""


def _one_line(text: object) -> str:
    """Collapse whitespace (newlines included) and clip to `_MAX_REASON` characters."""
    line = ' '.join(str(text).split())
    return line if len(line) <= _MAX_REASON else line[:_MAX_REASON - 3] + '...'


def _vector(value: Any, what: str, label: str) -> np.ndarray:
    """A float or 3 numbers as a float64 (3,) vector; MeshError if that is not possible."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape not in ((), (3,)):
        raise MeshError(f'vehicle mesh {label}: {what} must be a number or 3 numbers, '
                        f'got {_one_line(repr(value))}')
    return np.broadcast_to(arr, (3,)).copy()


def _scale_vector(scale: Any, label: str) -> np.ndarray:
    """Validated per-axis scale factors: finite and non-zero (negative mirrors)."""
    factors = _vector(scale, 'scale', label)
    if not np.all(np.isfinite(factors)) or np.any(factors == 0.0):
        raise MeshError(f'vehicle mesh {label}: scale must be finite and non-zero on every '
                        f'axis, got {_one_line(repr(scale))}')
    return factors


def _offset_vector(offset: Any, label: str) -> np.ndarray:
    """Validated translation [m]: 3 finite numbers (or one, used on every axis)."""
    shift = _vector(offset, 'offset', label)
    if not np.all(np.isfinite(shift)):
        raise MeshError(f'vehicle mesh {label}: offset must be finite, '
                        f'got {_one_line(repr(offset))}')
    return shift


def _builtin(name: str, label: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a built-in mesh; MeshError listing the known names otherwise."""
    build = BUILTIN_MESHES.get(name)
    if build is None:
        known = ', '.join(BUILTIN_PREFIX + k for k in sorted(BUILTIN_MESHES))
        raise MeshError(f'unknown built-in vehicle mesh {label!r}; known: {known}')
    mesh = build()
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def _check_path(path: Path) -> str:
    """Raise MeshError unless `path` is an existing file of a supported format; return it."""
    if not path.exists():
        raise MeshError(f'vehicle mesh file not found: {path}')
    if not path.is_file():
        raise MeshError(f'vehicle mesh {path} is not a regular file')
    ext = path.suffix.lower().lstrip('.')
    if ext not in SUPPORTED_FORMATS:
        supported = ', '.join(SUPPORTED_FORMATS)
        raise MeshError(f'vehicle mesh {path}: unknown format {path.suffix!r} '
                        f'(supported: {supported})')
    return ext


def _gather(loaded: Any) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a loaded Trimesh or of every Trimesh in a Scene (transforms
    applied); (0, 3) arrays when it holds no triangle mesh."""
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
    elif isinstance(loaded, trimesh.Trimesh):
        meshes = [loaded]
    else:
        meshes = []
    meshes = [m for m in meshes if len(m.faces)]
    if not meshes:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    vertices = np.concatenate([np.asarray(m.vertices, dtype=np.float64) for m in meshes])
    faces = np.concatenate([np.asarray(m.faces, dtype=np.int64) + o
                            for m, o in zip(meshes, offsets)])
    return vertices, faces


def _read_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a mesh file, read with trimesh without processing (so that bad
    values stay visible); MeshError if it cannot be read or holds no triangles."""
    ext = _check_path(path)
    try:
        vertices, faces = _gather(trimesh.load(str(path), file_type=ext, process=False))
    except ImportError as exc:
        raise MeshError(f'vehicle mesh {path} could not be read as {ext.upper()}: corrupt file '
                        f'or a missing optional reader ({_one_line(exc)})') from exc
    except Exception as exc:  # noqa: BLE001 - any reader failure means a bad file
        raise MeshError(f'vehicle mesh {path} could not be read as {ext.upper()} '
                        f'(corrupt file?): {type(exc).__name__}: {_one_line(exc)}') from exc
    if len(faces) == 0:
        raise MeshError(f'vehicle mesh {path} has no triangles (empty file, or not a valid '
                        f'{ext.upper()} mesh)')
    return vertices, faces


def _total_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Sum of the triangle areas [m^2]."""
    tri = vertices[faces]
    return float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                      axis=1).sum())


def _check_geometry(vertices: np.ndarray, faces: np.ndarray, label: str, when: str) -> None:
    """Raise MeshError if the mesh has no triangles, bad indices, non-finite vertices or no
    area. `when` is appended to the message (e.g. ' after scale and offset')."""
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise MeshError(f'vehicle mesh {label} has no triangles')
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f'vehicle mesh {label} has face indices outside its '
                        f'{len(vertices)} vertices')
    finite = np.all(np.isfinite(vertices), axis=1)
    if not np.all(finite):
        bad = int(np.count_nonzero(~finite))
        raise MeshError(f'vehicle mesh {label} has {bad} non-finite vertices (NaN or inf){when}')
    area = _total_area(vertices, faces)
    diag2 = float(np.sum(np.ptp(vertices, axis=0) ** 2))
    if not (math.isfinite(area) and area > 1e-12 * diag2):
        raise MeshError(f'vehicle mesh {label} has zero total triangle area{when}')


def load_vehicle_mesh(source: str | os.PathLike, *,
                      scale: float | Sequence[float] = 1.0,
                      offset: Sequence[float] = (0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """Load a vehicle mesh and place it in the vehicle frame.

    Args:
        source: `builtin:<name>` (`builtin:tank`) or a path to an STL, OBJ, PLY, OFF, GLB or
            GLTF file. A file holding a scene is flattened into one mesh with its node
            transforms applied.
        scale: One factor or (sx, sy, sz), applied to the vertices first. Each must be finite
            and non-zero; a negative product mirrors the mesh and the faces are re-wound so
            that normals keep their outward direction.
        offset: Translation (x, y, z) [m] in the vehicle frame, applied after scaling.

    Returns:
        The mesh: float64 vertices [m] (vehicle frame: x forward, y left, z up), int64 faces.
        File meshes have coincident vertices merged (so a triangle soup such as an STL becomes
        connected); built-in meshes are returned as built.

    Raises:
        MeshError: One line naming the file: file missing or not a file, unknown extension,
            unreadable or corrupt contents, no triangles, face indices out of range,
            non-finite vertices, zero total area, non-finite or zero scale, non-finite offset,
            unknown built-in name.
    """
    text = os.fspath(source)
    text = text if isinstance(text, str) else os.fsdecode(text)
    is_builtin = text.startswith(BUILTIN_PREFIX)
    label = text if is_builtin else str(Path(text))
    factors = _scale_vector(scale, label)
    shift = _offset_vector(offset, label)
    if is_builtin:
        vertices, faces = _builtin(text[len(BUILTIN_PREFIX):], label)
    else:
        vertices, faces = _read_file(Path(text))
    _check_geometry(vertices, faces, label, '')
    vertices = vertices * factors + shift
    if np.prod(np.sign(factors)) < 0:
        faces = faces[:, ::-1]
    _check_geometry(vertices, faces, label, ' after scale and offset')
    mesh = trimesh.Trimesh(vertices.astype(np.float64), np.ascontiguousarray(faces, np.int64),
                           process=not is_builtin)
    return mesh


def mesh_summary(mesh: trimesh.Trimesh) -> dict[str, Any]:
    """Plain-Python facts about a mesh, for logs and status messages.

    Args:
        mesh: Any triangle mesh (vehicle frame, metres).

    Returns:
        `triangles` (int), `vertices` (int), `extents` ([dx, dy, dz] m), `bounds`
        ([[xmin, ymin, zmin], [xmax, ymax, zmax]] m), `area` (m^2) and `watertight` (bool).
    """
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(vertices):
        lo, hi = vertices.min(0), vertices.max(0)
    else:
        lo = hi = np.zeros(3)
    return {
        'triangles': int(len(faces)),
        'vertices': int(len(vertices)),
        'extents': [float(v) for v in hi - lo],
        'bounds': [[float(v) for v in lo], [float(v) for v in hi]],
        'area': _total_area(vertices, faces) if len(faces) else 0.0,
        'watertight': bool(mesh.is_watertight),
    }
