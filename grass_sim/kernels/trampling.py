"""Flattened fraction per patch: the trampling map's source (gather, deterministic)."""

import warp as wp

wp.set_module_options({'enable_backward': False})


@wp.func
def blade_flattened(tip_z: float, rest_tip_z: float) -> float:
    """Flattened fraction of a blade: 1 - tip height / rest tip height, clamped to [0, 1]."""
    return wp.clamp(1.0 - tip_z / wp.max(rest_tip_z, 1.0e-6), 0.0, 1.0)


@wp.kernel
def patch_flattened(blades_per_patch: int, nodes: wp.array2d(dtype=wp.vec3), segments: int,
                    rest_tip_z: wp.array(dtype=wp.float32), stale: wp.array(dtype=wp.int32),
                    flattened: wp.array(dtype=wp.float32)):
    """Mean flattened fraction of the blades of patch p (one thread per patch), for the patches
    with stale[p] != 0, whose flag it clears."""
    p = wp.tid()
    if stale[p] == 0:
        return
    stale[p] = 0
    total = float(0.0)
    for i in range(blades_per_patch):
        b = p * blades_per_patch + i
        total += blade_flattened(nodes[segments, b][2], rest_tip_z[b])
    flattened[p] = total / float(blades_per_patch)


@wp.kernel
def mark_listed(patch_list: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32)):
    """flags[p] = 1 for each listed patch p (whose flattened fraction is to be summed again)."""
    flags[patch_list[wp.tid()]] = 1
