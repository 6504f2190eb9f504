"""OBB binary hierarchy (paper section 3.2) and eq. 8 equivalent normals (CPU only)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from grass_sim.config import EXACT_DEPTH
from grass_sim.errors import ParameterError
from grass_sim.vehicle import build_tank_mesh, ObbTree

SPLITS = ('sah', 'median')


@pytest.fixture(scope='module')
def tank() -> trimesh.Trimesh:
    return build_tank_mesh()


@pytest.fixture(scope='module', params=SPLITS)
def tank_tree(request, tank) -> ObbTree:
    return ObbTree.build(tank.vertices, tank.faces, leaf_size=4, split=request.param)


def _node_entries(tree: ObbTree) -> tuple[np.ndarray, np.ndarray]:
    """(node, triangle) index pairs: every triangle of every node's range."""
    node = np.repeat(np.arange(tree.node_count), tree.tri_count)
    first = np.repeat(tree.tri_start, tree.tri_count)
    offset = np.arange(len(node)) - np.repeat(np.cumsum(tree.tri_count) - tree.tri_count,
                                              tree.tri_count)
    return node, first + offset


def _check_structure(tree: ObbTree, leaf_size: int) -> None:
    """Invariants every tree must hold, whatever its mesh."""
    n, t = tree.node_count, tree.triangle_count
    assert tree.center.shape == (n, 3) and tree.center.dtype == np.float32
    assert tree.axes.shape == (n, 3, 3) and tree.axes.dtype == np.float32
    assert tree.half.shape == (n, 3) and tree.eqn.shape == (n, 3) and tree.area.shape == (n,)
    for name in ('left', 'right', 'depth', 'tri_start', 'tri_count', 'tri_order'):
        assert getattr(tree, name).dtype == np.int32, name
    assert tree.triangles.shape == (t, 3, 3) and tree.tri_normals.shape == (t, 3)
    assert tree.depth[0] == 0 and tree.tri_start[0] == 0 and tree.tri_count[0] == t
    leaf = tree.left < 0
    assert np.array_equal(leaf, tree.right < 0)
    assert np.all(tree.tri_count[leaf] <= leaf_size) and np.all(tree.tri_count >= 1)
    assert np.all(tree.tri_count[~leaf] > leaf_size)
    parents = np.flatnonzero(~leaf)
    lc, rc = tree.left[parents], tree.right[parents]
    assert np.all(lc > parents) and np.all(rc > parents)              # children after parents
    assert np.all(tree.depth[lc] == tree.depth[parents] + 1)
    assert np.all(tree.depth[rc] == tree.depth[parents] + 1)
    # The children's ranges partition the parent's range.
    assert np.all(tree.tri_start[lc] == tree.tri_start[parents])
    assert np.all(tree.tri_start[rc] == tree.tri_start[lc] + tree.tri_count[lc])
    assert np.all(tree.tri_count[lc] + tree.tri_count[rc] == tree.tri_count[parents])
    # Every node but the root is the child of exactly one parent.
    children = np.concatenate([lc, rc])
    assert np.array_equal(np.sort(children), np.arange(1, n))
    # Each triangle lies in exactly one leaf.
    hits = np.zeros(t, dtype=int)
    for s, c in zip(tree.tri_start[leaf], tree.tri_count[leaf]):
        hits[s:s + c] += 1
    assert np.all(hits == 1)
    assert np.array_equal(np.sort(tree.tri_order), np.arange(t))


def _check_axes(tree: ObbTree) -> None:
    axes = tree.axes.astype(np.float64)
    gram = axes @ np.transpose(axes, (0, 2, 1))
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), gram.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(axes), 1.0, atol=1e-5)   # right-handed


def _check_containment(tree: ObbTree, tol: float = 1e-5) -> None:
    node, tri = _node_entries(tree)
    points = tree.triangles[tri].astype(np.float64)                    # (E, 3, 3)
    rel = points - tree.center[node].astype(np.float64)[:, None, :]
    local = np.einsum('evj,eij->evi', rel, tree.axes[node].astype(np.float64))
    assert np.all(np.abs(local) <= tree.half[node].astype(np.float64)[:, None, :] + tol)


def _check_cuts(tree: ObbTree) -> None:
    for d in range(tree.max_depth + 3):
        nodes = tree.cut(d)
        assert nodes.dtype == np.int32
        hits = np.zeros(tree.triangle_count, dtype=int)
        for s, c in zip(tree.tri_start[nodes], tree.tri_count[nodes]):
            hits[s:s + c] += 1
        assert np.all(hits == 1), f'depth {d}'
        assert np.all((tree.depth[nodes] == d) | ((tree.left[nodes] < 0)
                                                  & (tree.depth[nodes] < d)))


# ---------------------------------------------------------------- the tank


def test_tank_tree_structure(tank_tree):
    _check_structure(tank_tree, leaf_size=4)


def test_tank_tree_axes_are_orthonormal_and_right_handed(tank_tree):
    _check_axes(tank_tree)


def test_tank_tree_boxes_contain_their_triangles(tank_tree):
    _check_containment(tank_tree)


def test_tank_tree_cuts_cover_each_triangle_once(tank_tree):
    _check_cuts(tank_tree)
    assert np.array_equal(tank_tree.cut(0), [0])
    assert np.array_equal(tank_tree.cut(EXACT_DEPTH), np.flatnonzero(tank_tree.left < 0))


def test_tank_tree_triangles_are_the_input_faces(tank, tank_tree):
    expected = tank.vertices[tank.faces[tank_tree.tri_order]]
    np.testing.assert_allclose(tank_tree.triangles, expected, atol=1e-6)
    normals = tank.face_normals[tank_tree.tri_order]                  # trimesh's own normals
    np.testing.assert_allclose(tank_tree.tri_normals, normals, atol=1e-5)


def test_tank_tree_areas_and_equivalent_normals(tank, tank_tree):
    """Area and eq. 8 per node, recomputed from trimesh's face areas and normals."""
    node, tri = _node_entries(tank_tree)
    face = tank_tree.tri_order[tri]
    area = np.bincount(node, weights=tank.area_faces[face], minlength=tank_tree.node_count)
    np.testing.assert_allclose(tank_tree.area, area, rtol=1e-5)
    assert tank_tree.area[0] == pytest.approx(tank.area, rel=1e-6)
    weighted = tank.face_normals[face] * tank.area_faces[face][:, None]
    eqn = np.stack([np.bincount(node, weights=weighted[:, k], minlength=tank_tree.node_count)
                    for k in range(3)], 1) / area[:, None]
    np.testing.assert_allclose(tank_tree.eqn, eqn, atol=1e-5)
    # The tank is a set of closed solids: the whole behaves like no face at all.
    assert np.linalg.norm(tank_tree.eqn[0]) < 1e-5
    leaf = tank_tree.left < 0
    assert np.all(np.linalg.norm(tank_tree.eqn[leaf], axis=1) <= 1.0 + 1e-5)


def test_tank_tree_root_aabb(tank, tank_tree):
    lo, hi = tank_tree.root_aabb()
    assert lo.dtype == np.float64 and lo.shape == (3,) and hi.shape == (3,)
    assert np.all(lo <= tank.bounds[0]) and np.all(hi >= tank.bounds[1])
    # The tank is axis-aligned, so its root box is its bounds plus the pad.
    np.testing.assert_allclose(lo, tank.bounds[0] - 1e-4, atol=1e-5)
    np.testing.assert_allclose(hi, tank.bounds[1] + 1e-4, atol=1e-5)
    all_lo, all_hi = tank_tree.all_boxes_aabb()
    corners = tank_tree.node_corners().reshape(-1, 3)
    assert np.all(corners >= all_lo - 1e-6) and np.all(corners <= all_hi + 1e-6)
    assert np.all(all_lo <= lo) and np.all(all_hi >= hi)


def test_tank_tree_size(tank, tank_tree):
    assert tank_tree.triangle_count == len(tank.faces)
    assert tank_tree.node_count >= 2 * len(tank.faces) // 4 - 1
    assert 8 <= tank_tree.max_depth <= 20


def test_build_is_deterministic(tank):
    one, two = (ObbTree.build(tank.vertices, tank.faces, leaf_size=4) for _ in range(2))
    for name in ('center', 'axes', 'half', 'eqn', 'left', 'right', 'tri_order'):
        assert np.array_equal(getattr(one, name), getattr(two, name)), name


@pytest.mark.parametrize('leaf_size', [1, 2, 7, 64, 100000])
def test_other_leaf_sizes(tank, leaf_size):
    tree = ObbTree.build(tank.vertices, tank.faces, leaf_size=leaf_size)
    _check_structure(tree, leaf_size)
    _check_cuts(tree)


def test_median_split_is_balanced(tank):
    tree = ObbTree.build(tank.vertices, tank.faces, leaf_size=4, split='median')
    inner = np.flatnonzero(tree.left >= 0)
    assert np.all(np.abs(tree.tri_count[tree.left[inner]] - tree.tri_count[tree.right[inner]])
                  <= 1)
    assert tree.max_depth == int(np.ceil(np.log2(len(tank.faces) / 4)))


# ---------------------------------------------------------------- unit box, by hand


def _box_face_normal(tri: np.ndarray) -> np.ndarray:
    """Outward normal of a unit-cube triangle from its vertices: the axis on which all three
    vertices sit at +-0.5, with that sign."""
    for axis in range(3):
        coord = tri[:, axis]
        if np.allclose(coord, coord[0]) and np.isclose(abs(coord[0]), 0.5):
            normal = np.zeros(3)
            normal[axis] = np.sign(coord[0])
            return normal
    raise AssertionError(f'not a face of the unit cube: {tri}')


@pytest.mark.parametrize('split', SPLITS)
@pytest.mark.parametrize('leaf_size', [1, 2, 4])
def test_unit_box_equivalent_normals(split, leaf_size):
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    tree = ObbTree.build(box.vertices, box.faces, leaf_size=leaf_size, split=split)
    _check_structure(tree, leaf_size)
    _check_axes(tree)
    _check_containment(tree)
    _check_cuts(tree)
    np.testing.assert_allclose(tree.eqn[0], 0.0, atol=1e-6)           # closed mesh
    assert tree.area[0] == pytest.approx(6.0)
    np.testing.assert_allclose(tree.half[0], 0.5 + 1e-4, atol=1e-6)   # the cube itself
    face_normals = np.array([_box_face_normal(t) for t in tree.triangles])
    np.testing.assert_allclose(tree.tri_normals, face_normals, atol=1e-6)
    face_pairs = 0
    for n in range(tree.node_count):
        own = face_normals[tree.tri_start[n]:tree.tri_start[n] + tree.tri_count[n]]
        # All triangles of the cube have area 1/2, so eq. 8 is the plain mean here.
        np.testing.assert_allclose(tree.eqn[n], own.mean(0), atol=1e-6)
        assert tree.area[n] == pytest.approx(0.5 * len(own))
        if len(own) == 2 and np.array_equal(own[0], own[1]):
            face_pairs += 1
            np.testing.assert_allclose(tree.eqn[n], own[0], atol=1e-6)
            assert np.linalg.norm(tree.eqn[n]) == pytest.approx(1.0)
    if leaf_size == 2:
        assert face_pairs >= 1


def test_unit_box_one_face_pair_node_by_hand():
    """The +x face of the cube alone: its two triangles give eqn = (1, 0, 0), area 1."""
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    plus_x = np.flatnonzero(np.all(np.isclose(box.vertices[box.faces][:, :, 0], 0.5), axis=1))
    assert len(plus_x) == 2
    tree = ObbTree.build(box.vertices, box.faces[plus_x], leaf_size=2)
    assert tree.node_count == 1
    np.testing.assert_allclose(tree.eqn[0], [1.0, 0.0, 0.0], atol=1e-7)
    assert tree.area[0] == pytest.approx(1.0)
    np.testing.assert_allclose(tree.half[0], [1e-4, 0.5 + 1e-4, 0.5 + 1e-4], atol=1e-7)


# ---------------------------------------------------------------- open mesh, by hand


def _two_triangles() -> tuple[np.ndarray, np.ndarray]:
    """T0 in the plane z = 0: legs 2 and 1, area 1, normal +z.
    T1 in the plane x = 5: legs 2 (y) and 3 (z), area 3, normal +x."""
    vertices = np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0],
                         [5, 0, 0], [5, 2, 0], [5, 0, 3]], dtype=float)
    return vertices, np.array([[0, 1, 2], [3, 4, 5]])


def test_open_mesh_root_equivalent_normal():
    vertices, faces = _two_triangles()
    tree = ObbTree.build(vertices, faces, leaf_size=4)
    assert tree.node_count == 1 and tree.max_depth == 0
    # (1 * (0, 0, 1) + 3 * (1, 0, 0)) / (1 + 3), not renormalised.
    np.testing.assert_allclose(tree.eqn[0], [0.75, 0.0, 0.25], atol=1e-7)
    assert tree.area[0] == pytest.approx(4.0)


def test_open_mesh_leaves_carry_their_face_normals():
    vertices, faces = _two_triangles()
    tree = ObbTree.build(vertices, faces, leaf_size=1)
    assert tree.node_count == 3 and tree.max_depth == 1
    np.testing.assert_allclose(tree.eqn[0], [0.75, 0.0, 0.25], atol=1e-7)
    by_face = {int(tree.tri_order[tree.tri_start[n]]): n for n in (1, 2)}
    np.testing.assert_allclose(tree.eqn[by_face[0]], [0.0, 0.0, 1.0], atol=1e-7)
    np.testing.assert_allclose(tree.eqn[by_face[1]], [1.0, 0.0, 0.0], atol=1e-7)
    assert tree.area[by_face[0]] == pytest.approx(1.0)
    assert tree.area[by_face[1]] == pytest.approx(3.0)
    assert np.array_equal(tree.cut(0), [0])
    assert np.array_equal(np.sort(tree.cut(1)), [1, 2])
    assert np.array_equal(np.sort(tree.cut(7)), [1, 2])


# ---------------------------------------------------------------- degenerate sets


def test_rotated_box_gets_a_tight_oriented_root():
    box = trimesh.creation.box(extents=(4.0, 1.0, 0.5))
    rot = trimesh.transformations.euler_matrix(0.3, -0.5, 0.8)[:3, :3]
    vertices = box.vertices @ rot.T
    tree = ObbTree.build(vertices, box.faces, leaf_size=4)
    _check_axes(tree)
    _check_containment(tree)
    np.testing.assert_allclose(np.sort(tree.half[0]), np.array([0.25, 0.5, 2.0]) + 1e-4,
                               atol=1e-4)
    # The long axis of the box is the rotated x axis (up to sign).
    long_axis = tree.axes[0][np.argmax(tree.half[0])]
    assert abs(float(long_axis @ rot[:, 0])) == pytest.approx(1.0, abs=1e-5)


def test_coplanar_axis_aligned_grid():
    grid = trimesh.creation.box(extents=(1.0, 1.0, 1.0)).subdivide().subdivide()
    top = grid.faces[np.all(np.isclose(grid.vertices[grid.faces][:, :, 2], 0.5), axis=1)]
    tree = ObbTree.build(grid.vertices, top, leaf_size=2)
    _check_structure(tree, 2)
    _check_axes(tree)
    _check_containment(tree)
    _check_cuts(tree)
    np.testing.assert_allclose(tree.eqn, np.broadcast_to([0.0, 0.0, 1.0], tree.eqn.shape),
                               atol=1e-6)
    # Flat: every box is only `pad` thick across the plane.
    assert np.all(np.min(tree.half, axis=1) <= 1e-4 + 1e-6)


def test_identical_triangles_fall_back_to_a_count_split():
    tri = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    vertices = np.tile(tri, (10, 1))
    faces = np.arange(30).reshape(10, 3)
    tree = ObbTree.build(vertices, faces, leaf_size=3)
    _check_structure(tree, 3)
    _check_cuts(tree)
    np.testing.assert_allclose(tree.eqn, np.broadcast_to([0.0, 0.0, 1.0], tree.eqn.shape),
                               atol=1e-6)


def test_degenerate_triangle_has_no_weight():
    vertices, faces = _two_triangles()
    vertices = np.vstack([vertices, [[9, 9, 9], [10, 10, 10], [11, 11, 11]]])  # collinear
    faces = np.vstack([faces, [[6, 7, 8]]])
    tree = ObbTree.build(vertices, faces, leaf_size=4)
    np.testing.assert_allclose(tree.eqn[0], [0.75, 0.0, 0.25], atol=1e-7)
    _check_containment(tree)


def test_single_triangle():
    tree = ObbTree.build(np.eye(3), [[0, 1, 2]])
    assert tree.node_count == 1 and tree.max_depth == 0
    np.testing.assert_allclose(tree.eqn[0], np.ones(3) / np.sqrt(3.0), atol=1e-6)
    assert np.array_equal(tree.cut(0), [0]) and np.array_equal(tree.cut(3), [0])
    _check_axes(tree)
    _check_containment(tree)


# ---------------------------------------------------------------- validation


@pytest.mark.parametrize('leaf_size', [0, -1, 2.5, True, '4'])
def test_bad_leaf_size(leaf_size):
    vertices, faces = _two_triangles()
    with pytest.raises(ParameterError, match='leaf_size'):
        ObbTree.build(vertices, faces, leaf_size=leaf_size)


@pytest.mark.parametrize('faces', [[[0, 1, 6]], [[-1, 1, 2]], np.zeros((0, 3), int),
                                   [[0, 1]], [[0.0, 1.0, 2.0]]])
def test_bad_faces(faces):
    vertices, _ = _two_triangles()
    with pytest.raises(ParameterError, match='faces'):
        ObbTree.build(vertices, np.asarray(faces))


def test_bad_vertices_pad_and_split():
    vertices, faces = _two_triangles()
    bad = vertices.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ParameterError, match='vertices'):
        ObbTree.build(bad, faces)
    with pytest.raises(ParameterError, match='pad'):
        ObbTree.build(vertices, faces, pad=-1e-3)
    with pytest.raises(ParameterError, match='split'):
        ObbTree.build(vertices, faces, split='random')


@pytest.mark.parametrize('depth', [-1, 1.5, None])
def test_bad_cut_depth(depth):
    vertices, faces = _two_triangles()
    tree = ObbTree.build(vertices, faces)
    with pytest.raises(ParameterError, match='depth'):
        tree.cut(depth)


@pytest.mark.parametrize('split', ('ground', 'sah'))
def test_children_inside_flags_boxes_whose_sampled_children_stay_inside(tank, split):
    """Points sampled in a flagged node's children lie in the node's box; every unflagged inner
    node has a child with a sampled point (a corner) outside it."""
    tree = ObbTree.build(tank.vertices, tank.faces, leaf_size=4, split=split)
    flags = tree.children_inside()
    rng = np.random.default_rng(3)
    unit = np.concatenate([rng.uniform(-1, 1, (200, 3)),
                           np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1)
                                     for z in (-1, 1)], float)])
    assert flags[0] and not flags[tree.is_leaf].any()
    for node in np.flatnonzero(~tree.is_leaf)[:400]:
        worst = 0.0
        for child in (tree.left[node], tree.right[node]):
            pts = tree.center[child] + (unit * tree.half[child]) @ tree.axes[child]
            q = (pts - tree.center[node]) @ tree.axes[node].T
            worst = max(worst, float((np.abs(q) - tree.half[node]).max()))
        assert (worst <= 1e-5) == bool(flags[node]), (node, worst)
