"""Control: the inputs of one step, a pose and velocity per vehicle (map frame)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VehiclePose:
    """Pose and velocity of a vehicle's frame in the `map` frame.

    Attributes:
        position: Vehicle frame origin (x, y, z) [m].
        orientation: Unit quaternion (qx, qy, qz, qw) rotating vehicle frame into map frame.
        velocity: Linear velocity (vx, vy, vz) [m/s] in the map frame, or None to derive it
            from successive poses.
    """

    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    velocity: tuple[float, float, float] | None = None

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
        except (TypeError, ValueError):
            return 'position, orientation and velocity must be numbers'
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
    """Velocity in the map frame, (3,) float64 [m/s]."""
