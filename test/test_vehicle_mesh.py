"""Built-in tank and vehicle mesh loading (CPU, no GPU needed)."""

from __future__ import annotations

from pathlib import Path
import struct

import numpy as np
import pytest
import trimesh

from grass_sim.errors import MeshError
from grass_sim.vehicle import build_tank_mesh, load_vehicle_mesh
from grass_sim.vehicle.mesh import mesh_summary
from grass_sim.vehicle.tank import tank_parts


@pytest.fixture(scope='module')
def tank() -> trimesh.Trimesh:
    return build_tank_mesh()


@pytest.fixture
def box_stl(tmp_path: Path) -> Path:
    """A unit cube centred on the origin (bounds +-0.5 m), written as STL."""
    path = tmp_path / 'unit_box.stl'
    trimesh.creation.box(extents=(1.0, 1.0, 1.0)).export(path)
    return path


# ---------------------------------------------------------------- built-in tank


def test_tank_is_closed_and_consistently_wound(tank):
    assert tank.is_watertight
    assert tank.is_winding_consistent
    assert tank.volume > 0.0


def test_every_tank_part_is_a_closed_solid_with_outward_normals():
    parts = tank_parts()
    assert len(parts) >= 6
    for part in parts:
        assert part.is_watertight and part.is_winding_consistent
        assert part.volume > 0.0
        assert part.area_faces.min() > 1e-8  # no degenerate triangles


def test_tank_size_and_triangle_count(tank):
    assert 2000 <= len(tank.faces) <= 6000
    length, width, height = tank.extents
    assert 6.5 <= length <= 7.5
    assert 3.3 <= width <= 3.7
    assert 2.2 <= height <= 2.7
    assert abs(tank.vertices[:, 2].min() - 0.01) <= 1e-6


def test_tank_layout_in_vehicle_frame(tank):
    lo, hi = tank.bounds
    assert hi[0] == pytest.approx(3.6, abs=1e-9)       # muzzle forward, at x = +3.6 m
    assert lo[0] > -3.5                                # nothing far behind the tracks
    assert lo[1] == pytest.approx(-hi[1])              # symmetric about y = 0
    v = tank.vertices
    ground = v[np.abs(v[:, 2] - 0.01) < 1e-9]          # the tracks' ground runs
    assert len(ground) > 0
    assert np.all((np.abs(ground[:, 1]) >= 1.15 - 1e-9) & (np.abs(ground[:, 1]) <= 1.75 + 1e-9))
    assert ground[:, 0].max() > 2.5 and ground[:, 0].min() < -2.5
    barrel = v[v[:, 0] > 3.4]                          # muzzle brake at z = 1.95 m
    assert np.all(np.abs(barrel[:, 2] - 1.95) <= 0.12)


def test_tank_is_deterministic(tank):
    again = build_tank_mesh()
    assert np.array_equal(tank.vertices, again.vertices)
    assert np.array_equal(tank.faces, again.faces)


def test_builtin_source_gives_the_tank(tank):
    mesh = load_vehicle_mesh('builtin:tank')
    assert np.array_equal(mesh.vertices, tank.vertices)
    assert np.array_equal(mesh.faces, tank.faces)
    assert mesh.vertices.dtype == np.float64
    assert np.issubdtype(mesh.faces.dtype, np.integer)


# ---------------------------------------------------------------- loading files


@pytest.mark.parametrize('ext', ['stl', 'obj', 'ply', 'glb', 'off'])
def test_tank_round_trip_through_file(tmp_path, tank, ext):
    path = tmp_path / f'tank.{ext}'
    tank.export(path)
    mesh = load_vehicle_mesh(path)
    assert len(mesh.faces) == len(tank.faces)
    assert mesh.area == pytest.approx(tank.area, rel=1e-5)
    np.testing.assert_allclose(mesh.bounds, tank.bounds, atol=1e-5)
    assert mesh.vertices.dtype == np.float64
    assert np.issubdtype(mesh.faces.dtype, np.integer)


def test_load_accepts_str_and_pathlike(box_stl):
    assert len(load_vehicle_mesh(str(box_stl)).faces) == 12
    assert len(load_vehicle_mesh(box_stl).faces) == 12


def test_scale_then_offset_on_unit_box(box_stl):
    mesh = load_vehicle_mesh(box_stl, scale=(2.0, 3.0, 4.0), offset=(1.0, -1.0, 0.5))
    # x: 2 * [-0.5, 0.5] + 1 = [0, 2]; y: 3 * [-0.5, 0.5] - 1 = [-2.5, 0.5];
    # z: 4 * [-0.5, 0.5] + 0.5 = [-1.5, 2.5].
    np.testing.assert_allclose(mesh.bounds, [[0.0, -2.5, -1.5], [2.0, 0.5, 2.5]], atol=1e-12)
    assert mesh.volume == pytest.approx(24.0)


def test_scalar_scale_on_unit_box(box_stl):
    mesh = load_vehicle_mesh(box_stl, scale=0.5)
    np.testing.assert_allclose(mesh.bounds, [[-0.25] * 3, [0.25] * 3], atol=1e-12)
    assert mesh.area == pytest.approx(6 * 0.25)


def test_mirroring_scale_keeps_normals_outward(box_stl):
    mesh = load_vehicle_mesh(box_stl, scale=(-1.0, 2.0, 1.0))
    np.testing.assert_allclose(mesh.bounds, [[-0.5, -1.0, -0.5], [0.5, 1.0, 0.5]], atol=1e-12)
    assert mesh.volume == pytest.approx(2.0)  # positive: still outward


def test_scene_is_flattened_with_its_transforms(tmp_path):
    scene = trimesh.Scene()
    a = trimesh.transformations.translation_matrix([2.0, 0.0, 0.0])
    b = trimesh.transformations.translation_matrix([0.0, 0.0, 3.0])
    scene.add_geometry(trimesh.creation.box(extents=(1.0, 1.0, 1.0)), transform=a)
    scene.add_geometry(trimesh.creation.box(extents=(1.0, 2.0, 1.0)), transform=b)
    path = tmp_path / 'two_boxes.glb'
    scene.export(path)
    mesh = load_vehicle_mesh(path)
    assert len(mesh.faces) == 24
    # Box A spans x [1.5, 2.5], z [-0.5, 0.5]; box B spans y [-1, 1], z [2.5, 3.5].
    np.testing.assert_allclose(mesh.bounds, [[-0.5, -1.0, -0.5], [2.5, 1.0, 3.5]], atol=1e-6)
    assert mesh.area == pytest.approx(6.0 + 10.0, rel=1e-6)


def test_mesh_summary_of_unit_box(box_stl):
    summary = mesh_summary(load_vehicle_mesh(box_stl))
    assert summary['triangles'] == 12
    assert summary['watertight'] is True
    np.testing.assert_allclose(summary['extents'], [1.0, 1.0, 1.0])
    assert summary['area'] == pytest.approx(6.0)


# ---------------------------------------------------------------- bad input


def _write_binary_stl(path: Path, triangles: np.ndarray) -> None:
    """Binary STL of (n, 3, 3) float32 triangles (zero normals)."""
    with open(path, 'wb') as f:
        f.write(b'\0' * 80 + struct.pack('<I', len(triangles)))
        for tri in np.asarray(triangles, dtype=np.float32):
            f.write(struct.pack('<12fH', 0.0, 0.0, 0.0, *tri.ravel(), 0))


def _assert_one_line_naming(exc: pytest.ExceptionInfo, name: str) -> None:
    text = str(exc.value)
    assert name in text
    assert '\n' not in text and text.strip() == text and text


def test_missing_file(tmp_path):
    with pytest.raises(MeshError) as exc:
        load_vehicle_mesh(tmp_path / 'no_such_tank.stl')
    _assert_one_line_naming(exc, 'no_such_tank.stl')
    assert 'not found' in str(exc.value)


def test_directory_is_not_a_mesh(tmp_path):
    folder = tmp_path / 'meshes.stl'
    folder.mkdir()
    with pytest.raises(MeshError) as exc:
        load_vehicle_mesh(folder)
    _assert_one_line_naming(exc, 'meshes.stl')


def test_unknown_extension(tmp_path):
    path = tmp_path / 'tank.blend'
    path.write_bytes(b'BLENDER')
    with pytest.raises(MeshError) as exc:
        load_vehicle_mesh(path)
    _assert_one_line_naming(exc, 'tank.blend')
    assert 'stl' in str(exc.value)  # lists the supported formats


@pytest.mark.parametrize('name, data', [
    ('corrupt.glb', b'this is not a glTF binary'),
    ('corrupt.ply', b'ply\nformat ascii 1.0\nelement vertex 3\nend_header\n0 0\n'),
    ('truncated.stl', b'\0' * 80 + struct.pack('<I', 1000) + b'\1' * 30),
])
def test_corrupt_file(tmp_path, name, data):
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(MeshError) as exc:
        load_vehicle_mesh(path)
    _assert_one_line_naming(exc, name)


@pytest.mark.parametrize('name, text', [
    ('points_only.obj', 'v 0 0 0\nv 1 0 0\nv 0 1 0\n'),
    ('empty.stl', ''),
    ('empty_solid.stl', 'solid nothing\nendsolid nothing\n'),
])
def test_file_without_triangles(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(MeshError) as exc:
        load_vehicle_mesh(path)
    _assert_one_line_naming(exc, name)
    assert 'no triangles' in str(exc.value)


def test_zero_total_area(tmp_path):
    path = tmp_path / 'flat.obj'
    path.write_text('v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 3 2\n')  # collinear points
    with pytest.raises(MeshError) as exc:
        load_vehicle_mesh(path)
    _assert_one_line_naming(exc, 'flat.obj')
    assert 'area' in str(exc.value)


@pytest.mark.parametrize('bad', [np.nan, np.inf, -np.inf])
def test_non_finite_vertices(tmp_path, bad):
    path = tmp_path / 'nan_tank.stl'
    _write_binary_stl(path, [[[0, 0, 0], [1, 0, 0], [0, 1, 0]],
                             [[0, 0, 0], [bad, 0, 1], [0, 1, 1]]])
    with pytest.raises(MeshError) as exc:
        load_vehicle_mesh(path)
    _assert_one_line_naming(exc, 'nan_tank.stl')
    assert 'non-finite' in str(exc.value)


def test_non_finite_vertices_in_obj(tmp_path):
    path = tmp_path / 'nan.obj'
    path.write_text('v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n')
    with pytest.raises(MeshError) as exc:
        load_vehicle_mesh(path)
    _assert_one_line_naming(exc, 'nan.obj')


@pytest.mark.parametrize('scale', [0.0, (1.0, 0.0, 1.0), np.nan, (1.0, np.inf, 1.0),
                                   (1.0, 2.0), 'big'])
def test_bad_scale(box_stl, scale):
    with pytest.raises(MeshError) as exc:
        load_vehicle_mesh(box_stl, scale=scale)
    _assert_one_line_naming(exc, box_stl.name)
    assert 'scale' in str(exc.value)


def test_bad_scale_on_builtin():
    with pytest.raises(MeshError) as exc:
        load_vehicle_mesh('builtin:tank', scale=0.0)
    _assert_one_line_naming(exc, 'builtin:tank')


def test_bad_offset(box_stl):
    with pytest.raises(MeshError) as exc:
        load_vehicle_mesh(box_stl, offset=(0.0, np.nan, 0.0))
    _assert_one_line_naming(exc, box_stl.name)
    assert 'offset' in str(exc.value)


def test_unknown_builtin_lists_the_known_ones():
    with pytest.raises(MeshError) as exc:
        load_vehicle_mesh('builtin:boat')
    _assert_one_line_naming(exc, 'builtin:boat')
    assert 'builtin:tank' in str(exc.value)
