"""Look-ahead split costs of the OBB tree build (`vehicle.obb_build`, `split='ground'`).

A look-ahead node (paper section 3.2's hierarchy, top levels) tries some 55 cuts, and for each
child of each cut the best one-level split along each box axis: a prefix and a suffix sweep
over the child's triangles in sorted order. In NumPy that is several passes per child over
arrays of up to the mesh's size; here it is one host kernel (CPU) whose two sweeps do the same
float64 operations in the same order as `obb_build._ground_cost` (one operation per statement,
so nothing is fused or reassociated), so the costs are the same bit for bit.
"""

import warp as wp

wp.set_module_options({'enable_backward': False})


@wp.func
def footprint(lo0: wp.float64, lo1: wp.float64, lo2: wp.float64, hi0: wp.float64,
              hi1: wp.float64, hi2: wp.float64, pad2: wp.float64,
              ground: wp.float64) -> wp.float64:
    """`obb_build._footprint` of the box [lo, hi] grown by pad2 / 2 on each side [m^2]."""
    ex = hi0 - lo0
    ex = ex + pad2
    ey = hi1 - lo1
    ey = ey + pad2
    ez = hi2 - lo2
    ez = ez + pad2
    area = ex * ey
    volume = area * ez
    small = wp.float64(0.001) * volume
    return wp.where(lo2 < ground, area, wp.float64(0.0)) + small


@wp.func
def sweep_step(bounds: wp.array3d(dtype=wp.float64), a: int, q: int, c: int,
               box: wp.array3d(dtype=wp.float64)):
    """Grow child c's running box (box[a, c]: min x, y, z, max x, y, z [m]) by triangle q."""
    box[a, c, 0] = wp.min(box[a, c, 0], bounds[a, 0, q])
    box[a, c, 1] = wp.min(box[a, c, 1], bounds[a, 1, q])
    box[a, c, 2] = wp.min(box[a, c, 2], bounds[a, 2, q])
    box[a, c, 3] = wp.max(box[a, c, 3], bounds[a, 3, q])
    box[a, c, 4] = wp.max(box[a, c, 4], bounds[a, 4, q])
    box[a, c, 5] = wp.max(box[a, c, 5], bounds[a, 5, q])


@wp.func
def box_footprint(box: wp.array3d(dtype=wp.float64), a: int, c: int, pad2: wp.float64,
                  ground: wp.float64) -> wp.float64:
    """`footprint` of child c's running box."""
    return footprint(box[a, c, 0], box[a, c, 1], box[a, c, 2], box[a, c, 3], box[a, c, 4],
                     box[a, c, 5], pad2, ground)


@wp.kernel
def child_split_costs(bounds: wp.array3d(dtype=wp.float64), pos: wp.array2d(dtype=wp.int64),
                      cut: wp.int64, first0: wp.int64, first1: wp.int64, pad2: wp.float64,
                      ground: wp.float64, box: wp.array3d(dtype=wp.float64),
                      count: wp.array2d(dtype=wp.int64), scratch: wp.array3d(dtype=wp.float64),
                      out: wp.array2d(dtype=wp.float64)):
    """Three threads, one per box axis a. `bounds[a]` (6, k): per-triangle min x, y, z and
    max x, y, z [m] in the stable sort order along axis a, `pos[a]` their positions in the
    candidate order: child 0 holds positions < `cut`, child 1 the rest. out[a, c] = the lowest
    cost over the cuts first_c .. n_c - first_c of child c's n_c triangles (first0, first1):
    the footprint of the first part's box plus that of the second's. `box` (3, 2, 6),
    `count` (3, 2) and `scratch` (3, 2, k + 1) are work space."""
    a = wp.tid()
    k = bounds.shape[2]
    inf = wp.float64(1.0e300) * wp.float64(1.0e300)
    for c in range(2):
        for i in range(3):
            box[a, c, i] = inf
            box[a, c, 3 + i] = -inf
        count[a, c] = wp.int64(0)
        out[a, c] = inf
    for q in range(k):                           # prefixes
        c = wp.where(pos[a, q] < cut, 0, 1)
        sweep_step(bounds, a, q, c, box)
        j = count[a, c] + wp.int64(1)
        count[a, c] = j
        scratch[a, c, j] = box_footprint(box, a, c, pad2, ground)
    for c in range(2):
        for i in range(3):
            box[a, c, i] = inf
            box[a, c, 3 + i] = -inf
    n0 = cut
    n1 = wp.int64(k) - cut
    for r in range(k):                           # suffixes, and the cost of each cut
        q = k - 1 - r
        c = wp.where(pos[a, q] < cut, 0, 1)
        sweep_step(bounds, a, q, c, box)
        j = count[a, c] - wp.int64(1)
        count[a, c] = j
        n = wp.where(c == 0, n0, n1)
        first = wp.where(c == 0, first0, first1)
        if j >= first and j <= n - first:
            cost = scratch[a, c, j] + box_footprint(box, a, c, pad2, ground)
            out[a, c] = wp.min(out[a, c], cost)
