# SPDX-License-Identifier: Apache-2.0
"""Cache of the OBB trees of vehicle mesh files: in this process and on disk.

Building the tree of a CAD mesh of 100k+ triangles takes seconds, and every vehicle of every
Simulation loads its mesh anew. `file_mesh_and_tree` keeps each loaded (mesh, tree) in this
process, keyed by the file's content hash (SHA-256 of its bytes) and the loading parameters
(scale, offset, leaf size, split, pad), and keeps the tree on disk as
`<cache dir>/trees/<key>.npz`, keyed by the loaded geometry (the vertices and faces after scale
and offset), the tree parameters, `FORMAT_VERSION` and the builder's
`obb_build.BUILDER_VERSION`, so a tree built by other code is never loaded.

The cache directory is `$GRASS_SIM_CACHE_DIR` if set, else `$XDG_CACHE_HOME/grass_sim`
(default `~/.cache/grass_sim`); `GRASS_SIM_CACHE_DIR=off` turns the disk cache off. A directory
that cannot be written logs one warning and the tree is just built; a cache file that cannot be
read, or does not match its mesh, logs a warning and is rebuilt and replaced.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, fields
import hashlib
import logging
import os
from pathlib import Path
import tempfile

import numpy as np

from grass_sim.vehicle.mesh import load_vehicle_mesh
from grass_sim.vehicle.obb_build import BUILDER_VERSION
from grass_sim.vehicle.obb_tree import ObbTree

_LOG = logging.getLogger('grass_sim')

FORMAT_VERSION = 1
"""Version of the cache file layout (the arrays of `ObbTree`, plus `key`)."""

CACHE_ENV = 'GRASS_SIM_CACHE_DIR'
"""Environment variable naming the cache directory; `off` disables the disk cache."""

MEMORY_ENTRIES = 32
"""Most (mesh, tree) pairs kept in this process (the least recently used go first)."""


@dataclass
class CacheStats:
    """What the cache did in this process (for tests and logs)."""

    memory_hits: int = 0
    """`file_mesh_and_tree` calls answered from this process's cache."""
    disk_hits: int = 0
    """Trees read from cache files."""
    builds: int = 0
    """Trees built (cache off, missing, stale or corrupt)."""
    writes: int = 0
    """Cache files written."""
    rejected: int = 0
    """Cache files ignored as corrupt or not matching their mesh."""


STATS = CacheStats()
"""This process's counters."""

_MEMORY: OrderedDict[tuple, tuple] = OrderedDict()
_WARNED_DIRS: set[str] = set()


def cache_dir() -> Path | None:
    """Directory of the tree cache files, or None when `GRASS_SIM_CACHE_DIR=off`."""
    env = os.environ.get(CACHE_ENV, '').strip()
    if env.lower() == 'off':
        return None
    if env:
        root = Path(env).expanduser()
    else:
        xdg = os.environ.get('XDG_CACHE_HOME', '').strip()
        root = (Path(xdg) if xdg else Path.home() / '.cache') / 'grass_sim'
    return root / 'trees'


def clear_memory() -> None:
    """Forget the (mesh, tree) pairs kept in this process (the disk cache stays)."""
    _MEMORY.clear()


def _digest(*parts: object) -> str:
    """SHA-256 hex digest of the parts (arrays by their dtype, shape and bytes)."""
    h = hashlib.sha256()
    for part in parts:
        if isinstance(part, np.ndarray):
            arr = np.ascontiguousarray(part)
            h.update(f'{arr.dtype.str}{arr.shape}'.encode())
            h.update(arr.tobytes())
        else:
            h.update(repr(part).encode())
        h.update(b'\0')
    return h.hexdigest()


def tree_key(vertices: np.ndarray, faces: np.ndarray, leaf_size: int, pad: float,
             split: str) -> str:
    """Cache key of the tree of a mesh: geometry, tree parameters and both versions."""
    return _digest('grass_sim-obb-tree', FORMAT_VERSION, BUILDER_VERSION,
                   np.asarray(vertices, np.float64), np.asarray(faces, np.int64),
                   int(leaf_size), float(pad), str(split))


_FIELDS = tuple(f.name for f in fields(ObbTree))
_INT_FIELDS = ('left', 'right', 'depth', 'tri_start', 'tri_count', 'tri_order')


def _read(path: Path, key: str, vertices: np.ndarray, faces: np.ndarray) -> ObbTree:
    """The tree stored in `path`; ValueError (or an OSError) if it is not that mesh's tree."""
    with np.load(path, allow_pickle=False) as data:
        if str(data['key']) != key:
            raise ValueError('its key does not match')
        arrays = {name: np.array(data[name]) for name in _FIELDS}
    tree = ObbTree(**arrays)
    n, t = tree.node_count, len(faces)
    tris = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    kinds = {name: (np.int32 if name in _INT_FIELDS else np.float32) for name in _FIELDS}
    if (any(getattr(tree, name).dtype != kinds[name] for name in _FIELDS)
            or any(len(getattr(tree, name)) != n for name in _FIELDS[:10])
            or tree.triangles.shape != (t, 3, 3) or tree.tri_order.shape != (t,)
            or not np.array_equal(np.sort(tree.tri_order), np.arange(t))
            or not np.array_equal(tree.triangles, tris[tree.tri_order].astype(np.float32))
            or np.any((tree.left < -1) | (tree.left >= n) | (tree.right < -1)
                      | (tree.right >= n))
            or np.any((tree.tri_start < 0) | (tree.tri_count < 1)
                      | (tree.tri_start + tree.tri_count > t))):
        raise ValueError('its arrays do not match the mesh')
    return tree


def _write(path: Path, key: str, tree: ObbTree) -> None:
    """Store the tree atomically (a temporary file in the same directory, then renamed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.stem, suffix='.tmp', dir=path.parent)
    try:
        with os.fdopen(fd, 'wb') as f:
            np.savez(f, key=np.array(key), **{name: getattr(tree, name) for name in _FIELDS})
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def cached_tree(vertices: np.ndarray, faces: np.ndarray, *, leaf_size: int = 4,
                pad: float = 1e-4, split: str = 'ground') -> ObbTree:
    """`ObbTree.build` of a mesh, read from the disk cache if it holds that tree.

    Args:
        vertices: (V, 3) vertex positions, vehicle frame [m].
        faces: (F, 3) vertex indices.
        leaf_size, pad, split: As `ObbTree.build` (pad in m).

    Returns:
        The tree, the same arrays as `ObbTree.build` gives.
    """
    folder = cache_dir()
    if folder is None:
        STATS.builds += 1
        return ObbTree.build(vertices, faces, leaf_size=leaf_size, pad=pad, split=split)
    key = tree_key(vertices, faces, leaf_size, pad, split)
    path = folder / f'{key}.npz'
    if path.is_file():
        try:
            tree = _read(path, key, vertices, faces)
            STATS.disk_hits += 1
            return tree
        except Exception as exc:             # any unreadable file: rebuild, never fail
            STATS.rejected += 1
            _LOG.warning('ignoring tree cache file %s (%s: %s); rebuilding it', path,
                         type(exc).__name__, exc)
    STATS.builds += 1
    tree = ObbTree.build(vertices, faces, leaf_size=leaf_size, pad=pad, split=split)
    try:
        _write(path, key, tree)
        STATS.writes += 1
    except OSError as exc:
        if str(folder) not in _WARNED_DIRS:
            _WARNED_DIRS.add(str(folder))
            _LOG.warning('tree cache directory %s is not writable (%s); OBB trees are built '
                         'without caching (set %s=off to silence this)', folder, exc,
                         CACHE_ENV)
    return tree


def file_mesh_and_tree(source: str | os.PathLike, *, scale: tuple, offset: tuple,
                       leaf_size: int = 4, pad: float = 1e-4, split: str = 'ground') -> tuple:
    """Load a mesh file (`load_vehicle_mesh`) and its tree, from this process's cache or the
    disk cache where they hold it.

    Args:
        source: Path of the mesh file.
        scale: (sx, sy, sz) factors; offset: (x, y, z) [m] (as `load_vehicle_mesh`).
        leaf_size, pad, split: As `ObbTree.build` (pad in m).

    Returns:
        (mesh, tree).

    Raises:
        MeshError: As `load_vehicle_mesh`.
    """
    try:
        content = hashlib.sha256(Path(source).read_bytes()).hexdigest()
    except OSError:                              # load_vehicle_mesh says what is wrong
        content = None
    key = (content, tuple(map(float, scale)), tuple(map(float, offset)), int(leaf_size),
           float(pad), str(split))
    if content is not None and key in _MEMORY:
        STATS.memory_hits += 1
        _MEMORY.move_to_end(key)
        return _MEMORY[key]
    mesh = load_vehicle_mesh(source, scale=scale, offset=offset)
    tree = cached_tree(mesh.vertices, mesh.faces, leaf_size=leaf_size, pad=pad, split=split)
    if content is not None:
        _MEMORY[key] = (mesh, tree)
        while len(_MEMORY) > MEMORY_ENTRIES:
            _MEMORY.popitem(last=False)
    return mesh, tree
