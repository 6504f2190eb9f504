# SPDX-License-Identifier: Apache-2.0
"""The rover's scripted drive: a twist per time, and the skid-steer wheel speeds for it.

The script (`DRIVE`): straight ahead, a figure-eight (two circles, left then right), a turn on
the spot, a reverse, a stop; it repeats when the run is longer. `SkidSteer` turns a body twist
(v [m/s] along the vehicle x, omega [rad/s] about z) into wheel angular velocities, with a
proportional correction from the measured twist (skid-steer wheels slip sideways in a turn,
so the plain kinematic speeds turn too slowly).
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np


@dataclass(frozen=True)
class Segment:
    """Part of the drive: a constant twist for `duration` [s]."""

    name: str
    duration: float
    """[s]"""
    v: float
    """Forward speed along the vehicle x [m/s]."""
    omega: float
    """Yaw rate about z [rad/s] (positive: left)."""


EIGHT_RADIUS = 1.0
"""Radius of each circle of the figure-eight [m]."""
EIGHT_SPEED = 1.0
"""Speed on the figure-eight [m/s]."""
_CIRCLE_S = 2.0 * math.pi * EIGHT_RADIUS / EIGHT_SPEED

DRIVE = (
    Segment('straight', 3.0, 1.0, 0.0),
    Segment('eight_left', _CIRCLE_S, EIGHT_SPEED, EIGHT_SPEED / EIGHT_RADIUS),
    Segment('eight_right', _CIRCLE_S, EIGHT_SPEED, -EIGHT_SPEED / EIGHT_RADIUS),
    Segment('turn_on_spot', math.pi / 1.2, 0.0, 1.2),
    Segment('reverse', 2.5, -0.6, 0.0),
    Segment('stop', 1.0, 0.0, 0.0),
)
"""The scripted drive; about 22 s."""


def drive_duration(script: tuple[Segment, ...] = DRIVE) -> float:
    """Length of one pass of the script [s]."""
    return float(sum(s.duration for s in script))


def segment_at(t: float, script: tuple[Segment, ...] = DRIVE) -> Segment:
    """The segment at time `t` [s] from the start (the script repeats)."""
    t = math.fmod(max(t, 0.0), drive_duration(script))
    for segment in script:
        if t < segment.duration:
            return segment
        t -= segment.duration
    return script[-1]


INTEGRAL_LIMIT = 1.0
"""Bound of each integrated twist error [m, rad]."""


@dataclass
class SkidSteer:
    """Wheel speeds of a skid-steer vehicle for a body twist.

    Args:
        wheel_radius: [m]
        track: Left to right wheel centre [m].
        gain: Proportional correction of the commanded twist by its error.
    """

    wheel_radius: float
    track: float
    gain: float = 1.0
    integral_gain: float = 8.0
    """[1/s]"""
    dt: float = 0.002
    """Control period [s]."""
    _sum_v: float = 0.0
    _sum_w: float = 0.0

    def wheel_speeds(self, v: float, omega: float, v_meas: float, omega_meas: float
                     ) -> tuple[float, float]:
        """(left, right) wheel angular velocity [rad/s] for the wanted twist (v [m/s], omega
        [rad/s]) given the measured one (a PI controller on each of v and omega; the
        integrals are bounded so that a stop does not overshoot for long)."""
        ev, ew = v - v_meas, omega - omega_meas
        self._sum_v = min(max(self._sum_v + ev * self.dt, -INTEGRAL_LIMIT), INTEGRAL_LIMIT)
        self._sum_w = min(max(self._sum_w + ew * self.dt, -INTEGRAL_LIMIT), INTEGRAL_LIMIT)
        v_cmd = v + self.gain * ev + self.integral_gain * self._sum_v
        w_cmd = omega + self.gain * ew + self.integral_gain * self._sum_w
        half = 0.5 * self.track * w_cmd
        return (v_cmd - half) / self.wheel_radius, (v_cmd + half) / self.wheel_radius

    def controls(self, names: list[str], v: float, omega: float, v_meas: float,
                 omega_meas: float) -> np.ndarray:
        """Actuator targets, one per wheel name in `names` (`*_left` / `*_right`) [rad/s]."""
        left, right = self.wheel_speeds(v, omega, v_meas, omega_meas)
        return np.array([left if n.endswith('left') else right for n in names])
