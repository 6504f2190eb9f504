# SPDX-License-Identifier: Apache-2.0
"""How `ObbTree.build` builds the hierarchy: box fits and split rules (paper section 3.2).

Top-down: the root box holds the whole mesh, each inner node splits its triangles in two along
one of its box's axes, and leaves hold at most `leaf_size` triangles. Everything is in the
vehicle frame (x forward, y left, z up) in metres, float64 while building.

Box fit: each node's candidate axes are (a) the principal axes of its triangles' vertices,
each vertex weighted by a third of its triangle's area (uniform weights if the node has no
area), and (b) the vehicle frame's axes; the candidate whose padded box has the smaller volume
wins (ties go to the vehicle axes, which also covers coplanar and axis-aligned sets). The
extents come from projecting every vertex of the node onto the axes, plus `pad` on each side,
so every box contains all of its triangles. A child's box is fit to the child's own triangles
and is not necessarily inside its parent's box.

Split (the paper does not say how). The default `split='ground'` is built for grass: it picks,
looking one level ahead at the top of the tree, the cut that leaves the smallest ground
footprint of the boxes that come down to grass height (GROUND_HEIGHT), with "the triangles that
reach that low against the rest" as an extra candidate; on the built-in tank the cut at depth 2
already covers only the two tracks (about 7.6 m^2 of the 24 m^2 under the tank), so coarse
precisions are both cheap and close to exact. `split='median'` cuts at the median of the triangle
centroids along the box's longest axis (a balanced tree). `split='sah'` sorts the
centroids along each box axis and takes the axis and cut of the smallest surface-area
heuristic, keeping at least a quarter of the triangles on each side (depth <= about
log_{4/3}(T / leaf_size)). On the built-in tank it separates the hull and turret from the
tracks early, so the boxes of a cut at depth 4-8 cover much less of the grass layer under the
vehicle than the median split's (which mixes both tracks and the hull down to depth ~8):
collision precision then improves steadily with depth.

How it runs: breadth first, one depth at a time, and within a depth the nodes with the same
triangle count together, as (m, k, ...) stacks. Each stacked NumPy call (matrix products,
reductions, the batched `np.linalg.eigh`, stable sorts) does per node exactly what the per-node
call did, so the tree is the same bit for bit as a node-by-node build (test_obb_build_fast keeps
that build as its reference); only the Python overhead per node is gone. The look-ahead nodes
of `split='ground'` (the top LOOKAHEAD_DEPTH levels) are done one by one: their candidate
children's sort orders come from the node's in linear time instead of sorting each child anew,
and the sweeps that cost each child's splits run in a host Warp kernel
(`kernels.obb_split`) doing the same float64 operations in the same order.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
import logging
import math

import numpy as np

from grass_sim.errors import ParameterError

_LOG = logging.getLogger('grass_sim')

BUILDER_VERSION = 1
"""Bumped whenever a change of this module changes the trees it builds (the on-disk tree cache,
`vehicle.tree_cache`, keys on it so that no stale tree is ever loaded)."""

PROGRESS_TRIANGLES = 20_000
"""Meshes with more triangles than this log one line when their tree build starts."""

_TIE = 1.0 - 1e-9
"""PCA axes replace the vehicle axes only if their box is smaller by more than this ratio."""

_IDENTITY = np.eye(3)
"""The vehicle frame's axes as box axes (rows)."""


def _triangle_geometry(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Areas [m^2] and unit normals of (T, 3, 3) triangles (zero normal if degenerate)."""
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    double = np.linalg.norm(cross, axis=1)
    normals = np.divide(cross, double[:, None], out=np.zeros_like(cross),
                        where=double[:, None] > 0.0)
    return 0.5 * double, normals


def _boxes_for_axes(points: np.ndarray, axes: np.ndarray,
                    pad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes of m point sets (m, n, 3) whose axes are the rows of `axes` ((3, 3) shared or
    (m, 3, 3)): centres (m, 3) [m], padded half extents (m, 3) [m], volumes (m,) [m^3]."""
    axes_t = np.swapaxes(axes, -1, -2)
    proj = np.ascontiguousarray(np.swapaxes(points @ axes_t, 1, 2))   # (m, 3, n)
    lo, hi = proj.min(axis=2), proj.max(axis=2)
    half = 0.5 * (hi - lo) + pad
    center = (axes_t @ (0.5 * (lo + hi))[..., None])[..., 0]
    return center, half, np.prod(half, axis=-1)


def _vertex_bounds(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-triangle minimum and maximum over its 3 vertices, (..., 3, 3) -> 2 x (..., 3)."""
    v0, v1, v2 = tris[..., 0, :], tris[..., 1, :], tris[..., 2, :]
    return np.minimum(np.minimum(v0, v1), v2), np.maximum(np.maximum(v0, v1), v2)


def _pca_axes(points: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(m, 3, 3): rows are the weighted principal axes of each of m point sets (m, n, 3),
    largest spread first, right-handed; uniform weights for a set whose weights sum to 0."""
    total = weights.sum(axis=1)
    flat = ~(total > 0.0)
    if flat.any():
        weights, total = weights.copy(), total.copy()
        weights[flat], total[flat] = 1.0, float(points.shape[1])
    mean = (weights[:, None, :] @ points)[:, 0, :] / total[:, None]
    dev = points - mean[:, None, :]
    cov = np.swapaxes(dev * weights[:, :, None], 1, 2) @ dev / total[:, None, None]
    _, vecs = np.linalg.eigh(cov)
    axes = np.swapaxes(vecs[:, :, ::-1], 1, 2).copy()
    (ax, ay, az), (bx, by, bz) = np.moveaxis(axes[:, 0], 1, 0), np.moveaxis(axes[:, 1], 1, 0)
    axes[:, 2, 0] = ay * bz - az * by            # u x v: right-handed
    axes[:, 2, 1] = az * bx - ax * bz
    axes[:, 2, 2] = ax * by - ay * bx
    return axes


def _fit_obbs(tris: np.ndarray, areas: np.ndarray,
              pad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Oriented boxes of m nodes of k triangles each, (m, k, 3, 3) with areas (m, k) [m^2]:
    centres (m, 3), axes (m, 3, 3) rows, half extents (m, 3) [m]."""
    m, k = areas.shape
    points = tris.reshape(m, 3 * k, 3)
    c_id, h_id, v_id = _boxes_for_axes(points, _IDENTITY, pad)
    pca = _pca_axes(points, np.repeat(areas / 3.0, 3, axis=1))
    c_pca, h_pca, v_pca = _boxes_for_axes(points, pca, pad)
    use = v_pca < _TIE * v_id
    return (np.where(use[:, None], c_pca, c_id),
            np.where(use[:, None, None], pca, _IDENTITY),
            np.where(use[:, None], h_pca, h_id))


SPLITS = ('ground', 'sah', 'median', 'volume')
"""Split rules of `ObbTree.build`."""

BALANCE = 0.25
"""With `split='sah'`, each child keeps at least this fraction of its parent's triangles."""


def _surface_area(extent: np.ndarray) -> np.ndarray:
    """Half the surface area of boxes with (..., 3, c) full extents [m^2]."""
    ex, ey, ez = extent[..., 0, :], extent[..., 1, :], extent[..., 2, :]
    return ex * ey + ey * ez + ex * ez


def _running_bounds(lo: np.ndarray, hi: np.ndarray, first: int) -> tuple[np.ndarray, ...]:
    """Bounds of the two children of sorted triangles for every cut from `first` to
    k - `first` (the first child's size).

    Args:
        lo, hi: (..., 3, k) per-triangle minimum and maximum [m], sorted along the last axis.
        first: Smallest child size, 1 <= first <= k - first.

    Returns:
        (first child min, first child max, second child min, second child max), each
        (..., 3, k - 2 first + 1) [m].
    """
    k = lo.shape[-1]
    stop = k - first
    count = k - 2 * first + 1
    tail_lo, tail_hi = lo[..., first:][..., ::-1], hi[..., first:][..., ::-1]
    return (np.minimum.accumulate(lo[..., :stop], axis=-1)[..., first - 1:],
            np.maximum.accumulate(hi[..., :stop], axis=-1)[..., first - 1:],
            np.minimum.accumulate(tail_lo, axis=-1)[..., ::-1][..., :count],
            np.maximum.accumulate(tail_hi, axis=-1)[..., ::-1][..., :count])


def _sah_cost(lo: np.ndarray, hi: np.ndarray, first: int, pad: float) -> np.ndarray:
    """Surface-area-heuristic cost of cutting sorted triangles at each cut.

    Args:
        lo: (..., 3, k) per-triangle minimum in the parent's box axes [m], one row of
            triangles per candidate axis, sorted along that axis.
        hi: (..., 3, k) per-triangle maximum, same order [m].
        first: The cuts are the first child's sizes first .. k - first.
        pad: Box margin [m].

    Returns:
        (..., c) cost: sum over the two children of (box surface area x triangle count) [m^2].
    """
    k = lo.shape[-1]
    cuts = np.arange(first, k - first + 1)
    pre_lo, pre_hi, suf_lo, suf_hi = _running_bounds(lo, hi, first)
    return (_surface_area(pre_hi - pre_lo + 2.0 * pad) * cuts
            + _surface_area(suf_hi - suf_lo + 2.0 * pad) * (k - cuts))


def _volume_cost(lo: np.ndarray, hi: np.ndarray, first: int, pad: float) -> np.ndarray:
    """Summed volume of the two children's boxes for each cut, (..., c) [m^3] (see
    `_sah_cost`).

    Unlike SAH it ignores triangle counts, so it separates parts in space (a track from the
    hull above it) rather than following where the triangles are dense (the road wheels).
    """
    pre_lo, pre_hi, suf_lo, suf_hi = _running_bounds(lo, hi, first)
    return _volume(pre_hi - pre_lo + 2.0 * pad) + _volume(suf_hi - suf_lo + 2.0 * pad)


def _volume(ext: np.ndarray) -> np.ndarray:
    """Volume of boxes with (..., 3, c) full extents [m^3] (x * y first, then * z)."""
    return ext[..., 0, :] * ext[..., 1, :] * ext[..., 2, :]


GROUND_HEIGHT = 0.4
"""With `split='ground'`: the height [m] below which a box can meet grass (vehicle frame)."""


def _footprint(ext: np.ndarray, zmin: np.ndarray) -> np.ndarray:
    """`_ground_cost` of boxes with (..., 3, c) full extents [m] and lowest points `zmin`
    (..., c) [m]."""
    area = ext[..., 0, :] * ext[..., 1, :]
    return np.where(zmin < GROUND_HEIGHT, area, 0.0) + 1e-3 * (area * ext[..., 2, :])


def _ground_cost(lo: np.ndarray, hi: np.ndarray, first: int, pad: float) -> np.ndarray:
    """Ground footprint of the children's boxes that reach grass height, per cut, (..., c)
    [m^2] (arguments as `_sah_cost`).

    lo/hi are per-triangle bounds in the vehicle frame (z up). A child whose box comes below
    GROUND_HEIGHT costs its x-y extent; a small volume term orders the splits of parts that
    stay above the grass (turret, barrel). Grass collision only sees the low boxes, so this
    separates the running gear from the hull above it as early as possible.
    """
    pre_lo, pre_hi, suf_lo, suf_hi = _running_bounds(lo, hi, first)
    return (_footprint(pre_hi - pre_lo + 2.0 * pad, pre_lo[..., 2, :])
            + _footprint(suf_hi - suf_lo + 2.0 * pad, suf_lo[..., 2, :]))


LOOKAHEAD_DEPTH = 3
"""With `split='ground'`, nodes shallower than this choose their split looking one level ahead."""


class _Lookahead:
    """One look-ahead node's triangles, with what every candidate child reuses.

    The candidates cut the node's triangles, in some order, into a first child (the first c)
    and a second one (the rest). Each child's best one-level split needs its triangles in the
    stable sort order of its own centroid projections along each box axis. Those come from
    the node's sorted order in linear time: the node's order along axis a, with equal
    projections put in candidate order, filtered to the child's members, is exactly the
    child's stable sort (equal values keep the child's order, which is the candidate order).
    That holds when the child's projections equal the node's (the same rows of the same
    matrix product), which is checked for every child (`exact_parts`, on a worker thread);
    otherwise the child is sorted anew (`child_costs`). The prefix and suffix sweeps over the
    sorted children run in the host kernel `kernels.obb_split.child_split_costs`.
    """

    def __init__(self, tris: np.ndarray, centroids: np.ndarray, axes: np.ndarray, pad: float):
        self.centroids, self.axes, self.pad = centroids, axes, pad
        lo, hi = _vertex_bounds(tris)
        self.bounds = np.ascontiguousarray(np.concatenate([lo, hi], axis=1).T)   # (6, k)
        self.proj = centroids @ axes.T
        proj_t = np.ascontiguousarray(self.proj.T)
        self.sorted = np.argsort(proj_t, axis=1, kind='stable')
        values = np.take_along_axis(proj_t, self.sorted, axis=1)
        self.runs = np.zeros(self.sorted.shape, dtype=np.int64)
        np.cumsum(values[:, 1:] != values[:, :-1], axis=1, out=self.runs[:, 1:])
        self.work = None

    def sequences(self, order: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per box axis: the node's bounds (6, k) sorted along the axis, equal projections in
        the order of `order`, and each of those triangles' position in `order` (k,)."""
        k = len(order)
        position = np.empty(k, dtype=np.int64)
        position[order] = np.arange(k)
        out = []
        for sort, runs in zip(self.sorted, self.runs):
            pos = position[sort]
            if runs[-1] < k - 1:                        # ties: by position in `order`
                resort = np.argsort(runs * k + pos)
                sort, pos = sort[resort], pos[resort]
            out.append((self.bounds[:, sort], pos))
        return out

    def _node_cost(self, rows: np.ndarray) -> float:
        """`_ground_cost` of one box around triangles with (6, n) bounds (no split)."""
        return self._box_cost(rows[:3].min(axis=1), rows[3:].max(axis=1))

    def child_costs(self, child: np.ndarray, sequences: list, cut: int,
                    first_child: bool) -> tuple[float, float]:
        """`_ground_cost` of one box around a child, and the lowest over its one-level splits.

        `child` lists the child's triangles: the first `cut` of the candidate's order
        (`first_child`) or the rest; `sequences` is `sequences(order)`.
        """
        k = len(child)
        first = max(1, min(k // 2, math.ceil(BALANCE * k)))
        if k < 2 or first > k - first:
            node = self._node_cost(self.bounds[:, child])
            return node, node
        proj = self.centroids[child] @ self.axes.T
        if np.array_equal(proj, self.proj[child]):
            rows = [bounds[:, (pos < cut) == first_child] for bounds, pos in sequences]
        else:
            rows = [self.bounds[:, child[order]]
                    for order in np.argsort(proj, axis=0, kind='stable').T]
        best = min(_ground_cost(r[:3], r[3:], first, self.pad).min() for r in rows)
        return self._node_cost(rows[0]), float(best)


    def prepare(self, order: np.ndarray) -> dict:
        """What every cut of the candidate order `order` reuses: `sequences(order)` (also as
        Warp arrays for `child_split_costs`), the triangles' centroids and projections in
        that order, and the running bounds of its prefixes and suffixes."""
        import warp as wp

        seqs = self.sequences(order)
        ordered = self.bounds[:, order]
        lo, hi = ordered[:3], ordered[3:]
        return {'order': order, 'sequences': seqs,
                'bounds': wp.array(np.stack([b for b, _ in seqs]), dtype=wp.float64,
                                   device='cpu'),
                'pos': wp.array(np.stack([q for _, q in seqs]), dtype=wp.int64, device='cpu'),
                'centroids': self.centroids[order], 'proj': self.proj[order],
                'pre': (np.minimum.accumulate(lo, axis=1), np.maximum.accumulate(hi, axis=1)),
                'suf': (np.minimum.accumulate(lo[:, ::-1], axis=1)[:, ::-1],
                        np.maximum.accumulate(hi[:, ::-1], axis=1)[:, ::-1])}

    def exact_parts(self, prep: dict, cut: int) -> list[bool]:
        """For the cut of `prep`'s order after `cut` triangles: whether each child's centroid
        projections (the matrix product a node-by-node build computes for it) equal the
        node's rows, so that the sequences of `prep` hold the child's sort orders."""
        parts = (slice(0, cut), slice(cut, len(prep['order'])))
        return [np.array_equal(prep['centroids'][part] @ self.axes.T, prep['proj'][part])
                for part in parts]

    def candidate_costs(self, prep: dict, cut: int, exact) -> tuple[list, list]:
        """For the cut of `prep`'s order after `cut` triangles: the box cost of each child and
        its best one-level split cost (as `child_costs`), computed by the `obb_split` kernel
        for children whose projections equal the node's (`exact`: `exact_parts`, or a
        future of it, computed on another thread while the kernel runs)."""
        import warp as wp

        from grass_sim.kernels.obb_split import child_split_costs

        order = prep['order']
        k = len(order)
        (pre_lo, pre_hi), (suf_lo, suf_hi) = prep['pre'], prep['suf']
        boxes = [self._box_cost(pre_lo[:, cut - 1], pre_hi[:, cut - 1]),
                 self._box_cost(suf_lo[:, cut], suf_hi[:, cut])]
        parts = (slice(0, cut), slice(cut, k))
        firsts = [max(1, min(n // 2, math.ceil(BALANCE * n))) for n in (cut, k - cut)]
        splits = [n >= 2 and f <= n - f for n, f in zip((cut, k - cut), firsts)]
        if any(splits):
            if self.work is None or self.work[0].shape[2] < k + 1:
                self.work = (wp.zeros((3, 2, k + 1), dtype=wp.float64, device='cpu'),
                             wp.zeros((3, 2), dtype=wp.float64, device='cpu'))
            wp.launch(child_split_costs, dim=3, device='cpu',
                      inputs=[prep['bounds'], prep['pos'], cut, firsts[0], firsts[1],
                              2.0 * self.pad, GROUND_HEIGHT, *self.work])
            out = self.work[1].numpy().T.copy()
        exact = exact.result() if hasattr(exact, 'result') else exact
        best = []
        for child, part in enumerate(parts):
            if not splits[child]:
                best.append(boxes[child])
            elif exact[child]:
                best.append(float(out[child].min()))
            else:
                best.append(self.child_costs(order[part], prep['sequences'], cut,
                                             child == 0)[1])
        return boxes, best

    def _box_cost(self, lo: np.ndarray, hi: np.ndarray) -> float:
        """`_ground_cost` of the box [lo, hi] (3,) [m] grown by the pad (no split)."""
        ext = hi - lo + 2.0 * self.pad
        return float((ext[0] * ext[1] if lo[2] < GROUND_HEIGHT else 0.0)
                     + 1e-3 * np.prod(ext))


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
    node = _Lookahead(tris, centroids, axes, pad)
    best, best_cost, prep, checks = candidates[0], np.inf, {'order': None}, {}
    with ThreadPoolExecutor(max_workers=1) as pool:   # NumPy checks beside the kernel
        for i, (order, c) in enumerate(candidates):
            if prep['order'] is not order:
                prep = node.prepare(order)
                checks = {j: pool.submit(node.exact_parts, prep, cj)
                          for j, (o, cj) in enumerate(candidates) if o is order}
            (box_lo, box_hi), (best_lo, best_hi) = node.candidate_costs(prep, c, checks[i])
            cost = best_lo + best_hi + 0.5 * (box_lo + box_hi)
            if cost < best_cost - 1e-12:
                best, best_cost = (order, c), cost
    return best


def _split_orders(tris: np.ndarray, centroids: np.ndarray, axes: np.ndarray,
                  half: np.ndarray, split: str, pad: float,
                  depth: int) -> tuple[np.ndarray, np.ndarray]:
    """How to split m nodes of k triangles each: permutations (m, k) of their triangles and
    the sizes (m,) of the first children.

    Candidates are the box axes along which the triangle centroids spread, longest first.
    `split='median'`: sorted by centroid along the longest candidate, cut at the median
    (k // 2). `split='sah'`: sorted by centroid along a candidate and cut anywhere that leaves
    at least `BALANCE` of the triangles in each child, choosing the axis and cut of the
    smallest surface-area-heuristic cost (`_sah_cost`, boxes measured in the parent's axes);
    near-ties go to the longer axis, then to the more balanced cut (likewise 'volume' and
    'ground', the latter looking one level ahead above LOOKAHEAD_DEPTH). In all, a half split
    by count in the current order if all centroids coincide.

    Args:
        tris: (m, k, 3, 3) triangles [m]; centroids: (m, k, 3) [m]; axes: (m, 3, 3) box
            axes (rows); half: (m, 3) half extents [m]; depth: the nodes' depth.
    """
    m, k = centroids.shape[:2]
    rows = np.arange(m)
    by_length = np.take_along_axis(axes, np.argsort(-half, axis=1, kind='stable')[:, :, None],
                                   axis=1)
    proj = np.ascontiguousarray(np.swapaxes(centroids @ np.swapaxes(by_length, 1, 2), 1, 2))
    spread = proj.max(axis=2) - proj.min(axis=2) > 1e-12 * (1.0 + np.abs(proj).max(axis=2))
    perm = np.broadcast_to(np.arange(k), (m, k)).copy()
    mid = np.full(m, k // 2, dtype=np.int64)
    live = np.flatnonzero(spread.any(axis=1))
    if not len(live):
        return perm, mid
    orders = np.argsort(proj, axis=-1, kind='stable')                        # (m, 3, k)
    if split == 'median':
        perm[live] = orders[live, np.argmax(spread[live], axis=1)]
        return perm, mid
    first = max(1, min(k // 2, math.ceil(BALANCE * k)))
    cuts = np.arange(first, k - first + 1)
    if split == 'ground' and depth < LOOKAHEAD_DEPTH and k > 64:
        for j in live:
            perm[j], mid[j] = _ground_lookahead(tris[j], centroids[j], axes[j],
                                                orders[j][spread[j]], cuts, pad)
        return perm, mid
    if split == 'ground':
        lo, hi = _vertex_bounds(tris)
        cost_fn = _ground_cost
    else:
        lo, hi = _vertex_bounds(tris @ np.swapaxes(axes, 1, 2)[:, None])
        cost_fn = _volume_cost if split == 'volume' else _sah_cost
    lo, hi = np.swapaxes(lo, 1, 2), np.swapaxes(hi, 1, 2)                   # (m, 3, k)
    at = rows[:, None, None, None], np.arange(3)[:, None], orders[:, :, None, :]
    cost = np.where(spread[:, :, None], cost_fn(lo[at], hi[at], first, pad), np.inf)
    near = cost <= cost.min(axis=(1, 2))[:, None, None] * (1.0 + 1e-6)
    rank = np.arange(3)[:, None] * (k + 1.0) + np.abs(cuts - 0.5 * k)[None, :]
    pick = np.argmin(np.where(near, rank, np.inf).reshape(m, -1), axis=1)
    axis, cut = np.unravel_index(pick, (3, len(cuts)))
    perm[live] = orders[live, axis[live]]
    mid[live] = cuts[cut[live]]
    return perm, mid


def check_inputs(vertices: np.ndarray, faces: np.ndarray, leaf_size: int, pad: float,
                  split: str) -> None:
    """Raise ParameterError naming the first bad argument."""
    if split not in SPLITS:
        raise ParameterError(f'split must be one of {SPLITS}, got {split!r}')
    if isinstance(leaf_size, bool) or not isinstance(leaf_size, (int, np.integer)) \
            or leaf_size < 1:
        raise ParameterError(f'leaf_size must be an integer >= 1, got {leaf_size!r}')
    if not (isinstance(pad, (int, float, np.floating)) and np.isfinite(pad) and pad >= 0.0):
        raise ParameterError(f'pad must be a finite number >= 0 [m], got {pad!r}')
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ParameterError(f'vertices must have shape (V, 3), got {vertices.shape}')
    if not np.all(np.isfinite(vertices)):
        raise ParameterError('vertices must all be finite')
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ParameterError(f'faces must have shape (F, 3) with F >= 1, got {faces.shape}')
    if not np.issubdtype(faces.dtype, np.integer):
        raise ParameterError(f'faces must be integer vertex indices, got dtype {faces.dtype}')
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ParameterError(f'faces index vertices outside [0, {len(vertices) - 1}]: '
                             f'min {faces.min()}, max {faces.max()}')


_NODE_FIELDS = ('center', 'axes', 'half', 'eqn', 'area', 'left', 'right', 'depth', 'start',
                'count')
"""Keys of `build_nodes`' per-node arrays."""


def build_nodes(vertices: np.ndarray, faces: np.ndarray, leaf_size: int, pad: float,
                split: str) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """Build the hierarchy top-down, breadth first (see `ObbTree.build` for the arguments).

    Returns:
        (nodes, triangles, normals, order): per-node arrays `center` (N, 3), `axes`
        (N, 3, 3), `half` (N, 3) [m], `eqn` (N, 3), `area` (N,) [m^2] (float64), `left`,
        `right`, `depth`, `start`, `count` (N,) (int64); the (T, 3, 3) float64 input
        triangles [m] and their (T, 3) unit normals, in input order; and the (T,)
        permutation that makes every node's triangle range contiguous.

    Raises:
        ParameterError: Naming `leaf_size`, `pad`, `split`, `vertices` or `faces` when
            invalid.
    """
    verts = np.asarray(vertices, dtype=np.float64)
    face_idx = np.asarray(faces)
    check_inputs(verts, face_idx, leaf_size, pad, split)
    tris = verts[face_idx.astype(np.int64)]
    if len(tris) > PROGRESS_TRIANGLES:
        _LOG.info('building OBB tree of %d triangles (split %r, leaf size %d) ...',
                  len(tris), split, leaf_size)
    areas, normals = _triangle_geometry(tris)
    mesh = (tris, areas, areas[:, None] * normals, tris.mean(axis=1))
    order = np.arange(len(tris))
    cap = 2 * len(tris)                           # a binary tree of T leaves has 2T - 1 nodes
    nodes = {'center': np.zeros((cap, 3)), 'axes': np.zeros((cap, 3, 3)),
             'half': np.zeros((cap, 3)), 'eqn': np.zeros((cap, 3)), 'area': np.zeros(cap),
             **{key: np.full(cap, -1, dtype=np.int64) for key in _NODE_FIELDS[5:]}}
    nodes['start'][0], nodes['count'][0], nodes['depth'][0] = 0, len(tris), 0
    level, size, depth = np.arange(1), 1, 0
    while len(level):
        counts = nodes['count'][level]
        mids = np.zeros(len(level), dtype=np.int64)
        for k in np.unique(counts):
            at = np.flatnonzero(counts == k)
            mids[at] = _build_group(nodes, level[at], int(k), mesh, order, leaf_size,
                                    float(pad), split, depth)
        inner = counts > leaf_size
        parents, mids = level[inner], mids[inner]
        kids = size + 2 * np.arange(len(parents))
        nodes['left'][parents], nodes['right'][parents] = kids, kids + 1
        nodes['start'][kids] = nodes['start'][parents]
        nodes['count'][kids] = mids
        nodes['start'][kids + 1] = nodes['start'][parents] + mids
        nodes['count'][kids + 1] = nodes['count'][parents] - mids
        depth += 1
        level = np.arange(size, size + 2 * len(parents))
        nodes['depth'][level] = depth
        size += 2 * len(parents)
    return {key: value[:size] for key, value in nodes.items()}, tris, normals, order


def _build_group(nodes: dict[str, np.ndarray], group: np.ndarray, k: int, mesh: tuple,
                 order: np.ndarray, leaf_size: int, pad: float, split: str,
                 depth: int) -> np.ndarray:
    """Fit the boxes of the nodes `group`, all of `k` triangles and at `depth`, and split
    those above `leaf_size` (reordering their ranges of `order` in place).

    Returns:
        (m,) the sizes of the first children (0 for leaves).
    """
    tris, areas, weighted, centroids = mesh
    slots = nodes['start'][group][:, None] + np.arange(k)
    idx = order[slots]
    g_tris, g_areas = tris[idx], areas[idx]
    center, axes, half = _fit_obbs(g_tris, g_areas, pad)
    total = g_areas.sum(axis=1)
    nodes['center'][group], nodes['axes'][group], nodes['half'][group] = center, axes, half
    nodes['area'][group] = total
    nodes['eqn'][group] = np.divide(weighted[idx].sum(axis=1), total[:, None],
                                    out=np.zeros((len(group), 3)), where=total[:, None] > 0.0)
    if k <= leaf_size:
        return np.zeros(len(group), dtype=np.int64)
    perm, mid = _split_orders(g_tris, centroids[idx], axes, half, split, pad, depth)
    order[slots] = np.take_along_axis(idx, perm, axis=1)
    return mid
