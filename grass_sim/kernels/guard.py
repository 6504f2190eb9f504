"""The state guard: find non-finite blade values in the patches a step touched, restore them.

Run after every step over the patches it deformed only (`SolverTrample.repair`), so it costs
a fraction of the step. A blade whose vertices or lodging direction are not finite is put
back on its lodged rest pose (a straight blade along `lodge`, the pose it springs back to)
when `lodge` is a finite direction, else upright at rest; its contact buffers are cleared.
"""

import warp as wp

from grass_sim.kernels.types import BladeContacts

wp.set_module_options({'enable_backward': False})


@wp.func
def finite3(v: wp.vec3) -> bool:
    return wp.isfinite(v[0]) and wp.isfinite(v[1]) and wp.isfinite(v[2])


@wp.func
def blade_finite(nodes: wp.array2d(dtype=wp.vec3), lodge: wp.array(dtype=wp.vec3),
                 segments: int, b: int) -> bool:
    if not finite3(lodge[b]):
        return False
    for k in range(segments + 1):
        if not finite3(nodes[k, b]):
            return False
    return True


@wp.kernel
def find_nonfinite(patches: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32),
                   slot: int, blades_per_patch: int, segments: int,
                   nodes: wp.array2d(dtype=wp.vec3), lodge: wp.array(dtype=wp.vec3),
                   bad: wp.array(dtype=wp.int32), bad_count: wp.array(dtype=wp.int32)):
    """One thread per blade of the listed patches (the first count[slot] of `patches`): a
    blade with a non-finite vertex or lodging direction sets bad[p] = 1 for its patch p and
    adds 1 to bad_count[0] (so bad_count counts bad blades; only its being 0 matters).
    A thread per blade, not per patch: a patch's thread walking its 64 blades is a chain of 64
    dependent global loads on a GPU (0.01 ms a step this way on an H200, 2026-12-21)."""
    i = wp.tid()
    listed = i // blades_per_patch
    if listed >= count[slot]:
        return
    p = patches[listed]
    if not blade_finite(nodes, lodge, segments, p * blades_per_patch + i % blades_per_patch):
        bad[p] = 1
        wp.atomic_add(bad_count, 0, 1)


@wp.kernel
def restore_blades(patches: wp.array(dtype=wp.int32), blades_per_patch: int, segments: int,
                   root: wp.array(dtype=wp.vec3), length: wp.array(dtype=wp.float32),
                   rest_dir: wp.array(dtype=wp.vec3), nodes: wp.array2d(dtype=wp.vec3),
                   lodge: wp.array(dtype=wp.vec3), contacts: BladeContacts):
    """One thread per blade of the listed patches: a non-finite blade goes back onto its
    lodged rest pose (finite unit-ish `lodge`), else upright at rest; no contact."""
    t = wp.tid()
    b = patches[t // blades_per_patch] * blades_per_patch + t % blades_per_patch
    if blade_finite(nodes, lodge, segments, b):
        return
    direction = rest_dir[b]
    lodged = lodge[b]
    if finite3(lodged) and wp.length(lodged) > 0.5:
        direction = wp.normalize(lodged)
    lodge[b] = direction
    seg = length[b] / float(segments)
    for k in range(segments + 1):
        nodes[k, b] = root[b] + (float(k) * seg) * direction
    contacts.gen[b] = -1
    contacts.force[b] = wp.vec3(0.0, 0.0, 0.0)
    contacts.num[b] = 0
