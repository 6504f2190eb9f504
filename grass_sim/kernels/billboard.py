"""Billboard tussocks (paper §3.3.2 (2), eq. 14) and the state transfers of §3.3.3 (eqs. 15-19).

A billboard-level patch is drawn as one tussock with a slope vector `slope` per patch, in units
of the patch's mean rest height (rest (0, 0, 1), slope.z = tip height over rest height). It is
simulated through its **tufts**: a T x T grid of straight skeleton lines per patch (tuft t of
patch p is p * T^2 + ty * T + tx), one for the blades planted in each sub-square of the patch,
standing on their mean root (map frame, z = 0), as long as their mean rest tip height [m],
with a unit direction `tuft_dir` and a lodged rest direction `tuft_lodge`.
A tuft is a straight one-segment stand-in for its blades, and it follows the blades' rules:

  (14) contact. The paper tests the billboard's skeleton line against the vehicle's OBB and
       tilts it by D_hat * R / |D|, which flattens whatever the root box covers (the strip
       between a tank's tracks too). Here each tuft's line is tested exactly as a blade's
       segment is (`collide.descend_tree` down the vehicle's OBB tree to the solver's
       precision, or the mesh itself at `exact`), so a billboard is flattened only where the
       blades would be touched; the line meets the vehicle sheared by its blades' mean rest
       lean in proportion to its height (`tuft_tip`: an upright tuft of one blade lies along
       that blade at rest). A tuft that meets the vehicle is treated as a hit blade of one
       segment is (`deform.deform_blades`, `penetration.press_out`): bent by eq. 7's contact
       force (the speed of the contact point, `collide.contact_motion`) by eqs. 10-12 (tip
       weight P(1), offset scale bend_gain over its blades' mean stiffness, damage's loss
       included), never lifted; laid down to the ground clearance along its lean if it is then
       inside a vehicle's mesh (as a blade pressed out from its root); else, if it still meets
       the vehicle, pressed along its lean to the highest tip height at which it clears it
       (bisection, never below the ground clearance).
  Force propagation (§3.3.1) over the tuft grid (`push_tufts`): a reached tuft bends
       elastically as a propagated blade does.
  Spring-back and lodging, as `deform.deform_blades` does for blades with the same
       SolverConfig `spring_tau`, `plasticity` and recovery profile: only a tuft the vehicle
       pressed itself loads its blades (one the spread force reached is elastic, as a blade
       reached by propagation is). Its severity is a directly hit blade's
       (`recovery.contact_severity`: ground pressure m g / max(hit tufts x tuft area, floor
       area), the contact point's speed and slip), and each of its blades takes that step of
       the pass as a direct hit (`recovery.lodge_pass`, the blades' own slow state: contact
       time, pass count and peak, damage, lodged angle; their tip direction the one eq. 19
       would lay them along, `follow_dir`): past the yield a blade lodges to theta =
       min(lodge_max, plasticity x its tilt, theta_1 n^beta) toward its tip and is damaged
       (multipass included), below it only its contact is recorded. So `damage_map`,
       `track_age_map` and the pass counts see a billboard-level track as a blade-level one.
       The tuft's lodge is then its blades' (eqs. 15-17 below), and so is its re-erection:
       `recovery.recover_patches` raises the blades' lodges by the closed-form curve (onset
       delay, rise rate, broken blades stay down) whatever their patch's level, and
       `sync_tuft_lodges` hands the tufts their blades' lodges again (`lod_stage.
       sync_recovery`, at the solver's recovery interval and after every time warp). The
       blades already carry every lodge change, so lodge_switch follows tuft_lodge (eq. 19
       has no lodge change left to hand them). A tuft not in contact springs back toward its
       lodge by alpha = 1 - exp(-dt / spring_tau): its height dir.z and its horizontal lean
       each go alpha of the way (its length kept, as eq. 13 keeps a blade's), and it snaps
       onto the lodge within settle_eps [m]. A patch at billboard level keeps its blades'
       poses (nodes) as they were when it left blade level; only their lodges and slow state
       change.
  (15-18) blades -> billboard, per tuft: the tuft's tip height ratio is the mean of its blades'
       tip height / rest tip height (so the weighted mean over the tufts, weight = the tuft's
       share of the patch's blades, is the patch's flattened fraction exactly as the trampling
       map defines it: no jump), its lean the mean of the blades' offsets off_i = slope_i -
       slope_i0 (eq. 16); its lodge the same means of the blades' lodging directions. The drawn
       slope is eq. 18's slope_b0 + off with off the weighted mean tuft offset (= the weighted
       mean of the tufts' directions), without the factor height_b, which the drawing applies.
  (19) billboard -> blades: we keep every blade's state while its patch is a billboard, so eq. 19
       applies each tuft's change since the patch left blade level (the tuft's direction and
       lodge at the switch are kept): off = dir - dir_switch pushes each of its blades' tips,
       the blades' tip heights scale by dir.z / dir_switch.z (their mean then matches the tuft's)
       and their lodges by lodge.z / lodge_switch.z (never up; 1 since the blades carry their
       own lodging, see above), and each blade is laid straight
       along its new direction with its length kept and every vertex at or above the ground
       clearance (eq. 13's walk, `deform.place_vertex`); where the tuft has settled on its lodge,
       its blades are laid exactly on their lodged rest pose instead (settled, as
       `deform.deform_blades` leaves them), unless that would put a vertex under the ground
       clearance. A tuft unchanged since the switch leaves
       its blades exactly as they were: nothing pops, and a trampled patch stays trampled
       across any number of switches.
"""

import warp as wp

from grass_sim.kernels.collide import contact_motion, control_to_vehicle, descend_tree, exact_hits
from grass_sim.kernels.deform import bend_base, horizontal_dir, place_vertex
from grass_sim.kernels.penetration import first_inside, VehicleFloors
from grass_sim.kernels.recovery import (
    damaged_stiffness,
    GRAVITY,
    lodge_pass,
    RecoveryParams,
    SlowBlades,
)
from grass_sim.kernels.resident import resident_patch
from grass_sim.kernels.trampling import blade_flattened
from grass_sim.kernels.types import (
    COL_ACTIVE,
    COL_ROTATION,
    ObbTreeArrays,
    SCALAR_SPRING,
    SCALAR_TIME,
)

wp.set_module_options({'enable_backward': False})

PRESS_STEPS = wp.constant(10)
"""Bisection steps of a pressed tuft's tip height: the height is found to 2^-10 of its range."""


@wp.func
def laid(z: float, lean: wp.vec3) -> wp.vec3:
    """Unit direction with vertical component z leaning along horizontal unit `lean`."""
    return wp.sqrt(wp.max(1.0 - z * z, 0.0)) * lean + wp.vec3(0.0, 0.0, z)


@wp.func
def slot_lo(k: int, side: int, per_edge: int) -> int:
    """First planting slot (along one axis of a patch) of tuft column or row k: the slots l
    with l * per_edge // side == k are [slot_lo(k), slot_lo(k + 1))."""
    return (k * side + per_edge - 1) // per_edge


@wp.func
def follow_dir(v: wp.vec3, size: float, rest_z: float, lodge_z: float, tuft: wp.vec3,
               switch: wp.vec3, clearance: float) -> wp.vec3:
    """Eq. 19: the unit direction of a blade of length size [m], tip offset v [m] from its root
    and rest tip height rest_z [m] (lodged rest direction's height lodge_z) once it follows its
    tuft's change from direction `switch` to `tuft`: its tip height ratio scaled by the tuft's
    (no higher than its lodged rest pose when rising), its lean pushed by the tuft's change,
    its tip at or above the ground clearance [m]."""
    r = 1.0 - blade_flattened(v[2], rest_z)
    k = tuft[2] / wp.max(switch[2], 1.0e-9)
    r_new = wp.clamp(r * k, 0.0, 1.0)
    if k > 1.0:
        r_new = wp.min(r_new, wp.max(r, lodge_z * size / rest_z))
    z = wp.clamp(r_new * rest_z / size, clearance / size, 1.0)
    return laid(z, horizontal_dir(v / wp.max(wp.length(v), 1.0e-9) + (tuft - switch), v))


@wp.func
def tuft_tip(a: wp.vec3, size: float, d: wp.vec3, shear: wp.vec3) -> wp.vec3:
    """Where tuft (base a [m], length size [m], direction d) meets a vehicle: its tip with its
    blades' mean rest lean as a shear (`shear` = the mean of rest_dir's horizontal part over
    its height, z = 0) in proportion to its height, so that an upright tuft of one blade lies
    exactly along that blade at rest and a pressed tuft along the ground."""
    return a + size * (d + d[2] * shear)


@wp.func
def tuft_contact(nodes: wp.array2d(dtype=wp.vec3), t: int,
                 control: wp.array2d(dtype=wp.float32), vehicle: int, tree: ObbTreeArrays,
                 exact: int, eqn_min: float) -> wp.vec4:
    """Tuft t's line (nodes[0, t] -> nodes[1, t]) against the vehicle, as a blade segment's
    collision tests it (`collide.collide_blade`): (sum of the hit normals, hit count)."""
    a = nodes[0, t]
    b = nodes[1, t]
    lo = wp.min(a, b)
    hi = wp.max(a, b)
    if lo[0] > tree.hi[0][0] or lo[1] > tree.hi[0][1] or lo[2] > tree.hi[0][2] \
            or hi[0] < tree.lo[0][0] or hi[1] < tree.lo[0][1] or hi[2] < tree.lo[0][2]:
        return wp.vec4(0.0, 0.0, 0.0, 0.0)
    if exact != 0:
        w2v = control_to_vehicle(control, vehicle)
        return exact_hits(nodes, t, 1, w2v, wp.quat_inverse(w2v.q), tree.mesh)
    return descend_tree(nodes, t, 1, lo, hi, tree, eqn_min)


@wp.func
def tuft_stiffness(r: int, j: int, blades_per_patch: int, side: int, per_edge: int,
                   stiffness: wp.array(dtype=wp.float32), slow: SlowBlades,
                   prof: RecoveryParams, now: float) -> float:
    """Mean stiffness of tuft j's blades in resident patch r at time now [s], damage's loss
    included (`recovery.damaged_stiffness`); 1 for a tuft without blades."""
    tx = j % per_edge
    ty = j // per_edge
    total = float(0.0)
    count = int(0)
    for ly in range(slot_lo(ty, side, per_edge), slot_lo(ty + 1, side, per_edge)):
        for lx in range(slot_lo(tx, side, per_edge), slot_lo(tx + 1, side, per_edge)):
            b = r * blades_per_patch + ly * side + lx
            total += stiffness[b] * damaged_stiffness(b, slow, prof, now)
            count += 1
    if count == 0:
        return 1.0
    return total / float(count)


@wp.kernel
def press_tufts(patch_list: wp.array(dtype=wp.int32), store_list: wp.array(dtype=wp.int32),
                tufts: int, blades_per_patch: int, side: int,
                tuft_len: wp.array(dtype=wp.float32), tuft_dir: wp.array(dtype=wp.vec3),
                tuft_shear: wp.array(dtype=wp.vec3),
                nodes: wp.array2d(dtype=wp.vec3), control: wp.array2d(dtype=wp.float32),
                vehicle: int, tree: ObbTreeArrays, exact: int, eqn_min: float,
                clearance: float, hit: wp.array(dtype=wp.int32),
                tuft_force: wp.array(dtype=wp.vec3), prof: RecoveryParams,
                vehicle_load: wp.array(dtype=wp.vec3), tuft_vehicle: wp.array(dtype=wp.int32),
                tuft_load: wp.array(dtype=wp.vec2), hit_count: wp.array(dtype=wp.int32),
                bend_gain: float, tip_weight: float, stiffness: wp.array(dtype=wp.float32),
                slow: SlowBlades, now: float, vehicle_count: int,
                mesh_ids: wp.array(dtype=wp.uint64), mesh_lo: wp.array(dtype=wp.vec3),
                mesh_hi: wp.array(dtype=wp.vec3), near_margin: float, floors: VehicleFloors):
    """Eq. 14 as a blade's contact (module docstring): the listed patches' tufts against one
    vehicle (placed tree, map frame); a tuft that meets it is bent by the contact force as a
    blade's tip is (eq. 10-12: offset scale bend_gain [s] over its blades' mean stiffness,
    damage's loss included, tip weight P(1)), then pressed down until it clears the vehicle,
    and marked `hit`. nodes[0, t] holds tuft t's base [m]; nodes[1, t] is scratch (its tip
    where it meets the vehicle, `tuft_tip` with the tuft's `tuft_shear`).
    patch_list holds grid patches (the tufts' index), store_list their resident patches (the
    blades'); now [s] is the time at the end of the step.

    For the lodging (`settle_tufts`) a pressed tuft records the vehicle (`tuft_vehicle`),
    (its severity per unit ground pressure [1/Pa], |sin slip angle|) (`tuft_load`: the speed
    and slip terms of `recovery.contact_severity` at its contact point), and counts into
    hit_count[vehicle]."""
    q = wp.tid()
    j = q % tufts
    t = patch_list[q // tufts] * tufts + j
    if control[vehicle, COL_ACTIVE] == 0.0:
        return
    size = tuft_len[t]
    a = nodes[0, t]
    d = tuft_dir[t]
    shear = tuft_shear[t]
    nodes[1, t] = tuft_tip(a, size, d, shear)
    r = tuft_contact(nodes, t, control, vehicle, tree, exact, eqn_min)
    if r[3] == 0.0:
        return
    # eq. 7's force, as `collide.collide_blade` gives a blade (never lifting)
    n = wp.vec3(r[0], r[1], r[2]) / r[3]
    n = wp.vec3(n[0], n[1], wp.min(n[2], 0.0))
    # with the speed and direction of the contact point (v + w x r, `collide.contact_motion`),
    # taken at the tuft's middle
    motion = contact_motion(control, vehicle, a + (0.5 * size) * d)
    f = motion[3] * n
    tuft_force[t] = tuft_force[t] + f
    travel = wp.vec3(motion[0], motion[1], 0.0)
    # the blade's n_hat (eq. 10): the contact normal's part across the tuft, else its lean,
    # else the direction of travel
    perp = n - wp.dot(n, d) * d
    lean = horizontal_dir(d, travel)
    if wp.length(perp) > 1.0e-6:
        lean = horizontal_dir(perp, lean)
    # A hit blade's bend this step (`deform.deform_blades`: its tip moves by P(1) times eq.
    # 10's base offset, its length kept, never under the clearance), never lifting; a blade
    # still inside the vehicle after it is pressed out (the bisection below).
    tip = a + size * d
    k_stiff = tuft_stiffness(store_list[q // tufts], j,
                             blades_per_patch, side, int(wp.round(wp.sqrt(float(tufts)))),
                             stiffness, slow, prof, now)
    base = bend_base(a, tip, f, int(r[3]), travel, bend_gain / k_stiff)
    bent = place_vertex(a, tip + tip_weight * base, size, clearance, travel) - a
    if wp.length(bent) > 1.0e-9:
        lean = horizontal_dir(bent, lean)
        d = laid(wp.min(bent[2] / wp.length(bent), d[2]), lean)
    z_lo = wp.min(clearance / wp.max(size, 1.0e-6), d[2])
    z_hi = d[2]
    nodes[1, t] = tuft_tip(a, size, d, shear)
    if first_inside(nodes, t, 1, clearance, vehicle_count, mesh_ids, control, mesh_lo, mesh_hi,
                    near_margin, floors) != 0:
        # inside a vehicle's mesh: laid down along its lean to the ground clearance, as
        # `penetration.press_out` lays a blade down from the root
        d = laid(wp.min(clearance / wp.max(size, 1.0e-6), d[2]), lean)
    elif tuft_contact(nodes, t, control, vehicle, tree, exact, eqn_min)[3] > 0.0:
        for _ in range(PRESS_STEPS):
            z = 0.5 * (z_lo + z_hi)
            nodes[1, t] = tuft_tip(a, size, laid(z, lean), shear)
            if tuft_contact(nodes, t, control, vehicle, tree, exact, eqn_min)[3] > 0.0:
                z_hi = z
            else:
                z_lo = z
        d = laid(z_lo, lean)
    tuft_dir[t] = d
    hit[t] = 1
    # the severity's speed and slip terms, as `recovery.contact_severity` takes them for a blade
    load = vehicle_load[vehicle]
    gain = prof.speed_gain_wheeled
    if load[1] != 0.0:
        gain = prof.speed_gain_tracked
    u = motion[3] / prof.speed_ref
    heading = wp.vec3(control[vehicle, COL_ROTATION + 0], control[vehicle, COL_ROTATION + 3], 0.0)
    slip = float(0.0)
    if wp.length(heading) > 1.0e-6 and wp.length(travel) > 1.0e-6:
        slip = wp.abs(wp.cross(wp.normalize(heading), wp.normalize(travel))[2])
    tuft_vehicle[t] = vehicle
    tuft_load[t] = wp.vec2((1.0 + gain * u * u) * (1.0 + prof.slip_gain * slip)
                           / prof.pressure_ref, slip)
    wp.atomic_add(hit_count, vehicle, 1)


@wp.func
def tuft_lodge_of(r: int, j: int, blades_per_patch: int, side: int, per_edge: int,
                  rest_dir: wp.array(dtype=wp.vec3), lodge: wp.array(dtype=wp.vec3),
                  fallback: wp.vec3) -> wp.vec3:
    """Eq. 15-17's lodge of tuft j of resident patch r from its blades' lodging directions:
    height ratio the mean of lodge.z / rest_dir.z, lean the mean of lodge - rest_dir (else
    `fallback`'s lean); up for a tuft without blades."""
    tx = j % per_edge
    ty = j // per_edge
    zl = float(0.0)
    off_l = wp.vec3(0.0, 0.0, 0.0)
    count = int(0)
    for ly in range(slot_lo(ty, side, per_edge), slot_lo(ty + 1, side, per_edge)):
        for lx in range(slot_lo(tx, side, per_edge), slot_lo(tx + 1, side, per_edge)):
            b = r * blades_per_patch + ly * side + lx
            zl += wp.clamp(lodge[b][2] / wp.max(rest_dir[b][2], 1.0e-6), 0.0, 1.0)
            off_l += lodge[b] - rest_dir[b]
            count += 1
    if count == 0:
        return wp.vec3(0.0, 0.0, 1.0)
    return laid(zl / float(count), horizontal_dir(off_l, fallback))


# A listed patch of -1 is a slot past the length of a list built on the device (the level of
# detail stage of the resident step, `grass_sim.core.lod_device`, launches over the lists'
# capacity): `settle_tufts`, `blades_to_tufts`, `tufts_to_blades` and `tuft_slopes` idle there.


@wp.kernel
def settle_tufts(patch_list: wp.array(dtype=wp.int32), store_list: wp.array(dtype=wp.int32),
                 tufts: int, blades_per_patch: int, side: int,
                 tuft_len: wp.array(dtype=wp.float32), weight: wp.array(dtype=wp.float32),
                 tuft_dir: wp.array(dtype=wp.vec3), tuft_lodge: wp.array(dtype=wp.vec3),
                 lodge_switch: wp.array(dtype=wp.vec3),
                 hit: wp.array(dtype=wp.int32), tuft_force: wp.array(dtype=wp.vec3),
                 alpha: float, plasticity: float,
                 settle_eps: float, slope: wp.array(dtype=wp.vec3),
                 patch_flat: wp.array(dtype=wp.float32), moving: wp.array(dtype=wp.int32),
                 prof: RecoveryParams, vehicle_load: wp.array(dtype=wp.vec3),
                 tuft_vehicle: wp.array(dtype=wp.int32), tuft_load: wp.array(dtype=wp.vec2),
                 hit_count: wp.array(dtype=wp.int32), tuft_area: float,
                 rest_dir: wp.array(dtype=wp.vec3), lodge: wp.array(dtype=wp.vec3),
                 slow: SlowBlades, now: float, nodes: wp.array2d(dtype=wp.vec3), segments: int,
                 length: wp.array(dtype=wp.float32), rest_tip_z: wp.array(dtype=wp.float32),
                 dir_switch: wp.array(dtype=wp.vec3), clearance: float,
                 step_scalars: wp.array(dtype=wp.float32), use_scalars: int):
    """Lodging of pressed tufts, spring-back of the others (module docstring), then the patch's
    drawn slope (eq. 18) and flattened fraction (weighted mean of 1 - dir.z); one thread per
    listed patch p (grid patch index; store_list holds its resident patch, where its
    flattened fraction is written and whose blades' slow state a pressed tuft's blades take).
    moving[p] = 1 where a tuft of p changed, else 0.

    tuft_area [m^2]: ground area of one tuft (its share of the patch); the pressure of vehicle
    v is m g / max(hit_count[v] tuft_area, floor area), as a blade's
    (`recovery.contact_severity`). now [s]: the time at the end of the step on the slow
    model's clock (since the state's clock origin). use_scalars != 0: alpha and now are read
    from the solver's step scalars instead (`types.SCALAR_SPRING`, `SCALAR_TIME`: the same
    float32 values), so that a captured CUDA graph takes each step's (`lod_device`)."""
    p = patch_list[wp.tid()]
    if p < 0:                   # past the length of a device-built list (`lod_device`)
        return
    if use_scalars != 0:
        alpha = step_scalars[SCALAR_SPRING]
        now = step_scalars[SCALAR_TIME]
    r = store_list[wp.tid()]
    per_edge = int(wp.round(wp.sqrt(float(tufts))))
    changed = int(0)
    s = wp.vec3(0.0, 0.0, 0.0)
    flat = float(0.0)
    for j in range(tufts):
        t = p * tufts + j
        d = tuft_dir[t]
        rest = tuft_lodge[t]
        if hit[t] != 0:
            # Only a tuft the vehicle itself pressed (hit 1) loads its blades; one the spread
            # force reached (hit 2) is bent elastically and springs back, as a blade reached by
            # propagation does (`recovery.lodge_after_contact` loads directly hit blades only).
            if hit[t] == 1:
                v = tuft_vehicle[t]
                load = vehicle_load[v]
                area = wp.max(float(hit_count[v]) * tuft_area, load[2])
                sev = tuft_load[t]
                sv = sev[0] * load[0] * GRAVITY / area
                # the pass on each of the tuft's blades, as a direct hit of that severity
                # with the tip direction eq. 19 would give it: their slow state (pass count,
                # damage, contact time, lodged angle) and lodging directions
                tx = j % per_edge
                ty = j // per_edge
                lowered = int(0)
                for ly in range(slot_lo(ty, side, per_edge), slot_lo(ty + 1, side, per_edge)):
                    for lx in range(slot_lo(tx, side, per_edge),
                                    slot_lo(tx + 1, side, per_edge)):
                        b = r * blades_per_patch + ly * side + lx
                        old = lodge[b]
                        # the blade's tip direction: where eq. 19 would lay it now
                        tip = follow_dir(nodes[segments, b] - nodes[0, b], length[b],
                                         wp.max(rest_tip_z[b], 1.0e-6), old[2], d,
                                         dir_switch[t], clearance)
                        new = lodge_pass(b, sv, sev[1], load, tip, rest_dir[b], old,
                                         plasticity, slow, prof, now, r)
                        if not (new == old):
                            lodge[b] = new
                            lowered = 1
                if lowered != 0:
                    # the tuft's lodge is its blades' (eqs. 15-17); they already carry it, so
                    # eq. 19 has no lodge change of the tuft left to hand them
                    rest = tuft_lodge_of(r, j, blades_per_patch, side, per_edge, rest_dir,
                                         lodge, d)
                    tuft_lodge[t] = rest
                    lodge_switch[t] = rest
            hit[t] = 0
            tuft_force[t] = wp.vec3(0.0, 0.0, 0.0)
            changed = 1
        elif not (d == rest):
            # height and lean each go alpha of the way (a chord between two leans would lift
            # a lying tuft above both)
            h = horizontal_dir(d, rest)
            n = laid(d[2] + alpha * (rest[2] - d[2]),
                     horizontal_dir(h + alpha * (horizontal_dir(rest, h) - h), h))
            # (a step float32 rounding leaves where it was would repeat for ever: snap too)
            if wp.length(n - rest) * tuft_len[t] < settle_eps or n == d:
                n = rest
            d = n
            tuft_dir[t] = d
            changed = 1
        w = weight[t]
        s += w * d
        flat += w * wp.clamp(1.0 - d[2], 0.0, 1.0)
    moving[p] = changed
    slope[p] = s
    patch_flat[r] = flat


@wp.kernel
def sync_tuft_lodges(patch_list: wp.array(dtype=wp.int32), store_list: wp.array(dtype=wp.int32),
                     blades_per_patch: int, side: int, per_edge: int,
                     rest_dir: wp.array(dtype=wp.vec3), lodge: wp.array(dtype=wp.vec3),
                     tuft_lodge: wp.array(dtype=wp.vec3), lodge_switch: wp.array(dtype=wp.vec3)):
    """Gravitropic re-erection at billboard level: each tuft of the listed patches takes its
    blades' lodge again (`tuft_lodge_of`), which `recovery.recover_patches` raises by the
    closed-form curve whatever the patch's level; the tuft then springs back to it
    (`settle_tufts`). One thread per tuft; patch_list holds grid patches, store_list their
    resident patches."""
    tufts = per_edge * per_edge
    q = wp.tid()
    t = patch_list[q // tufts] * tufts + q % tufts
    old = tuft_lodge[t]
    new = tuft_lodge_of(store_list[q // tufts], q % tufts, blades_per_patch, side, per_edge,
                        rest_dir, lodge, old)
    if not (new == old):
        tuft_lodge[t] = new
        lodge_switch[t] = new


@wp.kernel
def blades_to_tufts(patch_list: wp.array(dtype=wp.int32), store_list: wp.array(dtype=wp.int32),
                    blades_per_patch: int, side: int,
                    per_edge: int, nodes: wp.array2d(dtype=wp.vec3),
                    segments: int, rest_tip_z: wp.array(dtype=wp.float32),
                    rest_dir: wp.array(dtype=wp.vec3), lodge: wp.array(dtype=wp.vec3),
                    tuft_dir: wp.array(dtype=wp.vec3), tuft_lodge: wp.array(dtype=wp.vec3),
                    dir_switch: wp.array(dtype=wp.vec3), lodge_switch: wp.array(dtype=wp.vec3)):
    """Eqs. 15-18 per tuft (module docstring): one thread per tuft of the listed patches, over
    the blades of its sub-square (slots lx with lx * per_edge // side == tx, likewise y); the
    switch copies are set too. A tuft without blades stays upright. patch_list holds grid
    patches (the tufts' index), store_list their resident patches (the blades')."""
    tufts = per_edge * per_edge
    q = wp.tid()
    p = patch_list[q // tufts]
    if p < 0:                   # past the length of a device-built list (`lod_device`)
        return
    r = store_list[q // tufts]
    j = q % tufts
    tx = j % per_edge
    ty = j // per_edge
    up = wp.vec3(0.0, 0.0, 1.0)
    z = float(0.0)
    zl = float(0.0)
    off = wp.vec3(0.0, 0.0, 0.0)
    off_l = wp.vec3(0.0, 0.0, 0.0)
    count = int(0)
    for ly in range((ty * side + per_edge - 1) // per_edge,
                    ((ty + 1) * side + per_edge - 1) // per_edge):
        for lx in range((tx * side + per_edge - 1) // per_edge,
                        ((tx + 1) * side + per_edge - 1) // per_edge):
            b = r * blades_per_patch + ly * side + lx
            v = nodes[segments, b] - nodes[0, b]
            z += 1.0 - blade_flattened(v[2], rest_tip_z[b])
            zl += wp.clamp(lodge[b][2] / wp.max(rest_dir[b][2], 1.0e-6), 0.0, 1.0)
            off += v / wp.max(wp.length(v), 1.0e-9) - rest_dir[b]
            off_l += lodge[b] - rest_dir[b]
            count += 1
    d = up
    dl = up
    if count > 0:
        n = float(count)
        d = laid(z / n, horizontal_dir(off, off_l))
        dl = laid(zl / n, horizontal_dir(off_l, off))
    t = p * tufts + j
    tuft_dir[t] = d
    tuft_lodge[t] = dl
    dir_switch[t] = d
    lodge_switch[t] = dl


@wp.kernel
def tufts_to_blades(patch_list: wp.array(dtype=wp.int32), store_list: wp.array(dtype=wp.int32),
                    blades_per_patch: int, tufts: int,
                    blade_tuft: wp.array(dtype=wp.int32), nodes: wp.array2d(dtype=wp.vec3),
                    segments: int, length: wp.array(dtype=wp.float32),
                    rest_tip_z: wp.array(dtype=wp.float32), lodge: wp.array(dtype=wp.vec3),
                    tuft_dir: wp.array(dtype=wp.vec3), tuft_lodge: wp.array(dtype=wp.vec3),
                    dir_switch: wp.array(dtype=wp.vec3), lodge_switch: wp.array(dtype=wp.vec3),
                    clearance: float):
    """Eq. 19 per blade of the listed patches (module docstring): each blade follows its tuft's
    change since the switch; a blade whose tuft did not change is not touched. patch_list holds
    grid patches (the tufts' index), store_list their resident patches (the blades')."""
    q = wp.tid()
    p = patch_list[q // blades_per_patch]
    if p < 0:                   # past the length of a device-built list (`lod_device`)
        return
    i = q % blades_per_patch
    b = store_list[q // blades_per_patch] * blades_per_patch + i
    t = p * tufts + blade_tuft[i]
    off_l = tuft_lodge[t] - lodge_switch[t]
    if tuft_dir[t] == dir_switch[t] and tuft_lodge[t] == lodge_switch[t]:
        return
    size = length[b]
    rest_z = wp.max(rest_tip_z[b], 1.0e-6)
    # lodging: scaled by the tuft's, never up
    old_l = lodge[b]
    kl = wp.min(tuft_lodge[t][2] / wp.max(lodge_switch[t][2], 1.0e-9), 1.0)
    new_l = laid(old_l[2] * kl, horizontal_dir(old_l + off_l, old_l))
    if new_l[2] < old_l[2]:
        lodge[b] = new_l
    root = nodes[0, b]
    seg = size / float(segments)
    if tuft_dir[t] == tuft_lodge[t]:
        # a settled tuft: its blades settled on their lodged rest pose, exactly as
        # `deform_blades` leaves a settled blade (so they do not move in the next step)
        rest = lodge[b]
        if rest[2] * seg >= clearance:
            for s in range(1, segments + 1):
                nodes[s, b] = root + (float(s) * seg) * rest
            return
    # the tip: its height ratio scaled by the tuft's (no higher than its lodged rest pose)
    d = follow_dir(nodes[segments, b] - root, size, rest_z, lodge[b][2], tuft_dir[t],
                   dir_switch[t], clearance)
    prev = root
    for s in range(1, segments + 1):
        prev = place_vertex(prev, prev + seg * d, seg, clearance, d)
        nodes[s, b] = prev


@wp.kernel
def tuft_slopes(patch_list: wp.array(dtype=wp.int32), tufts: int,
                weight: wp.array(dtype=wp.float32), tuft_dir: wp.array(dtype=wp.vec3),
                slope: wp.array(dtype=wp.vec3)):
    """Eq. 18: each listed patch's drawn slope, the weighted mean of its tufts' directions."""
    p = patch_list[wp.tid()]
    if p < 0:                   # past the length of a device-built list (`lod_device`)
        return
    s = wp.vec3(0.0, 0.0, 0.0)
    for j in range(tufts):
        s += weight[p * tufts + j] * tuft_dir[p * tufts + j]
    slope[p] = s


@wp.func
def tuft_patch(x: int, y: int, side: int, patches_x: int, by_grid: int, per_tile: int,
               tiles_x: int, patches_y: int, tile_base: wp.array(dtype=wp.int32)) -> int:
    """The billboard index of the patch holding tuft-grid tuft (x, y) (inside the field): its
    grid patch when the billboards are indexed by grid patch (by_grid = 1), else its resident
    patch (`resident.resident_patch`), -1 not resident (grass at rest: no tuft pressed)."""
    if by_grid != 0:
        return (y // side) * patches_x + x // side
    return resident_patch(x // side, y // side, patches_x, patches_y, per_tile, tiles_x,
                          tile_base)


@wp.func
def line_push(gx: int, gy: int, sx: int, sy: int, side: int, patches_x: int, patches_y: int,
              max_k: int, ratio: float, att: float, life: float, hit: wp.array(dtype=wp.int32),
              tuft_force: wp.array(dtype=wp.vec3), by_grid: int, per_tile: int, tiles_x: int,
              tile_base: wp.array(dtype=wp.int32)) -> wp.vec4:
    """The nearest tuft pressed this step on the tuft-grid line from tuft (gx, gy) toward
    (sx, sy), within max_k tufts: if its force's component along the line points back here and
    stays alive (> life) all the way, (att^d times that component as a vector, d) with d the
    distance in blade steps (ratio per tuft step), else zeros. Tufts of patches not resident
    are at rest (never pressed); `tuft_patch` finds the others."""
    for k in range(1, max_k + 1):
        x = gx + k * sx
        y = gy + k * sy
        if x < 0 or y < 0 or x >= patches_x * side or y >= patches_y * side:
            return wp.vec4(0.0, 0.0, 0.0, 0.0)
        q = tuft_patch(x, y, side, patches_x, by_grid, per_tile, tiles_x, patches_y, tile_base)
        if q >= 0:
            n = q * side * side + (y % side) * side + x % side
            if hit[n] == 1:
                f = tuft_force[n]
                c = -(f[0] * float(sx) + f[1] * float(sy))     # the component pointing back
                d = float(k) * ratio
                if c <= 0.0 or wp.pow(att, d - 1.0) * c <= life:
                    return wp.vec4(0.0, 0.0, 0.0, 0.0)
                w = c * wp.pow(att, d)
                return wp.vec4(-float(sx) * w, -float(sy) * w, 0.0, d)
    return wp.vec4(0.0, 0.0, 0.0, 0.0)


@wp.kernel
def push_tufts(patch_list: wp.array(dtype=wp.int32), side: int, patches_x: int, patches_y: int,
               max_k: int, ratio: float, generations: float, att: float, life: float,
               scale: float, tip_weight: float, clearance: float,
               tuft_len: wp.array(dtype=wp.float32), tuft_dir: wp.array(dtype=wp.vec3),
               nodes: wp.array2d(dtype=wp.vec3), hit: wp.array(dtype=wp.int32),
               tuft_force: wp.array(dtype=wp.vec3), store_list: wp.array(dtype=wp.int32),
               blades_per_patch: int, blade_side: int, stiffness: wp.array(dtype=wp.float32),
               slow: SlowBlades, prof: RecoveryParams, now: float, by_grid: int,
               patch_xy: wp.array2d(dtype=wp.int32), per_tile: int, tiles_x: int,
               tile_base: wp.array(dtype=wp.int32)):
    """Force propagation (paper §3.3.1) over the tufts of the listed patches, as
    `propagate` spreads it over the blade grid: along each grid axis a pressed tuft's force
    component reaches the tufts it points at, attenuated by att per blade step (`ratio` blade
    steps per tuft step), while alive (> life) and within `generations` blade steps; the nearest
    line(s) win, as the first generation to reach a blade does. A reached tuft bends as a
    propagated blade does (eqs. 10-12 with num = 1: offset scale bend_gain [s] over its blades'
    mean stiffness, tip weight P(1))
    and is marked hit = 2 (elastic: it springs back, it does not lodge); its height never
    rises. Reads hit == 1 only, writes
    hit = 2: the result does not depend on thread order. The listed patches are billboard
    indices: grid patches (by_grid = 1) or resident patches (by_grid = 0, grid position from
    `patch_xy`, neighbours through the tile table `tile_base`, `resident.resident_patch`)."""
    q = wp.tid()
    tufts = side * side
    p = patch_list[q // tufts]
    j = q % tufts
    t = p * tufts + j
    if hit[t] != 0:
        return
    px = p % patches_x
    py = p // patches_x
    if by_grid == 0:
        px = patch_xy[p, 0]
        py = patch_xy[p, 1]
    gx = px * side + j % side
    gy = py * side + j // side
    best = generations + 0.5
    f = wp.vec3(0.0, 0.0, 0.0)
    for a in range(4):
        sx = int(0)
        sy = int(0)
        if a == 0:
            sx = -1
        elif a == 1:
            sx = 1
        elif a == 2:
            sy = -1
        else:
            sy = 1
        r = line_push(gx, gy, sx, sy, side, patches_x, patches_y, max_k, ratio, att, life, hit,
                      tuft_force, by_grid, per_tile, tiles_x, tile_base)
        if r[3] > 0.0 and r[3] <= best:
            if r[3] < best:
                f = wp.vec3(0.0, 0.0, 0.0)
                best = r[3]
            f += wp.vec3(r[0], r[1], r[2])
    if wp.length(f) == 0.0:
        return
    size = tuft_len[t]
    a0 = nodes[0, t]
    tip = a0 + size * tuft_dir[t]
    # over its blades' mean stiffness (damage's loss included), as a propagated blade's bend
    k_stiff = tuft_stiffness(store_list[q // tufts], j, blades_per_patch, blade_side, side,
                             stiffness, slow, prof, now)
    base = bend_base(a0, tip, f, 1, f, scale / k_stiff)
    new = wp.normalize(place_vertex(a0, tip + tip_weight * base, size, clearance, f) - a0)
    # a push bends the tuft over, never lifts it (a vehicle presses grass down)
    tuft_dir[t] = laid(wp.min(new[2], tuft_dir[t][2]), horizontal_dir(new, tuft_dir[t]))
    hit[t] = 2
