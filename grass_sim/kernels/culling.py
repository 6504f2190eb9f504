"""The host step's contact mask (`grass_sim.core.culling`) computed by a kernel (CPU device).

The NumPy statement in `ContactCuller` is the reference; this is the same test over the
patches of a window, one thread per patch, from the boxes `place_boxes` put in the map frame.
"""

import warp as wp

from grass_sim.kernels.types import ObbTreeArrays

wp.set_module_options({'enable_backward': False})


@wp.kernel
def cull_window(x0: int, y0: int, width: int, origin_x: float,
                origin_y: float, patch_size: float, reach: float, margin: float,
                cut: wp.array(dtype=wp.int32), cut_count: int, tree: ObbTreeArrays,
                mask: wp.array(dtype=wp.int32)):
    """mask[i] = 1 for the i-th grid patch of the window (x0, y0, `width` patches wide, row by
    row: i = (py - y0) * width + px - x0) whose blades
    can reach one of the tree's `cut` boxes (as placed this step) that comes down to grass
    height (`reach` [m], the longest blade), else 0: the patch lies within `reach` of the box's
    map-frame bounds and within `margin` [m] of the rectangle holding its shadow
    (`culling.footprints`). Map frame."""
    i = wp.tid()
    qy = i // width
    px = x0 + i - qy * width
    py = y0 + qy
    ax = origin_x + float(px) * patch_size
    ay = origin_y + float(py) * patch_size
    cx = ax + 0.5 * patch_size
    cy = ay + 0.5 * patch_size
    hit = int(0)
    for k in range(cut_count):
        n = cut[k]
        lo = tree.lo[n]
        hi = tree.hi[n]
        if lo[2] > reach or hi[2] < 0.0:
            continue
        if ax > hi[0] + reach or ax + patch_size < lo[0] - reach or \
                ay > hi[1] + reach or ay + patch_size < lo[1] - reach:
            continue
        a = tree.axes[n]
        h = tree.half[n]
        # The shadow's long direction u: the horizontal part of the axis that has most of it.
        pick = int(0)
        best = float(-1.0)
        for r in range(3):
            m = a[r, 0] * a[r, 0] + a[r, 1] * a[r, 1]
            if m > best:
                best = m
                pick = r
        norm = wp.max(wp.sqrt(best), 1.0e-12)
        ux = a[pick, 0] / norm
        uy = a[pick, 1] / norm
        ext_u = float(0.0)
        ext_v = float(0.0)
        for r in range(3):
            ext_u += h[r] * wp.abs(a[r, 0] * ux + a[r, 1] * uy)
            ext_v += h[r] * wp.abs(a[r, 1] * ux - a[r, 0] * uy)
        c = tree.center[n]
        dx = cx - c[0]
        dy = cy - c[1]
        if wp.abs(dx * ux + dy * uy) <= ext_u + margin and \
                wp.abs(dy * ux - dx * uy) <= ext_v + margin:
            hit = 1
            break
    mask[i] = hit
