"""The slow model's kernels: per-pass severity and lodging at a contact, gravitropic
re-erection, damage and regrowth, and the per-patch damage and contact-age maps.

Formulas and the sources of their constants: `grass_sim.core.recovery` (the profile). Every slow
quantity is closed form in the time since the blade's last contact, so evaluating it once after
72 h, or every minute for 72 h, gives the same value; only blades of patches listed as
recovering (`SlowBlades.recovering`) are visited, upright untouched ones cost nothing.
Every time `now` a kernel takes, and every contact time, is float32 seconds since the state's
clock origin (`GrassState.clock_origin`; see NEVER_TOUCHED below).
"""

import warp as wp

from grass_sim.kernels.geometry import gated_blade
from grass_sim.kernels.types import BladeContacts, COL_ROTATION

wp.set_module_options({'enable_backward': False})

GRAVITY = wp.constant(9.81)
"""Standard gravity [m/s^2] (ground pressure = m g / area)."""
DAMAGE_EPS = wp.constant(1.0e-3)
"""Damage below this counts as regrown: a patch with nothing above it and no lodged blade
leaves the recovering list."""
CONTACT_FLOOR = 0.2
"""Share of a vehicle's plan-view bounding box below which its contact area is not taken
(the built-in tank's tracks cover ~25 % of its box; measured hit area ~6-7 m^2 of 24.5)."""
LN8 = wp.constant(2.0794415416798357)
"""ln 8: Kane et al.'s multipass coefficients are over 8 passes."""

# -- the slow model's float32 clock ----------------------------------------------------------
# Kernel times (the step scalar SCALAR_TIME, `SlowBlades.contact_time`) are float32 seconds
# since the state's clock origin (`GrassState.clock_origin`, float64 on the host), which the
# solver moves forward by whole multiples of `core.state.CLOCK_REBASE_S` (`rebase_contacts`)
# so that the kernels' "now" stays small and finely resolved however long the simulation ran.
# A contact before the origin is a legitimate negative time, so "never touched" is a sentinel
# far below any real one.
NEVER_TOUCHED = wp.constant(-1.2676506002282294e30)
"""contact_time of a blade never touched: -2^100 s (exact in float32), far below LONG_AGO."""
LONG_AGO = wp.constant(-274877906944.0)
"""Oldest contact time kept [s]: -2^38 s (~8,700 years) before the clock origin; older ones
are clamped to it by the rebase. At that age every closed form of `core.recovery` has long
converged for any meaningful profile (re-erection is over after onset + broken delay + the
joints' duration, hours to a few regrowth constants; damage D_c exp(-2^38 / regrowth) is
below DAMAGE_EPS for regrowth < ~4e10 s, 460,000 days), so the clamp changes no state, only
the track age of such a blade (it reads 2^38 s). It also keeps every kept contact time below
2^39 s in magnitude, where float32 spacing (<= 2^15 s) divides the rebase step, so the shifts
are exact."""


@wp.struct
class RecoveryParams:
    """A `RecoveryProfile` in kernel units (s, rad, Pa); see `core.recovery` for each."""

    pressure_ref: float
    speed_ref: float
    speed_gain_wheeled: float
    speed_gain_tracked: float
    slip_gain: float
    yield_severity: float
    lodge_max: float
    """[rad]"""
    lodge_scale: float
    damage_rate: float
    mpc_tracked: float
    mpc_mass_ref: float
    mpc_mass_exp: float
    mpc_turn: float
    mpc_min: float
    mpc_max: float
    pass_gap: float
    """[s]"""
    onset: float
    """[s]"""
    rise_rate: float
    """[rad/s]"""
    rise_max: float
    """[rad]"""
    break_damage: float
    regrowth: float
    """[s]"""
    stiffness_loss: float


@wp.struct
class SlowBlades:
    """A state's slow per-blade arrays (storage order) and its per-patch recovering flags."""

    lodged: wp.array(dtype=wp.float32)
    """Lodged angle from the rest direction at the last contact, theta_c [rad]."""
    damage: wp.array(dtype=wp.float32)
    """Damage at the last contact, D_c in [0, 1]."""
    contact_time: wp.array(dtype=wp.float32)
    """Time of the last direct contact [s] since the state's clock origin (negative: before
    it; at least LONG_AGO); NEVER_TOUCHED never."""
    passes: wp.array(dtype=wp.int32)
    """Passes past the yield so far."""
    pass_peak: wp.array(dtype=wp.float32)
    """Peak severity of the current (last) pass."""
    recovering: wp.array(dtype=wp.int32)
    """Per patch: 1 while a blade of it is lodged or damaged (re-erection / regrowth to do)."""


@wp.func
def touched(tc: float) -> bool:
    """Whether a contact time tc [s] (`SlowBlades.contact_time`) is a contact's, not
    NEVER_TOUCHED."""
    return tc >= LONG_AGO


@wp.func
def damage_at(d_c: float, elapsed: float, prof: RecoveryParams) -> float:
    """D(t) = D_c exp(-elapsed / regrowth), elapsed [s] since the last contact."""
    return d_c * wp.exp(-wp.max(elapsed, 0.0) / prof.regrowth)


@wp.func
def lodged_at(theta_c: float, d_c: float, elapsed: float, prof: RecoveryParams) -> float:
    """theta(t) [rad]: no rise for the onset (and, for a broken blade, until it has regrown
    below break_damage), then rise_rate until rest or rise_max (`core.recovery`)."""
    if theta_c <= 0.0:
        return 0.0
    delay = prof.onset
    if d_c >= prof.break_damage:
        delay += prof.regrowth * wp.log(d_c / prof.break_damage)
    tau = wp.max(elapsed - delay, 0.0)
    return wp.max(0.0, theta_c - wp.min(prof.rise_rate * tau, prof.rise_max))


@wp.func
def lodge_dir(r0: wp.vec3, toward: wp.vec3, theta: float) -> wp.vec3:
    """The unit direction theta [rad] from rest direction r0, in the plane of r0 and `toward`
    (r0 itself, exactly, for theta = 0 or a `toward` along r0)."""
    if theta <= 0.0:
        return r0
    u = toward - wp.dot(toward, r0) * r0
    n = wp.length(u)
    if n < 1.0e-6:
        return r0
    return wp.cos(theta) * r0 + wp.sin(theta) * (u / n)


@wp.func
def damaged_stiffness(b: int, slow: SlowBlades, prof: RecoveryParams, now: float) -> float:
    """Stiffness factor of blade b at time now [s]: 1 - stiffness_loss * D(t)."""
    d_c = slow.damage[b]
    if d_c == 0.0:
        return 1.0
    return 1.0 - prof.stiffness_loss * damage_at(d_c, now - slow.contact_time[b], prof)


@wp.func
def contact_severity(b: int, v: int, contacts: BladeContacts,
                     control: wp.array2d(dtype=wp.float32),
                     vehicle_load: wp.array(dtype=wp.vec3),
                     hit_count: wp.array(dtype=wp.int32), blade_area: float,
                     prof: RecoveryParams) -> wp.vec2:
    """(severity, |sin slip angle|) of blade b's direct contact with vehicle v this step.

    Ground pressure p = m g / max(hit blades of v * blade_area, floor area) [Pa] (the floor,
    `vehicle_load[v][2]`, keeps a vehicle at the field's edge or on sparse grass from bearing
    its whole weight on a few blades); contact speed |force| [m/s]; slip from the contact
    point's velocity direction (`travel_dir`) against the heading (the vehicle's x axis in the
    map frame). `vehicle_load[v]` = (mass [kg], 1 tracked / 0 wheeled, floor area [m^2]).
    """
    load = vehicle_load[v]
    area = wp.max(float(hit_count[v]) * blade_area, load[2])
    p = load[0] * GRAVITY / area
    u = wp.length(contacts.force[b]) / prof.speed_ref
    gain = prof.speed_gain_wheeled
    if load[1] != 0.0:
        gain = prof.speed_gain_tracked
    heading = wp.vec3(control[v, COL_ROTATION + 0], control[v, COL_ROTATION + 3], 0.0)
    travel = contacts.travel_dir[b]
    travel = wp.vec3(travel[0], travel[1], 0.0)
    slip = float(0.0)
    if wp.length(heading) > 1.0e-6 and wp.length(travel) > 1.0e-6:
        slip = wp.abs(wp.cross(wp.normalize(heading), wp.normalize(travel))[2])
    s = (p / prof.pressure_ref) * (1.0 + gain * u * u) * (1.0 + prof.slip_gain * slip)
    return wp.vec2(s, slip)


@wp.func
def multipass_exponent(mass: float, tracked: float, slip: float, prof: RecoveryParams) -> float:
    """beta = ln(MPC) / ln 8, MPC the vehicle's multipass coefficient (Kane et al. 2013)."""
    r = mass / prof.mpc_mass_ref
    mpc = 1.0 + prof.mpc_turn * slip * wp.sqrt(r)
    if tracked != 0.0:
        mpc += prof.mpc_tracked * wp.pow(r, prof.mpc_mass_exp)
    mpc = wp.clamp(mpc, prof.mpc_min, prof.mpc_max)
    return wp.log(mpc) / LN8


@wp.func
def pass_lodge_angle(e: float, mult: float, prof: RecoveryParams) -> float:
    """Lodged angle [rad] of a pass of excess severity e > 0 (n-th pass factor mult):
    min(lodge_max (1 - exp(-e / lodge_scale)) mult, lodge_max) (`core.recovery`)."""
    return wp.min(prof.lodge_max * (1.0 - wp.exp(-e / prof.lodge_scale)) * mult, prof.lodge_max)


@wp.func
def plastic_cap(theta: float, tip_dir: wp.vec3, r0: wp.vec3, plasticity: float) -> float:
    """theta [rad], at most `plasticity` of the tilt of tip_dir from rest direction r0."""
    return wp.min(theta, plasticity * wp.acos(wp.clamp(wp.dot(tip_dir, r0), -1.0, 1.0)))


@wp.func
def lodge_pass(b: int, s: float, slip: float, load: wp.vec3, tip_dir: wp.vec3, r0: wp.vec3,
               lodge_now: wp.vec3, plasticity: float, slow: SlowBlades, prof: RecoveryParams,
               now: float, patch: int) -> wp.vec3:
    """Blade b's lodged rest direction after one step of direct contact of severity s
    (|sin slip angle| slip) by a vehicle of `load` (mass [kg], 1 tracked / 0 wheeled, floor
    area [m^2]) at time now [s], tip direction tip_dir; writes its slow state (storage patch
    `patch` flagged recovering where lodged or damaged). A blade's direct hit
    (`lodge_after_contact`) and a billboard tuft's press (`billboard.settle_tufts`, for each
    of the tuft's blades) both take it.

    Brings the slow state up to now, starts a pass if the last contact is more than pass_gap
    ago, and past the yield lodges the blade to min(lodge_max, plasticity * its tilt,
    theta_1 n^beta) and damages it to min(1, D_1 n^beta), never less than it was
    (`core.recovery`).
    """
    tc = slow.contact_time[b]
    theta_c = slow.lodged[b]
    theta = float(0.0)
    dmg = float(0.0)
    new_pass = not touched(tc)
    if not new_pass:
        theta = lodged_at(theta_c, slow.damage[b], now - tc, prof)
        dmg = damage_at(slow.damage[b], now - tc, prof)
        new_pass = now - tc > prof.pass_gap
    peak = slow.pass_peak[b]
    if new_pass:
        peak = 0.0
    n = slow.passes[b]
    if s > prof.yield_severity and peak <= prof.yield_severity:
        n += 1                           # this pass has just passed the yield
        slow.passes[b] = n
    rising = s > peak                    # the pass's damage can only grow with its peak
    peak = wp.max(peak, s)
    toward = lodge_now
    changed = theta != theta_c           # re-erection since the last contact to apply
    if peak > prof.yield_severity:
        e = peak - prof.yield_severity
        mult = float(1.0)
        if n > 1:
            mult = wp.pow(float(n), multipass_exponent(load[0], load[1], slip, prof))
        target = pass_lodge_angle(e, mult, prof)
        if target > theta:
            # At most plasticity of the blade's tilt; lodging only ever lowers the rest pose
            # (a slightly tilted blade leaning across its rest lean would otherwise stand
            # more upright than at rest).
            target = plastic_cap(target, tip_dir, r0, plasticity)
            if target > theta and lodge_dir(r0, tip_dir, target)[2] < lodge_now[2]:
                theta = target
                toward = tip_dir
                changed = True
        if rising:
            dmg = wp.max(dmg, wp.min(1.0, (1.0 - wp.exp(-prof.damage_rate * e)) * mult))
    slow.pass_peak[b] = peak
    slow.lodged[b] = theta
    slow.damage[b] = dmg
    slow.contact_time[b] = now
    if theta > 0.0 or dmg > DAMAGE_EPS:
        slow.recovering[patch] = 1
    if not changed:
        return lodge_now
    return lodge_dir(r0, toward, theta)


@wp.func
def lodge_after_contact(b: int, gen: int, tip_dir: wp.vec3, r0: wp.vec3, lodge_now: wp.vec3,
                        plasticity: float, contacts: BladeContacts, slow: SlowBlades,
                        prof: RecoveryParams, now: float,
                        control: wp.array2d(dtype=wp.float32),
                        vehicle_load: wp.array(dtype=wp.vec3),
                        hit_count: wp.array(dtype=wp.int32), blade_area: float,
                        patch: int) -> wp.vec3:
    """The lodged rest direction of blade b after this step's contact (the spring-back target).

    Only a direct hit (gen 0) loads the blade; a blade pushed by its neighbours (propagation)
    or laid flat inside a mesh without a hit is elastic only. A direct hit is one step of a
    pass of its severity (`contact_severity`, `lodge_pass`).
    """
    v = contacts.hit_vehicle[b]
    if gen != 0 or v < 0:
        return lodge_now
    sev = contact_severity(b, v, contacts, control, vehicle_load, hit_count, blade_area, prof)
    return lodge_pass(b, sev[0], sev[1], vehicle_load[v], tip_dir, r0, lodge_now, plasticity,
                      slow, prof, now, patch)


@wp.kernel
def count_hits(patch_list: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32),
               slot: int, blades_per_patch: int, contacts: BladeContacts,
               hit_count: wp.array(dtype=wp.int32)):
    """hit_count[v] += the directly hit blades (gen 0) of vehicle v in listed patch tid (one
    thread a patch, the first count[slot] listed): the contact area the collision found is
    hit_count * area per blade. One atomic add per patch and vehicle run."""
    i = wp.tid()
    if i >= count[slot]:
        return
    p = patch_list[i]
    run_vehicle = int(-1)
    run = int(0)
    for k in range(blades_per_patch):
        b = p * blades_per_patch + k
        if contacts.gen[b] == 0:
            v = contacts.hit_vehicle[b]
            if v != run_vehicle:
                if run > 0:
                    wp.atomic_add(hit_count, run_vehicle, run)
                run_vehicle = v
                run = 0
            if v >= 0:
                run += 1
    if run > 0:
        wp.atomic_add(hit_count, run_vehicle, run)


@wp.func
def straighten(nodes: wp.array2d(dtype=wp.vec3), b: int, segments: int, root: wp.vec3,
               seg: float, d: wp.vec3):
    """Blade b's vertices on the straight pose along d (segment length seg [m])."""
    for k in range(1, segments + 1):
        nodes[k, b] = root + (float(k) * seg) * d


@wp.kernel
def recover_patches(patch_list: wp.array(dtype=wp.int32), use_list: int,
                    blades_per_patch: int, segments: int, nodes: wp.array2d(dtype=wp.vec3),
                    length: wp.array(dtype=wp.float32), rest_dir: wp.array(dtype=wp.vec3),
                    lodge: wp.array(dtype=wp.vec3), slow: SlowBlades, prof: RecoveryParams,
                    now: float, stale: wp.array(dtype=wp.int32),
                    bounds_valid: wp.array(dtype=wp.int32)):
    """Bring the re-erection of a recovering patch up to time now [s] (one thread a patch:
    the listed one with use_list, else patch tid if flagged recovering).

    Each lodged blade past its onset delay has its rest direction brought to the closed-form
    angle theta(now) in its lodging plane (only ever raised); a blade at rest on its old pose
    is moved onto the new one (one still springing back is left to the deformation, which
    springs it toward the new target). A patch whose blades
    all stand at rest with damage below DAMAGE_EPS leaves the list; one whose blades moved has
    its flattened fraction marked stale and its kept box dropped.
    """
    p = wp.tid()
    if use_list != 0:
        p = patch_list[p]
    elif slow.recovering[p] == 0:
        return
    left = int(0)
    moved = int(0)
    for i in range(blades_per_patch):
        b = p * blades_per_patch + i
        tc = slow.contact_time[b]
        if not touched(tc):
            continue
        theta_c = slow.lodged[b]
        d_c = slow.damage[b]
        theta = lodged_at(theta_c, d_c, now - tc, prof)
        if theta > 0.0 or damage_at(d_c, now - tc, prof) > DAMAGE_EPS:
            left = 1
        if theta >= theta_c:
            continue                    # not lodged, or still in the onset delay
        cur = lodge[b]
        r0 = rest_dir[b]
        if cur == r0:
            continue
        # Only ever raise the rest pose (a pose laid lower by others, a level-of-detail
        # transfer, re-erects from its own angle once theta(t) is below it).
        if theta > 0.0 and theta >= wp.acos(wp.clamp(wp.dot(cur, r0), -1.0, 1.0)):
            continue
        new = lodge_dir(r0, cur, theta)
        if new == cur:
            continue
        root = nodes[0, b]
        seg = length[b] / float(segments)
        if nodes[segments, b] == root + (float(segments) * seg) * cur:
            straighten(nodes, b, segments, root, seg, new)
            moved = 1
        lodge[b] = new
    slow.recovering[p] = left
    if moved != 0:
        stale[p] = 1
        bounds_valid[p] = 0


@wp.kernel
def settle_patches(patch_list: wp.array(dtype=wp.int32), start: int, blades_per_patch: int,
                   segments: int, nodes: wp.array2d(dtype=wp.vec3),
                   length: wp.array(dtype=wp.float32), lodge: wp.array(dtype=wp.vec3),
                   gate: wp.array(dtype=wp.int32), use_gate: int):
    """Every blade of the listed patches onto its lodged rest pose: the elastic deflection has
    decayed (a time warp of many spring time constants, `Simulation.advance`)."""
    b = gated_blade(wp.tid() + start, patch_list, blades_per_patch, gate, use_gate)
    if b < 0:
        return
    straighten(nodes, b, segments, nodes[0, b], length[b] / float(segments), lodge[b])


@wp.kernel
def patch_slow_maps(blades_per_patch: int, slow: SlowBlades, prof: RecoveryParams, now: float,
                    damage: wp.array(dtype=wp.float32), age: wp.array(dtype=wp.float32)):
    """Per patch p: the mean damage D(now) of its blades, and the hours since its latest
    direct contact (-1 never); now and the contact times since the clock origin [s]."""
    p = wp.tid()
    total = float(0.0)
    latest = float(NEVER_TOUCHED)
    for i in range(blades_per_patch):
        b = p * blades_per_patch + i
        tc = slow.contact_time[b]
        if touched(tc):
            total += damage_at(slow.damage[b], now - tc, prof)
            latest = wp.max(latest, tc)
    damage[p] = total / float(blades_per_patch)
    if not touched(latest):
        age[p] = -1.0
    else:
        age[p] = wp.max(now - latest, 0.0) / 3600.0


@wp.kernel
def rebase_contacts(contact_time: wp.array(dtype=wp.float32), delta: wp.float64):
    """Move blade tid's contact time to a clock origin delta [s] later (tc - delta, rounded
    once from float64; at least LONG_AGO); NEVER_TOUCHED stays as it is. delta is a multiple
    of `core.state.CLOCK_REBASE_S`, so a recent contact keeps its float32 value's resolution
    and successive contacts of one pass keep their spacing."""
    b = wp.tid()
    tc = contact_time[b]
    if touched(tc):
        contact_time[b] = wp.max(wp.float32(wp.float64(tc) - delta), LONG_AGO)
