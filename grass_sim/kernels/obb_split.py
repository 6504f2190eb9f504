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


@wp.kernel
def child_split_costs(bounds: wp.array3d(dtype=wp.float64), pos: wp.array2d(dtype=wp.int64),
                      cut: wp.int64, first0: wp.int64, first1: wp.int64, pad2: wp.float64,
                      ground: wp.float64, scratch: wp.array3d(dtype=wp.float64),
                      out: wp.array2d(dtype=wp.float64)):
    """Three threads, one per box axis a. `bounds[a]` (6, k): per-triangle min x, y, z and
    max x, y, z [m] in the stable sort order along axis a, `pos[a]` their positions in the
    candidate order: child 0 holds positions < `cut`, child 1 the rest. out[a, c] = the lowest
    cost over the cuts first_c .. n_c - first_c of child c's n_c triangles (first0, first1):
    the footprint of the first part's box plus that of the second's (`scratch` (3, 2, k + 1)
    holds the first parts' footprints)."""
    a = wp.tid()
    k = bounds.shape[2]
    inf = wp.float64(1.0e300) * wp.float64(1.0e300)
    for c in range(2):
        n = cut
        first = first0
        if c == 1:
            n = wp.int64(k) - cut
            first = first1
        x0 = inf
        x1 = inf
        x2 = inf
        y0 = -inf
        y1 = -inf
        y2 = -inf
        j = wp.int64(0)
        for q in range(k):                       # prefixes: the first part's box
            if (pos[a, q] < cut) == (c == 0):
                x0 = wp.min(x0, bounds[a, 0, q])
                x1 = wp.min(x1, bounds[a, 1, q])
                x2 = wp.min(x2, bounds[a, 2, q])
                y0 = wp.max(y0, bounds[a, 3, q])
                y1 = wp.max(y1, bounds[a, 4, q])
                y2 = wp.max(y2, bounds[a, 5, q])
                j = j + wp.int64(1)
                scratch[a, c, j] = footprint(x0, x1, x2, y0, y1, y2, pad2, ground)
        x0 = inf
        x1 = inf
        x2 = inf
        y0 = -inf
        y1 = -inf
        y2 = -inf
        best = inf
        for r in range(k):                       # suffixes, and the cost of each cut
            q = k - 1 - r
            if (pos[a, q] < cut) == (c == 0):
                x0 = wp.min(x0, bounds[a, 0, q])
                x1 = wp.min(x1, bounds[a, 1, q])
                x2 = wp.min(x2, bounds[a, 2, q])
                y0 = wp.max(y0, bounds[a, 3, q])
                y1 = wp.max(y1, bounds[a, 4, q])
                y2 = wp.max(y2, bounds[a, 5, q])
                j = j - wp.int64(1)
                if j >= first and j <= n - first:
                    cost = scratch[a, c, j] + footprint(x0, x1, x2, y0, y1, y2, pad2, ground)
                    best = wp.min(best, cost)
        out[a, c] = best
