# SPDX-License-Identifier: Apache-2.0
"""The message side of the node's inputs: pose messages to `VehiclePose`s, per-vehicle state.

Whether a pose is accepted is decided by `grass_sim.core.inputs.PoseGate` (the rules the node
and the replay share); this module turns `geometry_msgs/PoseStamped` and `nav_msgs/Odometry`
messages into what the gate takes, holds each vehicle's gate with the node-clock time its
latest pose came, and words the log line of a refused pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Any, Sequence

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from grass_sim.core.control import VehiclePose
from grass_sim.core.inputs import (
    held_still,
    InputLimits,
    pose_from_fields,
    POSE_TIMEOUT_S,
    PoseGate,
)
from grass_sim.ros import params

MESSAGE_TYPE_NAMES = {PoseStamped: 'geometry_msgs/msg/PoseStamped',
                      Odometry: 'nav_msgs/msg/Odometry'}
"""ROS type name of each vehicle input message class."""

RELIABLE_INPUT_QOS = QoSProfile(depth=5, history=HistoryPolicy.KEEP_LAST,
                                reliability=ReliabilityPolicy.RELIABLE)
"""Input QoS for `vehicles.<name>.qos: reliable`."""


@dataclass
class VehicleInput:
    """One vehicle's input topic: its `PoseGate` (latest pose, stamp, counters) and arrival
    times. `pose`, `stamp_ns`, `fresh` and `counts` are the gate's."""

    name: str
    """Vehicle name."""
    topic: str
    """Resolved topic name."""
    odometry: bool
    """True for nav_msgs/Odometry, False for geometry_msgs/PoseStamped."""
    gate: PoseGate = field(default_factory=lambda: PoseGate('map'))
    """Acceptance rules and counters (`grass_sim.core.inputs`)."""
    received_at_ns: int = 0
    """Node-clock time the latest accepted pose arrived [ns]."""
    arrived_s: float = 0.0
    """Monotonic wall time the latest accepted pose arrived [s] (for the latency stats)."""

    @property
    def pose(self) -> VehiclePose | None:
        """Latest accepted pose (map frame); setting None forgets pose and stamp."""
        return self.gate.pose

    @pose.setter
    def pose(self, value: VehiclePose | None) -> None:
        if value is None:
            self.gate.reset()
        else:
            self.gate.pose = value

    @property
    def stamp_ns(self) -> int | None:
        """Header stamp of the latest accepted pose [ns]."""
        return self.gate.stamp_ns

    @stamp_ns.setter
    def stamp_ns(self, value: int | None) -> None:
        self.gate.stamp_ns = value

    @property
    def fresh(self) -> bool:
        """Whether `pose` has not been used by a step yet."""
        return self.gate.fresh

    @fresh.setter
    def fresh(self, value: bool) -> None:
        self.gate.fresh = value

    @property
    def counts(self) -> dict[str, int]:
        """Counters reported in the stats (`grass_sim.core.inputs.COUNTERS`)."""
        return self.gate.counts


def pose_from_message(msg: PoseStamped | Odometry
                      ) -> tuple[VehiclePose, tuple[float, float, float] | None]:
    """A pose message as a `VehiclePose` (header frame) and its angular velocity [rad/s]
    (`grass_sim.core.inputs.pose_from_fields`: the Odometry twist rotated from the child frame;
    None for a PoseStamped). Whether the pose is usable is the gate's to say."""
    pose = msg.pose.pose if isinstance(msg, Odometry) else msg.pose
    p, q = pose.position, pose.orientation
    if not isinstance(msg, Odometry):
        return pose_from_fields((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))
    linear, angular = msg.twist.twist.linear, msg.twist.twist.angular
    return pose_from_fields((p.x, p.y, p.z), (q.x, q.y, q.z, q.w),
                            (linear.x, linear.y, linear.z), (angular.x, angular.y, angular.z))


def stamp_ns(msg: Any) -> int:
    """Header stamp of a message in integer nanoseconds."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def yaw_of(orientation: Sequence[float]) -> float:
    """Heading [rad] of a quaternion (x, y, z, w): the rotation about z of its x axis."""
    x, y, z, w = (float(v) for v in orientation)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def viewpoint_from_message(msg: PoseStamped, frame_id: str
                           ) -> tuple[float, float, float] | None:
    """(x [m], y [m], heading [rad]) of a viewpoint message, or None when it is in another
    frame than `frame_id` or not finite."""
    p, q = msg.pose.position, msg.pose.orientation
    yaw = yaw_of((q.x, q.y, q.z, q.w))
    if msg.header.frame_id == frame_id and math.isfinite(p.x + p.y + yaw):
        return p.x, p.y, yaw
    return None


def choose_viewpoint(viewpoint: params.Viewpoint, vehicle_pose: VehiclePose | None,
                     topic_pose: tuple[float, float, float] | None
                     ) -> tuple[float, float, float]:
    """Viewpoint (x [m], y [m], heading [rad]) of the level of detail, map frame.

    Args:
        viewpoint: The `viewpoint.*` settings.
        vehicle_pose: The simulation's pose of `viewpoint.vehicle` (mode `vehicle`).
        topic_pose: The latest viewpoint from the topic (mode `topic`).

    Returns:
        The followed vehicle's or the topic's viewpoint, else `viewpoint.point` and `yaw`.
    """
    if viewpoint.mode == 'vehicle' and vehicle_pose is not None:
        return (float(vehicle_pose.position[0]), float(vehicle_pose.position[1]),
                yaw_of(vehicle_pose.orientation))
    if viewpoint.mode == 'topic' and topic_pose is not None:
        return topic_pose
    return viewpoint.point[0], viewpoint.point[1], viewpoint.yaw


def take_poses(inputs: dict[str, VehicleInput], now_ns: int
               ) -> tuple[dict[str, VehiclePose], list[tuple[float, int]]]:
    """The latest pose of every vehicle seen so far; one silent for POSE_TIMEOUT_S is held
    still. Marks the poses used (`applied`); the caller holds the inputs' lock.

    Args:
        inputs: The vehicles' inputs by name.
        now_ns: Node-clock time of the step [ns].

    Returns:
        The poses by vehicle, and (monotonic arrival time [s], header stamp [ns]) of those
        not used before.
    """
    poses, arrivals = {}, []
    for name, state in inputs.items():
        if state.pose is None:
            continue
        if state.fresh:
            state.counts['applied'] += 1
            state.fresh = False
            arrivals.append((state.arrived_s, state.stamp_ns))
        pose = state.pose
        if now_ns - state.received_at_ns > POSE_TIMEOUT_S * 1e9:
            pose = held_still(pose)
        poses[name] = pose
    return poses, arrivals


def pose_flow(inputs: dict[str, VehicleInput]) -> tuple[bool, int | None]:
    """(whether a pose not stepped yet waits, node-clock time [ns] the newest pose came, None
    if none); the caller holds the inputs' lock."""
    states = list(inputs.values())
    return (any(state.fresh for state in states),
            max((state.received_at_ns for state in states if state.pose is not None),
                default=None))


def problem_text(name: str, frame: str, reason: str | None, frame_id: str,
                 limits: InputLimits) -> str | None:
    """The warning logged for a pose of vehicle `name` in `frame` that was not used as it
    came (`reason`: a `Decision.reason`, or 'teleport'), None when there is nothing to say."""
    if reason == 'frame':
        return f'{name}: pose in frame "{frame}", expected "{frame_id}" (no tf2 here): skipped'
    if reason == 'stale':
        return f'{name}: pose older than the last one: dropped'
    if reason == 'leftover':
        return f'{name}: pose stamped before the clock jumped back: dropped'
    if reason == 'future':
        return (f'{name}: pose stamped more than future_tolerance_s '
                f'({limits.future_tolerance_s:g} s) after the clock: dropped')
    if reason == 'teleport':
        return (f'{name}: pose jumped farther than max_speed ({limits.max_speed:g} m/s) '
                'allows: re-seeded there (teleport)')
    if reason is not None:
        return f'{name}: pose rejected: {reason}'
    return None
