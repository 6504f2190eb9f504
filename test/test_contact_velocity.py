"""Contact-point velocity (issue 13): the force at a contact is |v + w x r| EqN (eq. 7 with the
velocity of the contact point, not of the vehicle origin), and a blade lodges along that
point's horizontal direction of travel.

Expectations are independent of the kernels: the ring a tank turning on the spot sweeps is
computed from the mesh's track strips with NumPy/trimesh geometry, derived angular velocities
against the analytic rate of a constant turn, the Odometry twist against rotation matrices
built here (trimesh.transformations).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import trimesh

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehicleControl, VehiclePose
from grass_sim.core.inputs import (
    held_still,
    InputLimits,
    pose_from_fields,
    PoseGate,
    relative_rotation_rate,
    VelocityEstimate,
)
from grass_sim.core.simulation import Simulation
from grass_sim.vehicle.mesh import load_vehicle_mesh

TURN_FIELD = FieldConfig(size=(8.0, 8.0), blades_per_cell=256)
"""Holds the ring the full-size tank sweeps about its origin (outer radius about 3.2 m)."""
TRAMPLED = 50
"""Map value [percent flattened] at and above which a cell counts as trampled (the threshold
of `TramplingMap.trampled_area`)."""
S = 1_000_000_000


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw))


def track_ring(mesh: trimesh.Trimesh, height: float = 0.05) -> tuple[float, float]:
    """Inner and outer radius [m] about the vehicle origin of the ground-level parts of the mesh
    (every triangle within `height` of its lowest point: the track strips), in the horizontal
    plane: the nearest and the farthest point of those triangles, sampled densely."""
    tri = mesh.triangles
    low = tri[(tri[:, :, 2] < mesh.bounds[0, 2] + height).all(axis=1)]
    assert len(low) > 0
    n = 40
    a, b = np.meshgrid(np.arange(n + 1), np.arange(n + 1))
    keep = a + b <= n
    u, v = a[keep] / n, b[keep] / n
    pts = (low[:, None, 0] * (1 - u - v)[None, :, None] + low[:, None, 1] * u[None, :, None]
           + low[:, None, 2] * v[None, :, None])
    r = np.hypot(pts[..., 0], pts[..., 1])
    return float(r.min()), float(r.max())


def turn_on_the_spot(rate: float, given: bool, seconds: float = 3.5, dt: float = 0.02):
    """The tank at the field's centre turning about its origin at `rate` [rad/s], v = 0; its
    angular velocity given with each pose, or (given=False) derived from the poses."""
    sim = Simulation(TURN_FIELD, [VehicleSpec()], SolverConfig(precision=3), device='cpu')
    for k in range(int(round(seconds / dt))):
        w = (0.0, 0.0, rate) if given else None
        sim.step({'tank': VehiclePose((0.0, 0.0, 0.0), _yaw_quat(rate * k * dt),
                                      (0.0, 0.0, 0.0), angular_velocity=w)}, dt)
    return sim


def test_track_ring_of_the_builtin_tank_is_what_its_drawing_says():
    # The tracks of the built-in tank lie at |y| 1.15..1.75 m (its geometry), so the ring's
    # inner radius is their inner edge; the outer one is a track strip's far corner.
    r_in, r_out = track_ring(load_vehicle_mesh('builtin:tank'))
    assert r_in == pytest.approx(1.15, abs=0.01)
    assert 2.5 < r_out < 3.6


@pytest.mark.parametrize('given', [True, False], ids=['given', 'derived'])
def test_tank_turning_on_the_spot_flattens_the_ring_its_tracks_sweep(given):
    r_in, r_out = track_ring(load_vehicle_mesh('builtin:tank'))
    grid = turn_on_the_spot(1.0, given).trampling_map()
    x, y = grid.cell_centers()
    r = np.hypot(x, y)
    cell = grid.resolution
    ring = (r > r_in + cell) & (r < r_out - cell)
    inside = r < r_in - 2 * cell
    outside = (r > r_out + 2 * cell) & (grid.data >= 0)
    assert ring.sum() > 100 and inside.sum() > 20 and outside.sum() > 100
    assert np.mean(grid.data[ring] >= TRAMPLED) > 0.9
    assert np.all(grid.data[inside] < 10)
    assert np.all(grid.data[outside] < 10)


def test_tank_standing_still_flattens_nothing():
    # The contrast of the turn: same poses without the turn (v = 0, w = 0), no force (eq. 7).
    sim = turn_on_the_spot(0.0, True, seconds=1.0)
    assert np.all(sim.trampling_map().data < TRAMPLED)


def _drive(speed: float, given: bool) -> Simulation:
    """Half-size tank heading +x over a 6 m x 4 m field driving at `speed` [m/s] along its
    heading (negative: reversing) for 0.5 s, its velocity given or derived from the poses."""
    field = FieldConfig(size=(6.0, 4.0), blades_per_cell=256)
    sim = Simulation(field, [VehicleSpec(scale=(0.5, 0.5, 0.5))], SolverConfig(precision=3),
                     device='cpu')
    dt = 0.02
    for k in range(25):
        pose = VehiclePose.from_xy_yaw(speed * k * dt, 0.0, 0.0,
                                       speed=speed if given else None)
        sim.step({'tank': pose}, dt)
    return sim


@pytest.mark.parametrize('given', [True, False], ids=['given', 'derived'])
def test_reversing_vehicle_pushes_backward(given):
    # What the last step's collision wrote for the blades it hit: their travel direction (the
    # direction the deformation lodges a pressed-down blade along) is the way the contact
    # points move, backward for a reversing vehicle, forward for one driving ahead; the force
    # is |v| EqN (eq. 7, no turn: every contact point moves at v).
    for speed, sign in ((-3.0, -1.0), (3.0, 1.0)):
        st = _drive(speed, given).state
        hit = st.num.numpy() > 0
        assert hit.sum() > 200
        travel = st.travel_dir.numpy()[hit]
        assert travel == pytest.approx(np.tile([sign, 0.0, 0.0], (hit.sum(), 1)), abs=1e-6)
        force = np.linalg.norm(st.force.numpy()[hit], axis=1)
        assert np.all(force <= 3.0 * (1 + 1e-6)) and force.max() > 0.5 * 3.0


def test_turning_vehicle_pushes_along_its_arc():
    # Turning on the spot at w = +1 rad/s about z: a contact point at r moves at w x r, so each
    # hit blade's travel direction is the tangent z x r / |r| at its place (the contact point
    # is within a blade's reach of its root: a few degrees at r > 1.1 m), and its force is at
    # most |w| (|r| + blade length) (eq. 7 with the contact point's speed, |EqN| <= 1).
    sim = turn_on_the_spot(1.0, True, seconds=0.3)
    st = sim.state
    hit = st.num.numpy() > 0
    assert hit.sum() > 500
    root = sim.model.host_root[hit]
    r = np.hypot(root[:, 0], root[:, 1])
    tangent = np.stack([-root[:, 1], root[:, 0], 0.0 * r], axis=1) / r[:, None]
    travel = st.travel_dir.numpy()[hit]
    assert np.all(np.einsum('ij,ij->i', travel, tangent) > math.cos(0.2))
    assert travel[:, 2] == pytest.approx(np.zeros(hit.sum()), abs=0.0)
    force = np.linalg.norm(st.force.numpy()[hit], axis=1)
    assert np.all(force <= 1.0 * (r + sim.model.max_length) + 1e-5)
    # Farther from the turn centre, faster, harder: outer blades get more force.
    assert force[r > 2.5].mean() > 1.5 * force[r < 1.6].mean()


def test_derived_angular_velocity_is_the_yaw_rate_of_a_constant_turn():
    # A vehicle on a circle of radius 2 m at 0.7 rad/s, heading along it; dt 0.02 s.
    omega, radius, dt = 0.7, 2.0, 0.02
    est = VelocityEstimate()
    for k in range(50):
        t = k * dt
        pos = np.array([radius * math.cos(omega * t), radius * math.sin(omega * t), 0.0])
        v, w, jumped = est.update(pos, dt, 50.0, False, _yaw_quat(omega * t + 0.5 * math.pi),
                                  10.0)
        assert not jumped
    assert w == pytest.approx([0.0, 0.0, omega], abs=1e-9)
    # The linear velocity is the chord over dt: |v| = 2 R sin(omega dt / 2) / dt.
    assert np.linalg.norm(v) == pytest.approx(2 * radius * math.sin(0.5 * omega * dt) / dt,
                                              rel=1e-9)
    # Turning on the spot is a distinct pose each step too (only the orientation changes).
    est = VelocityEstimate()
    for k in range(10):
        _, w, _ = est.update(np.zeros(3), dt, 50.0, False, _yaw_quat(-1.5 * k * dt), 10.0)
    assert w == pytest.approx([0.0, 0.0, -1.5], abs=1e-9)
    # Then it stops: the pose stays, and after 2.5 intervals (at least 0.1 s) w drops to 0.
    for _ in range(6):
        _, w, _ = est.update(np.zeros(3), dt, 50.0, False, _yaw_quat(-1.5 * 9 * dt), 10.0)
    assert not np.any(w)


def test_derived_angular_velocity_about_a_tilted_axis_is_in_the_map_frame():
    # R(t) = exp(t [w]x) R0 with a fixed map-frame w: the estimate gives w back, whatever R0.
    w = np.array([0.3, -0.4, 1.2])
    r0 = trimesh.transformations.euler_matrix(0.4, -0.2, 1.1)
    est = VelocityEstimate()
    dt = 0.05
    for k in range(5):
        t = k * dt
        rot = trimesh.transformations.rotation_matrix(np.linalg.norm(w) * t, w) @ r0
        q_wxyz = trimesh.transformations.quaternion_from_matrix(rot)
        got, angular, _ = est.update(np.zeros(3), dt, 50.0, False,
                                     (*q_wxyz[1:], q_wxyz[0]), 10.0)
    assert angular == pytest.approx(w, abs=1e-9)
    assert not np.any(got)
    # q and -q are one orientation: no turn between them.
    q = (0.1, 0.2, 0.3, math.sqrt(1 - 0.14))
    assert relative_rotation_rate(q, tuple(-c for c in q), 0.1) == (0.0, 0.0, 0.0)


def test_a_turn_faster_than_max_yaw_rate_is_a_teleport():
    est = VelocityEstimate()
    est.update(np.zeros(3), 0.02, 50.0, False, _yaw_quat(0.0), 10.0)
    # Half a turn in 0.02 s: 157 rad/s, above 10 rad/s.
    v, w, jumped = est.update(np.zeros(3), 0.02, 50.0, False, _yaw_quat(math.pi), 10.0)
    assert jumped and not np.any(v) and not np.any(w)


def _rotation_xyzw(q_xyzw) -> np.ndarray:
    x, y, z, w = q_xyzw
    return trimesh.transformations.quaternion_matrix([w, x, y, z])[:3, :3]


def test_odometry_twist_is_rotated_from_the_child_frame_into_map():
    # REP 105: the twist is in child_frame_id (the vehicle); the pose's orientation (vehicle ->
    # map) turns it into the header frame. Yawed 90 degrees: forward is map +y, a roll rate
    # is about map +y.
    q = _yaw_quat(0.5 * math.pi)
    pose = pose_from_fields((1.0, 2.0, 0.0), q, (2.0, 0.0, 0.0), (0.5, 0.0, 0.0))
    assert pose.velocity == pytest.approx((0.0, 2.0, 0.0), abs=1e-12)
    assert pose.angular_velocity == pytest.approx((0.0, 0.5, 0.0), abs=1e-12)
    # Any rotation (not normalised on input): R v and R w, R from the quaternion.
    q = (0.3, -0.5, 0.2, 0.9)
    n = math.sqrt(sum(c * c for c in q))
    rot = _rotation_xyzw([c / n for c in q])
    lin, ang = np.array([1.0, -2.0, 0.5]), np.array([0.1, 0.7, -0.3])
    pose = pose_from_fields((0.0, 0.0, 0.0), q, lin, ang)
    assert pose.velocity == pytest.approx(rot @ lin, abs=1e-12)
    assert pose.angular_velocity == pytest.approx(rot @ ang, abs=1e-12)
    # A PoseStamped has no twist: both are left to the core.
    pose = pose_from_fields((0.0, 0.0, 0.0), q)
    assert pose.velocity is None and pose.angular_velocity is None


def test_node_fills_both_velocities_from_the_odometry_twist():
    pytest.importorskip('nav_msgs.msg')
    from nav_msgs.msg import Odometry

    from grass_sim.ros.inputs import pose_from_message
    msg = Odometry()
    msg.pose.pose.orientation.z, msg.pose.pose.orientation.w = _yaw_quat(0.5 * math.pi)[2:]
    msg.twist.twist.linear.x = 3.0
    msg.twist.twist.angular.z = 0.8
    msg.twist.twist.angular.x = 0.2
    pose = pose_from_message(msg)
    assert pose.velocity == pytest.approx((0.0, 3.0, 0.0), abs=1e-12)
    assert pose.angular_velocity == pytest.approx((0.0, 0.2, 0.8), abs=1e-12)


def test_non_finite_angular_velocity_is_rejected_with_one_line_and_counted():
    bad = VehiclePose((0.0, 0.0, 0.0), angular_velocity=(0.0, math.inf, 0.0))
    reason = bad.problem()
    assert reason is not None and 'angular velocity' in reason and '\n' not in reason
    gate = PoseGate('map', InputLimits())
    decision = gate.offer(bad, S, 'map', S)
    assert not decision.accepted and decision.reason == reason
    assert gate.counts['rejected'] == 1 and gate.counts['received'] == 1
    # The core skips such a pose for the step with the same reason, the grass untouched.
    sim = Simulation(FieldConfig(size=(4.0, 4.0), blades_per_cell=64), [VehicleSpec()],
                     device='cpu')
    before = sim.state.nodes.numpy().copy()
    report = sim.step({'tank': dataclasses.replace(bad, velocity=(3.0, 0.0, 0.0))}, 0.02)
    assert report.skipped == [('tank', reason)]
    assert np.array_equal(sim.state.nodes.numpy(), before)
    # A given rate above max_yaw_rate: rejected by both too.
    fast = VehiclePose((0.0, 0.0, 0.0), angular_velocity=(0.0, 0.0, 11.0))
    assert 'max_yaw_rate' in gate.offer(fast, S, 'map', S).reason
    assert 'max_yaw_rate' in sim.step({'tank': fast}, 0.02).skipped[0][1]


def test_teleport_and_timeout_drop_both_velocities():
    gate = PoseGate('map', InputLimits())
    moving = VehiclePose((0.0, 0.0, 0.0), velocity=(1.0, 0.0, 0.0),
                         angular_velocity=(0.0, 0.0, 1.0))
    assert gate.offer(moving, S, 'map', S).accepted
    assert gate.pose.angular_velocity == (0.0, 0.0, 1.0)
    far = dataclasses.replace(moving, position=(1000.0, 0.0, 0.0))
    assert gate.offer(far, S + S // 50, 'map', S).teleport
    assert gate.pose.velocity is None and gate.pose.angular_velocity is None
    still = held_still(moving)
    assert still.velocity == (0.0, 0.0, 0.0) and still.angular_velocity == (0.0, 0.0, 0.0)


def test_speed_bound_covers_every_point_of_a_turning_vehicle():
    # |v + w x r| <= |v| + |w| |r| for every r within the radius (sampled here); |v| alone
    # for a vehicle that does not turn.
    rng = np.random.default_rng(3)
    c = VehicleControl(0, np.eye(3), np.zeros(3), np.array([1.0, -2.0, 0.3]),
                       np.array([0.2, 0.1, 1.5]))
    r = rng.normal(size=(2000, 3))
    r *= (4.0 * rng.random(2000) ** (1 / 3) / np.linalg.norm(r, axis=1))[:, None]
    speeds = np.linalg.norm(c.velocity + np.cross(c.angular_velocity, r), axis=1)
    assert speeds.max() <= c.speed_bound(4.0)
    assert speeds.max() > 0.9 * c.speed_bound(4.0)
    still = VehicleControl(0, np.eye(3), np.zeros(3), np.array([3.0, 4.0, 0.0]))
    assert still.speed_bound(100.0) == 5.0 and not still.stands_still()
    assert VehicleControl(0, np.eye(3), np.zeros(3), np.zeros(3)).stands_still()
    assert not VehicleControl(0, np.eye(3), np.zeros(3), np.zeros(3),
                              np.array([0.0, 0.0, 0.1])).stands_still()


def test_resident_step_equals_host_step_for_a_turning_vehicle():
    # The CUDA path's launches (run here on the CPU) take the same contact-point velocity:
    # a tank driving on an arc (v and w given), bit for bit the host-culled step's state.
    from grass_sim.solver.solver import SolverTrample

    sims = [Simulation(TURN_FIELD, [VehicleSpec(scale=(0.6, 0.6, 0.6))],
                       SolverConfig(precision=3), device='cpu', threads=1) for _ in range(2)]
    sims[1].solver = SolverTrample(sims[1].model, sims[1].solver_config, threads=1,
                                   resident=True)
    for k in range(15):
        yaw = 0.8 * k * 0.02
        pose = VehiclePose((-1.0 + 1.5 * k * 0.02, 0.0, 0.0), _yaw_quat(yaw),
                           (1.5 * math.cos(yaw), 1.5 * math.sin(yaw), 0.0),
                           angular_velocity=(0.0, 0.0, 0.8))
        for sim in sims:
            sim.step({'tank': pose}, 0.02)
    host, resident = (s.state for s in sims)
    assert (host.num.numpy() > 0).sum() > 100
    for name in ('nodes', 'lodge', 'force', 'num', 'travel_dir'):
        assert np.array_equal(getattr(host, name).numpy(), getattr(resident, name).numpy()), name
