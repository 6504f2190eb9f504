"""Deformation of polygon blades (paper §3.3.2, eqs. 10-13), spring-back and lodging.

Blades reached this step (gen >= 0) bend under their force:
  (10) base = ((F . n_hat) / num) * n_hat, n_hat the unit vector perpendicular to the root-tip
       axis AB in the plane of AB and F. Our reading for an axial force (a vehicle face pressing
       down the blade's length, where F . n_hat vanishes): a compressive axial part buckles the
       blade, so its magnitude is added along n_hat, and n_hat falls back to the direction of
       travel of the vehicle that hit it. The offset is scaled by
       (bend_gain + catch-up) / stiffness [s]: a fixed bend per contact step, less the part of
       it that catches up with the vehicle's advance over a step shorter than `types.MAX_STEP`
       (`types.CATCH_UP`), so the bend follows the vehicle's geometry, not the step count.
  (11-12) vertex k (top of segment k) moves by P(s) * base with s = k / n and the cubic weight
       P(s) = m s^3 / 6 + a s^2 + b s + c (constants are parameters).
  (13) length preservation from the root up:
       V'_k = V'_{k-1} + L * normalize(V_k + off_k - V'_{k-1}).
Every other blade of the listed patches springs back toward its lodged rest pose (a straight
blade along `lodge`) by the factor alpha = 1 - exp(-dt / tau), with the same length-preserving
walk. A directly hit blade whose pass is past the yield severity is lodged (`lodge` set from the
lodged angle, at most `plasticity` of its tilt) and damaged, and a damaged blade bends more
(stiffness x (1 - stiffness_loss D)): `kernels.recovery`, constants in `core.recovery`.
No vertex goes below `clearance`. A blade left with a point inside a vehicle mesh is pressed
down to the ground (`penetration.press_out`); it lodges by the same rule (only a direct hit
lodges: one pressed without a hit is elastic only).
"""

import warp as wp

from grass_sim.kernels.collide import control_to_vehicle
from grass_sim.kernels.geometry import GATE_COUNT, GATE_MASK, gated_blade
from grass_sim.kernels.penetration import (
    near_box,
    press_out,
    segment_inside,
    VehicleFloors,
    winding_below,
)
from grass_sim.kernels.recovery import (
    damaged_stiffness,
    lodge_after_contact,
    RecoveryParams,
    SlowBlades,
)
from grass_sim.kernels.types import (
    BladeContacts,
    COL_ACTIVE,
    PRESS_SLACK,
    SCALAR_BEND,
    SCALAR_SPRING,
    SCALAR_TIME,
)

wp.set_module_options({'enable_backward': False})


@wp.func
def horizontal_dir(v: wp.vec3, fallback: wp.vec3) -> wp.vec3:
    """Unit horizontal part of v, else of fallback, else +x."""
    h = wp.vec3(v[0], v[1], 0.0)
    if wp.length(h) > 1.0e-6:
        return wp.normalize(h)
    h = wp.vec3(fallback[0], fallback[1], 0.0)
    if wp.length(h) > 1.0e-6:
        return wp.normalize(h)
    return wp.vec3(1.0, 0.0, 0.0)


@wp.func
def place_vertex(prev: wp.vec3, target: wp.vec3, seg: float, clearance: float,
                 fallback: wp.vec3) -> wp.vec3:
    """Eq. 13 step: the vertex at distance seg from prev toward target, kept above clearance."""
    d = target - prev
    n = wp.length(d)
    if n < 1.0e-9:
        d = wp.vec3(0.0, 0.0, 1.0)
        n = 1.0
    v = prev + seg * (d / n)        # wp.normalize(d), without taking the length twice
    if v[2] < clearance:
        dz = clearance - prev[2]
        h = horizontal_dir(d, fallback)
        if dz * dz < seg * seg:
            v = prev + wp.sqrt(seg * seg - dz * dz) * h + wp.vec3(0.0, 0.0, dz)
        else:
            v = prev + seg * h
            v = wp.vec3(v[0], v[1], wp.max(v[2], clearance))
    return v


@wp.func
def spring_enters(nodes: wp.array2d(dtype=wp.vec3), b: int, segments: int, rest: wp.vec3,
                  seg: float, alpha: float, clearance: float, travel: wp.vec3,
                  vehicle_count: int, mesh_ids: wp.array(dtype=wp.uint64),
                  control: wp.array2d(dtype=wp.float32), lo: wp.array(dtype=wp.vec3),
                  hi: wp.array(dtype=wp.vec3), margin: float) -> bool:
    """Would this step's spring-back (the walk of `deform_blades`, not written) carry blade b
    into a vehicle mesh above the clearance plane (`kernels.penetration`)? Map frame [m]."""
    plane = clearance + PRESS_SLACK
    root = nodes[0, b]
    for i in range(vehicle_count):
        if control[i, COL_ACTIVE] == 0.0:
            continue
        xf = control_to_vehicle(control, i)
        a = wp.transform_point(xf, root)
        bl = lo[i]
        bh = hi[i]
        if not near_box(a, bl, bh, margin):
            continue
        mesh = mesh_ids[i]
        w = winding_below(mesh, a, bl[2])
        prev = root
        for k in range(1, segments + 1):
            v = nodes[k, b]
            v = place_vertex(prev, v + alpha * (root + (float(k) * seg) * rest - v), seg,
                             clearance, travel)
            c = wp.transform_point(xf, v)
            r = segment_inside(mesh, a, c, w, prev[2], v[2], plane)
            if r[0] != 0:
                return True
            w = r[1]
            a = c
            prev = v
    return False


@wp.func
def bend_base(a: wp.vec3, tip: wp.vec3, f: wp.vec3, count: int, travel: wp.vec3,
              scale: float) -> wp.vec3:
    """Eq. 10 base offset [m] for force f on blade root a, tip `tip`, `count` hit segments."""
    t = wp.normalize(tip - a)
    axial = wp.dot(f, t)
    perp = f - axial * t
    mag = wp.length(perp)
    n_hat = wp.vec3(0.0, 0.0, 0.0)
    if mag > 1.0e-6:
        n_hat = perp / mag
    if axial < 0.0:
        if mag <= 1.0e-6:
            w = horizontal_dir(travel, wp.vec3(1.0, 0.0, 0.0))
            w = w - wp.dot(w, t) * t
            if wp.length(w) > 1.0e-6:
                n_hat = wp.normalize(w)
        mag = mag - axial
    return (mag / float(wp.max(count, 1))) * scale * n_hat


@wp.kernel
def deform_blades(patch_list: wp.array(dtype=wp.int32), start: int, blades_per_patch: int,
                  nodes: wp.array2d(dtype=wp.vec3), segments: int,
                  length: wp.array(dtype=wp.float32), rest_dir: wp.array(dtype=wp.vec3),
                  stiffness: wp.array(dtype=wp.float32), contacts: BladeContacts,
                  lodge: wp.array(dtype=wp.vec3),
                  bend_gain: float, wm: float, wa: float, wb: float, wc: float,
                  step_scalars: wp.array(dtype=wp.float32),
                  plasticity: float, clearance: float, exact: int, vehicle_count: int,
                  mesh_ids: wp.array(dtype=wp.uint64), control: wp.array2d(dtype=wp.float32),
                  mesh_lo: wp.array(dtype=wp.vec3), mesh_hi: wp.array(dtype=wp.vec3),
                  floors: VehicleFloors,
                  near_margin: float, settle_eps: float, moving: wp.array(dtype=wp.int32),
                  gate: wp.array(dtype=wp.int32), use_gate: int, slow: SlowBlades,
                  prof: RecoveryParams, vehicle_load: wp.array(dtype=wp.vec3),
                  hit_count: wp.array(dtype=wp.int32), blade_area: float, per_patch: int):
    """Bend reached blades (eqs. 10-13), spring the others back, update lodging.

    Reached blades leave with gen = -1 (unreached again), so the next step starts clean.

    A blade in contact under zero force (hit by a vehicle standing still: EqF = |V| EqN = 0,
    eq. 7) is held: eq. 10 moves it by nothing, so it keeps its pose and lodging to the bit
    (not re-projected by eq. 13 each step).

    Every blade bent (reached) is then pressed out of the vehicle meshes (`press_out`: a blade
    with no point inside is left as it is, to the bit); one pressed lodges by the recovery rule
    of a reached blade (`lodge_after_contact`: a direct hit past the yield lodges, a propagated
    or unreached one is elastic only). A held blade is not (a vehicle standing still moves no
    grass, eq. 7; grass under a vehicle that has never moved stays as it was until the vehicle
    moves). At `exact` a blade springing
    back stays where it is (its patch kept active) if this step's spring-back would carry it
    into a vehicle (`spring_enters`). At numeric precisions it is not tested (that would cost
    a walk and a ray per segment for every springing blade near a vehicle: about 3x the default
    scene's step, measured): one that rises into a vehicle is inside a terminal box, so it is
    hit and pressed the next step, or held there by a vehicle standing still (a step's rise
    under a track is a few millimetres, measured 1-3 mm). At `exact` a settled
    blade near a vehicle is tested too: there a blade wholly inside a mesh meets no triangle, so
    it is not hit (at numeric precisions it is inside a terminal box, so it is hit).
    near_margin [m]: a blade whose root is further outside a vehicle's mesh box cannot reach
    the mesh.

    A blade springing back whose tip is within settle_eps [m] of its lodged rest pose snaps onto
    it. Every blade whose pose changed marks its patch as moving (`moving[patch] = 1`): a patch
    left unmarked is exactly as it was, and stays so until something touches it.

    per_patch != 0: a thread per listed patch (launch index = listed patch, gated per patch as
    `geometry.gated_blade` gates its blades), looping over its blades (CPU: a Warp CPU thread
    copies every argument of this kernel, about 2 KB, before its first blade, several times
    the work of a settled blade, and the patch of each blade costs an integer division);
    0: a thread per blade (GPU). Every blade's result is its own, so both give the same bits.
    """
    first = int(0)
    lanes = int(1)
    patch = int(0)
    if per_patch != 0:
        q = wp.tid() + start
        if use_gate == GATE_COUNT:
            if q >= gate[0]:
                return
        patch = patch_list[q]
        if use_gate == GATE_MASK:
            if gate[patch] == 0:
                return
        first = patch * blades_per_patch
        lanes = blades_per_patch
    else:
        first = gated_blade(wp.tid() + start, patch_list, blades_per_patch, gate, use_gate)
        if first < 0:
            return
        patch = first // blades_per_patch
    for b in range(first, first + lanes):
        alpha = step_scalars[SCALAR_SPRING]
        root = nodes[0, b]
        g0 = contacts.gen[b]
        reached = g0 >= 0
        rest = lodge[b]
        seg = length[b] / float(segments)
        travel = contacts.travel_dir[b]
        if reached:
            contacts.gen[b] = -1    # the contact ends with this step: no generation leaks on
            if g0 == 0 and exact == 0:
                if wp.length_sq(contacts.force[b]) == 0.0:
                    continue  # held by a vehicle standing still
        if not reached:
            if nodes[segments, b] == root + (float(segments) * seg) * rest:
                # Settled on its lodged pose: the common case in an active patch.
                if exact != 0:
                    if press_out(nodes, b, segments, seg, clearance, travel, vehicle_count,
                                 mesh_ids, control, mesh_lo, mesh_hi, near_margin, floors) != 0:
                        # Pressed without a hit: elastic only (`lodge_after_contact`), its rest
                        # pose unchanged; `spring_enters` holds it while the vehicle is there.
                        moving[patch] = 1
                continue
        if not reached and exact != 0:
            if spring_enters(nodes, b, segments, rest, seg, alpha, clearance, travel,
                             vehicle_count, mesh_ids, control, mesh_lo, mesh_hi, near_margin):
                # Held down where it lies: springing back would carry it into a vehicle (under a
                # standing vehicle a pressed blade would otherwise rise and be pressed again). Its
                # patch stays active, so it springs back once the vehicle has gone.
                moving[patch] = 1
                continue
        base = wp.vec3(0.0, 0.0, 0.0)
        if reached:
            # A fixed bend per contact step, its catch-up part scaled to this step's advance
            # (`types.CATCH_UP`): the vehicle's geometry, not the step count, sets the bend.
            gain = wp.max(bend_gain + step_scalars[SCALAR_BEND], 0.0)
            base = bend_base(root, nodes[segments, b], contacts.force[b], contacts.num[b], travel,
                             gain / (stiffness[b] * damaged_stiffness(
                                 b, slow, prof, step_scalars[SCALAR_TIME])))
        prev = root
        for k in range(1, segments + 1):
            v = nodes[k, b]
            target = v
            if reached:
                s = float(k) / float(segments)
                target = v + (wm * s * s * s / 6.0 + wa * s * s + wb * s + wc) * base
            else:
                target = v + alpha * (root + (float(k) * seg) * rest - v)
            v = place_vertex(prev, target, seg, clearance, travel)
            nodes[k, b] = v
            prev = v
        flat = int(0)
        if reached:
            flat = press_out(nodes, b, segments, seg, clearance, travel, vehicle_count, mesh_ids,
                             control, mesh_lo, mesh_hi, near_margin, floors)
        if reached or flat != 0:
            # Lodging past the yield, per-pass severity, damage (`kernels.recovery`), from the
            # blade's tip direction after the press-out.
            lodge[b] = lodge_after_contact(b, g0, wp.normalize(nodes[segments, b] - root),
                                           rest_dir[b], rest, plasticity, contacts, slow, prof,
                                           step_scalars[SCALAR_TIME], control, vehicle_load,
                                           hit_count, blade_area, patch)
            moving[patch] = 1
        else:
            if wp.length(prev - (root + (float(segments) * seg) * rest)) < settle_eps:
                for k in range(1, segments + 1):
                    nodes[k, b] = root + (float(k) * seg) * rest
            moving[patch] = 1


@wp.kernel
def reset_blades(root: wp.array(dtype=wp.vec3), length: wp.array(dtype=wp.float32),
                 rest_dir: wp.array(dtype=wp.vec3), segments: int,
                 nodes: wp.array2d(dtype=wp.vec3), lodge: wp.array(dtype=wp.vec3),
                 gen: wp.array(dtype=wp.int32), force: wp.array(dtype=wp.vec3),
                 num: wp.array(dtype=wp.int32)):
    """Put every blade upright at its rest pose, with no lodging and no contact."""
    b = wp.tid()
    seg = length[b] / float(segments)
    for k in range(segments + 1):
        nodes[k, b] = root[b] + (float(k) * seg) * rest_dir[b]
    lodge[b] = rest_dir[b]
    gen[b] = -1
    force[b] = wp.vec3(0.0, 0.0, 0.0)
    num[b] = 0
