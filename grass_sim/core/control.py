"""Control: the inputs of one step, a pose and velocity per vehicle (map frame)."""

from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np

from grass_sim.kernels.types import (
    COL_ACTIVE,
    COL_ANGULAR,
    COL_POSITION,
    COL_ROTATION,
    COL_SPEED,
    COL_TO_VEHICLE_P,
    COL_TO_VEHICLE_Q,
    COL_TRAVEL,
    COL_VELOCITY,
    CONTROL_WIDTH,
)


@dataclass(frozen=True)
class VehiclePose:
    """Pose and velocity of a vehicle's frame in the `map` frame.

    Attributes:
        position: Vehicle frame origin (x, y, z) [m].
        orientation: Unit quaternion (qx, qy, qz, qw) rotating vehicle frame into map frame.
        velocity: Linear velocity (vx, vy, vz) [m/s] in the map frame, or None to derive it
            from successive poses.
        reseed: True for a pose that does not continue the vehicle's motion (a teleport, see
            `grass_sim.core.inputs`): the simulation derives no velocity across it and gives the
            vehicle zero velocity (no force) until its next distinct pose.
        angular_velocity: Angular velocity (wx, wy, wz) [rad/s] of the vehicle in the map
            frame, or None to derive it from successive poses (each of the two velocities
            is derived when it is not given).
    """

    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    velocity: tuple[float, float, float] | None = None
    reseed: bool = False
    angular_velocity: tuple[float, float, float] | None = None

    @classmethod
    def from_xy_yaw(cls, x: float, y: float, yaw: float, speed: float | None = None
                    ) -> 'VehiclePose':
        """A pose on the ground at (x, y) [m] heading `yaw` [rad]; speed [m/s] along it."""
        q = (0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw))
        v = None if speed is None else (speed * math.cos(yaw), speed * math.sin(yaw), 0.0)
        return cls((x, y, 0.0), q, v)

    def problem(self) -> str | None:
        """Why this pose cannot be used (non-finite values, zero quaternion), or None."""
        # Plain floats, not NumPy: this runs per vehicle per step, on the host's critical path.
        try:
            p = tuple(float(v) for v in self.position)
            q = tuple(float(v) for v in self.orientation)
            v = None if self.velocity is None else tuple(float(c) for c in self.velocity)
            w = None if self.angular_velocity is None else tuple(
                float(c) for c in self.angular_velocity)
        except (TypeError, ValueError):
            return 'position, orientation, velocity and angular velocity must be numbers'
        if len(p) != 3 or len(q) != 4:
            return 'position must have 3 and orientation 4 components'
        if not all(map(math.isfinite, p)):
            return f'non-finite position {p}'
        if not all(map(math.isfinite, q)):
            return f'non-finite orientation {q}'
        if math.sqrt(sum(c * c for c in q)) < 1e-6:
            return 'zero quaternion'
        if v is not None and (len(v) != 3 or not all(map(math.isfinite, v))):
            return f'non-finite velocity {v}'
        if w is not None and (len(w) != 3 or not all(map(math.isfinite, w))):
            return f'non-finite angular velocity {w}'
        return None

    def rotation(self) -> np.ndarray:
        """Rotation matrix vehicle frame -> map frame, (3, 3) float64 (quaternion normalised)."""
        x, y, z, w = (float(c) for c in self.orientation)
        n = math.sqrt(x * x + y * y + z * z + w * w)
        x, y, z, w = x / n, y / n, z / n, w / n
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])


@dataclass
class VehicleControl:
    """What the solver needs of one vehicle for a step, derived from a `VehiclePose`."""

    index: int
    """Vehicle index in the model."""
    rotation: np.ndarray
    """Vehicle frame -> map frame, (3, 3) float64."""
    position: np.ndarray
    """Vehicle origin in the map frame, (3,) float64 [m]."""
    velocity: np.ndarray
    """Velocity of the vehicle origin in the map frame, (3,) float64 [m/s]."""
    angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Angular velocity in the map frame, (3,) float64 [rad/s]: a point at r [m] from the
    origin (map frame) moves at velocity + angular_velocity x r."""

    def stands_still(self) -> bool:
        """True when no point of the vehicle moves (v = 0 and w = 0)."""
        # (tolist: np.any on a 3-vector costs several times this, and it is asked per step.)
        return not (any(self.velocity.tolist()) or any(self.angular_velocity.tolist()))

    def speed_bound(self, radius: float) -> float:
        """The largest speed [m/s] of a point within `radius` [m] of the origin,
        |v| + |w| radius (|w x r| <= |w| |r|); |v| exactly for a vehicle that does not turn."""
        speed = math.hypot(*self.velocity.tolist())
        wx, wy, wz = self.angular_velocity.tolist()
        if wx == 0.0 and wy == 0.0 and wz == 0.0:
            return speed
        return speed + math.sqrt(wx * wx + wy * wy + wz * wz) * radius


def quat_from_rotation(r) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix (3 x 3, nested sequences or array)."""
    # Plain floats: this runs per vehicle per step on the host (NumPy on 3 x 3 costs more).
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = (
        (float(a), float(b), float(c)) for a, b, c in r)
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s]
    else:
        m = ((m00, m01, m02), (m10, m11, m12), (m20, m21, m22))
        diag = (m00, m11, m22)
        i = diag.index(max(diag))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i][i] - m[j][j] - m[k][k])
        q = [0.0, 0.0, 0.0, (m[k][j] - m[j][k]) / s]
        q[i] = 0.25 * s
        q[j] = (m[j][i] + m[i][j]) / s
        q[k] = (m[k][i] + m[i][k]) / s
    n = math.sqrt(sum(c * c for c in q))
    return q[0] / n, q[1] / n, q[2] / n, q[3] / n


def world_to_vehicle(control: VehicleControl) -> list[float]:
    """The inverse of the vehicle's pose as Warp transform components (px py pz qx qy qz qw)."""
    r = control.rotation.tolist()
    p = control.position.tolist()
    rt = [[r[0][i], r[1][i], r[2][i]] for i in range(3)]
    t = [-(rt[i][0] * p[0] + rt[i][1] * p[1] + rt[i][2] * p[2]) for i in range(3)]
    return t + list(quat_from_rotation(rt))


def control_row(c: VehicleControl) -> list[float]:
    """A vehicle's row of the control array, CONTROL_WIDTH floats (layout and frames:
    `grass_sim.kernels.types`)."""
    vx, vy, vz = (float(v) for v in c.velocity)
    norm = math.hypot(vx, vy)
    row = [0.0] * CONTROL_WIDTH
    row[COL_ROTATION:COL_ROTATION + 9] = c.rotation.ravel().tolist()
    row[COL_POSITION:COL_POSITION + 3] = c.position.tolist()
    row[COL_TO_VEHICLE_P:COL_TO_VEHICLE_Q + 4] = world_to_vehicle(c)
    row[COL_SPEED] = math.sqrt(vx * vx + vy * vy + vz * vz)
    row[COL_TRAVEL:COL_TRAVEL + 3] = [vx / norm, vy / norm, 0.0] if norm > 1e-9 else [vx, vy, 0.0]
    row[COL_ACTIVE] = 1.0
    row[COL_VELOCITY:COL_VELOCITY + 3] = [vx, vy, vz]
    row[COL_ANGULAR:COL_ANGULAR + 3] = [float(w) for w in c.angular_velocity]
    return row
