"""No blade left inside a vehicle (issue 13): after every step, no blade vertex and no point of a
segment is more than 1 cm inside the tank (1 mm at `exact`), at every precision from the
default up; blades that never enter the mesh are untouched by the pass, to the bit.

Independent expectation: the tank's closed parts as built (`tank_parts`, trimesh), a NumPy
generalised winding number per part for inside, trimesh's closest point on each triangle for the
depth; a point's penetration is at most its height above the ground clearance (the ground bounds
the vehicle: see `grass_sim.kernels.penetration`).
"""

import math

import numpy as np
import pytest
import trimesh

from grass_sim import FieldConfig, Simulation, SolverConfig, VehiclePose, VehicleSpec
from grass_sim.bench.penetration import max_penetration
from grass_sim.config import AUTO_DEPTH, EXACT_DEPTH
from grass_sim.solver.solver import SolverTrample
from grass_sim.vehicle.tank import tank_parts, TRACK_BOTTOM_Z

FIELD = FieldConfig(size=(3.0, 2.0), blades_per_cell=256)
CLEARANCE = SolverConfig().ground_clearance
SAMPLES = 8
"""Points per segment, ends included."""
PRECISIONS = [AUTO_DEPTH, 3, 5, 8, EXACT_DEPTH]
"""Every precision from the default (`auto`) up."""


def _winding(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    out = np.zeros(len(points))
    for s in range(0, len(points), 256):
        v = tris[None] - points[s:s + 256, None, None, :]
        a, b, c = v[:, :, 0], v[:, :, 1], v[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = (a * np.cross(b, c)).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (a * c).sum(-1) * lb + (b * c).sum(-1) * la
        out[s:s + 256] = (2.0 * np.arctan2(det, den)).sum(-1) / (4.0 * math.pi)
    return out


def _distance(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    best = np.full(len(points), np.inf)
    for p_i, p in enumerate(points):
        q = trimesh.triangles.closest_point(tris, np.repeat(p[None], len(tris), axis=0))
        best[p_i] = np.linalg.norm(q - p, axis=1).min()
    return best


def penetration(points_map: np.ndarray, pose: VehiclePose) -> np.ndarray:
    """Penetration [m] of map-frame points (P, 3) into the tank at `pose`."""
    rot = pose.rotation()
    q = (points_map - np.asarray(pose.position)) @ rot
    depth = np.zeros(len(q))
    for part in tank_parts():
        tris = np.asarray(part.triangles, np.float64)
        lo, hi = part.bounds
        sel = np.flatnonzero(np.all((q > lo) & (q < hi), axis=1))
        if sel.size:
            sel = sel[_winding(q[sel], tris) > 0.5]
        if sel.size:
            depth[sel] = np.maximum(depth[sel], _distance(q[sel], tris))
    return np.minimum(depth, np.maximum(points_map[:, 2] - CLEARANCE, 0.0))


def blade_points(sim: Simulation) -> np.ndarray:
    """Vertices and SAMPLES points along every segment of every blade, map frame [m]."""
    v = sim.blade_vertices().astype(np.float64)
    t = np.linspace(0.0, 1.0, SAMPLES)[None, None, :, None]
    return (v[:, :-1, None] + t * (v[:, 1:, None] - v[:, :-1, None])).reshape(-1, 3)


def turned(i: int) -> VehiclePose:
    """A turning pass: the tank's heading sweeps 0.5 rad while it crosses the field."""
    yaw = 0.6 + 0.04 * i
    return VehiclePose.from_xy_yaw(-3.9 + 0.2 * i * math.cos(yaw), -3.0 + 0.2 * i * math.sin(yaw),
                                   yaw, speed=5.0)


def straight(i: int) -> VehiclePose:
    return VehiclePose.from_xy_yaw(-4.6 + 0.2 * i, -0.3, 0.05, speed=5.0)


def test_penetration_reference_sanity():
    pose = VehiclePose.from_xy_yaw(1.0, 2.0, 0.5)
    local = np.array([[0.0, 1.45, 0.45],           # middle of the left track: 0.3 m deep
                      [0.0, -1.45, 0.02],          # 1 cm inside the right track's ground run
                      [0.0, 0.0, 0.2],             # under the hull, between the tracks
                      [0.0, 1.45, 0.005],          # under the track, above the ground
                      [5.0, 0.0, 0.2]])
    pts = local @ pose.rotation().T + np.asarray(pose.position)
    got = penetration(pts, pose)
    assert got[0] == pytest.approx(0.3, abs=1e-6)
    assert got[1] == pytest.approx(0.02 - TRACK_BOTTOM_Z, abs=1e-6)
    assert got[2:].tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize('path', [straight, turned], ids=['straight', 'turned'])
@pytest.mark.parametrize('precision', PRECISIONS, ids=lambda p: 'exact' if p >= EXACT_DEPTH
                         else str(p))
def test_no_blade_point_inside_the_tank_after_a_step(precision, path):
    sim = Simulation(FIELD, [VehicleSpec()], SolverConfig(precision=precision), device='cpu',
                     threads=1)
    limit = 1e-3 if precision >= EXACT_DEPTH else 1e-2
    pressed = 0
    for i in range(26):
        pose = path(i)
        sim.step({'tank': pose}, 0.04)
        if i % 8 == 7:
            pts = blade_points(sim)
            worst = penetration(pts, pose)
            assert worst.max() <= limit, f'step {i}: a blade point {worst.max():.4f} m inside'
            pressed += int(np.count_nonzero(sim.blade_vertices()[:, -1, 2] < 0.02))
    assert pressed > 100        # the tracks did lay grass down: the check is not vacuous


def test_resident_step_presses_blades_out_too():
    """The device-resident step (run on the CPU) takes the same deformation kernel."""
    sim = Simulation(FIELD, [VehicleSpec()], SolverConfig(precision=3), device='cpu')
    sim.solver = SolverTrample(sim.model, sim.solver_config, threads=1, resident=True)
    for i in range(16):
        pose = straight(i)
        sim.step({'tank': pose}, 0.04)
    assert penetration(blade_points(sim), pose).max() <= 1e-2
    assert np.count_nonzero(sim.blade_vertices()[:, -1, 2] < 0.02) > 20


@pytest.mark.parametrize('precision', [0, 3])
def test_blades_never_inside_are_untouched(precision):
    """Grass between the tracks, under the hull (its bottom at 0.45 m, above every blade): the
    blades are hit (the loose boxes reach them) but never inside the mesh, so the run gives the
    same state, to the bit, as a run without the pass."""
    field = FieldConfig(size=(2.0, 1.0), blades_per_cell=256)
    on, off = (Simulation(field, [VehicleSpec()], SolverConfig(precision=precision),
                          device='cpu', threads=1) for _ in range(2))
    off.solver.press_out = False
    hit = 0
    for i in range(30):
        pose = VehiclePose.from_xy_yaw(-4.6 + 0.25 * i, 0.0, 0.0, speed=5.0)
        for sim in (on, off):
            sim.step({'tank': pose}, 0.05)
        hit += int(np.count_nonzero(off.state.num.numpy()))
        if i % 6 == 0:
            assert penetration(blade_points(off), pose).max() == 0.0
    for name in ('nodes', 'lodge', 'num', 'force'):
        assert np.array_equal(getattr(on.state, name).numpy(), getattr(off.state, name).numpy())
    if precision == 0:
        assert hit > 1000        # the root box reached the grass: the pass had blades to test


def test_bench_measure_agrees_with_the_reference():
    """`grass_sim.bench.penetration.max_penetration` (the bench's `max_penetration_m`) against
    this file's reference, on a state left with blades inside (the pass off)."""
    sim = Simulation(FIELD, [VehicleSpec()], SolverConfig(precision=3), device='cpu', threads=1)
    sim.solver.press_out = False
    sim.time_step = 0.04        # coarse steps: blades are left deep inside (>= 5 cm)
    for i in range(20):
        pose = straight(i)
        sim.step({'tank': pose}, 0.04)
    want = penetration(blade_points(sim), pose).max()
    assert want > 0.05
    assert max_penetration(sim, CLEARANCE) == pytest.approx(want, abs=1e-6)
