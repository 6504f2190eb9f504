"""Geometric predicates for the collision kernels (paper §3.2): @wp.func only."""

import warp as wp

from grass_sim.kernels.types import SLAB_EPS, TRIANGLE_TOL

wp.set_module_options({'enable_backward': False})

EPS = SLAB_EPS


@wp.func
def slab_hits(la: wp.vec3, lb: wp.vec3, half: wp.vec3) -> bool:
    """Does segment la-lb, given in box coordinates, meet the box [-half, half]?

    Cheap outcome first: both ends beyond the same face (miss) or an end inside (hit); only
    the remaining segments run the slab test, the same answer at a fraction of the divisions.
    """
    for i in range(3):
        if (la[i] > half[i] and lb[i] > half[i]) or (la[i] < -half[i] and lb[i] < -half[i]):
            return False
    if wp.abs(la[0]) <= half[0] and wp.abs(la[1]) <= half[1] and wp.abs(la[2]) <= half[2]:
        return True
    if wp.abs(lb[0]) <= half[0] and wp.abs(lb[1]) <= half[1] and wp.abs(lb[2]) <= half[2]:
        return True
    d = lb - la
    t0 = float(0.0)
    t1 = float(1.0)
    for i in range(3):
        if wp.abs(d[i]) < EPS:
            if wp.abs(la[i]) > half[i]:
                return False
        else:
            inv = 1.0 / d[i]
            ta = (-half[i] - la[i]) * inv
            tb = (half[i] - la[i]) * inv
            t0 = wp.max(t0, wp.min(ta, tb))
            t1 = wp.min(t1, wp.max(ta, tb))
            if t0 > t1:
                return False
    return True


@wp.func
def segment_hits_obb(a: wp.vec3, b: wp.vec3, center: wp.vec3, axes: wp.mat33,
                     half: wp.vec3) -> bool:
    """Slab test: does segment a-b meet the box (centre, rows u v w, half)? One frame for all."""
    return slab_hits(axes * (a - center), axes * (b - center), half)


@wp.func
def obb_face_normal(p: wp.vec3, center: wp.vec3, axes: wp.mat33, half: wp.vec3) -> wp.vec3:
    """Outward normal (vehicle frame) of the box face nearest to point p, relative to size."""
    q = axes * (p - center)
    best = int(0)
    best_r = float(-1.0)
    for i in range(3):
        r = wp.abs(q[i]) / wp.max(half[i], 1.0e-6)
        if r > best_r:
            best_r = r
            best = i
    s = wp.where(q[best] >= 0.0, 1.0, -1.0)
    row = wp.vec3(axes[best, 0], axes[best, 1], axes[best, 2])
    return s * row


@wp.func
def segment_hits_triangle(a: wp.vec3, b: wp.vec3, p0: wp.vec3, p1: wp.vec3,
                          p2: wp.vec3) -> bool:
    """Moller-Trumbore for a segment: does a-b cross triangle p0 p1 p2 (edges included)?"""
    d = b - a
    e1 = p1 - p0
    e2 = p2 - p0
    h = wp.cross(d, e2)
    det = wp.dot(e1, h)
    scale = wp.length(d) * wp.length(e1) * wp.length(e2) + EPS
    if wp.abs(det) <= 1.0e-12 * scale:
        return False
    inv = 1.0 / det
    s = a - p0
    u = wp.dot(s, h) * inv
    if u < -TRIANGLE_TOL or u > 1.0 + TRIANGLE_TOL:
        return False
    q = wp.cross(s, e1)
    v = wp.dot(d, q) * inv
    if v < -TRIANGLE_TOL or u + v > 1.0 + TRIANGLE_TOL:
        return False
    t = wp.dot(e2, q) * inv
    return t >= -TRIANGLE_TOL and t <= 1.0 + TRIANGLE_TOL


@wp.func
def patch_blade(tid: int, patch_list: wp.array(dtype=wp.int32), blades_per_patch: int) -> int:
    """Blade index of thread tid in a launch over the listed patches."""
    q = tid // blades_per_patch
    return patch_list[q] * blades_per_patch + (tid - q * blades_per_patch)


GATE_NONE = wp.constant(0)
GATE_MASK = wp.constant(1)
GATE_COUNT = wp.constant(2)
"""`use_gate` modes of the per-blade kernels: every listed blade; only blades whose patch has
gate[patch] != 0; only the first gate[0] listed patches (a list built on the device)."""


@wp.func
def gated_blade(i: int, patch_list: wp.array(dtype=wp.int32), blades_per_patch: int,
                gate: wp.array(dtype=wp.int32), use_gate: int) -> int:
    """Blade index of launch index i over the listed patches, or -1 where the gate skips it.

    With GATE_COUNT the launch covers a list's capacity and indices past its device-side length
    gate[0] (patches) are idle, so a captured graph launches fixed dimensions over lists whose
    lengths change every step.
    """
    if use_gate == GATE_COUNT:
        if i >= gate[0] * blades_per_patch:
            return -1
    b = patch_blade(i, patch_list, blades_per_patch)
    if use_gate == GATE_MASK:
        if gate[b // blades_per_patch] == 0:
            return -1
    return b
