# SPDX-License-Identifier: Apache-2.0
"""The OBB tree cache of mesh files (`vehicle.tree_cache`): hits and misses observed through
its counters (never timing), trees from the cache equal to a fresh build, stale or corrupt
files rebuilt, an unwritable or disabled cache still working."""

import logging
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from grass_sim.config import VehicleSpec
from grass_sim.core.model import _mesh_and_tree
from grass_sim.vehicle import obb_build, tree_cache
from grass_sim.vehicle.obb_tree import ObbTree

FIELDS = ('center', 'axes', 'half', 'eqn', 'area', 'left', 'right', 'depth', 'tri_start',
          'tri_count', 'triangles', 'tri_normals', 'tri_order')


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    """A fresh cache directory and counters; nothing kept in this process."""
    root = tmp_path / 'cache'
    monkeypatch.setenv('GRASS_SIM_CACHE_DIR', str(root))
    monkeypatch.setattr(tree_cache, 'STATS', tree_cache.CacheStats())
    tree_cache.clear_memory()
    yield root / 'trees'
    tree_cache.clear_memory()


@pytest.fixture
def mesh_file(tmp_path) -> Path:
    path = tmp_path / 'part.stl'
    trimesh.creation.icosphere(subdivisions=2, radius=0.7).export(path)   # 320 triangles
    return path


def _load(path, scale=(1.0, 1.0, 1.0), offset=(0.0, 0.0, 0.0), leaf_size=4):
    return tree_cache.file_mesh_and_tree(path, scale=scale, offset=offset, leaf_size=leaf_size)


def _assert_tree_of(tree: ObbTree, mesh: trimesh.Trimesh, **kwargs) -> None:
    fresh = ObbTree.build(mesh.vertices, mesh.faces, **kwargs)
    for name in FIELDS:
        assert getattr(tree, name).tobytes() == getattr(fresh, name).tobytes(), name


def test_second_load_hits_memory_then_disk(cache, mesh_file):
    mesh, tree = _load(mesh_file)
    assert (tree_cache.STATS.builds, tree_cache.STATS.writes) == (1, 1)
    assert len(list(cache.glob('*.npz'))) == 1
    again = _load(mesh_file)
    assert tree_cache.STATS.memory_hits == 1 and again[1] is tree
    tree_cache.clear_memory()                                   # a new process: disk
    mesh2, tree2 = _load(mesh_file)
    assert (tree_cache.STATS.disk_hits, tree_cache.STATS.builds) == (1, 1)
    _assert_tree_of(tree2, mesh2)


def test_parameters_change_the_key(cache, mesh_file):
    _load(mesh_file)
    _load(mesh_file, scale=(2.0, 2.0, 2.0))
    _load(mesh_file, offset=(0.0, 0.0, -0.1))
    _load(mesh_file, leaf_size=2)
    assert tree_cache.STATS.builds == 4 and tree_cache.STATS.memory_hits == 0
    assert len(list(cache.glob('*.npz'))) == 4


def test_modified_file_misses(cache, mesh_file):
    _load(mesh_file)
    trimesh.creation.icosphere(subdivisions=2, radius=0.9).export(mesh_file)
    mesh, tree = _load(mesh_file)
    assert tree_cache.STATS.builds == 2 and tree_cache.STATS.memory_hits == 0
    assert np.isclose(np.linalg.norm(mesh.vertices, axis=1).max(), 0.9)
    _assert_tree_of(tree, mesh)


def test_builder_version_changes_the_key(cache, mesh_file, monkeypatch):
    mesh, _ = _load(mesh_file)
    key = tree_cache.tree_key(mesh.vertices, mesh.faces, 4, 1e-4, 'ground')
    monkeypatch.setattr(tree_cache, 'BUILDER_VERSION', obb_build.BUILDER_VERSION + 1)
    assert tree_cache.tree_key(mesh.vertices, mesh.faces, 4, 1e-4, 'ground') != key
    tree_cache.clear_memory()
    _load(mesh_file)
    assert tree_cache.STATS.builds == 2 and tree_cache.STATS.disk_hits == 0


@pytest.mark.parametrize('damage', ['garbage', 'truncated', 'wrong_tree'])
def test_corrupt_cache_file_is_rebuilt(cache, mesh_file, damage, caplog):
    mesh, _ = _load(mesh_file)
    (path,) = cache.glob('*.npz')
    if damage == 'garbage':
        path.write_bytes(b'not an npz file')
    elif damage == 'truncated':
        path.write_bytes(path.read_bytes()[:200])
    else:                                  # a valid file holding another mesh's tree
        other = trimesh.creation.box()
        wrong = ObbTree.build(other.vertices, other.faces)
        with np.load(path) as data:
            key = str(data['key'])
        np.savez(path, key=np.array(key), **{name: getattr(wrong, name) for name in FIELDS})
    tree_cache.clear_memory()
    with caplog.at_level(logging.WARNING, logger='grass_sim'):
        mesh2, tree2 = _load(mesh_file)
    assert tree_cache.STATS.rejected == 1 and tree_cache.STATS.builds == 2
    assert any('ignoring tree cache file' in r.getMessage() for r in caplog.records)
    _assert_tree_of(tree2, mesh2)
    tree_cache.clear_memory()
    _load(mesh_file)                                   # the rebuilt file is good again
    assert tree_cache.STATS.disk_hits == 1


@pytest.mark.skipif(hasattr(os, 'geteuid') and os.geteuid() == 0,
                    reason='root writes into read-only directories')
def test_unwritable_dir_still_builds(tmp_path, mesh_file, monkeypatch, caplog):
    locked = tmp_path / 'locked'
    locked.mkdir()
    locked.chmod(0o500)
    try:
        _unwritable_case(locked, mesh_file, monkeypatch, caplog)
    finally:
        locked.chmod(0o700)


def test_cache_dir_that_is_a_file_still_builds(tmp_path, mesh_file, monkeypatch, caplog):
    blocker = tmp_path / 'blocker'
    blocker.write_text('a file where the cache directory should be')
    _unwritable_case(blocker, mesh_file, monkeypatch, caplog)


def _unwritable_case(root: Path, mesh_file: Path, monkeypatch, caplog) -> None:
    monkeypatch.setenv('GRASS_SIM_CACHE_DIR', str(root))
    monkeypatch.setattr(tree_cache, 'STATS', tree_cache.CacheStats())
    monkeypatch.setattr(tree_cache, '_WARNED_DIRS', set())
    tree_cache.clear_memory()
    with caplog.at_level(logging.WARNING, logger='grass_sim'):
        mesh, tree = _load(mesh_file)
    tree_cache.clear_memory()
    assert tree_cache.STATS.builds == 1 and tree_cache.STATS.writes == 0
    assert any('not writable' in r.getMessage() for r in caplog.records)
    _assert_tree_of(tree, mesh)


def test_cache_off_writes_nothing(tmp_path, mesh_file, monkeypatch):
    monkeypatch.setenv('GRASS_SIM_CACHE_DIR', 'off')
    monkeypatch.setattr(tree_cache, 'STATS', tree_cache.CacheStats())
    tree_cache.clear_memory()
    assert tree_cache.cache_dir() is None
    _load(mesh_file)
    tree_cache.clear_memory()
    _load(mesh_file)
    tree_cache.clear_memory()
    assert tree_cache.STATS.builds == 2 and tree_cache.STATS.writes == 0


def test_default_dir_follows_xdg(monkeypatch, tmp_path):
    monkeypatch.delenv('GRASS_SIM_CACHE_DIR', raising=False)
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path))
    assert tree_cache.cache_dir() == tmp_path / 'grass_sim' / 'trees'
    monkeypatch.delenv('XDG_CACHE_HOME')
    assert tree_cache.cache_dir() == Path.home() / '.cache' / 'grass_sim' / 'trees'


def test_vehicles_share_one_build(cache, mesh_file):
    """Two vehicles (or Simulations) with the same mesh file build its tree once."""
    spec = VehicleSpec('a', mesh=str(mesh_file), scale=0.5)
    mesh, tree = _mesh_and_tree(spec)
    mesh2, tree2 = _mesh_and_tree(VehicleSpec('b', mesh=str(mesh_file), scale=0.5))
    assert tree2 is tree and tree_cache.STATS.builds == 1
    _assert_tree_of(tree, mesh, leaf_size=spec.leaf_size)


def test_big_build_logs_progress(caplog, monkeypatch):
    monkeypatch.setattr(obb_build, 'PROGRESS_TRIANGLES', 10)
    box = trimesh.creation.box()
    with caplog.at_level(logging.INFO, logger='grass_sim'):
        ObbTree.build(box.vertices, box.faces)
    assert any('building OBB tree of 12 triangles' in r.getMessage() for r in caplog.records)
    caplog.clear()
    monkeypatch.setattr(obb_build, 'PROGRESS_TRIANGLES', 12)
    with caplog.at_level(logging.INFO, logger='grass_sim'):
        ObbTree.build(box.vertices, box.faces)
    assert not caplog.records
