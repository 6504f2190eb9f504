"""Per-patch bookkeeping kernels of the device-resident step (no host culling, no readbacks).

On a GPU the host round trips of the culled step (patch lists up, hit flags down) cost more
than the work they save; the resident step launches over every patch and lets these small
kernels decide, on the device, which patches each stage touches. Same results as the culled
step: the gates reproduce its patch sets exactly.
"""

import warp as wp

wp.set_module_options({'enable_backward': False})


@wp.kernel
def gate_vehicle(box_lo: wp.array(dtype=wp.vec3), box_hi: wp.array(dtype=wp.vec3),
                 origin_x: float, origin_y: float, patch_size: float, patches_x: int,
                 reach: float, control: wp.array2d(dtype=wp.float32), vehicle: int,
                 gate: wp.array(dtype=wp.int32)):
    """gate[p] = 1 where a blade of patch p can reach the vehicle's root box (map frame)."""
    p = wp.tid()
    if control[vehicle, 23] == 0.0:
        return
    lo = box_lo[0]
    hi = box_hi[0]
    if lo[2] > reach or hi[2] < 0.0:
        return
    py = p // patches_x
    px = p - py * patches_x
    x0 = origin_x + float(px) * patch_size
    y0 = origin_y + float(py) * patch_size
    if x0 + patch_size >= lo[0] - reach and x0 <= hi[0] + reach and \
            y0 + patch_size >= lo[1] - reach and y0 <= hi[1] + reach:
        gate[p] = 1


@wp.kernel
def mark_domain(patch_hit: wp.array(dtype=wp.int32), radius: int, patches_x: int,
                patches_y: int, unsettled: wp.array(dtype=wp.int32),
                domain: wp.array(dtype=wp.int32), active: wp.array(dtype=wp.int32)):
    """domain = patches within `radius` patches of a hit; active = domain or still moving."""
    p = wp.tid()
    py = p // patches_x
    px = p - py * patches_x
    near = int(0)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            qx = px + dx
            qy = py + dy
            if qx >= 0 and qy >= 0 and qx < patches_x and qy < patches_y:
                if patch_hit[qy * patches_x + qx] != 0:
                    near = 1
    domain[p] = near
    active[p] = wp.where(near != 0 or unsettled[p] != 0, 1, 0)


@wp.kernel
def finish_patches(moving: wp.array(dtype=wp.int32), active: wp.array(dtype=wp.int32),
                   unsettled: wp.array(dtype=wp.int32), patch_hit: wp.array(dtype=wp.int32),
                   gate: wp.array(dtype=wp.int32)):
    """End of step: a patch stays unsettled only if its blades still moved; flags cleared."""
    p = wp.tid()
    unsettled[p] = wp.where(active[p] != 0 and moving[p] != 0, 1, 0)
    patch_hit[p] = 0
    gate[p] = 0
