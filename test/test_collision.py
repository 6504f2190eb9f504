"""Collision with controllable precision (paper §3.2) against brute-force numpy references.

The tank stands over part of a 6 m x 4 m field (256 blades per cell) and one collide stage runs
from the rest state; `state.num > 0` is the set of hit blades. References are written here:
every blade segment against every tank triangle (plane crossing + barycentric), a winding-number
inside test per closed tank part, and a vectorised re-statement of the documented descent for a
simple box vehicle (eq. 8 normals computed here from the triangles).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
import warp as wp

from grass_sim.config import EXACT_DEPTH, FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehicleControl, VehiclePose
from grass_sim.core.model import build_model
from grass_sim.core.simulation import Simulation
from grass_sim.core.state import new_state
from grass_sim.kernels.billboard import tufts_to_blades
from grass_sim.kernels.collide import collide_patches
from grass_sim.solver.solver import SolverTrample
from grass_sim.tolerances import GROUND_CLEARANCE
from grass_sim.vehicle.tank import tank_parts

FIELD = FieldConfig(size=(6.0, 4.0), blades_per_cell=256)
BAND = 1.0e-5
"""Float32 boundary band [m]: segments this close to a surface may go either way."""
DEPTHS = list(range(9)) + [EXACT_DEPTH]
TANK_POSE = VehiclePose.from_xy_yaw(-1.6, 0.35, 0.3, speed=5.0)
"""Tank over the left part of the field, turned 0.3 rad, both tracks on the grass."""


def control_of(pose: VehiclePose, index: int = 0) -> VehicleControl:
    return VehicleControl(index, pose.rotation(), np.asarray(pose.position, float),
                          np.asarray(pose.velocity, float))


def collide_once(model, precision, control, *, cull=True, threads=1, state=None):
    """One clear + collide stage from the rest state over the solver's contact patches."""
    solver = SolverTrample(model, SolverConfig(precision=precision), threads=threads, cull=cull)
    state = new_state(model) if state is None else state
    mask, _ = solver.contact_mask(control)
    ids = np.flatnonzero(mask.ravel())
    patches = wp.array(ids.astype(np.int32), dtype=wp.int32, device=model.device)
    solver.clear(state, patches, ids.size)
    solver.write_controls([control], 0.05)        # this step's pose into the device inputs
    solver.collide(state, control, patches, ids.size)
    return state


def test_collide_stage_uses_the_control_it_is_given(tank_model):
    control = control_of(TANK_POSE)
    solver = SolverTrample(tank_model, SolverConfig(precision=3), threads=1)
    state = new_state(tank_model)
    ids = np.arange(tank_model.layout.patch_count, dtype=np.int32)
    patches = wp.array(ids, dtype=wp.int32, device=tank_model.device)
    solver.clear(state, patches, ids.size)
    solver.collide(state, control, patches, ids.size)
    assert np.count_nonzero(state.num.numpy()) > 200


def to_vehicle(points: np.ndarray, control: VehicleControl) -> np.ndarray:
    """Map-frame points (..., 3) into the vehicle frame, float64."""
    return (np.asarray(points, np.float64) - control.position) @ control.rotation


# -- references -----------------------------------------------------------------------------------

def triangle_clearance(a, b, p0, p1, p2) -> np.ndarray:
    """Signed clearance [m] of segments a-b and triangles (broadcast over leading axes).

    > 0: apart by at least that much; < 0: crossing, robust to moves of that size; plane
    crossing then barycentric coordinates (see test_geometry_kernels for the derivation).
    """
    n = np.cross(p1 - p0, p2 - p0)
    twice = np.linalg.norm(n, axis=-1)
    nh = n / twice[..., None]
    da = ((a - p0) * nh).sum(-1)
    db = ((b - p0) * nh).sum(-1)
    d = b - a
    dlen = np.linalg.norm(d, axis=-1)
    denom = da - db
    t = np.divide(da, denom, out=np.zeros(np.broadcast(da, denom).shape), where=denom != 0)
    x = a + t[..., None] * d
    r = None
    for q1, q2 in ((p1, p2), (p2, p0), (p0, p1)):
        lam = (np.cross(q1 - x, q2 - x) * nh).sum(-1) / twice
        dist = lam * twice / np.linalg.norm(q2 - q1, axis=-1)
        r = dist if r is None else np.minimum(r, dist)
    cos = np.abs(np.divide((d * nh).sum(-1), dlen, out=np.zeros(np.broadcast(dlen, da).shape),
                           where=dlen > 0))
    near_end = np.minimum(np.abs(da), np.abs(db))
    out = np.where(r > 0.0, -np.minimum(near_end, r * cos), -r * cos)
    out = np.where(da * db > 0.0, near_end, out)
    return np.where((da == 0.0) & (db == 0.0), 0.0, out)


def sat_clearance(a, b, center, axes, half) -> np.ndarray:
    """Separating-axis clearance [m] of segments (S, 3) and one box (rows of axes = u v w)."""
    m = (0.5 * (a + b) - center) @ axes.T
    e = (0.5 * (b - a)) @ axes.T
    best = np.full(len(a), -np.inf)
    for ax in [np.broadcast_to(np.eye(3)[i], e.shape) for i in range(3)] + \
            [np.cross(e, np.eye(3)[i]) for i in range(3)]:
        norm = np.linalg.norm(ax, axis=1)
        ok = norm > 1e-12 * (1.0 + np.linalg.norm(e, axis=1))
        unit = np.divide(ax, norm[:, None], out=np.zeros(ax.shape), where=ok[:, None])
        gap = np.abs((m * unit).sum(1)) - (np.abs(unit) * half).sum(1) - np.abs((e * unit).sum(1))
        best = np.where(ok, np.maximum(best, gap), best)
    return best


def winding_number(points: np.ndarray, tris: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Generalised winding number of points (P, 3) w.r.t. triangles (T, 3, 3) (van Oosterom)."""
    out = np.zeros(len(points))
    for s in range(0, len(points), chunk):
        p = points[s:s + chunk, None, None, :]
        v = tris[None] - p                                     # (c, T, 3, 3)
        a, b, c = v[:, :, 0], v[:, :, 1], v[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = (a * np.cross(b, c)).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (a * c).sum(-1) * lb + (b * c).sum(-1) * la
        out[s:s + chunk] = (2.0 * np.arctan2(det, den)).sum(-1) / (4.0 * math.pi)
    return out


def point_triangle_distance(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Distance [m] of each point (P, 3) to the nearest of the triangles (T, 3, 3)."""
    best = np.full(len(points), np.inf)
    for s in range(0, len(points), 128):
        p = points[s:s + 128, None, :]
        p0, p1, p2 = tris[None, :, 0], tris[None, :, 1], tris[None, :, 2]
        n = np.cross(p1 - p0, p2 - p0)
        nh = n / np.linalg.norm(n, axis=-1, keepdims=True)
        h = ((p - p0) * nh).sum(-1)
        x = p - h[..., None] * nh
        inside = np.ones(h.shape, bool)
        for q1, q2 in ((p0, p1), (p1, p2), (p2, p0)):
            inside &= (np.cross(q2 - q1, x - q1) * nh).sum(-1) >= 0.0
        d = np.where(inside, np.abs(h), np.inf)
        for q1, q2 in ((p0, p1), (p1, p2), (p2, p0)):
            e = q2 - q1
            t = np.clip(((p - q1) * e).sum(-1) / (e * e).sum(-1), 0.0, 1.0)
            d = np.minimum(d, np.linalg.norm(p - (q1 + t[..., None] * e), axis=-1))
        best[s:s + 128] = np.minimum(best[s:s + 128], d.min(axis=1))
    return best


# -- fixtures -------------------------------------------------------------------------------------

@pytest.fixture(scope='module')
def tank_model(device):
    return build_model(FIELD, [VehicleSpec()], device)


@pytest.fixture(scope='module')
def tank_hits(tank_model):
    """Per precision: (hit mask, num) after one collide stage with the tank at TANK_POSE."""
    control = control_of(TANK_POSE)
    out = {}
    for d in DEPTHS:
        state = collide_once(tank_model, d, control)
        num = state.num.numpy()
        out[d] = (num > 0, num)
    return out


# -- (a) precision monotonic ----------------------------------------------------------------------

def test_hit_set_never_grows_with_depth(tank_hits):
    exact_hits, exact_num = tank_hits[EXACT_DEPTH]
    assert 200 < exact_hits.sum(), 'the tracks should hit hundreds of blades'
    for d in range(8):
        hits, num = tank_hits[d]
        deeper, deeper_num = tank_hits[d + 1]
        assert not np.any(deeper & ~hits), f'depth {d + 1} hits blades that depth {d} misses'
        assert np.all(deeper_num <= num), f'depth {d + 1} has more hit segments than {d}'
    for d in range(9):
        hits, num = tank_hits[d]
        assert not np.any(exact_hits & ~hits), f'exact hits blades that depth {d} misses'
        assert np.all(exact_num <= num)
    # The root box also covers the grass between the tracks, where the exact mesh is 45 cm up.
    assert tank_hits[0][0].sum() > 2 * exact_hits.sum()


# -- (b) exact equals the brute-force triangle test -----------------------------------------------

def test_exact_hits_equal_brute_force_triangle_test(tank_model, tank_hits):
    control = control_of(TANK_POSE)
    nodes = new_state(tank_model).nodes.numpy()                  # rest pose (S + 1, N, 3)
    veh = tank_model.vehicles[0]
    tris = np.asarray(veh.triangles, np.float64)                 # every triangle of the mesh
    local = to_vehicle(nodes, control)                           # vehicle frame
    lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
    # Blades whose segments' bounding boxes meet the mesh's bounding box (the others cannot hit).
    blo, bhi = local.min(axis=0), local.max(axis=0)
    cand = np.flatnonzero(np.all((bhi >= lo) & (blo <= hi), axis=1))
    hits, num = tank_hits[EXACT_DEPTH]
    assert not hits[np.setdiff1d(np.arange(len(hits)), cand)].any()
    segs = tank_model.segments
    a = local[:-1, cand].transpose(1, 0, 2).reshape(-1, 3)       # (C * S, 3), blade-major
    b = local[1:, cand].transpose(1, 0, 2).reshape(-1, 3)
    # Triangles entirely above every segment cannot be hit (exact pruning on z).
    tris = tris[tris[:, :, 2].min(axis=1) <= max(a[:, 2].max(), b[:, 2].max())]
    tlo, thi = tris.min(axis=1), tris.max(axis=1)
    sure = np.zeros(len(a), bool)
    maybe = np.zeros(len(a), bool)
    for s in range(0, len(a), 64):
        sa, sb = a[s:s + 64], b[s:s + 64]
        # Triangles whose bounding box is more than 1 mm from the chunk's cannot be met.
        lo_c = np.minimum(sa, sb).min(0) - 1e-3
        hi_c = np.maximum(sa, sb).max(0) + 1e-3
        near = np.all((thi >= lo_c) & (tlo <= hi_c), axis=1)
        if not near.any():
            continue
        t = tris[near]
        c = triangle_clearance(sa[:, None], sb[:, None], t[None, :, 0], t[None, :, 1],
                               t[None, :, 2])
        sure[s:s + 64] = (c < -BAND).any(axis=1)
        maybe[s:s + 64] = (c <= BAND).any(axis=1)
    sure_num = sure.reshape(-1, segs).sum(1)
    maybe_num = maybe.reshape(-1, segs).sum(1)
    got = num[cand]
    assert np.all(got >= sure_num), f'{np.count_nonzero(got < sure_num)} blades under-counted'
    assert np.all(got <= maybe_num), f'{np.count_nonzero(got > maybe_num)} blades over-counted'
    undecided = np.count_nonzero(sure_num != maybe_num)
    assert undecided <= max(2, 0.01 * np.count_nonzero(maybe_num)), undecided
    assert np.count_nonzero(sure_num) > 200


# -- (c) culling is conservative -----------------------------------------------------------------

@pytest.mark.parametrize('depth', [0, 3, 8, EXACT_DEPTH])
def test_culled_and_dense_solvers_agree(tank_model, depth):
    poses = [TANK_POSE,
             VehiclePose.from_xy_yaw(2.9, -1.9, 2.2, speed=3.0),      # over a field corner
             VehiclePose.from_xy_yaw(0.0, 0.0, math.pi / 2, speed=5.0)]
    for pose in poses:
        control = control_of(pose)
        culled = collide_once(tank_model, depth, control)
        dense = collide_once(tank_model, depth, control, cull=False)
        assert np.array_equal(culled.num.numpy(), dense.num.numpy()), pose
        assert np.array_equal(culled.force.numpy(), dense.force.numpy()), pose
        assert np.count_nonzero(dense.num.numpy()) > 50, pose


@pytest.mark.parametrize('depth', [0, 3, 8, EXACT_DEPTH])
def test_step_mask_kernel_keeps_every_patch_of_the_numpy_mask(tank_model, depth):
    """The host step computes the contact mask with a kernel from the placed boxes
    (`cull_window`); it must hold every patch of the float64 NumPy reference and differ from
    it only where float32 rounding and the slack of 0.1 mm decide (a few border patches)."""
    rng = np.random.default_rng(7)
    poses = [TANK_POSE, VehiclePose.from_xy_yaw(2.9, -1.9, 2.2, speed=3.0),
             VehiclePose((0.0, 0.0, 0.5), velocity=(5.0, 0.0, 0.0))]
    poses += [VehiclePose.from_xy_yaw(*rng.uniform([-4, -3, -math.pi], [4, 3, math.pi]),
                                      speed=2.0) for _ in range(20)]
    kept = 0
    for pose in poses:
        control = control_of(pose)
        solver = SolverTrample(tank_model, SolverConfig(precision=depth), threads=1)
        reference, cells = solver.contact_mask(control)
        solver = SolverTrample(tank_model, SolverConfig(precision=depth), threads=1)
        solver.write_controls([control], 0.05)
        mask, kernel_cells = solver._step_mask(control)
        assert kernel_cells == cells
        assert not (reference & ~mask).any(), pose
        assert (mask & ~reference).sum() <= 2, pose
        kept += int(reference.sum())
    assert kept > 1000


@pytest.mark.parametrize('depth', [3, EXACT_DEPTH])
def test_culled_and_dense_simulations_step_alike(depth):
    """Whole steps (collision, propagation, bending): culling changes nothing."""
    sims = [Simulation(FIELD, [VehicleSpec()], SolverConfig(precision=depth), device='cpu',
                       threads=1, cull=cull) for cull in (True, False)]
    for i in range(12):
        pose = VehiclePose.from_xy_yaw(-5.0 + 0.25 * i, -0.6, 0.2, speed=5.0)
        reports = [sim.step({'tank': pose}, 0.05) for sim in sims]
    assert reports[1].contact_blades == FIELD.blade_count > reports[0].contact_blades
    a, b = (sim.state for sim in sims)
    assert np.abs(a.nodes.numpy() - new_state(sims[0].model).nodes.numpy()).max() > 0.05
    assert np.array_equal(a.nodes.numpy(), b.nodes.numpy())
    assert np.array_equal(a.lodge.numpy(), b.lodge.numpy())
    assert np.array_equal(sims[0].patch_flattened(), sims[1].patch_flattened())


def test_two_vehicles_on_separate_patches_step_as_the_dense_solver():
    """Culled, each vehicle collides over its own patches and overwrites (no clear); dense,
    both share every patch and accumulate. The whole steps must come out the same."""
    field = FieldConfig(size=(12.0, 9.0), blades_per_cell=64)
    specs = [VehicleSpec(name='a'), VehicleSpec(name='b')]
    sims = [Simulation(field, specs, SolverConfig(precision=3), device='cpu', threads=1,
                       cull=cull) for cull in (True, False)]
    for i in range(10):
        poses = {'a': VehiclePose.from_xy_yaw(-4.0 + 0.25 * i, -2.6, 0.1, speed=5.0),
                 'b': VehiclePose.from_xy_yaw(3.0 - 0.2 * i, 2.6, math.pi - 0.2, speed=4.0)}
        for sim in sims:
            sim.step(poses, 0.05)
    solver = sims[0].solver
    masks = [solver.contact_mask(control_of(p, k))[0] for k, p in enumerate(poses.values())]
    assert masks[0].any() and masks[1].any() and not (masks[0] & masks[1]).any()
    a, b = (sim.state for sim in sims)
    assert np.abs(a.nodes.numpy() - new_state(sims[0].model).nodes.numpy()).max() > 0.05
    assert np.array_equal(a.nodes.numpy(), b.nodes.numpy())
    assert np.array_equal(a.lodge.numpy(), b.lodge.numpy())


def test_culling_skips_a_vehicle_off_the_field(tank_model):
    solver = SolverTrample(tank_model, SolverConfig(precision=3), threads=1)
    far = control_of(VehiclePose.from_xy_yaw(20.0, 0.0, 0.0, speed=5.0))
    mask, cells = solver.contact_mask(far)
    assert not mask.any() and cells == 0
    lifted = VehiclePose((0.0, 0.0, 0.5), velocity=(5.0, 0.0, 0.0))   # tracks 51 cm up
    mask, _ = solver.contact_mask(control_of(lifted))
    dense = collide_once(tank_model, 3, control_of(lifted), cull=False)
    assert not dense.num.numpy().any()
    assert mask.sum() < 0.5 * mask.size


def lean(model, state, toward: np.ndarray, angle: float) -> None:
    """Put every blade straight, tilted by `angle` [rad] from upright toward the horizontal
    direction `toward` (map frame), and make that its lodged rest pose."""
    toward = np.array([toward[0], toward[1], 0.0]) / np.hypot(toward[0], toward[1])
    u = math.cos(angle) * np.array([0.0, 0.0, 1.0]) + math.sin(angle) * toward
    seg = model.length.numpy().astype(np.float64) / model.segments
    k = np.arange(model.segments + 1, dtype=np.float64)
    nodes = model.host_root[None] + k[:, None, None] * seg[None, :, None] * u[None, None]
    state.nodes.assign(nodes.astype(np.float32))
    state.lodge.assign(np.tile(u, (model.blade_count, 1)).astype(np.float32))
    state.unsettled[:] = True


def collide_per_patch(model, precision, control, state):
    """The CPU step's collision (`collide_patches`, a thread per patch with the patch's box
    tested first) over every patch, overwriting the contact buffers."""
    solver = SolverTrample(model, SolverConfig(precision=precision), threads=1)
    ids = np.arange(model.layout.patch_count, dtype=np.int32)
    solver.write_controls([control], 0.05)
    solver.place(control)
    inputs = solver._collide_inputs(state, control.index, False)
    cache = solver.cache(state)
    wp.launch(collide_patches, dim=ids.size, device=model.device, inputs=[
        wp.array(ids, dtype=wp.int32, device=model.device), 0, model.layout.blades_per_patch,
        *inputs, cache.bounds_lo, cache.bounds_hi, cache.bounds_valid])
    return state


@pytest.mark.parametrize('depth', DEPTHS)
def test_patch_kernel_hits_what_the_blade_kernel_hits(tank_model, depth):
    """The CPU's per-patch collision skips the blades of patches whose box cannot meet the
    tree; the contact buffers must be those of the per-blade kernel (itself checked against
    the brute-force references above): upright, with every blade leaning 1 rad sideways, and
    bent by a tank that drove by."""
    driven = Simulation(FIELD, [VehicleSpec()], SolverConfig(precision=3), device='cpu')
    for i in range(8):
        driven.step({'tank': VehiclePose.from_xy_yaw(-3.0 + 0.3 * i, -0.4, 0.1, speed=6.0)},
                    0.05)
    bent = driven.state.nodes.numpy()
    for x, y, yaw in ((-1.6, 0.35, 0.3), (2.9, -1.9, 2.2)):
        pose = VehiclePose.from_xy_yaw(x, y, yaw, speed=3.0)
        control = control_of(pose)
        for tilt in (None, (-math.sin(yaw), math.cos(yaw)), 'bent'):
            states = [new_state(tank_model) for _ in range(2)]
            for st in states:
                if tilt == 'bent':
                    st.nodes.assign(bent)
                elif tilt is not None:
                    lean(tank_model, st, np.array(tilt), 1.0)
            blade = collide_once(tank_model, depth, control, cull=False, state=states[0])
            patch = collide_per_patch(tank_model, depth, control, states[1])
            for name in ('num', 'force', 'normal', 'gen', 'hit_vehicle', 'travel_dir'):
                assert np.array_equal(getattr(blade, name).numpy(),
                                      getattr(patch, name).numpy()), (pose, tilt, name)
            assert np.count_nonzero(blade.num.numpy()) > 50


def tank_sim() -> Simulation:
    """The tank on FIELD at precision 3, one CPU thread."""
    return Simulation(FIELD, [VehicleSpec()], SolverConfig(precision=3), device='cpu',
                      threads=1)


def step_alike_fresh(sim: Simulation, lodge: np.ndarray) -> Simulation:
    """Step `sim` and a simulation that never ran, given sim's blades and `lodge`, with the
    tank at TANK_POSE; the hits must be the same (and hundreds). Returns the fresh one."""
    fresh = tank_sim()
    fresh.state.nodes.assign(sim.state.nodes.numpy())
    fresh.state.lodge.assign(lodge)
    for name in ('lodged', 'damage', 'contact_time', 'passes', 'pass_peak', 'recovering'):
        getattr(fresh.state, name).assign(getattr(sim.state, name))   # the grass's memory
    fresh.state.time = sim.state.time
    hits = []
    for s in (sim, fresh):
        s.step({'tank': TANK_POSE}, 0.05)
        hits.append(s.state.num.numpy() > 0)
    assert hits[1].sum() > 200
    assert np.array_equal(hits[0], hits[1])
    return fresh


def test_patch_boxes_follow_blades_that_moved_out_of_contact():
    """The per-patch box is kept while a patch's blades stand still. Blades that lean over
    into the tank's tracks while it is away (springing back toward a lodged pose that leans
    1 rad sideways) must be hit when it comes back, as by a simulation that never saw the
    upright field: the boxes of the first step must not be reused."""
    yaw = 0.3
    sim = tank_sim()
    sim.step({'tank': TANK_POSE}, 0.05)            # the boxes of the upright patches kept
    state = sim.state
    nodes0 = state.nodes.numpy().copy()
    left = np.array([-math.sin(yaw), math.cos(yaw)])
    lean(sim.model, state, left, 1.0)
    lodge = state.lodge.numpy().copy()
    state.nodes.assign(nodes0)                     # as they were; they spring over to `lodge`
    for _ in range(80):                            # 16 tau: every blade settles on it
        sim.step({}, 0.05)
    assert not sim.state.unsettled.any()
    fresh = step_alike_fresh(sim, lodge)
    assert np.array_equal(sim.state.nodes.numpy(), fresh.state.nodes.numpy())


def test_patch_boxes_follow_blades_laid_on_a_new_pose_without_moving():
    """A patch coming back from a billboard (eq. 19, `tufts_to_blades`) whose tufts settled
    on a new lodge gets its blades laid straight onto a new lodged pose and is marked
    unsettled; the bending then finds them settled and moves nothing. The box kept from before
    must not be used when the tank comes: the hits are those of a simulation that never saw
    the upright field."""
    yaw = 0.3
    sim = tank_sim()
    sim.step({'tank': TANK_POSE}, 0.05)            # the boxes of the upright patches kept
    model, state = sim.model, sim.state
    count, bpp = model.layout.patch_count, model.layout.blades_per_patch
    up = np.tile(np.float32([0.0, 0.0, 1.0]), (count, 1))
    tilt = np.float32([-0.9 * math.sin(yaw), 0.9 * math.cos(yaw), 0.55])
    tilt = np.tile(tilt / np.linalg.norm(tilt), (count, 1))   # toward the tank's left
    tuft = np.zeros(bpp, dtype=np.int32)           # one tuft per patch, settled on its lodge
    every = wp.array(np.arange(count, dtype=np.int32))     # grid patch = its storage, here
    wp.launch(tufts_to_blades, dim=count * bpp, device='cpu', inputs=[
        every, every, bpp, 1, wp.array(tuft), state.nodes,
        model.segments, model.length, model.rest_tip_z, state.lodge,
        wp.array(tilt, dtype=wp.vec3), wp.array(tilt, dtype=wp.vec3),
        wp.array(up, dtype=wp.vec3), wp.array(up, dtype=wp.vec3), GROUND_CLEARANCE])
    assert (state.lodge.numpy()[:, 2] < 0.7).all()
    state.unsettled[:] = True                       # what LodStage.begin does
    nodes, lodge = state.nodes.numpy().copy(), state.lodge.numpy().copy()
    sim.step({}, 0.05)
    assert np.array_equal(sim.state.nodes.numpy(), nodes), 'laid exactly on the lodged pose'
    step_alike_fresh(sim, lodge)


def test_patch_boxes_are_kept_per_state(tank_model):
    """One solver stepping two states collides each state with boxes of its own blades, as a
    solver that only ever saw that state; after resident steps (CPU) no kept box is stale."""
    control = control_of(TANK_POSE)
    left = np.array([-math.sin(0.3), math.cos(0.3)])

    def leaning():
        st = new_state(tank_model)
        lean(tank_model, st, left, 1.0)
        st.unsettled[:] = False                     # settled on its lodged pose
        return st
    shared = SolverTrample(tank_model, SolverConfig(precision=3), threads=1)
    upright, other = new_state(tank_model), leaning()
    shared.step(upright, [control], 0.05)
    shared.step(other, [control], 0.05)
    reference = leaning()
    SolverTrample(tank_model, SolverConfig(precision=3), threads=1).step(reference, [control],
                                                                       0.05)
    assert np.count_nonzero(reference.num.numpy()) > 200
    assert np.array_equal(other.num.numpy(), reference.num.numpy())
    assert np.array_equal(other.nodes.numpy(), reference.nodes.numpy())
    # The resident step moves blades without keeping boxes: every box the next host step
    # would use must still be the box of its patch's vertices.
    shared.step(upright, [control], 0.05)
    shared.resident = True
    for i in range(6):
        pose = VehiclePose.from_xy_yaw(-1.6 + 0.25 * (i + 1), 0.35, 0.3, speed=5.0)
        shared.step(upright, [control_of(pose)], 0.05)
    shared._keep_bounds(upright)                    # what the host step does first
    cache = shared.cache(upright)
    valid = cache.bounds_valid.numpy() != 0
    nodes = upright.nodes.numpy().reshape(tank_model.segments + 1, -1,
                                          tank_model.layout.blades_per_patch, 3)
    lo, hi = nodes.min(axis=(0, 2)), nodes.max(axis=(0, 2))
    assert np.array_equal(cache.bounds_lo.numpy()[valid], lo[valid])
    assert np.array_equal(cache.bounds_hi.numpy()[valid], hi[valid])


@pytest.mark.parametrize('depth', [3, EXACT_DEPTH])
def test_collide_is_identical_with_one_and_two_threads(tank_model, depth):
    control = control_of(TANK_POSE)
    one = collide_once(tank_model, depth, control, cull=False, threads=1)
    two = collide_once(tank_model, depth, control, cull=False, threads=2)
    for name in ('num', 'force', 'normal', 'gen'):
        assert np.array_equal(getattr(one, name).numpy(), getattr(two, name).numpy()), name


@pytest.mark.parametrize('depth', [1, 2, 3, 5, 8])
def test_skipping_boxes_that_hold_their_children_changes_no_hit(depth):
    """The descent goes straight to the children of a box that holds both (`children_inside`);
    with that shortcut switched off (every box tested) the hits and normals are the same."""
    model = build_model(FIELD, [VehicleSpec()], 'cpu')
    flags = model.vehicles[0].arrays.children_inside
    assert flags.numpy()[0] == 1 and flags.numpy().sum() > 10      # the root holds its halves
    for pose in (TANK_POSE, VehiclePose.from_xy_yaw(0.4, -0.8, 2.0, speed=4.0)):
        control = control_of(pose)
        fast = collide_once(model, depth, control)
        flags.zero_()
        slow = collide_once(model, depth, control)
        flags.assign(model.vehicles[0].tree.children_inside().astype(np.int32))
        for name in ('num', 'force', 'normal'):
            assert np.array_equal(getattr(fast, name).numpy(), getattr(slow, name).numpy()), name
        assert np.count_nonzero(fast.num.numpy()) > 50


# -- (d) no blade vertex inside the mesh after exact steps ----------------------------------------

def _vertices_inside(points: np.ndarray, tol: float = 1e-4) -> np.ndarray:
    """Indices of vehicle-frame points inside a closed tank part and deeper than tol."""
    bad = []
    for part in tank_parts():
        tris = np.asarray(part.triangles, np.float64)
        lo, hi = part.bounds
        sel = np.flatnonzero(np.all((points > lo - tol) & (points < hi + tol), axis=1))
        if sel.size == 0:
            continue
        inside = sel[winding_number(points[sel], tris) > 0.5]
        if inside.size:
            deep = point_triangle_distance(points[inside], tris) > tol
            bad.extend(inside[deep].tolist())
    return np.unique(np.array(bad, dtype=np.int64))


def test_inside_reference_sanity():
    pts = np.array([[0.0, 1.45, 0.45],     # middle of the left track
                    [0.0, -1.45, 0.02],    # just inside the right track's ground run
                    [0.0, 0.0, 0.2],       # under the hull, between the tracks
                    [0.0, 1.45, 0.005],    # under the track, above the ground
                    [5.0, 0.0, 0.2]])
    assert _vertices_inside(pts).tolist() == [0, 1]
    for part in tank_parts():
        assert part.is_watertight


def test_no_blade_vertex_inside_tank_after_exact_steps():
    sim = Simulation(FIELD, [VehicleSpec()], SolverConfig(precision=EXACT_DEPTH), device='cpu',
                     threads=1)
    parts = tank_parts()
    assert sum(len(p.faces) for p in parts) == len(sim.vehicle_triangles('tank'))
    dt, speed = 0.04, 5.0
    checked = 0
    for i in range(16):
        pose = VehiclePose.from_xy_yaw(-4.2 + speed * dt * i, 0.2, 0.05, speed=speed)
        sim.step({'tank': pose}, dt)
        if i % 5 == 0 or i == 15:
            control = control_of(pose)
            verts = sim.blade_vertices().reshape(-1, 3)
            bad = _vertices_inside(to_vehicle(verts, control))
            assert bad.size == 0, (f'step {i}: {bad.size} blade vertices inside the tank, '
                                   f'e.g. {verts[bad[:3]]}')
            checked += 1
    # The tracks did press grass this pass (the check is not vacuous).
    flat = sim.blade_vertices()[:, -1, 2] < 0.05
    assert flat.sum() > 300 and checked == 4


# -- (e) equivalent normal of a box vehicle -------------------------------------------------------

BOX_LO, BOX_HI = np.array([-2.0, -1.5, 0.1]), np.array([2.0, 1.5, 1.1])


@pytest.fixture(scope='module')
def box_model(tmp_path_factory):
    box = trimesh.creation.box(extents=BOX_HI - BOX_LO)
    box.apply_translation(0.5 * (BOX_LO + BOX_HI))
    path = tmp_path_factory.mktemp('box') / 'box.stl'
    box.export(path)
    return build_model(FIELD, [VehicleSpec(name='box', mesh=str(path), leaf_size=1)], 'cpu')


def _preorder(tree) -> list[int]:
    order, stack = [], [0]
    while stack:
        n = stack.pop()
        order.append(n)
        if tree.left[n] >= 0:
            stack += [int(tree.right[n]), int(tree.left[n])]
    return order


def reference_normals(tree, a, b, depth, eqn_min):
    """Per segment a-b (vehicle frame): (hit, normal, ambiguous) as documented.

    Depth d: a node is entered if the segment meets its box and its parent was entered; the
    first node in left-first pre-order at depth d (or a leaf) gives the normal: the direction
    of its eq. 8 normal sum(S_i N_i) / sum(S_i), computed here from its triangles, or, if that
    is shorter than eqn_min, the outward normal of the box face nearest (relative to the half
    size) to the segment's midpoint. Exact: the first triangle met going from a to b.
    """
    s = len(a)
    ambiguous = np.zeros(s, bool)
    hit = np.zeros(s, bool)
    normal = np.zeros((s, 3))
    tris_all = tree.triangles.astype(np.float64)
    if depth >= EXACT_DEPTH:
        p0, p1, p2 = tris_all[None, :, 0], tris_all[None, :, 1], tris_all[None, :, 2]
        c = triangle_clearance(a[:, None], b[:, None], p0, p1, p2)        # (S, T)
        n = np.cross(p1 - p0, p2 - p0)[0]
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        da = ((a[:, None] - p0) * n).sum(-1)
        db = ((b[:, None] - p0) * n).sum(-1)
        t = np.where(c < 0.0, da / np.where(da != db, da - db, 1.0), np.inf)
        first = np.argmin(t, axis=1)
        hit = np.isfinite(t[np.arange(s), first])
        normal[hit] = n[first[hit]]
        ambiguous = (np.abs(c) <= BAND).any(axis=1)
        # Two different faces met at (almost) the same point: the order is a float32 matter.
        seg_len = np.linalg.norm(b - a, axis=1)[:, None]
        t_first = np.where(hit, t[np.arange(s), first], 0.0)[:, None]
        close = np.isfinite(t) & ((t - t_first) * seg_len < 1e-5)
        differ = np.abs(n[None] - normal[:, None]).max(-1) > 1e-6
        ambiguous |= hit & (close & differ).any(axis=1)
        return hit, normal, ambiguous
    entered = {}
    for node in _preorder(tree):
        parent_in = np.ones(s, bool) if node == 0 else entered[_parent(tree, node)]
        clr = sat_clearance(a, b, tree.center[node].astype(np.float64),
                            tree.axes[node].astype(np.float64),
                            tree.half[node].astype(np.float64))
        ambiguous |= parent_in & (np.abs(clr) <= BAND)
        entered[node] = parent_in & (clr < 0.0)
        if not (tree.left[node] < 0 or tree.depth[node] >= depth):
            continue
        take = entered[node] & ~hit
        t0, cnt = int(tree.tri_start[node]), int(tree.tri_count[node])
        tris = tris_all[t0:t0 + cnt]
        cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        eqn = cross.sum(0) / np.linalg.norm(cross, axis=1).sum()    # eq. 8
        if np.linalg.norm(eqn) >= eqn_min:
            normal[take] = eqn / np.linalg.norm(eqn)     # the node acts as one (unit) face
        else:
            axes = tree.axes[node].astype(np.float64)
            q = (0.5 * (a + b) - tree.center[node]) @ axes.T
            r = np.abs(q) / np.maximum(tree.half[node].astype(np.float64), 1e-6)
            best = np.argmax(r, axis=1)
            srt = np.sort(r, axis=1)
            ambiguous |= take & (srt[:, 2] - srt[:, 1] < 1e-5)
            sign = np.where(q[np.arange(s), best] >= 0.0, 1.0, -1.0)
            normal[take] = (sign[:, None] * axes[best])[take]
        hit |= take
    return hit, normal, ambiguous


def _parent(tree, node):
    return int(np.flatnonzero((tree.left == node) | (tree.right == node))[0])


def test_box_normal_at_depth_zero_and_exact_is_the_bottom_face(box_model):
    """Identity pose: blades well inside the footprint meet the bottom face only (hand value)."""
    pose = VehiclePose((0.0, 0.0, 0.0), velocity=(5.0, 0.0, 0.0))
    root = box_model.host_root
    inner = (np.abs(root[:, 0]) < 1.2) & (np.abs(root[:, 1]) < 0.9)
    tall = box_model.rest_tip_z.numpy() > 0.11                      # reaches z = 0.1
    for depth in (0, EXACT_DEPTH):
        state = collide_once(box_model, depth, control_of(pose))
        num, normal, force = state.num.numpy(), state.normal.numpy(), state.force.numpy()
        sel = inner & tall
        assert sel.sum() > 1000
        assert np.all(num[sel] > 0)
        # Depth 0: the closed box's eq. 8 normal cancels to 0, so the nearest face (bottom)
        # acts; exact: the bottom face's triangles are crossed. Both give (0, 0, -1).
        assert np.allclose(normal[sel], [0.0, 0.0, -1.0], atol=1e-6), depth
        assert np.allclose(force[sel], [0.0, 0.0, -5.0], atol=1e-5), depth   # eq. 7
        assert not np.any(num[~tall & inner])
    # Exact counts only the segment crossing the bottom face; depth 0 every segment in the box.
    exact = collide_once(box_model, EXACT_DEPTH, control_of(pose)).num.numpy()
    assert np.all(exact[inner & tall] == 1)


@pytest.mark.parametrize('depth', [0, 1, 2, 3, 4, 5, EXACT_DEPTH])
def test_box_normal_matches_hand_descent(box_model, depth):
    pose = VehiclePose.from_xy_yaw(0.3, -0.2, 0.4, speed=4.0)
    control = control_of(pose)
    cfg = SolverConfig(precision=depth)
    state = collide_once(box_model, depth, control)
    tree = box_model.vehicles[0].tree
    nodes = new_state(box_model).nodes.numpy()
    local = to_vehicle(nodes, control)
    segs = box_model.segments
    nblades = local.shape[1]
    a = local[:-1].transpose(1, 0, 2).reshape(-1, 3)
    b = local[1:].transpose(1, 0, 2).reshape(-1, 3)
    # Blades near the box only (others cannot reach a box 10 cm above the ground).
    near = np.all((local.max(0) > BOX_LO - 0.05) & (local.min(0) < BOX_HI + 0.05), axis=1)
    rows = np.repeat(near, segs)
    hit, n_veh, amb = reference_normals(tree, a[rows], b[rows], depth, cfg.eqn_min)
    hit = hit.reshape(-1, segs)
    n_veh = n_veh.reshape(-1, segs, 3)
    amb = amb.reshape(-1, segs).any(axis=1)
    count = hit.sum(axis=1)
    mean = (n_veh * hit[..., None]).sum(1) / np.maximum(count, 1)[:, None]
    want = mean @ control.rotation.T
    want[:, 2] = np.minimum(want[:, 2], 0.0)          # pressed down or aside, never lifted
    idx = np.flatnonzero(near)
    num = state.num.numpy()
    normal = state.normal.numpy()
    ok = ~amb
    assert amb.sum() <= 0.02 * near.sum(), amb.sum()
    assert not num[np.flatnonzero(~near)].any()
    assert np.array_equal(num[idx[ok]], count[ok])
    hitb = ok & (count > 0)
    assert hitb.sum() > 1000
    err = np.abs(normal[idx[hitb]] - want[hitb]).max(axis=1)
    assert err.max() < 1e-5, (depth, idx[hitb][np.argmax(err)], err.max())
    force = state.force.numpy()[idx[hitb]]
    assert np.allclose(force, 4.0 * want[hitb], atol=1e-4)       # eq. 7: |V| * EqN
    if depth in (1, 2, 3):
        # Not every blade gets the bottom normal at mid depths: the check is not trivial.
        assert np.abs(want[hitb] - [0.0, 0.0, -1.0]).max() > 0.1 or depth == 0
    assert nblades == box_model.blade_count
