"""`penetration.blade_clear`, the test that lets `first_inside` skip a blade's segment walk.

Blades are polylines scattered around the built-in tank's surface (vehicle frame = map frame
at the origin pose). A blade the test clears must meet no triangle (exact segment-triangle
test in float64, independent of the kernels), and `first_inside` with the skip must give
what the walk without it gives (a reference kernel here walks every blade).
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from grass_sim import FieldConfig, Simulation, SolverConfig, VehiclePose, VehicleSpec
from grass_sim.kernels.penetration import (
    blade_clear,
    first_inside,
    VehicleFloors,
)
from grass_sim.vehicle import load_vehicle_mesh

SEGMENTS = 4
BLADES = 3000


def _blades(tri: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(SEGMENTS + 1, BLADES, 3) polylines: roots within 6 cm of random surface points (a third
    on the ground below them), segments 2-6 cm long in random directions."""
    face = rng.integers(0, len(tri), BLADES)
    u, v = rng.random(BLADES), rng.random(BLADES)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    surface = tri[face, 0] + u[:, None] * (tri[face, 1] - tri[face, 0]) \
        + v[:, None] * (tri[face, 2] - tri[face, 0])
    root = surface + rng.uniform(-0.06, 0.06, (BLADES, 3))
    ground = rng.random(BLADES) < 1.0 / 3.0
    root[ground, 2] = 0.0
    nodes = [root]
    for _ in range(SEGMENTS):
        step = rng.normal(size=(BLADES, 3))
        step *= rng.uniform(0.02, 0.06, (BLADES, 1)) / np.linalg.norm(step, axis=1, keepdims=True)
        nodes.append(nodes[-1] + step)
    return np.stack(nodes).astype(np.float32)


def _meets(p: np.ndarray, q: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(len(p),) bool: does segment p-q meet any triangle (closed segment, closed triangle,
    float64; Moller-Trumbore without an epsilon but for the parallel case)?"""
    p, q, tri = p.astype(np.float64), q.astype(np.float64), tri.astype(np.float64)
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    out = np.zeros(len(p), dtype=bool)
    for i in range(len(p)):
        d = q[i] - p[i]
        h = np.cross(d, e2)
        det = np.einsum('ij,ij->i', e1, h)
        ok = np.abs(det) > 1e-18
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = p[i] - a
        bu = np.einsum('ij,ij->i', s, h) * inv
        qv = np.cross(s, e1)
        bv = (qv @ d) * inv
        t = np.einsum('ij,ij->i', qv, e2) * inv
        out[i] = bool(np.any(ok & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t >= 0) & (t <= 1)))
    return out


@wp.kernel
def _clear_kernel(mesh: wp.uint64, nodes: wp.array2d(dtype=wp.vec3), segments: int,
                  out: wp.array(dtype=wp.int32)):
    b = wp.tid()
    xf = wp.transform_identity()
    a = nodes[0, b]
    lo = a
    hi = a
    for k in range(1, segments + 1):
        lo = wp.min(lo, nodes[k, b])
        hi = wp.max(hi, nodes[k, b])
    out[b] = int(blade_clear(mesh, xf, nodes, b, segments, a, lo, hi))


@wp.kernel
def _first_kernel(nodes: wp.array2d(dtype=wp.vec3), segments: int, clearance: float,
                  vehicle_count: int, mesh_ids: wp.array(dtype=wp.uint64),
                  control: wp.array2d(dtype=wp.float32), lo: wp.array(dtype=wp.vec3),
                  hi: wp.array(dtype=wp.vec3), margin: float, floors: VehicleFloors,
                  walking: VehicleFloors, skip: wp.array(dtype=wp.int32),
                  walk: wp.array(dtype=wp.int32)):
    """skip[b]: `first_inside` with `blade_clear` (floors.clear = 1); walk[b]: the same with
    the same floors but clear = 0 (every blade it does not reject before the walk is walked,
    as on CUDA)."""
    b = wp.tid()
    skip[b] = first_inside(nodes, b, segments, clearance, vehicle_count, mesh_ids, control, lo,
                           hi, margin, floors)
    walk[b] = first_inside(nodes, b, segments, clearance, vehicle_count, mesh_ids, control, lo,
                           hi, margin, walking)


@pytest.fixture(scope='module')
def tank_triangles() -> np.ndarray:
    mesh = load_vehicle_mesh('builtin:tank')
    return np.asarray(mesh.triangles, dtype=np.float32)


def test_cleared_blades_meet_no_triangle(tank_triangles):
    rng = np.random.default_rng(7)
    tri = tank_triangles
    mesh = wp.Mesh(points=wp.array(tri.reshape(-1, 3), dtype=wp.vec3, device='cpu'),
                   indices=wp.array(np.arange(tri.size // 3, dtype=np.int32), dtype=wp.int32,
                                    device='cpu'))
    nodes = _blades(tri, rng)
    out = wp.zeros(BLADES, dtype=wp.int32, device='cpu')
    wp.launch(_clear_kernel, dim=BLADES, inputs=[mesh.id, wp.array(nodes, dtype=wp.vec3,
                                                                    device='cpu'), SEGMENTS, out],
              device='cpu')
    clear = out.numpy() != 0
    # Only candidates near a blade can matter: the triangles whose boxes come within 10 cm.
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    met = np.zeros(BLADES, dtype=bool)
    for k in range(SEGMENTS):
        p, q = nodes[k], nodes[k + 1]
        for i in range(BLADES):
            blo, bhi = np.minimum(p[i], q[i]) - 0.1, np.maximum(p[i], q[i]) + 0.1
            near = np.all((lo <= bhi) & (hi >= blo), axis=1)
            if near.any() and not met[i]:
                met[i] = _meets(p[i:i + 1], q[i:i + 1], tri[near])[0]
    assert not np.any(clear & met), 'a blade cleared meets a triangle'
    # The population holds both kinds, and the test clears most blades that meet nothing.
    assert met.sum() > 100
    assert clear.sum() > 0.5 * (~met).sum()


def test_first_inside_with_the_skip_equals_the_walk(tank_triangles):
    sim = Simulation(FieldConfig(size=(3.0, 2.0)), [VehicleSpec()], SolverConfig(), device='cpu')
    sim.step({'tank': VehiclePose.from_xy_yaw(0.3, -0.2, 0.4, speed=1.0)}, 0.02)
    solver = sim.solver
    assert solver._floors.clear == 1, 'the CPU takes blade_clear (CUDA walks at once)'
    rng = np.random.default_rng(11)
    local = _blades(tank_triangles, rng)
    # Vehicle frame -> map frame at the pose (yaw about z, then the position).
    c, s = np.cos(0.4), np.sin(0.4)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)
    nodes = (local @ rot.T + np.array([0.3, -0.2, 0.0], dtype=np.float32)).astype(np.float32)
    args = [wp.array(nodes, dtype=wp.vec3, device='cpu'), SEGMENTS,
            solver.config.ground_clearance, len(solver.model.vehicles), solver._mesh_ids,
            solver._control, solver._mesh_lo, solver._mesh_hi, 1.5 * 0.3, solver._floors]
    walking = VehicleFloors()
    walking.z, walking.grid, walking.dims = (solver._floors.z, solver._floors.grid,
                                             solver._floors.dims)
    walking.clear = 0
    args.append(walking)
    skip = wp.zeros(BLADES, dtype=wp.int32, device='cpu')
    walk = wp.zeros(BLADES, dtype=wp.int32, device='cpu')
    wp.launch(_first_kernel, dim=BLADES, inputs=args + [skip, walk], device='cpu')
    skip, walk = skip.numpy(), walk.numpy()
    np.testing.assert_array_equal(skip, walk)
    assert np.count_nonzero(walk) > 100          # blades inside the tank
    assert np.count_nonzero(walk == 0) > 100     # and blades outside it
