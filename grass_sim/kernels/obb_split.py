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
    low = wp.float64(0.0)
    if lo2 < ground:
        low = area
    return low + small


@wp.kernel
def child_split_costs(bounds: wp.array3d(dtype=wp.float64), pos: wp.array2d(dtype=wp.int64),
                      cut: wp.int64, first0: wp.int64, first1: wp.int64, pad2: wp.float64,
                      ground: wp.float64, scratch: wp.array2d(dtype=wp.float64),
                      out: wp.array(dtype=wp.float64)):
    """Six threads: (child, axis) for child 0 (triangles at candidate positions < `cut`) and
    child 1 (the rest), axis 0..2. `bounds[a]` (6, k): per-triangle min x, y, z and max x, y, z
    [m] in the child's stable sort order along axis a (members of either child interleaved),
    `pos[a]` their positions in the candidate order. out[tid] = the lowest cost over the cuts
    first .. n - first of the child's n triangles (first0, first1): footprint of the first
    part's box plus that of the second's."""
    tid = wp.tid()
    child = tid // 3
    a = tid % 3
    k = bounds.shape[2]
    n = cut
    if child == 1:
        n = wp.int64(k) - cut
    first = first0
    if child == 1:
        first = first1
    inf = wp.float64(1.0e300) * wp.float64(1.0e300)
    lo0 = inf
    lo1 = inf
    lo2 = inf
    hi0 = -inf
    hi1 = -inf
    hi2 = -inf
    j = wp.int64(0)
    for q in range(k):
        member = pos[a, q] < cut
        if child == 1:
            member = not member
        if member:
            lo0 = wp.min(lo0, bounds[a, 0, q])
            lo1 = wp.min(lo1, bounds[a, 1, q])
            lo2 = wp.min(lo2, bounds[a, 2, q])
            hi0 = wp.max(hi0, bounds[a, 3, q])
            hi1 = wp.max(hi1, bounds[a, 4, q])
            hi2 = wp.max(hi2, bounds[a, 5, q])
            j = j + wp.int64(1)
            if j >= first and j <= n - first:
                scratch[tid, j] = footprint(lo0, lo1, lo2, hi0, hi1, hi2, pad2, ground)
    lo0 = inf
    lo1 = inf
    lo2 = inf
    hi0 = -inf
    hi1 = -inf
    hi2 = -inf
    best = inf
    for r in range(k):
        q = k - 1 - r
        member = pos[a, q] < cut
        if child == 1:
            member = not member
        if member:
            lo0 = wp.min(lo0, bounds[a, 0, q])
            lo1 = wp.min(lo1, bounds[a, 1, q])
            lo2 = wp.min(lo2, bounds[a, 2, q])
            hi0 = wp.max(hi0, bounds[a, 3, q])
            hi1 = wp.max(hi1, bounds[a, 4, q])
            hi2 = wp.max(hi2, bounds[a, 5, q])
            j = j - wp.int64(1)
            if j >= first and j <= n - first:
                cost = scratch[tid, j] + footprint(lo0, lo1, lo2, hi0, hi1, hi2, pad2, ground)
                best = wp.min(best, cost)
    out[tid] = best
