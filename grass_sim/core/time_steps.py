"""Fixed time steps: the caller's steps (poses given every dt [s]) turned into the solver's
steps of one fixed length, so that results do not depend on the rate poses come at (issue 13).

The contact and the bending are not exact in time: a blade is met once per step, and what a
step of 0.04 s flattens differs from two of 0.02 s (measured: on an arc, 88 % of the map's
trampled cells within 1 point between dt 0.01 and 0.02 s, and no convergence as dt -> 0 at a
turn's outer edge). So the solver steps on one grid of `Simulation.time_step` (`TIME_STEP`,
0.02 s by default) whatever the caller's dt: a shorter dt is carried over until a whole step is
due (the state lags the newest pose by less than one step), a longer one is split, and each
vehicle's pose at a step's end is interpolated between the two poses given around it
(`interpolate_pose`: position linearly, orientation by slerp, given velocities linearly). A
vehicle's pose given at the very end of a step is used as given, so a caller stepping at
TIME_STEP gets the same steps as without any of this, to the bit.

Where no vehicle moves (none given, standing still, or re-seeded), the time due is one step
however long: the spring-back and the slow model are exact for any step (hours of recovery stay
one step), and the grid starts again from there.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Mapping, Sequence

from grass_sim.core.control import VehiclePose
from grass_sim.core.inputs import InputLimits, relative_rotation_rate, unit_quaternion
from grass_sim.kernels.types import MAX_STEP

TIME_STEP = MAX_STEP
"""Default `Simulation.time_step` [s]: the solver's fixed step (the step the bending's
calibration is stated at, `kernels.types.MAX_STEP`)."""

MAX_SUBSTEPS = 100
"""Most fixed steps one call of `Simulation.step` runs (2 s of motion at `TIME_STEP`): a vehicle
that moves in a much longer call is stepped coarser (equal steps) rather than without end."""

CURVE_SPAN_S = 0.25
"""Longest time [s] between two given poses (and, for the parabola, between the earlier two)
over which a step's pose follows a curve through them; beyond it, the straight line. A curve's
tangents are the vehicle's velocity at the poses: over a long gap (a vehicle that sat out for
a minute) v * span would carry it far off its path, where the line stays between the poses."""

_ROUNDING = 1.0e-9
"""Share of a step below which time left over is rounding (a caller's dt of 0.02 s summed)."""


def continues(last: VehiclePose, pose: VehiclePose, dt: float, limits: InputLimits) -> bool:
    """Does `pose` continue the motion from `last` over dt [s] (no `reseed`, no jump faster
    than `limits.max_speed` or turn faster than `limits.max_yaw_rate`, as a teleport is told
    apart in `core.inputs.VelocityEstimate`)? Only then is the pose interpolated."""
    if pose.reseed:
        return False
    d = math.dist(tuple(map(float, last.position)), tuple(map(float, pose.position)))
    w = relative_rotation_rate(unit_quaternion(last.orientation),
                               unit_quaternion(pose.orientation), dt)
    return d / dt <= limits.max_speed and math.hypot(*w) <= limits.max_yaw_rate


def _lerp(a: Sequence[float] | None, b: Sequence[float] | None, s: float
          ) -> tuple[float, ...] | None:
    """a + s (b - a), or b where a is not given (None stays None: derived from the poses)."""
    if b is None or a is None:
        return None if b is None else tuple(float(c) for c in b)
    return tuple(float(p) + s * (float(q) - float(p)) for p, q in zip(a, b))


def slerp(q0: Sequence[float], q1: Sequence[float], s: float
          ) -> tuple[float, float, float, float]:
    """Unit quaternion (x y z w) the share s in [0, 1] of the shorter rotation from q0 to q1."""
    a, b = unit_quaternion(q0), unit_quaternion(q1)
    dot = sum(p * q for p, q in zip(a, b))
    if dot < 0.0:                   # q and -q are the same rotation: take the shorter way
        b, dot = tuple(-c for c in b), -dot
    if dot > 0.9995:                # nearly equal: linear, normalised
        return unit_quaternion(tuple(p + s * (q - p) for p, q in zip(a, b)))
    theta = math.acos(dot)
    ka = math.sin((1.0 - s) * theta) / math.sin(theta)
    kb = math.sin(s * theta) / math.sin(theta)
    return unit_quaternion(tuple(ka * p + kb * q for p, q in zip(a, b)))


def interpolate_pose(last: VehiclePose, pose: VehiclePose, s: float,
                     span_s: float | None = None) -> VehiclePose:
    """The pose the share s in [0, 1] of the way from `last` to `pose` (map frame), `span_s`
    [s] apart: orientation by `slerp`, the angular velocity linearly; where both give their
    velocity and the span is known, the position and velocity of the cubic Hermite curve
    through both positions with those velocities (it follows an arc to O(span^4): the chord
    of a 0.16 m step on a 9 m radius misses it by 0.36 mm), else the position linearly and the
    velocity `pose` gives linearly from `last`'s (`pose`'s own where `last` gives none; one
    `pose` leaves to be derived stays so)."""
    orientation = slerp(last.orientation, pose.orientation, s)
    angular = _lerp(last.angular_velocity, pose.angular_velocity, s)
    if span_s is None or last.velocity is None or pose.velocity is None:
        return VehiclePose(_lerp(last.position, pose.position, s), orientation,
                           _lerp(last.velocity, pose.velocity, s), angular_velocity=angular)
    s2, s3 = s * s, s * s * s
    h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
    d00, d10, d01, d11 = 6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s
    p0, p1 = tuple(map(float, last.position)), tuple(map(float, pose.position))
    v0, v1 = tuple(map(float, last.velocity)), tuple(map(float, pose.velocity))
    position = tuple(h00 * a + h10 * span_s * u + h01 * b + h11 * span_s * w
                     for a, b, u, w in zip(p0, p1, v0, v1))
    velocity = tuple((d00 * a + d01 * b) / span_s + d10 * u + d11 * w
                     for a, b, u, w in zip(p0, p1, v0, v1))
    return VehiclePose(position, orientation, velocity, angular_velocity=angular)


def _through_three(earlier: tuple[VehiclePose, float], last: VehiclePose, pose: VehiclePose,
                   s: float, span_s: float) -> VehiclePose:
    """`interpolate_pose` for poses without their velocity: the position on the parabola
    through the earlier, last and new positions (times -gap, 0 and span_s [s]; it follows an
    arc to O(span^3), where the chord misses it by its sagitta), the rest as there."""
    first, gap = earlier
    t, t0, t1 = s * span_s, -gap, span_s
    k0 = t * (t - t1) / (t0 * (t0 - t1))            # Lagrange weights of the three positions
    k1 = (t - t0) * (t - t1) / (t0 * t1)
    k2 = (t - t0) * t / (t1 * (t1 - t0))
    lin = interpolate_pose(last, pose, s)
    position = tuple(k0 * float(a) + k1 * float(b) + k2 * float(c)
                     for a, b, c in zip(first.position, last.position, pose.position))
    return VehiclePose(position, lin.orientation, lin.velocity,
                       angular_velocity=lin.angular_velocity)


def _wrap(t: float, step: float) -> float:
    """t [s] modulo step, a rounding error short of a whole step counted as one."""
    left = math.fmod(t, step)
    return 0.0 if left < _ROUNDING * step or step - left < _ROUNDING * step else left


def _moved(a: VehiclePose, b: VehiclePose) -> bool:
    return tuple(a.position) != tuple(b.position) or tuple(a.orientation) != tuple(b.orientation)


@dataclass
class _Given:
    """A vehicle's newest pose as given, the caller's time since [s], and the pose given
    before it with the time between the two [s] (None: none, or not a continued motion)."""
    pose: VehiclePose
    age_s: float = 0.0
    earlier: tuple[VehiclePose, float] | None = None


class StepClock:
    """The grid of fixed steps (module docstring): what of the caller's time is not stepped
    yet, and each vehicle's newest given pose. Lives on the `Simulation` (reset with it)."""

    def __init__(self) -> None:
        self.pending_s = 0.0
        """Caller's time since the last step's end [s] (0 <= pending < the step)."""
        self.offset_s = 0.0
        """How far the last step's end lies past the grid's last point [s] (0: on it; a
        step with no vehicle moving takes all the time due, off the grid)."""
        self._given: dict[str, _Given] = {}
        self._unapplied: dict[str, VehiclePose] = {}   # given after the last step's end

    def reset(self) -> None:
        self.pending_s = self.offset_s = 0.0
        self._given.clear()
        self._unapplied.clear()

    def plan(self, poses: Mapping[str, VehiclePose], dt: float, step: float | None,
             limits: InputLimits, *, most: int = MAX_SUBSTEPS, nearest: bool = False
             ) -> list[tuple[dict[str, VehiclePose], float]]:
        """The steps (each one's poses, its length [s]) that a call of dt [s] with `poses`
        runs on the grid of `step` [s] (None: one step of dt, the caller's own).

        With a vehicle moving on (`continues` from its last given pose), the whole steps due
        (none while less than a step is due; at most `most`: more due are taken as `most`
        equal longer ones), its pose interpolated at each one's end. Else one step of all
        the time due, the grid starting again from the call's end. `nearest` (a real-time
        caller, whose dt jitters about the step): the number of steps nearest to the time due
        (none below half a step), equal ones ending at the call's end. A vehicle given a pose
        since the last step's end but not in this call takes part in the next step at that
        pose; one that does not move holds its new pose.
        """
        if step is None or (self.pending_s == 0.0 and self.offset_s == 0.0
                            and not self._unapplied and abs(dt - step) < _ROUNDING * step):
            # One step of dt, moving or not (the common call, at the step's own rate: no
            # vehicle needs its motion tested).
            self._remember(poses, dt, unapplied={})
            return [(dict(poses), dt)]
        total = self.pending_s + dt
        held = {n: p for n, p in self._unapplied.items() if n not in poses}
        moving = {n for n, p in poses.items() if n in self._given
                  and _moved(self._given[n].pose, p)
                  and continues(self._given[n].pose, p, self._given[n].age_s + dt, limits)}
        ends = self._ends(total, step, bool(moving), nearest, most)
        if not ends:
            self._remember(poses, dt, unapplied={**self._unapplied, **poses})
            self.pending_s = total
            return []
        exact_end = total - ends[-1] < _ROUNDING * step
        plan, start = [], 0.0
        for j, end in enumerate(ends):
            if j == len(ends) - 1 and exact_end:
                at = dict(poses)
            else:
                since = end - self.pending_s             # since this call's start [s]
                at = {name: self._between(name, pose, since, dt, limits) if name in moving
                      else pose for name, pose in poses.items()}
            plan.append(({**held, **at} if j == 0 else at, end - start))
            start = end
        self._remember(poses, dt, unapplied={} if exact_end else
                       {n: p for n, p in poses.items() if n in moving})
        self.pending_s = 0.0 if exact_end else total - ends[-1]
        return plan

    def _ends(self, total: float, step: float, moving: bool, nearest: bool, most: int
              ) -> list[float]:
        """The ends of this call's steps, as times [s] since the last step's end, `total`
        being due (`plan`); keeps `offset_s`."""
        if moving and nearest:
            count = min(most, math.floor(total / step + 0.5))
            if count:
                self.offset_s = 0.0
            return [total * j / count for j in range(1, count + 1)]
        if moving:
            first = step - self.offset_s if self.offset_s > 0.0 else step
            count = max(0, math.floor((total - first) / step + _ROUNDING) + 1)
            if count <= most:           # the grid's points within `total`
                if count:
                    self.offset_s = 0.0
                return [first + k * step for k in range(count)]
        # One step of all the time due (or `most` equal ones): off the grid, which goes on
        # from its last point (the next moving step ends there).
        n = most if moving else 1
        self.offset_s = _wrap(self.offset_s + total, step)
        return [total * j / n for j in range(1, n + 1)]

    def _between(self, name: str, pose: VehiclePose, end: float, dt: float,
                 limits: InputLimits) -> VehiclePose:
        """`name`'s pose `end` [s] after this call's start, between its given pose before the
        call and `pose` (given at dt); `limits` tell a continued motion from a jump."""
        given = self._given[name]
        span = dt + given.age_s
        s = (end + given.age_s) / span
        if span > CURVE_SPAN_S:
            return interpolate_pose(given.pose, pose, s)
        if given.earlier is not None and (given.pose.velocity is None or pose.velocity is None) \
                and given.earlier[1] <= CURVE_SPAN_S \
                and continues(given.earlier[0], given.pose, given.earlier[1], limits):
            return _through_three(given.earlier, given.pose, pose, s, span)
        return interpolate_pose(given.pose, pose, s, span)

    def _remember(self, poses: Mapping[str, VehiclePose], dt: float, *,
                  unapplied: dict[str, VehiclePose]) -> None:
        """Note the call's poses as the newest given (with the one before, where it moved:
        `_between` checks that the motion continued before using it), and which given poses
        no step has reached yet."""
        for g in self._given.values():
            g.age_s += dt
        for name, pose in poses.items():
            last = self._given.get(name)
            earlier = None if last is None or last.age_s <= 0.0 or not _moved(last.pose, pose) \
                else (last.pose, last.age_s)
            self._given[name] = _Given(pose, 0.0, earlier)
        self._unapplied = unapplied
