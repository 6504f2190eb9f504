"""Force propagation over the blade grid, "population breeding" (paper §3.3.1).

The directly hit blades are the ancestors (generation 0). Generation g is found by a gather: every
blade not yet reached (gen = -1) looks at its four grid neighbours of generation g - 1 that are
alive (|force| > L). Each such parent's force is split into its two grid-axis components; the
component pointing at this blade reaches it attenuated by att (reconstructed reading of the
garbled step 3: EF' = EF_own + att * EF_k, EF_own = 0 for a blade not yet reached). A blade is
reached once (no re-visits: ancestors and earlier generations are skipped), across patch, cell
and tile borders (through the tile table's neighbour patches; a tile that is not resident is at
rest and ends the grid like the field's edge). Reads touch only generation g - 1 and writes only
blades of generation -1, so the result does not depend on thread order.
"""

import warp as wp

from grass_sim.kernels.geometry import gated_blade
from grass_sim.kernels.types import BladeContacts

wp.set_module_options({'enable_backward': False})


@wp.func
def parent_push(nb: int, g: int, life: float, contacts: BladeContacts) -> wp.vec3:
    """Force of neighbour nb if it is an alive parent of generation g - 1, else zero."""
    if contacts.gen[nb] != g - 1:
        return wp.vec3(0.0, 0.0, 0.0)
    f = contacts.force[nb]
    if wp.length(f) <= life:
        return wp.vec3(0.0, 0.0, 0.0)
    return f


@wp.func
def neighbour_blade(b: int, lx: int, ly: int, patch: int, direction: int, side: int,
                    blades_per_patch: int, neighbours: wp.array2d(dtype=wp.int32)) -> int:
    """The grid neighbour of blade b (slot lx, ly of resident patch `patch`) in `direction`
    (0 -x, 1 +x, 2 -y, 3 +y), or -1 past the field's edge or into a tile that is not resident
    (its blades are at rest). Inside the patch it is b -+ 1 (x) or b -+ side (y); across a
    patch edge, the matching blade of the neighbour patch (`residency.TilePool.neighbours`)."""
    nb = int(-1)
    if direction == 0:
        if lx > 0:
            nb = b - 1
        else:
            q = neighbours[patch, 0]
            if q >= 0:
                nb = q * blades_per_patch + ly * side + side - 1
    elif direction == 1:
        if lx < side - 1:
            nb = b + 1
        else:
            q = neighbours[patch, 1]
            if q >= 0:
                nb = q * blades_per_patch + ly * side
    elif direction == 2:
        if ly > 0:
            nb = b - side
        else:
            q = neighbours[patch, 2]
            if q >= 0:
                nb = q * blades_per_patch + (side - 1) * side + lx
    else:
        if ly < side - 1:
            nb = b + side
        else:
            q = neighbours[patch, 3]
            if q >= 0:
                nb = q * blades_per_patch + lx
    return nb


@wp.func
def gather_blade(b: int, lx: int, ly: int, patch: int, side: int, blades_per_patch: int,
                 neighbours: wp.array2d(dtype=wp.int32), g: int, att: float, life: float,
                 contacts: BladeContacts) -> int:
    """Give blade b (slot lx, ly of resident patch `patch`) generation g if an alive parent
    pushes at it (its grid neighbours: `neighbour_blade`). Returns 1 if the blade was reached.
    """
    if contacts.gen[b] != -1:
        return 0
    fx = float(0.0)
    fy = float(0.0)
    reached = int(0)
    nb = neighbour_blade(b, lx, ly, patch, 0, side, blades_per_patch, neighbours)
    if nb >= 0:
        f = parent_push(nb, g, life, contacts)
        if f[0] > 0.0:
            fx += att * f[0]
            reached = 1
    nb = neighbour_blade(b, lx, ly, patch, 1, side, blades_per_patch, neighbours)
    if nb >= 0:
        f = parent_push(nb, g, life, contacts)
        if f[0] < 0.0:
            fx += att * f[0]
            reached = 1
    nb = neighbour_blade(b, lx, ly, patch, 2, side, blades_per_patch, neighbours)
    if nb >= 0:
        f = parent_push(nb, g, life, contacts)
        if f[1] > 0.0:
            fy += att * f[1]
            reached = 1
    nb = neighbour_blade(b, lx, ly, patch, 3, side, blades_per_patch, neighbours)
    if nb >= 0:
        f = parent_push(nb, g, life, contacts)
        if f[1] < 0.0:
            fy += att * f[1]
            reached = 1
    if reached != 0:
        contacts.force[b] = wp.vec3(fx, fy, 0.0)    # EF_own is 0: not hit this step
        contacts.gen[b] = g
        contacts.num[b] = 0
        contacts.travel_dir[b] = wp.vec3(0.0, 0.0, 0.0)
    return reached


@wp.func
def gather_at(b: int, blades_per_patch: int, side: int,
              neighbours: wp.array2d(dtype=wp.int32), g: int, att: float, life: float,
              contacts: BladeContacts) -> int:
    """`gather_blade` for blade b given by its index alone."""
    patch = b // blades_per_patch
    local = b - patch * blades_per_patch
    ly = local // side
    return gather_blade(b, local - ly * side, ly, patch, side, blades_per_patch, neighbours,
                        g, att, life, contacts)


@wp.kernel
def propagate_generation(patch_list: wp.array(dtype=wp.int32), start: int,
                         blades_per_patch: int, side: int,
                         neighbours: wp.array2d(dtype=wp.int32), g: int, att: float,
                         life: float, contacts: BladeContacts,
                         gate: wp.array(dtype=wp.int32), use_gate: int,
                         frontier: wp.array(dtype=wp.int32)):
    """Give generation g to every unreached blade of the listed patches that an alive
    generation g - 1 pushes at; one thread per blade. A reached blade's patch gets
    frontier = 1 (the next generation can only reach that patch's neighbours)."""
    b = gated_blade(wp.tid() + start, patch_list, blades_per_patch, gate, use_gate)
    if b < 0:
        return
    if contacts.gen[b] != -1:
        return
    if gather_at(b, blades_per_patch, side, neighbours, g, att, life, contacts) != 0:
        frontier[b // blades_per_patch] = 1


@wp.func
def visit(nb: int, blades_per_patch: int, side: int, neighbours: wp.array2d(dtype=wp.int32),
          g: int, att: float, life: float, contacts: BladeContacts,
          in_domain: wp.array(dtype=wp.int32), out: wp.array2d(dtype=wp.int32), slot: int,
          n: int) -> int:
    """Gather at candidate nb (if any, unreached and in the domain); append it to out[slot]
    if it was reached. Returns the new length n."""
    if nb < 0:
        return n
    if contacts.gen[nb] != -1:
        return n
    if in_domain[nb // blades_per_patch] == 0:
        return n
    if gather_at(nb, blades_per_patch, side, neighbours, g, att, life, contacts) != 0:
        out[slot, n] = nb
        return n + 1
    return n


@wp.kernel
def propagate_frontier(patch_list: wp.array(dtype=wp.int32), count: int,
                       blades_per_patch: int, side: int,
                       neighbours: wp.array2d(dtype=wp.int32), generations: int,
                       att: float, life: float, contacts: BladeContacts,
                       in_domain: wp.array(dtype=wp.int32),
                       frontier: wp.array2d(dtype=wp.int32)):
    """Every generation over the listed patches (the domain, in_domain[p] = 1 for them) in one
    launch of one thread (CPU), visiting only the grid neighbours of the blades the previous
    generation reached.

    Generation g can only reach an unreached neighbour of an alive blade of generation g - 1
    (gather_blade reads nothing else), so gathering at those neighbours alone, in any order,
    gives what gathering at every blade of the domain gives (`propagate_generation`): the
    same blades, the same forces to the bit. The frontier of generation 0 is the hit blades of
    the domain whose force is alive (the caller's domain holds every alive hit blade);
    `frontier` holds two lists (ping-pong) of capacity >= the domain's blades. Warp's CPU
    kernels run on one thread anyway; here the per-generation launches and the blades that
    no parent borders cost nothing.
    """
    n = int(0)
    for i in range(count):
        b0 = patch_list[i] * blades_per_patch
        for b in range(b0, b0 + blades_per_patch):
            if contacts.gen[b] == 0:
                if wp.length(contacts.force[b]) > life:
                    frontier[0, n] = b
                    n += 1
    for g in range(1, generations + 1):
        cur = (g - 1) % 2
        nxt = g % 2
        m = int(0)
        for i in range(n):
            f = frontier[cur, i]
            patch = f // blades_per_patch
            local = f - patch * blades_per_patch
            ly = local // side
            lx = local - ly * side
            for direction in range(4):
                nb = neighbour_blade(f, lx, ly, patch, direction, side, blades_per_patch,
                                     neighbours)
                m = visit(nb, blades_per_patch, side, neighbours, g, att, life, contacts,
                          in_domain, frontier, nxt, m)
        if m == 0:
            break
        # Only alive blades push on (parent_push): the dead ones need no visit.
        n = int(0)
        for i in range(m):
            b = frontier[nxt, i]
            if wp.length(contacts.force[b]) > life:
                frontier[nxt, n] = b
                n += 1
