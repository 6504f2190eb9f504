"""Collision with controllable precision (paper §3.2) and the direct force (eq. 7).

One thread per blade of the listed patches. Each skeleton segment descends the vehicle's OBB tree
from the root; a node is entered only if the segment meets its box, and the descent ends at the
precision depth (or at a leaf). At `exact` precision the leaves' triangles are tested instead of
the leaf boxes. The first terminal node (or triangle) a segment meets gives that segment's normal:
the node's equivalent normal (eq. 8), or, where the node's faces cancel (|EqN| < eqn_min, e.g.
the closed root box), the outward normal of the box face nearest to the segment's midpoint.
"""

import warp as wp

from grass_sim.kernels.geometry import (obb_face_normal, patch_blade, segment_hits_obb,
                                        segment_hits_triangle)

wp.set_module_options({'enable_backward': False})

STACK_SIZE = 48
Stack = wp.types.vector(length=STACK_SIZE, dtype=wp.int32)


@wp.func
def segment_normal(a: wp.vec3, b: wp.vec3,
                   center: wp.array(dtype=wp.vec3), axes: wp.array(dtype=wp.mat33),
                   half: wp.array(dtype=wp.vec3), eqn: wp.array(dtype=wp.vec3),
                   left: wp.array(dtype=wp.int32), right: wp.array(dtype=wp.int32),
                   depth: wp.array(dtype=wp.int32), tri_start: wp.array(dtype=wp.int32),
                   tri_count: wp.array(dtype=wp.int32), tri_verts: wp.array(dtype=wp.vec3),
                   tri_normals: wp.array(dtype=wp.vec3), max_depth: int, exact: int,
                   eqn_min: float) -> wp.vec4:
    """Descend the tree for segment a-b; returns (normal, 1) on a hit, (0, 0, 0, 0) on a miss."""
    stack = Stack()
    stack[0] = 0
    sp = int(1)
    while sp > 0:
        sp -= 1
        node = stack[sp]
        if not segment_hits_obb(a, b, center[node], axes[node], half[node]):
            continue
        is_leaf = left[node] < 0
        if is_leaf and exact != 0:
            t0 = tri_start[node]
            for t in range(t0, t0 + tri_count[node]):
                if segment_hits_triangle(a, b, tri_verts[3 * t], tri_verts[3 * t + 1],
                                         tri_verts[3 * t + 2]):
                    n = tri_normals[t]
                    return wp.vec4(n[0], n[1], n[2], 1.0)
        elif is_leaf or (exact == 0 and depth[node] >= max_depth):
            n = eqn[node]
            if wp.length(n) < eqn_min:
                n = obb_face_normal(0.5 * (a + b), center[node], axes[node], half[node])
            return wp.vec4(n[0], n[1], n[2], 1.0)
        elif sp + 2 <= STACK_SIZE:
            stack[sp] = right[node]
            stack[sp + 1] = left[node]
            sp += 2
    return wp.vec4(0.0, 0.0, 0.0, 0.0)


@wp.kernel
def collide_segments(patch_list: wp.array(dtype=wp.int32), start: int, blades_per_patch: int,
                     nodes: wp.array2d(dtype=wp.vec3), segments: int,
                     world_to_vehicle: wp.transform, vehicle_rot: wp.quat, speed: float,
                     travel: wp.vec3, vehicle: int,
                     center: wp.array(dtype=wp.vec3), axes: wp.array(dtype=wp.mat33),
                     half: wp.array(dtype=wp.vec3), eqn: wp.array(dtype=wp.vec3),
                     left: wp.array(dtype=wp.int32), right: wp.array(dtype=wp.int32),
                     depth: wp.array(dtype=wp.int32), tri_start: wp.array(dtype=wp.int32),
                     tri_count: wp.array(dtype=wp.int32), tri_verts: wp.array(dtype=wp.vec3),
                     tri_normals: wp.array(dtype=wp.vec3), max_depth: int, exact: int,
                     eqn_min: float,
                     force: wp.array(dtype=wp.vec3), gen: wp.array(dtype=wp.int32),
                     num: wp.array(dtype=wp.int32), normal: wp.array(dtype=wp.vec3),
                     hit_vehicle: wp.array(dtype=wp.int32), travel_dir: wp.array(dtype=wp.vec3)):
    """Test every segment of a blade against one vehicle; on a hit write eq. 7's force.

    EqF = |V| * EqN (eq. 7) with EqN the mean over the blade's collided segments of their
    normals, rotated into the map frame, its upward part dropped. A blade hit by several
    vehicles sums their forces.
    """
    b = patch_blade(wp.tid() + start, patch_list, blades_per_patch)
    a = wp.transform_point(world_to_vehicle, nodes[0, b])
    count = int(0)
    acc = wp.vec3(0.0, 0.0, 0.0)
    for s in range(segments):
        c = wp.transform_point(world_to_vehicle, nodes[s + 1, b])
        hit = segment_normal(a, c, center, axes, half, eqn, left, right, depth, tri_start,
                             tri_count, tri_verts, tri_normals, max_depth, exact, eqn_min)
        if hit[3] > 0.0:
            count += 1
            acc += wp.vec3(hit[0], hit[1], hit[2])
        a = c
    if count > 0:
        n_world = wp.quat_rotate(vehicle_rot, acc / float(count))
        # A vehicle presses grass down or aside, never lifts it: a loose box whose faces point
        # up on average would otherwise pull blades upright.
        n_world = wp.vec3(n_world[0], n_world[1], wp.min(n_world[2], 0.0))
        force[b] = force[b] + speed * n_world
        num[b] = num[b] + count
        gen[b] = 0
        normal[b] = n_world
        hit_vehicle[b] = vehicle
        travel_dir[b] = travel


@wp.kernel
def clear_contacts(patch_list: wp.array(dtype=wp.int32), start: int, blades_per_patch: int,
                   force: wp.array(dtype=wp.vec3), gen: wp.array(dtype=wp.int32),
                   num: wp.array(dtype=wp.int32), hit_vehicle: wp.array(dtype=wp.int32),
                   travel_dir: wp.array(dtype=wp.vec3)):
    """Reset the per-step contact buffers of the listed patches' blades."""
    b = patch_blade(wp.tid() + start, patch_list, blades_per_patch)
    force[b] = wp.vec3(0.0, 0.0, 0.0)
    gen[b] = -1
    num[b] = 0
    hit_vehicle[b] = -1
    travel_dir[b] = wp.vec3(0.0, 0.0, 0.0)
