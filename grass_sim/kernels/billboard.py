"""Billboard tussocks (paper §3.3.2 (2), eq. 14) and the state transfers of §3.3.3 (eqs. 15-19).

A billboard-level patch is one tussock whose state is a slope vector `slope` per patch, in units
of the patch's mean rest height `height` [m]: the billboard's skeleton line runs from the patch
centre on the ground `base` (map frame, z = 0) to `base + height * slope`, and the rest slope
`slope_b0` is straight up, (0, 0, 1); slope.z is the tip height over the rest height.
`slope_switch` holds the slope the patch had when it last left blade level.

Readings of the garbled or underspecified equations (the constants are parameters):
  (14) slope' = slope + gain * D_hat * R / |D| for every vehicle box the skeleton line meets,
       D from the box centre to the billboard's centre (the line's midpoint), R half the box's
       diagonal: the closer, the flatter. The sum is then renormalised to the slope's length before
       the tilt (a billboard bends, never stretches), its height never rises (a vehicle presses
       grass down, never lifts it) and stays >= clearance / height (above the ground).
  (15-18) slope_i = (B_i - A_i) / |B_i - A_i|, off_i = slope_i - slope_i0 (slope_i0 the blade's
       rest direction), off = mean of off_i over all blades of the patch (all of them are
       simulated, so the mean runs over n_max, not only the K drawn), slope_b = slope_b0 + off
       (eq. 18 without the factor height_b, which the drawing applies).
  (19) the paper rebuilds blades from the billboard alone; we keep every blade's state while its
       patch is a billboard, so eq. 19 applies the change of the billboard since the patch left
       blade level, off = slope - slope_switch (the paper's slope_b - slope_b0 for a patch that
       was at rest when it switched), as the push on each blade's tip: its lean follows
       slope_i + off, its tip height scales by slope.z / slope_switch.z (never up; for blades
       at rest that is the paper's slope_i0 + off to within their rest lean, cos 0.15 = 0.989,
       and blades already lying on the ground cannot take more than their share), and the blade
       is laid straight along that unit direction with its length kept (eq. 13's rule), lodged
       there. With off = 0 the blades are left exactly as they were: nothing pops, and a
       trampled patch stays trampled across any number of switches.
The patch's flattened fraction f follows the same scale at billboard level:
1 - f' = (1 - f) * slope'.z / slope.z, i.e. f = 1 - slope.z for a patch that switched at rest,
and the blades' patch mean after eq. 19 matches the billboard's (no jump in the trampling map).
"""

import warp as wp

from grass_sim.kernels.deform import horizontal_dir
from grass_sim.kernels.geometry import patch_blade, segment_hits_obb

wp.set_module_options({'enable_backward': False})


@wp.func
def press_slope(s: wp.vec3, push: wp.vec3, z_min: float) -> wp.vec3:
    """Eq. 14's tilted slope: s + push renormalised to |s|, z never above s.z nor below z_min."""
    size = wp.length(s)
    t = s + push
    if wp.length(t) < 1.0e-9 or size < 1.0e-9:
        return s
    n = size * wp.normalize(t)
    z = wp.min(s[2], wp.max(n[2], wp.min(z_min, size)))
    h = horizontal_dir(n, push)
    return wp.sqrt(wp.max(size * size - z * z, 0.0)) * h + wp.vec3(0.0, 0.0, z)


@wp.kernel
def billboard_tilt(patch_list: wp.array(dtype=wp.int32), base: wp.array(dtype=wp.vec3),
                   height: wp.array(dtype=wp.float32), box_center: wp.array(dtype=wp.vec3),
                   box_axes: wp.array(dtype=wp.mat33), box_half: wp.array(dtype=wp.vec3),
                   box_count: int, gain: float, clearance: float,
                   slope: wp.array(dtype=wp.vec3), patch_flat: wp.array(dtype=wp.float32)):
    """Eq. 14 for the listed billboard patches against vehicle boxes in the map frame.

    Boxes are a centre, rows u v w and half extents [m] (a cut of the vehicle's OBB tree, placed
    by its pose). The patch's standing fraction 1 - flattened scales with slope.z, so a value
    the blades left at the switch carries on without a jump.
    """
    p = patch_list[wp.tid()]
    s = slope[p]
    h = height[p]
    a = base[p]
    tip = a + h * s
    mid = a + (0.5 * h) * s
    push = wp.vec3(0.0, 0.0, 0.0)
    hit = int(0)
    for j in range(box_count):
        if segment_hits_obb(a, tip, box_center[j], box_axes[j], box_half[j]):
            d = mid - box_center[j]
            dist = wp.max(wp.length(d), 1.0e-6)
            push += (gain * wp.length(box_half[j]) / (dist * dist)) * d
            hit = 1
    if hit == 0:
        return
    s_new = press_slope(s, push, clearance / wp.max(h, 1.0e-6))
    scale = wp.clamp(s_new[2] / wp.max(s[2], 1.0e-9), 0.0, 1.0)
    patch_flat[p] = wp.clamp(1.0 - (1.0 - patch_flat[p]) * scale, 0.0, 1.0)
    slope[p] = s_new


@wp.kernel
def blades_to_billboard(patch_list: wp.array(dtype=wp.int32), blades_per_patch: int,
                        nodes: wp.array2d(dtype=wp.vec3), segments: int,
                        rest_dir: wp.array(dtype=wp.vec3), slope: wp.array(dtype=wp.vec3),
                        slope_switch: wp.array(dtype=wp.vec3)):
    """Eqs. 15-18: each listed patch's billboard slope from its blades' mean tip offset."""
    p = patch_list[wp.tid()]
    off = wp.vec3(0.0, 0.0, 0.0)
    for i in range(blades_per_patch):
        b = p * blades_per_patch + i
        v = nodes[segments, b] - nodes[0, b]
        off += v / wp.max(wp.length(v), 1.0e-9) - rest_dir[b]
    s = wp.vec3(0.0, 0.0, 1.0) + off / float(blades_per_patch)
    slope[p] = s
    slope_switch[p] = s


@wp.kernel
def billboard_to_blades(patch_list: wp.array(dtype=wp.int32), start: int, blades_per_patch: int,
                        nodes: wp.array2d(dtype=wp.vec3), segments: int,
                        length: wp.array(dtype=wp.float32), lodge: wp.array(dtype=wp.vec3),
                        slope: wp.array(dtype=wp.vec3), slope_switch: wp.array(dtype=wp.vec3),
                        clearance: float):
    """Eq. 19: push the listed patches' blades by the billboard's offset since the switch.

    A blade whose patch's offset is zero is not touched. Otherwise its tip height scales by
    slope.z / slope_switch.z (never rises; tip >= clearance [m] unless already lower), it leans
    toward the horizontal part of slope_i + off, and it is laid straight along that unit
    direction d:
    V_k = A + k (L / n) d, with `lodge` taking d if d is lower (lodging never stands back up).
    """
    b = patch_blade(wp.tid() + start, patch_list, blades_per_patch)
    p = b // blades_per_patch
    off = slope[p] - slope_switch[p]
    if off[0] == 0.0 and off[1] == 0.0 and off[2] == 0.0:
        return
    root = nodes[0, b]
    v = nodes[segments, b] - root
    size = length[b]
    z_now = v[2] / size
    scale = wp.clamp(slope[p][2] / wp.max(slope_switch[p][2], 1.0e-9), 0.0, 1.0)
    z = wp.min(z_now, wp.max(z_now * scale, clearance / size))
    lean = horizontal_dir(v / wp.max(wp.length(v), 1.0e-9) + off, v)
    d = wp.sqrt(wp.max(1.0 - z * z, 0.0)) * lean + wp.vec3(0.0, 0.0, z)
    seg = size / float(segments)
    for k in range(1, segments + 1):
        nodes[k, b] = root + (float(k) * seg) * d
    if d[2] < lodge[b][2]:
        lodge[b] = d
