# SPDX-License-Identifier: Apache-2.0
"""The rover in MuJoCo: build it, step it under the scripted drive, read its odometry and the
wheel-ground contact points MuJoCo computes (no ROS here)."""

from __future__ import annotations

from dataclasses import dataclass
import time

import numpy as np

from grass_sim.apps.examples.rover_drive import segment_at, SkidSteer
from grass_sim.apps.examples.rover_model import FLOOR, rover_mjcf, RoverSpec, WHEEL_PREFIX
from grass_sim.errors import GrassSimError

INSTALL_HINT = "MuJoCo is not installed: pip install 'grass_sim[mujoco]'"
"""The one line `grass-sim example mujoco-rover` prints without the `mujoco` package."""


def import_mujoco():
    """The `mujoco` module; GrassSimError(INSTALL_HINT) when it is missing."""
    try:
        import mujoco
    except ImportError:
        raise GrassSimError(INSTALL_HINT) from None
    return mujoco


@dataclass(frozen=True)
class Odom:
    """The `base` body's state: pose in the world (= map) frame, twist in the body frame."""

    position: np.ndarray
    """(x, y, z) [m]"""
    quat_wxyz: np.ndarray
    """Orientation quaternion (w, x, y, z), MuJoCo's order."""
    linear: np.ndarray
    """Linear velocity of the body origin in the body frame [m/s]."""
    angular: np.ndarray
    """Angular velocity in the body frame [rad/s]."""


class RoverSim:
    """The MuJoCo model and data of the rover, stepped by the scripted drive."""

    def __init__(self, spec: RoverSpec | None = None, *, x: float = 0.0, y: float = 0.0,
                 yaw: float = 0.0) -> None:
        """Build the rover (default `RoverSpec()`) at (x, y) [m] heading `yaw` [rad]."""
        self.mj = mj = import_mujoco()
        self.spec = spec = spec or RoverSpec()
        self.model = mj.MjModel.from_xml_string(rover_mjcf(spec, x=x, y=y, yaw=yaw))
        self.data = mj.MjData(self.model)
        self.base = mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_BODY, 'base')
        self.floor = mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_GEOM, FLOOR)
        self.wheel_geoms = {g for g in range(self.model.ngeom)
                            if (self.model.geom(g).name or '').startswith(WHEEL_PREFIX)}
        self.actuators = [self.model.actuator(i).name for i in range(self.model.nu)]
        self.steer = SkidSteer(spec.wheel_radius, spec.track, dt=self.model.opt.timestep)
        self.steps = 0
        self.step_wall_s = 0.0
        """Wall time spent in control and `mj_step` [s]."""
        self._vel = np.zeros(6)
        mj.mj_forward(self.model, self.data)

    @property
    def time_s(self) -> float:
        """Simulation time [s]."""
        return float(self.data.time)

    @property
    def timestep_s(self) -> float:
        """[s]"""
        return float(self.model.opt.timestep)

    def odom(self) -> Odom:
        """Pose and body-frame twist of the `base` body now."""
        self.mj.mj_objectVelocity(self.model, self.data, self.mj.mjtObj.mjOBJ_BODY, self.base,
                                  self._vel, 1)
        return Odom(self.data.xpos[self.base].copy(), self.data.xquat[self.base].copy(),
                    self._vel[3:].copy(), self._vel[:3].copy())

    def step(self) -> None:
        """One MuJoCo step under the scripted twist of the current time."""
        start = time.perf_counter()
        self.mj.mj_objectVelocity(self.model, self.data, self.mj.mjtObj.mjOBJ_BODY, self.base,
                                  self._vel, 1)
        seg = segment_at(self.time_s)
        self.data.ctrl[:] = self.steer.controls(self.actuators, seg.v, seg.omega,
                                                self._vel[3], self._vel[2])
        self.mj.mj_step(self.model, self.data)
        self.steps += 1
        self.step_wall_s += time.perf_counter() - start

    def wheel_contacts(self) -> np.ndarray:
        """World-frame points (K, 3) [m] of MuJoCo's active wheel-floor contacts."""
        n = int(self.data.ncon)
        if n == 0:
            return np.zeros((0, 3))
        c = self.data.contact
        g1, g2 = np.asarray(c.geom1[:n]), np.asarray(c.geom2[:n])
        wheels = np.array(sorted(self.wheel_geoms))
        keep = (((g1 == self.floor) & np.isin(g2, wheels))
                | ((g2 == self.floor) & np.isin(g1, wheels)))
        keep &= np.asarray(c.dist[:n]) <= 0.0          # touching, not merely within margin
        return np.asarray(c.pos[:n])[keep].copy()
