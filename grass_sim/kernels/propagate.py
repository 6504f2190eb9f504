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
                         blades_per_patch: int, side: int, patches_x: int, patches_y: int,
                         g: int, att: float, life: float,
                         gen: wp.array(dtype=wp.int32), force: wp.array(dtype=wp.vec3),
                         num: wp.array(dtype=wp.int32), travel_dir: wp.array(dtype=wp.vec3),
                         gate: wp.array(dtype=wp.int32), use_gate: int,
                         frontier: wp.array(dtype=wp.int32)):
    """Give generation g to every unreached blade that an alive generation g - 1 pushes at.

    Neighbours inside the patch are b -+ 1 (x) and b -+ side (y); across a patch edge they are
    the matching blade of the next patch, so no grid-to-storage division is needed per neighbour.
    """
    b = patch_blade(wp.tid() + start, patch_list, blades_per_patch)
    if use_gate != 0:
        if gate[b // blades_per_patch] == 0:
            return
    if gen[b] != -1:
        return
    patch = b // blades_per_patch
    local = b - patch * blades_per_patch
    ly = local // side
    lx = local - ly * side
    py = patch // patches_x
    px = patch - py * patches_x
    row = patches_x * blades_per_patch
    edge = (side - 1) * side
    fx = float(0.0)
    fy = float(0.0)
    reached = int(0)
    if lx > 0 or px > 0:
        nb = wp.where(lx > 0, b - 1, b - blades_per_patch + side - 1)
        f = parent_push(nb, g, life, gen, force)
        if f[0] > 0.0:
            fx += att * f[0]
            reached = 1
    if lx < side - 1 or px < patches_x - 1:
        nb = wp.where(lx < side - 1, b + 1, b + blades_per_patch - side + 1)
        f = parent_push(nb, g, life, gen, force)
        if f[0] < 0.0:
            fx += att * f[0]
            reached = 1
    if ly > 0 or py > 0:
        nb = wp.where(ly > 0, b - side, b - row + edge)
        f = parent_push(nb, g, life, gen, force)
        if f[1] > 0.0:
            fy += att * f[1]
            reached = 1
    if ly < side - 1 or py < patches_y - 1:
        nb = wp.where(ly < side - 1, b + side, b + row - edge)
        f = parent_push(nb, g, life, gen, force)
        if f[1] < 0.0:
            fy += att * f[1]
            reached = 1
    if reached != 0:
        force[b] = wp.vec3(fx, fy, 0.0)     # EF_own is 0: the blade was not hit this step
        gen[b] = g
        num[b] = 0
        travel_dir[b] = wp.vec3(0.0, 0.0, 0.0)
        frontier[patch] = 1     # the next generation can only reach this patch's neighbours


@wp.kernel
def end_contacts(patch_list: wp.array(dtype=wp.int32), start: int, blades_per_patch: int,
                 gen: wp.array(dtype=wp.int32), gate: wp.array(dtype=wp.int32), use_gate: int):
    """Mark the listed blades unreached again, so stale generations never leak into a step."""
    b = patch_blade(wp.tid() + start, patch_list, blades_per_patch)
    if use_gate != 0:
        if gate[b // blades_per_patch] == 0:
            return
    gen[b] = -1
