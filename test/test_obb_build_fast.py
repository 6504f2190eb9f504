# SPDX-License-Identifier: Apache-2.0
"""The batched OBB tree build (`obb_build.build_nodes`) gives the same tree, bit for bit, as
the straightforward node-by-node build it replaced, kept below as the reference: the same node
order, splits and float32 arrays, for every split rule, on the built-in meshes, a subdivided
one, random triangle soups and degenerate sets (coplanar, axis-aligned, coincident, zero-area,
signed zeros). The simulation's state hashes depend on the tank's tree.
"""

import math

import numpy as np
import pytest
import trimesh

from grass_sim.vehicle import obb_build
from grass_sim.vehicle.mesh import load_vehicle_mesh
from grass_sim.vehicle.obb_tree import ObbTree

# ---- reference: the node-by-node build (obb_build.py before the batched build), verbatim ---

_TIE = 1.0 - 1e-9
"""PCA axes replace the vehicle axes only if their box is smaller by more than this ratio."""


def _triangle_geometry(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Areas [m^2] and unit normals of (T, 3, 3) triangles (zero normal if degenerate)."""
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    double = np.linalg.norm(cross, axis=1)
    normals = np.divide(cross, double[:, None], out=np.zeros_like(cross),
                        where=double[:, None] > 0.0)
    return 0.5 * double, normals


def _box_for_axes(points: np.ndarray, axes: np.ndarray,
                  pad: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre [m], padded half extents [m] and volume [m^3] of the box of `points` whose
    axes are the rows of `axes`."""
    proj = points @ axes.T
    lo, hi = proj.min(0), proj.max(0)
    half = 0.5 * (hi - lo) + pad
    return axes.T @ (0.5 * (lo + hi)), half, float(np.prod(half))


def _pca_axes(points: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Rows: the weighted principal axes of `points`, largest spread first, right-handed."""
    total = weights.sum()
    if not total > 0.0:
        weights, total = np.ones(len(points)), float(len(points))
    mean = weights @ points / total
    dev = points - mean
    cov = (dev * weights[:, None]).T @ dev / total
    _, vecs = np.linalg.eigh(cov)
    axes = vecs[:, ::-1].T.copy()
    (ax, ay, az), (bx, by, bz) = axes[0], axes[1]
    axes[2] = (ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx)  # u x v: right-handed
    return axes


def _fit_obb(tris: np.ndarray, areas: np.ndarray,
             pad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Oriented box of (k, 3, 3) triangles: centre (3,), axes (3, 3) rows, half (3,) [m]."""
    points = tris.reshape(-1, 3)
    identity = np.eye(3)
    c_id, h_id, v_id = _box_for_axes(points, identity, pad)
    pca = _pca_axes(points, np.repeat(areas / 3.0, 3))
    c_pca, h_pca, v_pca = _box_for_axes(points, pca, pad)
    if v_pca < _TIE * v_id:
        return c_pca, pca, h_pca
    return c_id, identity, h_id


SPLITS = ('ground', 'sah', 'median', 'volume')
"""Split rules of `ObbTree.build`."""

BALANCE = 0.25
"""With `split='sah'`, each child keeps at least this fraction of its parent's triangles."""


def _surface_area(extent: np.ndarray) -> np.ndarray:
    """Half the surface area of boxes with (..., 3) full extents [m^2]."""
    ex, ey, ez = extent[..., 0], extent[..., 1], extent[..., 2]
    return ex * ey + ey * ez + ex * ez


def _sah_cost(lo: np.ndarray, hi: np.ndarray, cuts: np.ndarray, pad: float) -> np.ndarray:
    """Surface-area-heuristic cost of cutting sorted triangles at each of `cuts`.

    Args:
        lo: (m, k, 3) per-triangle minimum in the parent's box axes [m], one row of triangles
            per candidate axis, sorted along that axis.
        hi: (m, k, 3) per-triangle maximum, same order [m].
        cuts: (c,) sizes of the first child.
        pad: Box margin [m].

    Returns:
        (m, c) cost: sum over the two children of (box surface area x triangle count) [m^2].
    """
    k = lo.shape[1]
    pre = np.maximum.accumulate(hi, axis=1) - np.minimum.accumulate(lo, axis=1)
    suf = (np.maximum.accumulate(hi[:, ::-1], axis=1)
           - np.minimum.accumulate(lo[:, ::-1], axis=1))[:, ::-1]
    return (_surface_area(pre[:, cuts - 1] + 2.0 * pad) * cuts
            + _surface_area(suf[:, cuts] + 2.0 * pad) * (k - cuts))


def _volume_cost(lo: np.ndarray, hi: np.ndarray, cuts: np.ndarray, pad: float) -> np.ndarray:
    """Summed volume of the two children's boxes for each cut, (m, c) [m^3] (see `_sah_cost`).

    Unlike SAH it ignores triangle counts, so it separates parts in space (a track from the
    hull above it) rather than following where the triangles are dense (the road wheels).
    """
    pre = np.maximum.accumulate(hi, axis=1) - np.minimum.accumulate(lo, axis=1) + 2.0 * pad
    suf = (np.maximum.accumulate(hi[:, ::-1], axis=1)
           - np.minimum.accumulate(lo[:, ::-1], axis=1))[:, ::-1] + 2.0 * pad
    return np.prod(pre[:, cuts - 1], axis=-1) + np.prod(suf[:, cuts], axis=-1)


GROUND_HEIGHT = 0.4
"""With `split='ground'`: the height [m] below which a box can meet grass (vehicle frame)."""


def _ground_cost(lo: np.ndarray, hi: np.ndarray, cuts: np.ndarray, pad: float) -> np.ndarray:
    """Ground footprint of the children's boxes that reach grass height, per cut, (m, c) [m^2].

    lo/hi are per-triangle bounds in the vehicle frame (z up). A child whose box comes below
    GROUND_HEIGHT costs its x-y extent; a small volume term orders the splits of parts that
    stay above the grass (turret, barrel). Grass collision only sees the low boxes, so this
    separates the running gear from the hull above it as early as possible.
    """
    def footprint(ext: np.ndarray, zmin: np.ndarray) -> np.ndarray:
        return np.where(zmin < GROUND_HEIGHT, ext[..., 0] * ext[..., 1], 0.0) \
            + 1e-3 * np.prod(ext, axis=-1)

    pre_lo = np.minimum.accumulate(lo, axis=1)
    pre = np.maximum.accumulate(hi, axis=1) - pre_lo + 2.0 * pad
    suf_lo = np.minimum.accumulate(lo[:, ::-1], axis=1)[:, ::-1]
    suf = np.maximum.accumulate(hi[:, ::-1], axis=1)[:, ::-1] - suf_lo + 2.0 * pad
    return (footprint(pre[:, cuts - 1], pre_lo[:, cuts - 1, 2])
            + footprint(suf[:, cuts], suf_lo[:, cuts, 2]))


LOOKAHEAD_DEPTH = 3
"""With `split='ground'`, nodes shallower than this choose their split looking one level ahead."""


def _best_ground_cost(tris: np.ndarray, centroids: np.ndarray, axes: np.ndarray,
                      pad: float) -> float:
    """Lowest `_ground_cost` over the one-level splits of a set of triangles."""
    k = len(tris)
    first = max(1, min(k // 2, math.ceil(BALANCE * k)))
    if k < 2 or first > k - first:
        return _node_ground_cost(tris, pad)
    orders = np.argsort(centroids @ axes.T, axis=0, kind='stable').T
    cuts = np.arange(first, k - first + 1)
    return float(_ground_cost(tris.min(axis=1)[orders], tris.max(axis=1)[orders], cuts,
                              pad).min())


def _node_ground_cost(tris: np.ndarray, pad: float) -> float:
    """`_ground_cost` of one box around `tris` (no split)."""
    if not len(tris):
        return 0.0
    lo, hi = tris.reshape(-1, 3).min(axis=0), tris.reshape(-1, 3).max(axis=0)
    ext = hi - lo + 2.0 * pad
    return float((ext[0] * ext[1] if lo[2] < GROUND_HEIGHT else 0.0) + 1e-3 * np.prod(ext))


def _ground_lookahead(tris: np.ndarray, centroids: np.ndarray, axes: np.ndarray,
                      orders: np.ndarray, cuts: np.ndarray, pad: float) -> tuple[np.ndarray, int]:
    """Pick the split whose children split best (two levels of `_ground_cost`).

    A greedy split cannot see that cutting a tank in half lengthwise only pays once each half
    then separates its track from the hull; looking one level ahead on 16 candidate cuts per
    axis does.
    """
    low = tris[:, :, 2].min(axis=1) < GROUND_HEIGHT
    candidates = []
    for order in orders:
        # 16 evenly spaced cuts, the median, and the widest gap between sorted centroids
        # (where two separate parts, say the left and right tracks, come apart).
        proj = centroids[order] @ axes.T
        gaps = np.abs(np.diff(proj, axis=0)).max(axis=1)[cuts[0] - 1:cuts[-1]]
        picks = np.concatenate([np.linspace(cuts[0], cuts[-1], 16).round(),
                                [len(order) // 2, cuts[0] + int(np.argmax(gaps))]])
        candidates += [(order, int(c)) for c in np.unique(np.clip(picks, cuts[0], cuts[-1]))]
    if 0 < low.sum() < len(tris):
        # The parts that reach down to the grass against those that stay above it.
        candidates.append((np.concatenate([np.flatnonzero(low), np.flatnonzero(~low)]),
                           int(low.sum())))
    best, best_cost = candidates[0], np.inf
    for order, c in candidates:
        lo, hi = order[:c], order[c:]
        cost = (_best_ground_cost(tris[lo], centroids[lo], axes, pad)
                + _best_ground_cost(tris[hi], centroids[hi], axes, pad)
                + 0.5 * (_node_ground_cost(tris[lo], pad) + _node_ground_cost(tris[hi], pad)))
        if cost < best_cost - 1e-12:
            best, best_cost = (order, c), cost
    return best


def _split_order(tris: np.ndarray, centroids: np.ndarray, axes: np.ndarray, half: np.ndarray,
                 split: str, pad: float, depth: int = 0) -> tuple[np.ndarray, int]:
    """How to split a node: a permutation of its triangles and the size of the first child.

    Candidates are the box axes along which the triangle centroids spread, longest first.
    `split='median'`: sorted by centroid along the longest candidate, cut at the median
    (k // 2). `split='sah'`: sorted by centroid along a candidate and cut anywhere that leaves
    at least `BALANCE` of the triangles in each child, choosing the axis and cut of the
    smallest surface-area-heuristic cost (`_sah_cost`, boxes measured in the parent's axes);
    near-ties go to the longer axis, then to the more balanced cut. In both, a half split by
    count in the current order if all centroids coincide.
    """
    k = len(centroids)
    proj = centroids @ axes[np.argsort(-half, kind='stable')].T
    spread = np.ptp(proj, axis=0) > 1e-12 * (1.0 + np.abs(proj).max(axis=0))
    if not spread.any():
        return np.arange(k), k // 2
    orders = np.argsort(proj[:, spread], axis=0, kind='stable').T
    if split == 'median':
        return orders[0], k // 2
    local = tris @ axes.T
    first = max(1, min(k // 2, math.ceil(BALANCE * k)))
    cuts = np.arange(first, k - first + 1)
    if split == 'ground':
        if depth < LOOKAHEAD_DEPTH and k > 64:
            return _ground_lookahead(tris, centroids, axes, orders, cuts, pad)
        cost = _ground_cost(tris.min(axis=1)[orders], tris.max(axis=1)[orders], cuts, pad)
    else:
        cost_fn = _volume_cost if split == 'volume' else _sah_cost
        cost = cost_fn(local.min(axis=1)[orders], local.max(axis=1)[orders], cuts, pad)
    near = cost <= cost.min() * (1.0 + 1e-6)
    rank = np.arange(len(orders))[:, None] * (k + 1.0) + np.abs(cuts - 0.5 * k)[None, :]
    axis, cut = np.unravel_index(np.argmin(np.where(near, rank, np.inf)), cost.shape)
    return orders[axis], int(cuts[cut])


def build_nodes(vertices: np.ndarray, faces: np.ndarray, leaf_size: int, pad: float,
                split: str) -> tuple[dict[str, list], np.ndarray, np.ndarray, np.ndarray]:
    """Build the hierarchy top-down, breadth first (see `ObbTree.build` for the arguments).

    Returns:
        (nodes, triangles, normals, order): per-node lists `center`, `axes`, `half` [m],
        `eqn`, `area` [m^2], `left`, `right`, `depth`, `start`, `count`; the (T, 3, 3)
        float64 input triangles [m] and their (T, 3) unit normals, in input order; and the
        (T,) permutation that makes every node's triangle range contiguous.

    Raises:
        ParameterError: Naming `leaf_size`, `pad`, `split`, `vertices` or `faces` when
            invalid.
    """
    verts = np.asarray(vertices, dtype=np.float64)
    face_idx = np.asarray(faces)
    obb_build.check_inputs(verts, face_idx, leaf_size, pad, split)
    tris = verts[face_idx.astype(np.int64)]
    areas, normals = _triangle_geometry(tris)
    weighted = areas[:, None] * normals
    centroids = tris.mean(axis=1)
    order = np.arange(len(tris))
    nodes: dict[str, list] = {k: [] for k in ('center', 'axes', 'half', 'eqn', 'area',
                                              'left', 'right', 'depth', 'start', 'count')}
    _append_node(nodes, 0, len(tris), 0)
    i = 0
    while i < len(nodes['start']):
        start, count = nodes['start'][i], nodes['count'][i]
        idx = order[start:start + count]
        center, axes, half = _fit_obb(tris[idx], areas[idx], float(pad))
        total = areas[idx].sum()
        nodes['center'].append(center)
        nodes['axes'].append(axes)
        nodes['half'].append(half)
        nodes['area'].append(total)
        nodes['eqn'].append(weighted[idx].sum(0) / total if total > 0.0 else np.zeros(3))
        if count > leaf_size:
            perm, mid = _split_order(tris[idx], centroids[idx], axes, half, split,
                                     float(pad), depth=nodes['depth'][i])
            order[start:start + count] = idx[perm]
            nodes['left'].append(len(nodes['start']))
            _append_node(nodes, start, mid, nodes['depth'][i] + 1)
            nodes['right'].append(len(nodes['start']))
            _append_node(nodes, start + mid, count - mid, nodes['depth'][i] + 1)
        else:
            nodes['left'].append(-1)
            nodes['right'].append(-1)
        i += 1
    return nodes, tris, normals, order


def _append_node(nodes: dict[str, list], start: int, count: int, depth: int) -> None:
    """Register a node's triangle range and depth; its box is fit when it is visited."""
    nodes['start'].append(start)
    nodes['count'].append(count)
    nodes['depth'].append(depth)


# ---- tests ----------------------------------------------------------------------------


def _reference_tree(vertices, faces, leaf_size=4, pad=1e-4, split='ground') -> ObbTree:
    nodes, tris, normals, order = build_nodes(np.asarray(vertices, np.float64),
                                              np.asarray(faces), leaf_size, pad, split)
    return ObbTree._from_lists(nodes, tris, normals, order)


def _assert_same(vertices, faces, **kwargs) -> None:
    ref = _reference_tree(vertices, faces, **kwargs)
    new = ObbTree.build(vertices, faces, **kwargs)
    for name in ('center', 'axes', 'half', 'eqn', 'area', 'left', 'right', 'depth',
                 'tri_start', 'tri_count', 'triangles', 'tri_normals', 'tri_order'):
        a, b = getattr(ref, name), getattr(new, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert a.tobytes() == b.tobytes(), f'{name} differs ({kwargs})'


@pytest.fixture(scope='module')
def builtin_meshes():
    return {name: load_vehicle_mesh('builtin:' + name) for name in ('tank', 'rover', 'tractor')}


def test_tank_default_tree_matches_reference(builtin_meshes):
    mesh = builtin_meshes['tank']
    _assert_same(mesh.vertices, mesh.faces)


@pytest.mark.parametrize('split', obb_build.SPLITS)
@pytest.mark.parametrize('name', ['rover', 'tractor'])
def test_builtin_trees_match_reference(builtin_meshes, name, split):
    mesh = builtin_meshes[name]
    _assert_same(mesh.vertices, mesh.faces, split=split)


@pytest.mark.parametrize('leaf_size', [1, 7])
def test_subdivided_mesh_matches_reference(builtin_meshes, leaf_size):
    mesh = builtin_meshes['rover'].subdivide()          # 2336 triangles: look-ahead at work
    _assert_same(mesh.vertices, mesh.faces, leaf_size=leaf_size)


@pytest.mark.parametrize('seed', range(4))
@pytest.mark.parametrize('split', obb_build.SPLITS)
def test_random_soups_match_reference(seed, split):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(20, 300))
    vertices = rng.normal(size=(n, 3)) * rng.uniform(0.1, 3.0, size=3)
    if seed % 2:                    # ties: coordinates on a coarse grid, with signed zeros
        vertices = np.round(vertices, 1)
        vertices[vertices == 0.0] = -0.0
    faces = rng.integers(0, n, size=(int(rng.integers(1, 400)), 3))
    _assert_same(vertices, faces, split=split, leaf_size=int(rng.integers(1, 6)),
                 pad=float(rng.choice([0.0, 1e-4])))


def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A flat n x n grid in the plane z = 0 (axis-aligned, coplanar, many equal centroids)."""
    x, y = np.meshgrid(np.arange(n + 1.0), np.arange(n + 1.0), indexing='ij')
    vertices = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    i = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]
    quads = np.stack([i, i + n + 1, i + n + 2, i + 1], axis=-1).reshape(-1, 4)
    return vertices, np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


@pytest.mark.parametrize('split', obb_build.SPLITS)
def test_degenerate_sets_match_reference(split):
    vertices, faces = _grid(12)                               # coplanar, axis-aligned: 288
    _assert_same(vertices, faces, split=split)
    _assert_same(vertices, faces[:, [0, 0, 1]], split=split)  # zero area everywhere
    same = np.zeros((40, 3), dtype=np.int64)                  # one point, 40 times
    _assert_same(np.ones((1, 3)), same, split=split, leaf_size=3)
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))       # closed, symmetric
    _assert_same(box.vertices, box.faces, split=split, leaf_size=1, pad=0.0)
    _assert_same(vertices, faces[:1], split=split)            # a single triangle


def test_lookahead_child_orders_are_stable_sorts():
    """The look-ahead's children's orders from the node's order equal a fresh stable sort."""
    rng = np.random.default_rng(7)
    k = 500
    tris = np.round(rng.normal(size=(k, 3, 3)), 1)            # many equal projections
    centroids = tris.mean(axis=1)
    axes = np.eye(3)
    node = obb_build._Lookahead(tris, centroids, axes, 1e-4)
    order = rng.permutation(k)
    sequences = node.sequences(order)
    for cut in (1, 137, 250, 499):
        for child, first_child in ((order[:cut], True), (order[cut:], False)):
            proj = centroids[child] @ axes.T
            for a, (bounds, pos) in enumerate(sequences):
                expect = child[np.argsort(proj[:, a], kind='stable')]
                got = bounds[:, (pos < cut) == first_child]
                assert np.array_equal(got, node.bounds[:, expect])


def test_lookahead_fallback_when_projections_differ(builtin_meshes, monkeypatch):
    """Children whose projections do not equal the node's are sorted anew: same tree."""
    init = obb_build._Lookahead.__init__

    def perturbed(self, *args):
        init(self, *args)
        self.proj = self.proj + 1e-9                         # every child check now fails

    mesh = builtin_meshes['rover']
    ref = _reference_tree(mesh.vertices, mesh.faces)
    monkeypatch.setattr(obb_build._Lookahead, '__init__', perturbed)
    new = ObbTree.build(mesh.vertices, mesh.faces)
    assert new.tri_order.tobytes() == ref.tri_order.tobytes()
    assert new.center.tobytes() == ref.center.tobytes()


@pytest.mark.parametrize('pad', [0.0, 1e-4])
def test_lookahead_kernel_costs_equal_numpy_costs(pad):
    """The `obb_split` kernel's best split cost of each child equals, bit for bit, the NumPy
    `_ground_cost` minimum over the child's sorted triangles (the node-by-node build's)."""
    rng = np.random.default_rng(3)
    k = 400
    tris = np.round(rng.normal(size=(k, 3, 3)) * [1.5, 1.0, 0.6] + [0.0, 0.0, 0.5], 2)
    centroids = tris.mean(axis=1)
    axes = np.linalg.qr(rng.normal(size=(3, 3)))[0].T
    node = obb_build._Lookahead(tris, centroids, axes, pad)
    for order in (np.argsort(centroids[:, 0], kind='stable'), rng.permutation(k)):
        prep = node.prepare(order)
        for cut in (100, 173, 200, 300):
            boxes, best = node.candidate_costs(prep, cut, [True, True])
            for child, part in ((0, order[:cut]), (1, order[cut:])):
                ref_best = _best_ground_cost(tris[part], centroids[part], axes, pad)
                assert best[child] == ref_best            # exact float equality
                assert boxes[child] == _node_ground_cost(tris[part], pad)
