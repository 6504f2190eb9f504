"""Warp predicates `segment_hits_obb` and `segment_hits_triangle` against plain-numpy references.

The references are independent of the kernels' algorithms:
  * segment / OBB: a separating-axis test (the 3 box axes and the 3 cross products of the
    segment direction with them), itself cross-checked against dense sampling of the segment
    with a point-in-box test;
  * segment / triangle: the segment's crossing with the triangle's plane, then barycentric
    coordinates of the crossing point.
Both return a signed clearance [m] (> 0 clearly apart, < 0 clearly overlapping) that bounds how
far the inputs may move before the answer can change; the Warp result (float32) must agree
wherever |clearance| > 1e-5 m. Cases are built so that most are clearly in or out, with many
near misses, grazing and touching cases on purpose.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from grass_sim.kernels.geometry import segment_hits_obb, segment_hits_triangle

BAND = 1.0e-5
"""Half width of the boundary band [m] where float32 and float64 may disagree."""


@wp.kernel
def _obb_hits(a: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3),
              center: wp.array(dtype=wp.vec3), axes: wp.array(dtype=wp.mat33),
              half: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out[i] = 0
    if segment_hits_obb(a[i], b[i], center[i], axes[i], half[i]):
        out[i] = 1


@wp.kernel
def _tri_hits(a: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3),
              p0: wp.array(dtype=wp.vec3), p1: wp.array(dtype=wp.vec3),
              p2: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out[i] = 0
    if segment_hits_triangle(a[i], b[i], p0[i], p1[i], p2[i]):
        out[i] = 1


def _vec(x: np.ndarray) -> wp.array:
    return wp.array(np.ascontiguousarray(x, dtype=np.float32), dtype=wp.vec3, device='cpu')


def warp_obb(a, b, center, axes, half) -> np.ndarray:
    n = len(a)
    out = wp.zeros(n, dtype=wp.int32, device='cpu')
    wp.launch(_obb_hits, dim=n, inputs=[_vec(a), _vec(b), _vec(center),
                                         wp.array(np.ascontiguousarray(axes, np.float32),
                                                  dtype=wp.mat33, device='cpu'),
                                         _vec(half)],
              outputs=[out], device='cpu')
    return out.numpy().astype(bool)


def warp_tri(a, b, p0, p1, p2) -> np.ndarray:
    n = len(a)
    out = wp.zeros(n, dtype=wp.int32, device='cpu')
    wp.launch(_tri_hits, dim=n, inputs=[_vec(a), _vec(b), _vec(p0), _vec(p1), _vec(p2)],
              outputs=[out], device='cpu')
    return out.numpy().astype(bool)


# -- references (float64) ---------------------------------------------------------------------

def sat_clearance(a, b, center, axes, half) -> np.ndarray:
    """Separating-axis clearance between segments a-b and boxes (rows of `axes` = u, v, w).

    The largest gap over the candidate axes: > 0 iff some axis separates them (and then it is
    a lower bound of their distance); <= 0 iff they overlap (and then minus the depth of the
    origin inside the convex Minkowski difference).
    """
    a, b, center, axes, half = (np.asarray(x, np.float64) for x in (a, b, center, axes, half))
    m = np.einsum('nij,nj->ni', axes, 0.5 * (a + b) - center)   # segment midpoint, box frame
    e = np.einsum('nij,nj->ni', axes, 0.5 * (b - a))            # half segment, box frame
    eye = np.broadcast_to(np.eye(3), (len(a), 3, 3))
    cand = [eye[:, i] for i in range(3)] + [np.cross(e, eye[:, i]) for i in range(3)]
    best = np.full(len(a), -np.inf)
    for ax in cand:
        norm = np.linalg.norm(ax, axis=1)
        ok = norm > 1e-12 * (1.0 + np.linalg.norm(e, axis=1))
        unit = np.divide(ax, norm[:, None], out=np.zeros_like(ax), where=ok[:, None])
        gap = (np.abs((m * unit).sum(1)) - (np.abs(unit) * half).sum(1)
               - np.abs((e * unit).sum(1)))
        best = np.where(ok, np.maximum(best, gap), best)
    return best


def sampled_hits(a, b, center, axes, half, samples=2001) -> np.ndarray:
    """Dense sampling of each segment with a point-in-box test (checks the SAT reference)."""
    t = np.linspace(0.0, 1.0, samples)
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    pts = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
    local = np.einsum('nij,nkj->nki', np.asarray(axes, np.float64),
                      pts - np.asarray(center, np.float64)[:, None, :])
    inside = np.all(np.abs(local) <= np.asarray(half, np.float64)[:, None, :], axis=2)
    return inside.any(axis=1)


def triangle_clearance(a, b, p0, p1, p2) -> np.ndarray:
    """Plane crossing plus barycentric test; signed clearance as in `sat_clearance`.

    Same side of the plane: the nearer endpoint's distance to the plane. Crossing the plane at
    x: r cos(theta), with r the in-plane distance of x to the nearest edge line (signed: inside
    positive) and theta the angle between segment and normal (a lower bound of the distance
    for a miss); a hit is also only as robust as its endpoints' distances to the plane.
    """
    a, b, p0, p1, p2 = (np.asarray(x, np.float64) for x in (a, b, p0, p1, p2))
    n = np.cross(p1 - p0, p2 - p0)
    twice_area = np.linalg.norm(n, axis=1)
    nh = n / twice_area[:, None]
    da = ((a - p0) * nh).sum(1)
    db = ((b - p0) * nh).sum(1)
    d = b - a
    dlen = np.linalg.norm(d, axis=1)
    denom = da - db
    t = np.divide(da, denom, out=np.zeros_like(da), where=denom != 0.0)
    x = a + t[:, None] * d
    # Barycentric coordinates of x from sub-triangle areas, signed by the normal.
    lam = np.stack([((np.cross(q1 - x, q2 - x)) * nh).sum(1) / twice_area
                    for q1, q2 in ((p1, p2), (p2, p0), (p0, p1))], axis=1)
    edge_len = np.stack([np.linalg.norm(p2 - p1, axis=1), np.linalg.norm(p0 - p2, axis=1),
                         np.linalg.norm(p1 - p0, axis=1)], axis=1)
    r = (lam * twice_area[:, None] / edge_len).min(axis=1)      # signed in-plane depth [m]
    cos = np.abs(np.divide((d * nh).sum(1), dlen, out=np.zeros_like(dlen), where=dlen > 0))
    same_side = da * db > 0.0
    out = np.where(r > 0.0, -np.minimum(np.minimum(np.abs(da), np.abs(db)), r * cos),
                   -r * cos)
    out = np.where(same_side, np.minimum(np.abs(da), np.abs(db)), out)
    return np.where((da == 0.0) & (db == 0.0), 0.0, out)   # coplanar: undecided


# -- case generators ------------------------------------------------------------------------------

def _rotations(rng, n) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    r = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                  2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                  2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1)
    return r.reshape(n, 3, 3)


def _signed_small(rng, n, lo=1e-4, hi=1e-2) -> np.ndarray:
    return rng.choice([-1.0, 1.0], n) * np.exp(rng.uniform(np.log(lo), np.log(hi), n))


def obb_cases(seed=1):
    """(a, b, center, axes, half, kind) for ~2,400 segment/box cases, in float32."""
    rng = np.random.default_rng(seed)
    a_l, b_l, c_l, ax_l, h_l, kinds = [], [], [], [], [], []

    def add(kind, a_loc, b_loc, center, axes, half):
        # a_loc, b_loc are in box coordinates; map them to the world.
        a_l.append(center + np.einsum('nji,nj->ni', axes, a_loc))
        b_l.append(center + np.einsum('nji,nj->ni', axes, b_loc))
        c_l.append(center)
        ax_l.append(axes)
        h_l.append(half)
        kinds.extend([kind] * len(center))

    def boxes(n, aligned=False):
        center = rng.uniform(-2.0, 2.0, (n, 3))
        axes = np.broadcast_to(np.eye(3), (n, 3, 3)).copy() if aligned else _rotations(rng, n)
        return center, axes, rng.uniform(0.05, 1.5, (n, 3))

    # 1. uniformly random segments around the box.
    n = 700
    c, ax, h = boxes(n)
    span = 2.0 * h.max(1, keepdims=True)
    add('random', rng.uniform(-1, 1, (n, 3)) * span, rng.uniform(-1, 1, (n, 3)) * span, c, ax, h)

    # 2. segments parallel to a face, just outside (miss by delta) or just inside (hit).
    n = 500
    c, ax, h = boxes(n)
    face = rng.integers(0, 3, n)
    sign = rng.choice([-1.0, 1.0], n)
    delta = _signed_small(rng, n)
    p = rng.uniform(-0.9, 0.9, (n, 3)) * h
    p[np.arange(n), face] = sign * (h[np.arange(n), face] + delta)
    tangent = rng.normal(size=(n, 3))
    tangent[np.arange(n), face] = 0.0
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    length = rng.uniform(0.01, 2.0, (n, 1))
    add('face-parallel', p - tangent * length * rng.uniform(0, 1, (n, 1)),
        p + tangent * length * rng.uniform(0, 1, (n, 1)), c, ax, h)

    # 3. segments aimed past an edge or a corner of the box by a small margin.
    n = 400
    c, ax, h = boxes(n)
    s = rng.choice([-1.0, 1.0], (n, 3))
    q = s * (h + np.abs(_signed_small(rng, n))[:, None] * rng.uniform(0.0, 1.0, (n, 3)))
    free = rng.integers(0, 4, n)                 # 3: corner; else an edge along axis `free`
    edge = free < 3
    q[edge, free[edge]] = rng.uniform(-0.9, 0.9, edge.sum()) * h[edge, free[edge]]
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    length = rng.uniform(0.05, 2.0, (n, 1))
    add('edge-corner', q - direction * length, q + direction * length, c, ax, h)

    # 4. touching: a segment from outside that ends exactly on a face (boundary band).
    n = 200
    c, ax, h = boxes(n)
    face = rng.integers(0, 3, n)
    sign = rng.choice([-1.0, 1.0], n)
    p = rng.uniform(-0.9, 0.9, (n, 3)) * h
    p[np.arange(n), face] = sign * h[np.arange(n), face]
    out = p.copy()
    out[np.arange(n), face] += sign * rng.uniform(0.05, 1.0, n)
    add('touching', out, p, c, ax, h)

    # 5. axis-aligned boxes and segments exactly parallel to an axis (the |d| ~ 0 branch).
    n = 300
    c, ax, h = boxes(n, aligned=True)
    axis = rng.integers(0, 3, n)
    p = rng.uniform(-1.5, 1.5, (n, 3)) * h
    q = p.copy()
    q[np.arange(n), axis] = rng.uniform(-1.5, 1.5, n) * h[np.arange(n), axis]
    other = (axis + rng.integers(1, 3, n)) % 3
    near = rng.random(n) < 0.6                   # put many of them just off a face
    off = rng.choice([-1.0, 1.0], n) * (h[np.arange(n), other] + _signed_small(rng, n))
    p[near, other[near]] = off[near]           # p and q share it: parallel to that face
    q[near, other[near]] = off[near]
    add('axis-parallel', p, q, c, ax, h)

    # 6. degenerate segments (points) inside or just outside.
    n = 200
    c, ax, h = boxes(n)
    p = rng.uniform(-1.0, 1.0, (n, 3)) * h
    face = rng.integers(0, 3, n)
    p[np.arange(n), face] = rng.choice([-1.0, 1.0], n) * (h[np.arange(n), face]
                                                           + _signed_small(rng, n))
    add('point', p, p.copy(), c, ax, h)

    # 7. long segments straight through the box (or passing it by a clear margin).
    n = 200
    c, ax, h = boxes(n)
    target = rng.uniform(-1.4, 1.4, (n, 3)) * h
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    add('through', target - 5.0 * direction, target + 5.0 * direction, c, ax, h)

    f32 = lambda xs: np.concatenate(xs).astype(np.float32)  # noqa: E731
    return (f32(a_l), f32(b_l), f32(c_l), f32(ax_l).reshape(-1, 3, 3), f32(h_l),
            np.array(kinds))


def triangle_cases(seed=2):
    """(a, b, p0, p1, p2, kind) for ~2,300 segment/triangle cases, in float32."""
    rng = np.random.default_rng(seed)
    out = {k: [] for k in ('a', 'b', 'p0', 'p1', 'p2', 'kind')}

    def triangles(n):
        tri = rng.uniform(-1.0, 1.0, (4 * n, 3, 3))
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), 1)
        edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(1)
        good = area > 0.05 * edges ** 2           # no slivers: clearance bounds stay useful
        return tri[good][:n]

    def add(kind, a, b, tri):
        for key, value in (('a', a), ('b', b), ('p0', tri[:, 0]), ('p1', tri[:, 1]),
                           ('p2', tri[:, 2])):
            out[key].append(value)
        out['kind'].extend([kind] * len(a))

    def frame(tri):
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def steep_dirs(normal, min_cos=0.3):
        d = rng.normal(size=normal.shape)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        c = (d * normal).sum(1, keepdims=True)
        weak = np.abs(c[:, 0]) < min_cos
        d[weak] = normal[weak] * np.sign(c[weak] + 1e-12) + 0.5 * d[weak]
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    # 1. random segments in the triangle's neighbourhood.
    n = 700
    tri = triangles(n)
    add('random', rng.uniform(-1.5, 1.5, (n, 3)), rng.uniform(-1.5, 1.5, (n, 3)), tri)

    # 2. crossing the plane just inside or just outside an edge.
    n = 500
    tri = triangles(n)
    nrm = frame(tri)
    k = rng.integers(0, 3, n)
    i, j = tri[np.arange(n), (k + 1) % 3], tri[np.arange(n), (k + 2) % 3]
    opposite = tri[np.arange(n), k]
    s = rng.uniform(0.05, 0.95, (n, 1))
    on_edge = i + s * (j - i)
    edge_dir = (j - i) / np.linalg.norm(j - i, axis=1, keepdims=True)
    inward = np.cross(nrm, edge_dir)
    inward *= np.sign(((opposite - on_edge) * inward).sum(1, keepdims=True))
    q = on_edge + _signed_small(rng, n)[:, None] * inward
    d = steep_dirs(nrm)
    add('edge', q - d * rng.uniform(0.02, 1.0, (n, 1)), q + d * rng.uniform(0.02, 1.0, (n, 1)),
        tri)

    # 3. crossing the plane just beyond a vertex.
    n = 200
    tri = triangles(n)
    nrm = frame(tri)
    k = rng.integers(0, 3, n)
    vtx = tri[np.arange(n), k]
    centroid = tri.mean(axis=1)
    away = (vtx - centroid) / np.linalg.norm(vtx - centroid, axis=1, keepdims=True)
    q = vtx + np.abs(_signed_small(rng, n))[:, None] * away
    d = steep_dirs(nrm)
    add('vertex', q - d * rng.uniform(0.02, 1.0, (n, 1)), q + d * rng.uniform(0.02, 1.0, (n, 1)),
        tri)

    # 4. an endpoint just short of, or just past, the plane over the interior.
    n = 300
    tri = triangles(n)
    nrm = frame(tri)
    w = rng.dirichlet([3, 3, 3], n)
    x = np.einsum('nk,nkj->nj', w, tri)
    d = steep_dirs(nrm)
    along = (d * nrm).sum(1, keepdims=True)
    end = x + (_signed_small(rng, n)[:, None] / along) * d
    add('endpoint', end - d * rng.uniform(0.05, 1.0, (n, 1)), end, tri)

    # 5. touching: a segment ending exactly on the triangle (boundary band).
    n = 200
    tri = triangles(n)
    w = rng.dirichlet([1, 1, 1], n)
    x = np.einsum('nk,nkj->nj', w, tri)
    add('touching', x + rng.normal(size=(n, 3)) * 0.5, x, tri)

    # 6. parallel to the plane, offset by a small or large distance (the det ~ 0 branch).
    n = 300
    tri = triangles(n)
    nrm = frame(tri)
    w = rng.dirichlet([2, 2, 2], n)
    x = np.einsum('nk,nkj->nj', w, tri)
    t = np.cross(nrm, rng.normal(size=(n, 3)))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    off = _signed_small(rng, n, 1e-4, 1e-1)[:, None] * nrm
    add('parallel', x + off - 0.7 * t, x + off + 0.7 * t, tri)

    # 7. degenerate segments (points) on either side of the plane.
    n = 100
    tri = triangles(n)
    nrm = frame(tri)
    x = np.einsum('nk,nkj->nj', rng.dirichlet([2, 2, 2], n), tri)
    p = x + _signed_small(rng, n)[:, None] * nrm
    add('point', p, p.copy(), tri)

    cat = {k: np.concatenate(v).astype(np.float32) for k, v in out.items() if k != 'kind'}
    return cat['a'], cat['b'], cat['p0'], cat['p1'], cat['p2'], np.array(out['kind'])


# -- tests ---------------------------------------------------------------------------------------

@pytest.fixture(scope='module')
def obb():
    a, b, c, ax, h, kind = obb_cases()
    return a, b, c, ax, h, kind, sat_clearance(a, b, c, ax, h)


@pytest.fixture(scope='module')
def tri():
    a, b, p0, p1, p2, kind = triangle_cases()
    return a, b, p0, p1, p2, kind, triangle_clearance(a, b, p0, p1, p2)


def _report(kind, bad):
    names, counts = np.unique(kind[bad], return_counts=True)
    return dict(zip(names.tolist(), counts.tolist()))


def _assert_decisive_and_balanced(kind, clr, hit_share: tuple[float, float]) -> None:
    """Most cases clear of the float band, hits among them within `hit_share`, many near the
    boundary, and the 'touching' kind inside the band."""
    assert len(clr) >= 2000
    clear = np.abs(clr) > BAND
    assert clear.mean() > 0.85
    hits = clr < -BAND
    assert hit_share[0] < hits.sum() / clear.sum() < hit_share[1]
    near = clear & (np.abs(clr) < 1e-2)
    assert near.sum() >= 400, 'too few near-boundary cases'
    assert np.all(np.abs(clr[kind == 'touching']) <= BAND)


def _assert_agrees_outside_band(got, kind, clr, kinds) -> None:
    """The predicate matches the reference wherever the reference is clear of the float band;
    each of `kinds` shows both outcomes."""
    clear = np.abs(clr) > BAND
    wrong = clear & (got != (clr < 0.0))
    assert not wrong.any(), (f'{wrong.sum()} disagreements outside the band: '
                             f'{_report(kind, wrong)}; first {np.flatnonzero(wrong)[:5]}')
    for k in kinds:
        sel = (kind == k) & clear
        assert got[sel].any() and (~got[sel]).any(), k   # both outcomes exercised


def test_sat_reference_matches_dense_sampling(obb):
    """The SAT reference agrees with sampling wherever the sample spacing can resolve it."""
    a, b, c, ax, h, kind, clr = obb
    sampled = sampled_hits(a, b, c, ax, h)
    spacing = np.linalg.norm(b.astype(np.float64) - a, axis=1) / 2000.0
    decided = np.abs(clr) > spacing + 1e-9
    assert decided.mean() > 0.75
    # A sampled point inside the box is an overlap, whatever the spacing.
    assert not np.any(sampled & (clr > 1e-9))
    assert np.array_equal(sampled[decided], clr[decided] < 0.0)


def test_obb_cases_are_mostly_decisive_and_balanced(obb):
    a, b, c, ax, h, kind, clr = obb
    assert len(a) == len(clr)
    _assert_decisive_and_balanced(kind, clr, (0.25, 0.75))


def test_segment_hits_obb_agrees_with_separating_axis_reference(obb):
    a, b, c, ax, h, kind, clr = obb
    _assert_agrees_outside_band(warp_obb(a, b, c, ax, h), kind, clr,
                                ('face-parallel', 'edge-corner', 'axis-parallel', 'point'))


def test_segment_hits_obb_known_cases():
    """Hand-made cases: unit cube at the origin, rotated 45 degrees about z in the second half."""
    r = np.sqrt(0.5)
    rot = np.array([[r, r, 0.0], [-r, r, 0.0], [0.0, 0.0, 1.0]])   # rows u, v, w
    cases = [  # a, b, axes, expected
        ((-2, 0, 0), (2, 0, 0), np.eye(3), True),          # straight through
        ((-2, 1.01, 0), (2, 1.01, 0), np.eye(3), False),   # parallel, 1 cm above a face
        ((0, 0, 0), (0, 0, 0), np.eye(3), True),           # point at the centre
        ((0.5, 0.5, 0.5), (0.6, 0.6, 0.6), np.eye(3), True),   # inside, not reaching a face
        ((2, 2, 0), (3, 3, 0), np.eye(3), False),          # beyond a corner, pointing away
        ((1.2, 0.0, 0.0), (0.0, 1.2, 0.0), np.eye(3), True),   # cuts the edge region
        ((1.1, 0.0, 0.0), (0.0, 1.1, 0.0), rot, True),     # rotated box reaches 1.41 on x
        ((1.5, 0.0, 0.0), (0.0, 1.5, 0.0), rot, False),    # 1.5/sqrt2 = 1.06 > 1 along u
    ]
    a = np.array([c[0] for c in cases], float)
    b = np.array([c[1] for c in cases], float)
    ax = np.array([c[2] for c in cases], float)
    n = len(cases)
    got = warp_obb(a, b, np.zeros((n, 3)), ax, np.ones((n, 3)))
    want = np.array([c[3] for c in cases])
    assert np.array_equal(got, want), np.flatnonzero(got != want)
    assert np.array_equal(sat_clearance(a, b, np.zeros((n, 3)), ax, np.ones((n, 3))) < 0, want)


def test_triangle_cases_are_mostly_decisive_and_balanced(tri):
    a, b, p0, p1, p2, kind, clr = tri
    assert len(a) == len(clr)
    _assert_decisive_and_balanced(kind, clr, (0.2, 0.8))


def test_segment_hits_triangle_agrees_with_plane_barycentric_reference(tri):
    a, b, p0, p1, p2, kind, clr = tri
    got = warp_tri(a, b, p0, p1, p2)
    _assert_agrees_outside_band(got, kind, clr, ('edge', 'endpoint', 'random'))
    assert not got[(kind == 'parallel') & (np.abs(clr) > BAND)].any()


def test_segment_hits_triangle_known_cases():
    """Hand-made cases against the triangle (0,0,0) (1,0,0) (0,1,0) in the z = 0 plane."""
    cases = [  # a, b, expected
        ((0.2, 0.2, 1.0), (0.2, 0.2, -1.0), True),     # straight down through the interior
        ((0.2, 0.2, -1.0), (0.2, 0.2, 1.0), True),     # from below (either winding side)
        ((0.2, 0.2, 1.0), (0.2, 0.2, 0.01), False),    # stops 1 cm short of the plane
        ((0.6, 0.6, 1.0), (0.6, 0.6, -1.0), False),    # beyond the hypotenuse
        ((-0.01, 0.5, 1.0), (-0.01, 0.5, -1.0), False),  # 1 cm beside the edge x = 0
        ((0.01, 0.5, 1.0), (0.01, 0.5, -1.0), True),   # 1 cm inside that edge
        ((0.0, 0.0, 1.0), (1.0, 1.0, -1.0), True),     # oblique, crosses at (0.5, 0.5): edge
        ((-1.0, 0.2, 0.1), (2.0, 0.2, 0.1), False),    # parallel to the plane, 10 cm above
        ((0.3, 0.3, 0.5), (0.3, 0.3, 0.5), False),     # a point above the triangle
    ]
    a = np.array([c[0] for c in cases], float)
    b = np.array([c[1] for c in cases], float)
    n = len(cases)
    p0 = np.zeros((n, 3))
    p1 = np.tile([1.0, 0.0, 0.0], (n, 1))
    p2 = np.tile([0.0, 1.0, 0.0], (n, 1))
    got = warp_tri(a, b, p0, p1, p2)
    want = np.array([c[2] for c in cases])
    decided = np.abs(triangle_clearance(a, b, p0, p1, p2)) > BAND
    assert np.array_equal(got[decided], want[decided]), np.flatnonzero(got != want)
    assert decided.sum() == n - 1                       # all but the edge case (6) are clear
    assert np.array_equal(triangle_clearance(a, b, p0, p1, p2)[decided] < 0, want[decided])
