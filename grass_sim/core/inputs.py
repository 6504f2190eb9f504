"""Input acceptance: which vehicle poses the simulator takes, and what is counted (no rclpy).

One `PoseGate` per vehicle decides, for each converted pose with its header stamp and frame and
the clock's time, whether the pose is used, and keeps the counters that `/grass_sim/stats`
reports per vehicle. The rules, in the order they are applied:

1. `dropped_frame`: the pose's frame is not the field's frame (there is no tf2 here).
2. `dropped_stale`: stamped before the last accepted pose, or a leftover from before a backward
   clock jump (the caller says so).
3. `dropped_future`: stamped more than `InputLimits.future_tolerance_s` after the clock's now.
   It never becomes the last accepted stamp, so it changes nothing for later poses.
4. `rejected`: non-finite values or a zero quaternion (`VehiclePose.problem`), a given speed
   |v| above `max_speed`, or a given angular rate |omega| (any axis) above `max_yaw_rate`,
   or an undecodable message (counted by the caller).
5. Accepted. If it lies farther from the last accepted pose than the vehicle could have moved,
   `max_speed * (stamp - last stamp) + teleport_slack`, it is a **teleport** (`teleports`): it
   is kept with `VehiclePose.reseed` set and no velocity, so the simulator re-seeds the vehicle
   there (no velocity is derived across the jump, no force this step).

An accepted pose waits for the next step (`take`): `applied` when a step takes it,
`superseded` when a newer one replaces it first. `skipped_by_core` counts steps whose
`Simulation.step` left the vehicle out (it is per step, not per pose). So at any time

    received == applied + superseded + dropped_stale + dropped_frame + dropped_future
                + rejected + (1 if a pose waits else 0)

and teleports <= applied + superseded + (1 if a pose waits else 0).

`VelocityEstimate` derives a vehicle's linear and angular velocity from its successive poses
when they are not given.

Positions are in the field frame [m], velocities in the field frame [m/s], angular rates
[rad/s], stamps and clock times in integer nanoseconds of the same clock.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
import math

import numpy as np

from grass_sim.core.control import VehiclePose
from grass_sim.errors import ParameterError

COUNTERS = ('received', 'applied', 'superseded', 'dropped_stale', 'dropped_frame',
            'dropped_future', 'rejected', 'teleports', 'skipped_by_core')
"""The per-vehicle counters (the keys of `/grass_sim/stats` `vehicles.<name>`)."""

DROPS = ('dropped_stale', 'dropped_frame', 'dropped_future')
"""The counters of poses dropped without being looked at (their sum is stats' `dropped`)."""


@dataclass(frozen=True)
class InputLimits:
    """Physical bounds on vehicle inputs."""

    max_speed: float = 50.0
    """Largest linear speed |v| a vehicle can have [m/s]: a given velocity above it is
    rejected, a derived one (a pose jump) is a teleport."""
    max_yaw_rate: float = 10.0
    """Largest angular rate |omega| (about any axis) a given twist may have [rad/s]."""
    teleport_slack: float = 1.0
    """Distance a pose may jump beyond max_speed * elapsed stamp time before it is a
    teleport [m] (pose noise, stamp jitter)."""
    future_tolerance_s: float = 1.0
    """Most a stamp may lie after the clock's now [s]; later ones are dropped."""

    def __post_init__(self) -> None:
        for name in ('max_speed', 'max_yaw_rate', 'teleport_slack', 'future_tolerance_s'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value < 0.0 \
                    or (value == 0.0 and name in ('max_speed', 'max_yaw_rate')):
                raise ParameterError(f'{name} must be a finite number > 0 (slack, tolerance'
                                     f' >= 0), got {value!r}')

    def speed_problem(self, velocity: Sequence[float] | None) -> str | None:
        """Why a given velocity [m/s] exceeds the bound, or None (None velocity: no problem)."""
        if velocity is None:
            return None
        speed = math.sqrt(sum(float(c) * float(c) for c in velocity))
        if not speed <= self.max_speed:
            return f'speed {speed:.3g} m/s above max_speed {self.max_speed:g} m/s'
        return None

    def rate_problem(self, angular: Sequence[float] | None) -> str | None:
        """Why a given angular velocity [rad/s] is unusable or above the bound, or None."""
        if angular is None:
            return None
        try:
            w = [float(c) for c in angular]
        except (TypeError, ValueError):
            return 'angular velocity must be numbers'
        if len(w) != 3 or not all(map(math.isfinite, w)):
            return f'non-finite angular velocity {tuple(w)}'
        rate = math.sqrt(sum(c * c for c in w))
        if not rate <= self.max_yaw_rate:
            return f'angular rate {rate:.3g} rad/s above max_yaw_rate {self.max_yaw_rate:g} rad/s'
        return None


@dataclass(frozen=True)
class Decision:
    """What `PoseGate.offer` made of a pose."""

    reason: str | None
    """None when accepted; else 'frame', 'stale', 'leftover', 'future' or the rejection."""
    counter: str
    """The counter it went to: 'accepted' (not a counter), or one of DROPS, 'rejected'."""
    teleport: bool = False
    """Accepted as a teleport (re-seeds the vehicle)."""

    @property
    def accepted(self) -> bool:
        """Whether the pose is kept for the next step."""
        return self.reason is None


class PoseGate:
    """The acceptance rules and counters of one vehicle's pose input (see the module doc)."""

    def __init__(self, frame_id: str, limits: InputLimits | None = None) -> None:
        """Args:
            frame_id: The field frame; poses in other frames are dropped.
            limits: Bounds; default `InputLimits()`.
        """
        self.frame_id = frame_id
        self.limits = limits or InputLimits()
        self.counts: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        """Counters since creation (see the module doc for the identity they keep)."""
        self.pose: VehiclePose | None = None
        """The latest accepted pose (field frame), or None."""
        self.stamp_ns: int | None = None
        """Header stamp of the latest accepted pose [ns], or None."""
        self.fresh = False
        """Whether `pose` waits for a step (has not been taken)."""

    def reset(self) -> None:
        """Forget the last pose and stamp (after a reset of the grass); a waiting pose is
        counted as superseded."""
        if self.fresh:
            self.counts['superseded'] += 1
        self.pose, self.stamp_ns, self.fresh = None, None, False

    def offer(self, pose: VehiclePose, stamp_ns: int, frame: str, now_ns: int | None, *,
              angular_velocity: Sequence[float] | None = None,
              leftover: bool = False) -> Decision:
        """Count a received pose and keep it if it passes the rules.

        Args:
            pose: The converted pose (field frame; velocity None to have it derived).
            stamp_ns: Its header stamp [ns].
            frame: Its header frame.
            now_ns: The clock's now [ns], or None when the clock has not started (sim time
                before the first /clock): then no stamp is in the future.
            angular_velocity: Given angular velocity (wx, wy, wz) [rad/s] in place of the
                pose's `angular_velocity` (kept on the pose), or None for the pose's own.
            leftover: The caller knows the stamp dates from before a backward clock jump.

        Returns:
            The decision; when accepted, `pose` is the pose as kept (a teleport is kept with
            `reseed` set and no velocities).
        """
        counts = self.counts
        counts['received'] += 1
        if frame != self.frame_id:
            return self._drop('frame', 'dropped_frame')
        if self.stamp_ns is not None and stamp_ns < self.stamp_ns:
            return self._drop('stale', 'dropped_stale')
        if leftover:
            return self._drop('leftover', 'dropped_stale')
        tolerance_ns = self.limits.future_tolerance_s * 1e9
        if now_ns is not None and stamp_ns - now_ns > tolerance_ns:
            return self._drop('future', 'dropped_future')
        if angular_velocity is not None:     # checked with the pose (`VehiclePose.problem`)
            pose = replace(pose, angular_velocity=angular_velocity)
        problem = (pose.problem() or self.limits.speed_problem(pose.velocity)
                   or self.limits.rate_problem(pose.angular_velocity))
        if problem is not None:
            return self._drop(problem, 'rejected')
        teleport = self._is_teleport(pose, stamp_ns)
        if teleport:
            pose = replace(pose, velocity=None, angular_velocity=None, reseed=True)
        elif self.fresh and self.pose is not None and self.pose.reseed:
            # A pose replacing one the core has not seen yet: it still spans the jump from
            # the core's point of view.
            pose = replace(pose, reseed=True)
        if teleport:
            counts['teleports'] += 1
        if self.fresh:
            counts['superseded'] += 1
        self.pose, self.stamp_ns, self.fresh = pose, stamp_ns, True
        return Decision(None, 'accepted', teleport)

    def report(self) -> dict[str, int]:
        """The counters as `/grass_sim/stats` reports them per vehicle (and `grass-sim replay
        --json` under `inputs`): COUNTERS plus `dropped`, the sum of DROPS."""
        out = dict(self.counts)
        out['dropped'] = sum(out[k] for k in DROPS)
        return out

    def take(self) -> VehiclePose | None:
        """The latest accepted pose for a step (counted `applied` the first time), or None."""
        if self.fresh:
            self.counts['applied'] += 1
            self.fresh = False
        return self.pose

    def _drop(self, reason: str, counter: str) -> Decision:
        self.counts[counter] += 1
        return Decision(reason, counter)

    def _is_teleport(self, pose: VehiclePose, stamp_ns: int) -> bool:
        last = self.pose
        if last is None or self.stamp_ns is None:
            return False
        elapsed = max(0, stamp_ns - self.stamp_ns) * 1e-9
        reach = self.limits.max_speed * elapsed + self.limits.teleport_slack
        d2 = 0.0
        for a, b in zip(pose.position, last.position):
            d = float(a) - float(b)
            d2 += d * d              # may overflow to inf: a teleport all the same
        return not math.sqrt(d2) <= reach


POSE_TIMEOUT_S = 0.5
"""After this long without a new accepted pose [s] a vehicle is held still (velocity 0) where
it is: the node and the replay both."""


def unit_quaternion(q: Sequence[float]) -> tuple[float, float, float, float]:
    """q / |q| (|q| summed x, y, z, w in that order, as NumPy's norm of 4 values does)."""
    x, y, z, w = (float(c) for c in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return x / n, y / n, z / n, w / n


def _rotate(q: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    """Rotate vector v by the unit quaternion q = (x, y, z, w): q v q*, as
    v + w t + u x t with t = 2 u x v (the operations of `io.bag_reader.rotate_by_quaternion`,
    in the same order, so offline and live give the same bits)."""
    x, y, z, w = q
    vx, vy, vz = (float(c) for c in v)
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx))


def pose_from_fields(position: Sequence[float], orientation: Sequence[float],
                     body_linear: Sequence[float] | None = None,
                     body_angular: Sequence[float] | None = None) -> VehiclePose:
    """A pose message's fields as a `VehiclePose` in the header frame, with its velocities.

    The one conversion of the node and the replay. An Odometry twist (`body_linear` [m/s],
    `body_angular` [rad/s]) is given in the child (vehicle) frame (REP 105) and is rotated
    into the header frame by the pose's orientation (normalised): `velocity` and
    `angular_velocity` of the pose. PoseStamped passes None for both (the core derives them
    from successive poses). Nothing is refused here: `PoseGate.offer` decides,
    so values that cannot be rotated (a non-finite or zero quaternion, a non-finite twist) are
    passed on as they are, for the gate to reject with the reason.
    """
    pose = VehiclePose(tuple(position), tuple(orientation), None)
    usable = pose.problem() is None
    if usable:                       # normalised once, here: the core takes it as it is
        pose = replace(pose, orientation=unit_quaternion(pose.orientation))

    def to_header(body: Sequence[float] | None) -> tuple[float, float, float] | None:
        if body is None:
            return None
        values = tuple(float(c) for c in body)
        if usable and all(map(math.isfinite, values)):
            return _rotate(pose.orientation, values)
        return values

    return replace(pose, velocity=to_header(body_linear),
                   angular_velocity=to_header(body_angular))


def held_still(pose: VehiclePose) -> VehiclePose:
    """The pose with zero velocities (linear and angular): a vehicle whose poses stopped
    coming (POSE_TIMEOUT_S)."""
    return replace(pose, velocity=(0.0, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0))


def relative_rotation_rate(q0: Sequence[float], q1: Sequence[float], elapsed: float
                           ) -> tuple[float, float, float]:
    """The constant angular velocity [rad/s] (map frame) that turns orientation q0 into q1
    (unit quaternions x y z w, vehicle -> map) in `elapsed` [s]: the axis-angle of the
    relative rotation q1 q0* (R1 = R_rel R0, so its axis is in the map frame), the shorter way
    round, over the elapsed time. Exactly 0 for equal orientations."""
    x0, y0, z0, w0 = (float(c) for c in q0)
    x1, y1, z1, w1 = (float(c) for c in q1)
    # q1 * conj(q0), conj(q0) = (-x0, -y0, -z0, w0).
    x = -w1 * x0 + x1 * w0 - y1 * z0 + z1 * y0
    y = -w1 * y0 + y1 * w0 - z1 * x0 + x1 * z0
    z = -w1 * z0 + z1 * w0 - x1 * y0 + y1 * x0
    w = w1 * w0 + x1 * x0 + y1 * y0 + z1 * z0
    if w < 0.0:                 # q and -q are the same rotation: take the shorter way
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    if s == 0.0:
        return 0.0, 0.0, 0.0
    k = 2.0 * math.atan2(s, w) / (s * elapsed)
    return x * k, y * k, z * k


class VelocityEstimate:
    """Linear (m/s) and angular (rad/s) velocity from successive distinct poses of one vehicle,
    map frame.

    A pose is distinct when its position or its orientation differs from the last one. The
    linear velocity is the displacement over the elapsed time, the angular velocity the
    relative rotation over it (`relative_rotation_rate`). Between distinct poses the last
    estimates hold; once a pose has stayed the same for longer than 2.5 times the last
    interval between distinct poses (at least 0.1 s), the vehicle has stopped and both drop
    to zero. A distinct pose that would give a speed above `max_speed` or an angular rate above
    `max_rate` (or that is marked `reseed`) is a teleport: the estimates restart there at zero.
    """

    def __init__(self) -> None:
        self.position: np.ndarray | None = None
        self.orientation: tuple[float, ...] | None = None
        self.elapsed = 0.0
        self.interval = 0.0
        self.velocity = np.zeros(3)
        self.angular = np.zeros(3)

    def update(self, position: np.ndarray, dt: float, max_speed: float = math.inf,
               reseed: bool = False, orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
               max_rate: float = math.inf) -> tuple[np.ndarray, np.ndarray, bool]:
        """Take this step's position [m] and orientation (quaternion x y z w, vehicle -> map)
        after dt [s]; return (velocity [m/s], angular velocity [rad/s], teleported)."""
        self.elapsed += dt
        orientation = unit_quaternion(orientation)
        if self.position is None:
            self.position = position
            self.orientation = orientation
            self.elapsed = 0.0
        elif not (np.array_equal(position, self.position) and orientation == self.orientation):
            if not reseed and self.elapsed > 0.0:
                with np.errstate(over='ignore', invalid='ignore'):
                    velocity = (position - self.position) / self.elapsed
                vx, vy, vz = velocity.tolist()
                angular = relative_rotation_rate(self.orientation, orientation, self.elapsed)
                wx, wy, wz = angular
                reseed = not (math.sqrt(vx * vx + vy * vy + vz * vz) <= max_speed
                              and math.sqrt(wx * wx + wy * wy + wz * wz) <= max_rate)
                if not reseed:
                    self.velocity = velocity
                    self.angular = np.array(angular)
            self.position = position
            self.orientation = orientation
            if reseed:
                self.velocity = np.zeros(3)
                self.angular = np.zeros(3)
                self.interval = 0.0
                self.elapsed = 0.0
                return self.velocity, self.angular, True
            self.interval = self.elapsed
            self.elapsed = 0.0
        elif self.elapsed > max(2.5 * self.interval, 0.1):
            self.velocity = np.zeros(3)
            self.angular = np.zeros(3)
        return self.velocity, self.angular, False
