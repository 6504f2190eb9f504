"""Force propagation over the blade grid, "population breeding" (paper §3.3.1).

The directly hit blades are the ancestors (generation 0). Generation g is found by a gather: every
blade not yet reached (gen = -1) looks at its four grid neighbours of generation g - 1 that are
alive (|force| > L). Each such parent's force is split into its two grid-axis components; the
component pointing at this blade reaches it attenuated by att (reconstructed reading of the
garbled step 3: EF' = EF_own + att * EF_k, EF_own = 0 for a blade not yet reached). A blade is
reached once (no re-visits: ancestors and earlier generations are skipped), across patch and cell
borders, since the grid is global. Reads touch only generation g - 1 and writes only blades of
generation -1, so the result does not depend on thread order.
"""

import warp as wp

from grass_sim.kernels.geometry import patch_blade

wp.set_module_options({'enable_backward': False})


@wp.func
def grid_blade(gx: int, gy: int, patches_x: int, side: int) -> int:
    """Storage index of the blade at global grid slot (gx, gy)."""
    patch = (gy // side) * patches_x + gx // side
    return patch * side * side + (gy % side) * side + gx % side


@wp.func
def parent_push(nb: int, g: int, life: float, gen: wp.array(dtype=wp.int32),
                force: wp.array(dtype=wp.vec3)) -> wp.vec3:
    """Force of neighbour nb if it is an alive parent of generation g - 1, else zero."""
    if gen[nb] != g - 1:
        return wp.vec3(0.0, 0.0, 0.0)
    f = force[nb]
    if wp.length(f) <= life:
        return wp.vec3(0.0, 0.0, 0.0)
    return f


@wp.kernel
def propagate_generation(patch_list: wp.array(dtype=wp.int32), start: int,
                         blades_per_patch: int, side: int, patches_x: int, grid_w: int,
                         grid_h: int, g: int, att: float, life: float,
                         gen: wp.array(dtype=wp.int32), force: wp.array(dtype=wp.vec3)):
    """Give generation g to every unreached blade that an alive generation g - 1 pushes at."""
    b = patch_blade(wp.tid() + start, patch_list, blades_per_patch)
    if gen[b] != -1:
        return
    local = b % blades_per_patch
    patch = b // blades_per_patch
    gx = (patch % patches_x) * side + local % side
    gy = (patch // patches_x) * side + local // side
    fx = float(0.0)
    fy = float(0.0)
    reached = int(0)
    if gx > 0:
        f = parent_push(grid_blade(gx - 1, gy, patches_x, side), g, life, gen, force)
        if f[0] > 0.0:
            fx += att * f[0]
            reached = 1
    if gx + 1 < grid_w:
        f = parent_push(grid_blade(gx + 1, gy, patches_x, side), g, life, gen, force)
        if f[0] < 0.0:
            fx += att * f[0]
            reached = 1
    if gy > 0:
        f = parent_push(grid_blade(gx, gy - 1, patches_x, side), g, life, gen, force)
        if f[1] > 0.0:
            fy += att * f[1]
            reached = 1
    if gy + 1 < grid_h:
        f = parent_push(grid_blade(gx, gy + 1, patches_x, side), g, life, gen, force)
        if f[1] < 0.0:
            fy += att * f[1]
            reached = 1
    if reached != 0:
        force[b] = force[b] + wp.vec3(fx, fy, 0.0)
        gen[b] = g


@wp.kernel
def end_contacts(patch_list: wp.array(dtype=wp.int32), start: int, blades_per_patch: int,
                 gen: wp.array(dtype=wp.int32)):
    """Mark the listed blades unreached again, so stale generations never leak into a step."""
    b = patch_blade(wp.tid() + start, patch_list, blades_per_patch)
    gen[b] = -1
