"""Collision with controllable precision (paper §3.2) and the direct force (eq. 7).

One thread per blade of the listed patches. Each skeleton segment descends the vehicle's OBB tree
from the root; a node is entered only if the segment meets its box, and the descent ends at the
node the tree's `terminal` flags mark (a leaf, the precision depth, or at `auto` the first box
no larger than `precision_size`). At `exact` precision the segment is tested against the mesh's
triangles through Warp's mesh BVH (`mesh_query_ray` with the segment as a ray of length 1), which
finds the same triangles as descending our tree to its leaves, at a fraction of the cost.
The first terminal node (or triangle) a segment meets gives that segment's normal:
the node's equivalent normal (eq. 8), or, where the node's faces cancel (|EqN| < eqn_min, e.g.
the closed root box), the outward normal of the box face nearest to the segment's midpoint.
"""

import warp as wp

from grass_sim.kernels.geometry import gated_blade, obb_face_normal, slab_hits
from grass_sim.kernels.types import (
    BladeContacts,
    BOX_PAD,
    COL_ACTIVE,
    COL_ANGULAR,
    COL_POSITION,
    COL_ROTATION,
    COL_SPEED,
    COL_TO_VEHICLE_P,
    COL_TO_VEHICLE_Q,
    COL_TRAVEL,
    COL_VELOCITY,
    ObbTreeArrays,
)

wp.set_module_options({'enable_backward': False})

STACK_SIZE = 24
"""A depth-first descent to depth d holds at most d + 1 entries, and it pushes a node's children
only below depth STACK_SIZE - 1 (`MAX_DESCENT_DEPTH`): enough for every built-in tree (the
tank's is 18 deep) and for `auto` on trees up to that deep."""
MAX_DESCENT_DEPTH = STACK_SIZE - 1
"""Deepest node a descent reaches: the host marks every node this deep terminal
(`SolverTrample`'s terminal flags), so the stack never overflows."""
Stack = wp.types.vector(length=STACK_SIZE, dtype=wp.int32)
StackBoxes = wp.types.vector(length=6 * STACK_SIZE, dtype=wp.float32)
FRONTIER_SIZE = 48
"""Most nodes a patch's frontier holds (`collide_patches`); a patch with more descends from
the root."""
FrontierNodes = wp.types.vector(length=FRONTIER_SIZE, dtype=wp.int32)
FrontierBoxes = wp.types.vector(length=6 * FRONTIER_SIZE, dtype=wp.float32)


@wp.func
def control_rotation(control: wp.array2d(dtype=wp.float32), v: int) -> wp.mat33:
    """Vehicle -> map rotation of vehicle v from the control array."""
    r = COL_ROTATION
    return wp.mat33(control[v, r + 0], control[v, r + 1], control[v, r + 2],
                    control[v, r + 3], control[v, r + 4], control[v, r + 5],
                    control[v, r + 6], control[v, r + 7], control[v, r + 8])


@wp.func
def control_to_vehicle(control: wp.array2d(dtype=wp.float32), v: int) -> wp.transform:
    """Map -> vehicle transform of vehicle v from the control array."""
    p = COL_TO_VEHICLE_P
    q = COL_TO_VEHICLE_Q
    return wp.transform(wp.vec3(control[v, p + 0], control[v, p + 1], control[v, p + 2]),
                        wp.quat(control[v, q + 0], control[v, q + 1], control[v, q + 2],
                                control[v, q + 3]))


@wp.kernel
def place_boxes(tree: ObbTreeArrays, control: wp.array2d(dtype=wp.float32), vehicle: int):
    """Move every tree box into the map frame for this step (x_map = rot x_vehicle + pos): the
    tree's vehicle-frame boxes give its map-frame center, axes, eqn and AABB (lo, hi).

    Testing map-frame segments against map-frame boxes spares each blade the transform of
    its vertices; the tree has a few thousand nodes, the contact patches tens of thousands of
    blades. Axes stay rows (u v w), so `axes * (p - c)` gives box coordinates.
    """
    i = wp.tid()
    if control[vehicle, COL_ACTIVE] == 0.0:
        return
    rot = control_rotation(control, vehicle)
    pos = wp.vec3(control[vehicle, COL_POSITION + 0], control[vehicle, COL_POSITION + 1],
                  control[vehicle, COL_POSITION + 2])
    a = tree.vehicle_axes[i] * wp.transpose(rot)
    c = rot * tree.vehicle_center[i] + pos
    h = tree.half[i]
    ext = wp.vec3(0.0, 0.0, 0.0)
    for k in range(3):
        ext += h[k] * wp.vec3(wp.abs(a[k, 0]), wp.abs(a[k, 1]), wp.abs(a[k, 2]))
    tree.center[i] = c
    tree.axes[i] = a
    tree.eqn[i] = rot * tree.vehicle_eqn[i]
    tree.lo[i] = c - ext - wp.vec3(BOX_PAD, BOX_PAD, BOX_PAD)
    tree.hi[i] = c + ext + wp.vec3(BOX_PAD, BOX_PAD, BOX_PAD)


@wp.func
def boxes_overlap(lo: wp.vec3, hi: wp.vec3, a: wp.vec3, b: wp.vec3) -> bool:
    """Do the axis-aligned boxes [lo, hi] and [a, b] overlap?"""
    return (lo[0] <= b[0] and a[0] <= hi[0] and lo[1] <= b[1] and a[1] <= hi[1]
            and lo[2] <= b[2] and a[2] <= hi[2])


@wp.func
def sphere_misses_box(mid: wp.vec3, radius: float, center: wp.vec3, axes: wp.mat33,
                      half: wp.vec3) -> bool:
    """Is the sphere (mid, radius) clear of the box (centre, rows u v w, half) along one of the
    box's axes? Then nothing inside the sphere meets the box. Map frame."""
    q = axes * (mid - center)
    return wp.abs(q[0]) > half[0] + radius or wp.abs(q[1]) > half[1] + radius or \
        wp.abs(q[2]) > half[2] + radius


@wp.struct
class Descent:
    """A blade's descent so far (`descend_subtree`): what its segments have met."""

    acc: wp.vec3
    """Sum of the normals of the terminal nodes met (map frame)."""
    count: int
    """Segments that met a terminal node."""
    open_mask: int
    """Bit s set while segment s has met no terminal node."""


@wp.func
def descend_subtree(nodes: wp.array2d(dtype=wp.vec3), b: int, segments: int, lo: wp.vec3,
                    hi: wp.vec3, mid: wp.vec3, radius: float, tree: ObbTreeArrays,
                    eqn_min: float, start: int, state: Descent) -> Descent:
    """`descend_tree` from node `start` (its ancestors passed), carrying `state` on: the
    terminal nodes met are added to it in the same depth-first left-to-right order."""
    stack_node = Stack()
    stack_mask = Stack()
    stack_node[0] = start
    stack_mask[0] = (1 << segments) - 1
    sp = int(1)
    open_mask = state.open_mask
    acc = state.acc
    count = state.count
    while sp > 0 and open_mask != 0:
        sp -= 1
        node = stack_node[sp]
        mask = stack_mask[sp] & open_mask
        if mask == 0 or not boxes_overlap(lo, hi, tree.lo[node], tree.hi[node]):
            continue
        push = mask
        terminal = tree.terminal[node] != 0
        if node == 0 and not terminal and tree.children_inside[0] != 0:
            # The root is passed through (below), but one transform of the blade's bounding
            # sphere still rejects the whole tree for the grass beside the vehicle: inside its
            # loose map-frame AABB and the culled patches, yet clear of the box (5 % of the
            # collision time under a turned tank, measured).
            if sphere_misses_box(mid, radius, tree.center[0], tree.axes[0], tree.half[0]):
                continue
        if terminal or tree.children_inside[node] == 0:
            # (An inner node holding both children is not tested: that could only prune, and
            # under the vehicle it is nearly always met.)
            c = tree.center[node]
            m = tree.axes[node]
            h = tree.half[node]
            # The blade's bounding sphere against the box: one transform rejects what a
            # turned box's loose map-frame AABB let through, before the segment tests' five.
            if sphere_misses_box(mid, radius, c, m, h):
                continue
            hit = int(0)
            la = m * (nodes[0, b] - c)          # each vertex into box coordinates once
            for s in range(segments):
                lb = m * (nodes[s + 1, b] - c)
                if (mask >> s) & 1 != 0:
                    if slab_hits(la, lb, h):
                        hit = hit | (1 << s)
                la = lb
            if hit == 0:
                continue
            if terminal:
                n = tree.eqn[node]
                for s in range(segments):
                    if (hit >> s) & 1 != 0:
                        if wp.length(n) < eqn_min:
                            acc += obb_face_normal(0.5 * (nodes[s, b] + nodes[s + 1, b]), c, m,
                                                   h)
                        else:
                            acc += wp.normalize(n)
                        count += 1
                open_mask = open_mask & ~hit
                continue
            push = hit
        if sp + 2 <= STACK_SIZE:
            stack_node[sp] = tree.right[node]
            stack_mask[sp] = push
            stack_node[sp + 1] = tree.left[node]
            stack_mask[sp + 1] = push
            sp += 2
    out = Descent()
    out.acc = acc
    out.count = count
    out.open_mask = open_mask
    return out


@wp.func
def fresh_descent(segments: int) -> Descent:
    """A descent that has met nothing yet."""
    out = Descent()
    out.acc = wp.vec3(0.0, 0.0, 0.0)
    out.count = 0
    out.open_mask = (1 << segments) - 1
    return out


@wp.func
def descend_tree(nodes: wp.array2d(dtype=wp.vec3), b: int, segments: int, lo: wp.vec3,
                 hi: wp.vec3, tree: ObbTreeArrays, eqn_min: float) -> wp.vec4:
    """All segments of blade b down the tree at once; returns (sum of normals, hit count).

    A segment enters a node only if it met the parent's box; its descent ends at the first
    terminal node (`tree.terminal`: leaf, precision depth or, at `auto`, size) it meets, in
    depth-first left-to-right order. The blade's AABB [lo, hi] against each node's AABB
    rejects whole subtrees cheaply. An inner
    node whose box holds both children's (`children_inside`) is passed through untested: a
    segment meeting a child meets it too, so the hits are the same (tested). The normal
    of a terminal node is the direction of its EqN (eq. 8: the node acts as a single face, and
    a face's normal is a unit vector, so |EqF| = |V| whatever the node's size), or where the
    node's faces cancel (|EqN| < eqn_min) the outward normal of the box face nearest to the
    segment's midpoint. Map frame throughout.
    """
    d = descend_subtree(nodes, b, segments, lo, hi, 0.5 * (lo + hi), 0.5 * wp.length(hi - lo),
                        tree, eqn_min, 0, fresh_descent(segments))
    return wp.vec4(d.acc[0], d.acc[1], d.acc[2], float(d.count))


@wp.func
def box_misses_obb(mid: wp.vec3, ext: wp.vec3, center: wp.vec3, axes: wp.mat33,
                   half: wp.vec3) -> bool:
    """Is the axis-aligned box (centre mid, half-extents ext) clear of the box (centre, rows
    u v w, half) along one of that box's axes? Map frame."""
    q = axes * (mid - center)
    for i in range(3):
        r = ext[0] * wp.abs(axes[i, 0]) + ext[1] * wp.abs(axes[i, 1]) + ext[2] * wp.abs(axes[i, 2])
        if wp.abs(q[i]) > half[i] + r:
            return True
    return False


@wp.func
def tree_may_touch(lo: wp.vec3, hi: wp.vec3, tree: ObbTreeArrays) -> bool:
    """Can a segment inside the map-frame box [lo, hi] meet a terminal node of the descent
    (`descend_tree`, `tree.terminal`)? False only if every path from the root to such a node has a
    box that [lo, hi] misses: a segment meets every box on its path that the descent tests,
    and a box that holds its children (`children_inside`) holds whatever a segment meets in
    them, so testing it too only prunes what the descent could never hit."""
    ext = 0.5 * (hi - lo)
    mid = lo + ext
    stack = Stack()
    stack[0] = 0
    sp = int(1)
    while sp > 0:
        sp -= 1
        node = stack[sp]
        if not boxes_overlap(lo, hi, tree.lo[node], tree.hi[node]):
            continue
        if box_misses_obb(mid, ext, tree.center[node], tree.axes[node], tree.half[node]):
            continue
        if tree.terminal[node] != 0:
            return True
        if sp + 2 > STACK_SIZE:
            return True
        stack[sp] = tree.right[node]
        stack[sp + 1] = tree.left[node]
        sp += 2
    return False


@wp.func
def exact_hits(nodes: wp.array2d(dtype=wp.vec3), b: int, segments: int,
               world_to_vehicle: wp.transform, vehicle_rot: wp.quat, mesh: wp.uint64) -> wp.vec4:
    """Exact precision: each segment against the triangles (Warp's mesh BVH, ray of length 1).

    Returns the sum of the hit triangles' unit normals in the map frame and the hit count.
    """
    acc = wp.vec3(0.0, 0.0, 0.0)
    count = int(0)
    a = wp.transform_point(world_to_vehicle, nodes[0, b])
    for s in range(segments):
        c = wp.transform_point(world_to_vehicle, nodes[s + 1, b])
        q = wp.mesh_query_ray(mesh, a, c - a, 1.0)
        if q.result:
            acc += wp.quat_rotate(vehicle_rot, wp.normalize(q.normal))
            count += 1
        a = c
    return wp.vec4(acc[0], acc[1], acc[2], float(count))


@wp.func
def contact_motion(control: wp.array2d(dtype=wp.float32), v: int, point: wp.vec3) -> wp.vec4:
    """How the point `point` (map frame [m]) of vehicle v moves: (unit horizontal direction of
    its velocity (3), its speed [m/s]). The velocity of a point at r from the origin is
    v + w x r (rigid body, map frame). A vehicle that does not turn (w = 0 exactly) gives the
    origin's speed and travel direction from the row as they are (to the bit)."""
    w = wp.vec3(control[v, COL_ANGULAR + 0], control[v, COL_ANGULAR + 1],
                control[v, COL_ANGULAR + 2])
    if w[0] == 0.0 and w[1] == 0.0 and w[2] == 0.0:
        return wp.vec4(control[v, COL_TRAVEL + 0], control[v, COL_TRAVEL + 1],
                       control[v, COL_TRAVEL + 2], control[v, COL_SPEED])
    origin = wp.vec3(control[v, COL_POSITION + 0], control[v, COL_POSITION + 1],
                     control[v, COL_POSITION + 2])
    vel = wp.vec3(control[v, COL_VELOCITY + 0], control[v, COL_VELOCITY + 1],
                  control[v, COL_VELOCITY + 2]) + wp.cross(w, point - origin)
    norm = wp.sqrt(vel[0] * vel[0] + vel[1] * vel[1])
    travel = wp.vec3(vel[0], vel[1], 0.0)
    if norm > 1.0e-9:           # as `core.control.control_row` does for the origin
        travel = travel / norm
    return wp.vec4(travel[0], travel[1], travel[2], wp.length(vel))


@wp.func
def clear_contact(b: int, contacts: BladeContacts):
    """Blade b's contact buffers as before any vehicle met it (all but gen)."""
    contacts.force[b] = wp.vec3(0.0, 0.0, 0.0)
    contacts.num[b] = 0
    contacts.hit_vehicle[b] = -1
    contacts.travel_dir[b] = wp.vec3(0.0, 0.0, 0.0)


@wp.func
def blade_bounds(nodes: wp.array2d(dtype=wp.vec3), b: int, segments: int) -> wp.mat33:
    """Rows: the lower and upper corner of blade b's vertices' box (map frame [m]), and 0."""
    lo = nodes[0, b]
    hi = lo
    for k in range(1, segments + 1):
        q = nodes[k, b]
        lo = wp.min(lo, q)
        hi = wp.max(hi, q)
    return wp.mat33(lo[0], lo[1], lo[2], hi[0], hi[1], hi[2], 0.0, 0.0, 0.0)


@wp.func
def record_hits(b: int, blades_per_patch: int, control: wp.array2d(dtype=wp.float32),
                vehicle: int, lo: wp.vec3, hi: wp.vec3, hits: wp.vec4,
                contacts: BladeContacts, patch_hit: wp.array(dtype=wp.int32)):
    """Write blade b's contact with `vehicle` from its descent's hits (sum of normals, count;
    see `collide_segments`); nothing for no hit. lo, hi: the blade's box (map frame [m])."""
    count = int(hits[3])
    if count > 0:
        n_world = wp.vec3(hits[0], hits[1], hits[2]) / float(count)
        # A vehicle presses grass down or aside, never lifts it: a loose box whose faces point
        # up on average would otherwise pull blades upright.
        n_world = wp.vec3(n_world[0], n_world[1], wp.min(n_world[2], 0.0))
        # The contact point: the centre of the blade's box (within half a blade of where the
        # vehicle meets it; the speed of a turning vehicle varies over metres).
        motion = contact_motion(control, vehicle, 0.5 * (lo + hi))
        travel = wp.vec3(motion[0], motion[1], motion[2])
        contacts.force[b] = contacts.force[b] + motion[3] * n_world
        contacts.num[b] = contacts.num[b] + count
        contacts.gen[b] = 0
        contacts.normal[b] = n_world
        contacts.hit_vehicle[b] = vehicle
        contacts.travel_dir[b] = travel
        patch_hit[b // blades_per_patch] = 1


@wp.func
def collide_blade(b: int, blades_per_patch: int, nodes: wp.array2d(dtype=wp.vec3),
                  segments: int, control: wp.array2d(dtype=wp.float32), vehicle: int,
                  tree: ObbTreeArrays, exact: int, eqn_min: float,
                  accumulate: int, contacts: BladeContacts,
                  patch_hit: wp.array(dtype=wp.int32)):
    """Blade b against one vehicle (see `collide_segments`)."""
    if accumulate == 0:         # what clear_contacts would do (gen is -1 between steps)
        clear_contact(b, contacts)
    box = blade_bounds(nodes, b, segments)
    lo = box[0]
    hi = box[1]
    if not boxes_overlap(lo, hi, tree.lo[0], tree.hi[0]):
        return
    hits = wp.vec4(0.0, 0.0, 0.0, 0.0)
    if exact != 0:
        world_to_vehicle = control_to_vehicle(control, vehicle)
        hits = exact_hits(nodes, b, segments, world_to_vehicle,
                          wp.quat_inverse(world_to_vehicle.q), tree.mesh)
    else:
        hits = descend_tree(nodes, b, segments, lo, hi, tree, eqn_min)
    record_hits(b, blades_per_patch, control, vehicle, lo, hi, hits, contacts, patch_hit)


@wp.kernel
def collide_segments(patch_list: wp.array(dtype=wp.int32), start: int, blades_per_patch: int,
                     nodes: wp.array2d(dtype=wp.vec3), segments: int,
                     control: wp.array2d(dtype=wp.float32), vehicle: int,
                     tree: ObbTreeArrays, exact: int, eqn_min: float,
                     accumulate: int, contacts: BladeContacts,
                     patch_hit: wp.array(dtype=wp.int32), gate: wp.array(dtype=wp.int32),
                     use_gate: int):
    """Test every segment of a blade against one vehicle; on a hit write eq. 7's force.

    The tree's map-frame boxes are this step's (`place_boxes`). EqF = |V| * EqN (eq. 7)
    with EqN the mean over the blade's collided segments of their normals, its upward part
    dropped, and V the velocity of the contact point, v + w x r (`contact_motion`: a vehicle
    turning on the spot pushes along its arc, a reversing one backward); the blade's
    `travel_dir` is V's horizontal direction. A blade hit by several vehicles sums their
    forces (accumulate = 1, after `clear_contacts`); with accumulate = 0 the buffers of every
    listed blade are overwritten.
    A patch with a hit gets patch_hit = 1. Gated as `geometry.gated_blade` says. One thread
    per blade (a GPU's launch); `collide_patches` is the CPU's.
    """
    if control[vehicle, COL_ACTIVE] == 0.0:
        return
    b = gated_blade(wp.tid() + start, patch_list, blades_per_patch, gate, use_gate)
    if b < 0:
        return
    collide_blade(b, blades_per_patch, nodes, segments, control, vehicle, tree, exact, eqn_min,
                  accumulate, contacts, patch_hit)


@wp.kernel
def collide_patches(patch_list: wp.array(dtype=wp.int32), start: int, blades_per_patch: int,
                    nodes: wp.array2d(dtype=wp.vec3), segments: int,
                    control: wp.array2d(dtype=wp.float32), vehicle: int,
                    tree: ObbTreeArrays, exact: int, eqn_min: float,
                    accumulate: int, contacts: BladeContacts,
                    patch_hit: wp.array(dtype=wp.int32), bounds_lo: wp.array(dtype=wp.vec3),
                    bounds_hi: wp.array(dtype=wp.vec3), bounds_valid: wp.array(dtype=wp.int32)):
    """`collide_segments` with one thread per listed patch (CPU: Warp runs a CPU launch on one
    thread, so a thread per blade buys nothing there).

    The box around the patch's vertices is tested against the tree first (`tree_may_touch`):
    beside a track, about half of the patches the host culling lets through cannot be hit,
    and their blades skip the per-blade descent (their buffers are overwritten all the same,
    as `collide_segments` does for a blade it misses). The box is kept in bounds_lo/hi[p] and
    reused while bounds_valid[p] != 0; the caller clears it for every patch whose blades may
    have moved since (the box is the exact min/max of the vertices, so reuse changes nothing).
    At a numeric precision the patch's box also gives, once for all its blades, its frontier:
    the first nodes below the passed-through ones (`descend_tree`: inner nodes holding their
    children) that a segment inside the box can enter, in depth-first left-to-right order,
    each with the intersection of its own and its ancestors' AABBs. A descent passes through
    such a node testing only its AABB and hands its segments on unchanged, so it enters a
    listed node exactly when the blade's box meets every AABB on the way, i.e. (per axis,
    lo <= min hi and max lo <= hi) the intersection: each blade's descents start at the listed
    nodes it meets so (`descend_subtree`), which finds the same terminal nodes in the same
    order, so the same sums, without passing the upper tree again per blade.
    """
    if control[vehicle, COL_ACTIVE] == 0.0:
        return
    p = patch_list[wp.tid() + start]
    b0 = p * blades_per_patch
    lo = bounds_lo[p]
    hi = bounds_hi[p]
    if bounds_valid[p] == 0:
        lo = nodes[0, b0]
        hi = lo
        for b in range(b0, b0 + blades_per_patch):
            for k in range(segments + 1):
                q = nodes[k, b]
                lo = wp.min(lo, q)
                hi = wp.max(hi, q)
        bounds_lo[p] = lo
        bounds_hi[p] = hi
        bounds_valid[p] = 1
    # (At `exact` the host marks only the root terminal: it holds every triangle.)
    if not tree_may_touch(lo, hi, tree):
        if accumulate == 0:
            for b in range(b0, b0 + blades_per_patch):
                clear_contact(b, contacts)
    elif exact != 0:
        for b in range(b0, b0 + blades_per_patch):
            collide_blade(b, blades_per_patch, nodes, segments, control, vehicle, tree, exact,
                          eqn_min, accumulate, contacts, patch_hit)
    else:
        # The patch's frontier (local vectors, written and read in place: a Warp function
        # would take them by value).
        front_nodes = FrontierNodes()
        front_boxes = FrontierBoxes()
        stack_node = Stack()
        stack_box = StackBoxes()
        stack_node[0] = 0
        for k in range(3):
            stack_box[k] = -1.0e30
            stack_box[3 + k] = 1.0e30
        sp = int(1)
        count = int(0)
        while sp > 0:
            sp -= 1
            node = stack_node[sp]
            clip_lo = wp.max(wp.vec3(stack_box[6 * sp], stack_box[6 * sp + 1],
                                     stack_box[6 * sp + 2]), tree.lo[node])
            clip_hi = wp.min(wp.vec3(stack_box[6 * sp + 3], stack_box[6 * sp + 4],
                                     stack_box[6 * sp + 5]), tree.hi[node])
            if not boxes_overlap(lo, hi, clip_lo, clip_hi):
                continue
            if tree.terminal[node] != 0 or tree.children_inside[node] == 0 \
                    or sp + 2 > STACK_SIZE:
                if count == FRONTIER_SIZE:
                    count = -1
                    break
                front_nodes[count] = node
                for k in range(3):
                    front_boxes[6 * count + k] = clip_lo[k]
                    front_boxes[6 * count + 3 + k] = clip_hi[k]
                count += 1
                continue
            stack_node[sp] = tree.right[node]
            stack_node[sp + 1] = tree.left[node]
            for k in range(3):
                stack_box[6 * sp + k] = clip_lo[k]
                stack_box[6 * sp + 3 + k] = clip_hi[k]
                stack_box[6 * sp + 6 + k] = clip_lo[k]
                stack_box[6 * sp + 9 + k] = clip_hi[k]
            sp += 2
        root_open = tree.terminal[0] == 0 and tree.children_inside[0] != 0
        for b in range(b0, b0 + blades_per_patch):
            if accumulate == 0:         # as in `collide_blade`
                clear_contact(b, contacts)
            box = blade_bounds(nodes, b, segments)
            blo = box[0]
            bhi = box[1]
            if not boxes_overlap(blo, bhi, tree.lo[0], tree.hi[0]):
                continue
            if count < 0:
                hits = descend_tree(nodes, b, segments, blo, bhi, tree, eqn_min)
                record_hits(b, blades_per_patch, control, vehicle, blo, bhi, hits, contacts,
                            patch_hit)
                continue
            mid = 0.5 * (blo + bhi)
            radius = 0.5 * wp.length(bhi - blo)
            if root_open:
                # The root's own pass-through test (`descend_subtree`).
                if sphere_misses_box(mid, radius, tree.center[0], tree.axes[0], tree.half[0]):
                    continue
            d = fresh_descent(segments)
            for f in range(count):
                if d.open_mask == 0:
                    break
                if boxes_overlap(blo, bhi, wp.vec3(front_boxes[6 * f], front_boxes[6 * f + 1],
                                                   front_boxes[6 * f + 2]),
                                 wp.vec3(front_boxes[6 * f + 3], front_boxes[6 * f + 4],
                                         front_boxes[6 * f + 5])):
                    d = descend_subtree(nodes, b, segments, blo, bhi, mid, radius, tree,
                                        eqn_min, front_nodes[f], d)
            record_hits(b, blades_per_patch, control, vehicle, blo, bhi,
                        wp.vec4(d.acc[0], d.acc[1], d.acc[2], float(d.count)), contacts,
                        patch_hit)


@wp.kernel
def clear_contacts(patch_list: wp.array(dtype=wp.int32), start: int, blades_per_patch: int,
                   contacts: BladeContacts, gate: wp.array(dtype=wp.int32), use_gate: int):
    """Reset the per-step contact buffers of the listed patches' blades (gated like collide)."""
    b = gated_blade(wp.tid() + start, patch_list, blades_per_patch, gate, use_gate)
    if b < 0:
        return
    contacts.gen[b] = -1
    clear_contact(b, contacts)


@wp.kernel
def rearm_contacts(patch_list: wp.array(dtype=wp.int32), start: int, blades_per_patch: int,
                   vehicle: int, contacts: BladeContacts, patch_hit: wp.array(dtype=wp.int32)):
    """What `collide_segments` (overwrite mode) writes again when nothing changed since it
    last ran for this vehicle: its contact buffers still hold that run's hits (only `gen` was
    reset by the bending), so the hit blades get gen = 0 and their patches patch_hit = 1.

    A thread per listed patch (launch index + start), looping over its blades: on CPU a
    thread per blade costs more in launch overhead than this test does.
    """
    patch = patch_list[wp.tid() + start]
    first = patch * blades_per_patch
    hit = int(0)
    for b in range(first, first + blades_per_patch):
        if contacts.hit_vehicle[b] == vehicle and contacts.num[b] > 0:
            contacts.gen[b] = 0
            hit = 1
    if hit != 0:
        patch_hit[patch] = 1
