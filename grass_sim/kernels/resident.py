"""Per-patch bookkeeping kernels of the device-resident step (no host culling, no readbacks).

On a GPU the host round trips of the culled step (patch lists up, hit flags down) cost more
than the work they save; in the resident step these small kernels build, on the device, the
list of patches each stage touches (appended with an atomic counter, so in no fixed order:
no stage's result depends on the order of its blades). The per-blade stages then launch over
the lists' capacity, idle past their lengths (`geometry.gated_blade`). Same results as the
culled step: the lists hold exactly its patch sets.
"""

import warp as wp

from grass_sim.kernels.recovery import (
    damage_at,
    DAMAGE_EPS,
    lodged_at,
    RecoveryParams,
    SlowBlades,
    touched,
)
from grass_sim.kernels.types import COL_ACTIVE

wp.set_module_options({'enable_backward': False})


@wp.kernel
def gate_vehicle(box_lo: wp.array(dtype=wp.vec3), box_hi: wp.array(dtype=wp.vec3),
                 origin_x: float, origin_y: float, patch_size: float,
                 patch_xy: wp.array2d(dtype=wp.int32), reach: float,
                 control: wp.array2d(dtype=wp.float32), vehicle: int,
                 level: wp.array(dtype=wp.int32), use_level: int,
                 counts: wp.array(dtype=wp.int32), patch_list: wp.array(dtype=wp.int32)):
    """List the resident patches with a blade that can reach the vehicle's root box (map
    frame): appended to patch_list, counted in counts[vehicle]. patch_xy[p] is resident patch
    p's grid patch (-1 for storage not in use, `residency.TilePool`). With use_level, only
    patches at blade level (level[p] != 0, levels of detail: the host step's
    `mask & blade_level`)."""
    p = wp.tid()
    if control[vehicle, COL_ACTIVE] == 0.0:
        return
    px = patch_xy[p, 0]
    py = patch_xy[p, 1]
    if px < 0:
        return
    if use_level != 0 and level[p] == 0:
        return
    lo = box_lo[0]
    hi = box_hi[0]
    if lo[2] > reach or hi[2] < 0.0:
        return
    x0 = origin_x + float(px) * patch_size
    y0 = origin_y + float(py) * patch_size
    if x0 + patch_size >= lo[0] - reach and x0 <= hi[0] + reach and \
            y0 + patch_size >= lo[1] - reach and y0 <= hi[1] + reach:
        patch_list[wp.atomic_add(counts, vehicle, 1)] = p


@wp.func
def resident_patch(gx: int, gy: int, patches_x: int, patches_y: int, per_tile: int,
                   tiles_x: int, tile_base: wp.array(dtype=wp.int32)) -> int:
    """The resident patch of grid patch (gx, gy), -1 outside the field or not resident
    (`residency.TilePool.lookup`)."""
    if gx < 0 or gy < 0 or gx >= patches_x or gy >= patches_y:
        return -1
    tx = gx // per_tile
    ty = gy // per_tile
    base = tile_base[ty * tiles_x + tx]
    if base < 0:
        return -1
    w = wp.min(per_tile, patches_x - tx * per_tile)
    return base + (gy - ty * per_tile) * w + gx - tx * per_tile


@wp.kernel
def mark_domain(patch_hit: wp.array(dtype=wp.int32), radius: int,
                patch_xy: wp.array2d(dtype=wp.int32), patches_x: int, patches_y: int,
                per_tile: int, tiles_x: int, tile_base: wp.array(dtype=wp.int32),
                unsettled: wp.array(dtype=wp.int32),
                level: wp.array(dtype=wp.int32), use_level: int,
                active: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32),
                domain_slot: int, domain_list: wp.array(dtype=wp.int32),
                active_list: wp.array(dtype=wp.int32)):
    """List the domain (patches within `radius` patches of a hit) in domain_list and the active
    patches (domain or still moving) in active_list, counted in counts[domain_slot] and
    counts[domain_slot + 1]; active[p] = 1 marks the active ones. Neighbours are found on the
    grid through the tile table (`resident_patch`): those not resident are at rest. With
    use_level, both sets keep only patches at blade level (level[p] != 0: the host step's
    `domain &= blade_level` and `active = unsettled & level`)."""
    p = wp.tid()
    if use_level != 0 and level[p] == 0:
        active[p] = 0
        return
    px = patch_xy[p, 0]
    py = patch_xy[p, 1]
    near = int(0)
    if px >= 0:
        for dy in range(-radius, radius + 1):
            for dx in range(-radius, radius + 1):
                q = resident_patch(px + dx, py + dy, patches_x, patches_y, per_tile, tiles_x,
                                   tile_base)
                if q >= 0:
                    if patch_hit[q] != 0:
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
                   stale: wp.array(dtype=wp.int32), moved: wp.array(dtype=wp.int32)):
    """End of step: an active patch stays unsettled only if its blades still moved (one not
    active keeps its flag, as in the host step: without levels of detail no such patch is
    unsettled); flags cleared; an active patch's flattened fraction is stale
    (`SolverTrample.refresh` sums it) and it is marked moved for the markers (OR-ed in,
    cleared by them: `SolverCache.take_moved`; the host step's `touched`)."""
    p = wp.tid()
    patch_hit[p] = 0
    if active[p] != 0:
        unsettled[p] = wp.where(moving[p] != 0, 1, 0)
        stale[p] = 1
        moved[p] = 1


@wp.kernel
def patch_at_rest(blades_per_patch: int, segments: int, nodes: wp.array2d(dtype=wp.vec3),
                  root: wp.array(dtype=wp.vec3), length: wp.array(dtype=wp.float32),
                  rest_dir: wp.array(dtype=wp.vec3), lodge: wp.array(dtype=wp.vec3),
                  slow: SlowBlades, prof: RecoveryParams, now: float, tolerance: float,
                  first: int, at_rest: wp.array(dtype=wp.int32)):
    """at_rest[p] = 1 when every blade of resident patch p (first + the launch index) is as
    planted (`reset_blades`): its vertices within `tolerance` [m] of the upright rest pose,
    its lodged rest direction its rest direction, and, with the recovery model at time now
    [s] (since the state's clock origin, as the contact times), re-erected (theta(now) = 0)
    and regrown (D(now) <= DAMAGE_EPS; the patch not `recovering`); else 0. Such a tile can
    go back to the procedural pool (`Simulation.release_settled`)."""
    p = wp.tid() + first
    ok = int(1)
    if slow.recovering[p] != 0:
        ok = 0
    for i in range(blades_per_patch):
        if ok == 0:
            break
        b = p * blades_per_patch + i
        r0 = rest_dir[b]
        if wp.length(lodge[b] - r0) > 1.0e-6:
            ok = 0
        tc = slow.contact_time[b]
        if touched(tc):
            d_c = slow.damage[b]
            if lodged_at(slow.lodged[b], d_c, now - tc, prof) > 0.0 or \
                    damage_at(d_c, now - tc, prof) > DAMAGE_EPS:
                ok = 0
        seg = length[b] / float(segments)
        for k in range(1, segments + 1):
            if wp.length(nodes[k, b] - (root[b] + (float(k) * seg) * r0)) > tolerance:
                ok = 0
    at_rest[p] = ok
