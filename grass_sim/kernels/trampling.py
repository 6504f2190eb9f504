"""Flattened fraction per patch: the trampling map's source (gather, deterministic)."""

import warp as wp

from grass_sim.kernels.geometry import GATE_COUNT, GATE_MASK

wp.set_module_options({'enable_backward': False})


@wp.func
def blade_flattened(tip_z: float, rest_tip_z: float) -> float:
    """Flattened fraction of a blade: 1 - tip height / rest tip height, clamped to [0, 1]."""
    return wp.clamp(1.0 - tip_z / wp.max(rest_tip_z, 1.0e-6), 0.0, 1.0)


@wp.kernel
def patch_flattened(patch_list: wp.array(dtype=wp.int32), blades_per_patch: int,
                    nodes: wp.array2d(dtype=wp.vec3), segments: int,
                    rest_tip_z: wp.array(dtype=wp.float32), flattened: wp.array(dtype=wp.float32),
                    gate: wp.array(dtype=wp.int32), use_gate: int):
    """Mean flattened fraction of the blades of each listed patch (gated per patch as
    `geometry.gated_blade` gates blades: GATE_MASK, or GATE_COUNT)."""
    i = wp.tid()
    if use_gate == GATE_COUNT:
        if i >= gate[0]:
            return
    p = patch_list[i]
    if use_gate == GATE_MASK:
        if gate[p] == 0:
            return
    total = float(0.0)
    for i in range(blades_per_patch):
        b = p * blades_per_patch + i
        total += blade_flattened(nodes[segments, b][2], rest_tip_z[b])
    flattened[p] = total / float(blades_per_patch)


@wp.kernel
def mark_listed(patch_list: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32)):
    """flags[p] = 1 for each listed patch p (whose flattened fraction is to be summed again)."""
    flags[patch_list[wp.tid()]] = 1
