"""Per-patch bookkeeping kernels of the device-resident step (no host culling, no readbacks).

On a GPU the host round trips of the culled step (patch lists up, hit flags down) cost more
than the work they save; in the resident step these small kernels build, on the device, the
list of patches each stage touches (appended with an atomic counter, so in no fixed order:
no stage's result depends on the order of its blades). The per-blade stages then launch over
the lists' capacity, idle past their lengths (`geometry.gated_blade`). Same results as the
culled step: the lists hold exactly its patch sets.
"""

import warp as wp

from grass_sim.kernels.types import COL_ACTIVE

wp.set_module_options({'enable_backward': False})


@wp.kernel
def gate_vehicle(box_lo: wp.array(dtype=wp.vec3), box_hi: wp.array(dtype=wp.vec3),
                 origin_x: float, origin_y: float, patch_size: float, patches_x: int,
                 reach: float, control: wp.array2d(dtype=wp.float32), vehicle: int,
                 counts: wp.array(dtype=wp.int32), patch_list: wp.array(dtype=wp.int32)):
    """List the patches with a blade that can reach the vehicle's root box (map frame):
    appended to patch_list, counted in counts[vehicle]."""
    p = wp.tid()
    if control[vehicle, COL_ACTIVE] == 0.0:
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
        patch_list[wp.atomic_add(counts, vehicle, 1)] = p


@wp.kernel
def mark_domain(patch_hit: wp.array(dtype=wp.int32), radius: int, patches_x: int,
                patches_y: int, unsettled: wp.array(dtype=wp.int32),
                active: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32),
                domain_slot: int, domain_list: wp.array(dtype=wp.int32),
                active_list: wp.array(dtype=wp.int32)):
    """List the domain (patches within `radius` patches of a hit) in domain_list and the active
    patches (domain or still moving) in active_list, counted in counts[domain_slot] and
    counts[domain_slot + 1]; active[p] = 1 marks the active ones."""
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
    if near != 0:
        domain_list[wp.atomic_add(counts, domain_slot, 1)] = p
    if near != 0 or unsettled[p] != 0:
        active[p] = 1
        active_list[wp.atomic_add(counts, domain_slot + 1, 1)] = p
    else:
        active[p] = 0


@wp.kernel
def finish_patches(moving: wp.array(dtype=wp.int32), active: wp.array(dtype=wp.int32),
                   unsettled: wp.array(dtype=wp.int32), patch_hit: wp.array(dtype=wp.int32),
                   stale: wp.array(dtype=wp.int32)):
    """End of step: a patch stays unsettled only if its blades still moved; flags cleared;
    an active patch's flattened fraction is stale (`SolverTrample.refresh` sums it)."""
    p = wp.tid()
    unsettled[p] = wp.where(active[p] != 0 and moving[p] != 0, 1, 0)
    patch_hit[p] = 0
    if active[p] != 0:
        stale[p] = 1
