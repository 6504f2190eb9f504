# SPDX-License-Identifier: Apache-2.0
"""The message side of the node's inputs: pose messages to `VehiclePose`s, per-vehicle state.

Whether a pose is accepted is decided by `grass_sim.core.inputs.PoseGate` (the rules the node
and the replay share); this module turns `geometry_msgs/PoseStamped` and `nav_msgs/Odometry`
messages into what the gate takes, holds each vehicle's gate with the node-clock time its
latest pose came (`VehicleInputs`: decoding, leftovers after a backward clock jump, resets and
the counters), and words the log line of a refused pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import threading
import time
from typing import Any, Callable, Iterable, Iterator, Sequence

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.qos import HistoryPolicy, qos_profile_sensor_data, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.serialization import deserialize_message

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

LEFTOVER_TOLERANCE_NS = 500_000_000
"""After a backward jump, until the clock is back where it was, a pose stamped more than this
ahead of the clock [ns] is a leftover from before the jump and is dropped."""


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


def pose_from_message(msg: PoseStamped | Odometry) -> VehiclePose:
    """A pose message as a `VehiclePose` (header frame) with its linear [m/s] and angular
    [rad/s] velocity (`grass_sim.core.inputs.pose_from_fields`: the Odometry twist rotated from
    the child frame into the header frame; None for a PoseStamped, the core derives them).
    Whether the pose is usable is the gate's to say."""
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


class VehicleInputs:
    """The vehicles' inputs of the node: decoding, the gates, leftovers after a backward jump.

    `lock` guards every vehicle's state (the node also guards its pending output jobs with it);
    the methods take it themselves, except where said. Times are node-clock nanoseconds.
    """

    def __init__(self, now_ns: Callable[[], int], logger: Any,
                 settings: Callable[[], params.NodeSettings],
                 on_accepted: Callable[[], None]) -> None:
        """Inputs read the node clock through `now_ns` [ns], warn through `logger` (an rclpy
        logger), word their warnings by the current `settings()` and call `on_accepted()`
        after each pose they accept."""
        self._now_ns, self._logger, self._settings = now_ns, logger, settings
        self._on_accepted = on_accepted
        self._by_name: dict[str, VehicleInput] = {}
        self._leftover_until_ns: int | None = None
        self.lock = threading.Lock()

    def subscribe(self, node: Any, group: Any,
                  record: Callable[[str, str, bytes, dict], None] | None) -> None:
        """Subscribe `node` (an `rclpy.node.Node`) to the topic of each vehicle of the settings.

        Raw CDR, in callback group `group`, QoS sensor-data or RELIABLE_INPUT_QOS by
        `vehicles.<name>.qos` (overridable through `qos_overrides.*`); `record(topic, type
        name, data, message info)`, unless None, gets every message as received.
        """
        settings = self._settings()
        for vehicle in settings.vehicles:
            odometry = vehicle.extra['type'] == 'Odometry'
            qos = (qos_profile_sensor_data if vehicle.extra['qos'] == 'sensor_data'
                   else RELIABLE_INPUT_QOS)
            kind = Odometry if odometry else PoseStamped
            sub = node.create_subscription(
                kind, vehicle.extra['topic'], self._callback(vehicle.name, kind, record), qos,
                callback_group=group, raw=True,
                qos_overriding_options=QoSOverridingOptions.with_default_policies())
            self._by_name[vehicle.name] = VehicleInput(
                vehicle.name, sub.topic_name, odometry,
                PoseGate(settings.frame_id, settings.inputs))

    def _callback(self, name: str, kind: type, record: Callable[..., None] | None
                  ) -> Callable[[bytes, dict], None]:
        """Subscription callback of a vehicle: raw CDR and rmw message info."""
        type_name = MESSAGE_TYPE_NAMES[kind]

        def callback(data: bytes, info: dict) -> None:
            if record is not None:
                record(self._by_name[name].topic, type_name, data, info)
            self.offer_bytes(name, kind, data)
        return callback

    def describe(self) -> str:
        """'name <- topic (type), ...' of the inputs, 'none' without any."""
        return ', '.join(f'{i.name} <- {i.topic} ({"Odometry" if i.odometry else "PoseStamped"})'
                         for i in self._by_name.values()) or 'none'

    def __getitem__(self, name: str) -> VehicleInput:
        return self._by_name[name]

    def __iter__(self) -> Iterator[VehicleInput]:
        return iter(self._by_name.values())

    def offer_bytes(self, name: str, kind: type, data: bytes) -> bool:
        """Decode a raw CDR message of vehicle `name` (class `kind`) and offer its pose; an
        undecodable one counts as received and rejected, and is logged. Returns whether the
        pose was accepted."""
        try:
            msg = deserialize_message(data, kind)
        except Exception as exc:  # noqa: BLE001 - rclpy raises bare exceptions here
            with self.lock:
                self._by_name[name].counts['received'] += 1
                self._by_name[name].counts['rejected'] += 1
            self._logger.warning(f'{name}: undecodable message dropped: {exc}',
                                 throttle_duration_sec=5.0)
            return False
        return self.offer(name, msg)

    def offer(self, name: str, msg: PoseStamped | Odometry) -> bool:
        """Keep the newest usable pose of a vehicle, counting what is dropped or rejected
        (the rules: `grass_sim.core.inputs.PoseGate`; the node clock is its now, none before the
        first /clock under sim time). Returns whether the pose was accepted."""
        state = self._by_name[name]
        stamp = stamp_ns(msg)
        frame = msg.header.frame_id
        pose = pose_from_message(msg)
        with self.lock:
            now = self._now_ns()
            decision = state.gate.offer(pose, stamp, frame, now if now > 0 else None,
                                        leftover=self.is_leftover(stamp))
            if decision.accepted:
                state.received_at_ns = now
                state.arrived_s = time.monotonic()
        if decision.accepted:
            self._on_accepted()
        settings = self._settings()
        text = problem_text(name, frame, 'teleport' if decision.teleport else decision.reason,
                            settings.frame_id, settings.inputs)
        if text is not None:
            self._logger.warning(text, throttle_duration_sec=5.0)
        return decision.accepted

    def is_leftover(self, stamp: int) -> bool:
        """Whether a pose stamp [ns] dates from before the last backward clock jump."""
        until = self._leftover_until_ns
        if until is None:
            return False
        now = self._now_ns()
        if now >= until:
            self._leftover_until_ns = None
            return False
        return stamp > now + LEFTOVER_TOLERANCE_NS

    def jumped_back(self, before_ns: int) -> None:
        """The clock jumped back from `before_ns` [ns]: until it is back there, poses stamped
        ahead of it are leftovers from before the jump."""
        self._leftover_until_ns = before_ns

    def forget_poses(self) -> None:
        """Forget every vehicle's pose and stamp (a reset of the grass)."""
        with self.lock:
            for state in self._by_name.values():
                state.pose, state.stamp_ns, state.fresh = None, None, False

    def take(self, now_ns: int) -> tuple[dict[str, VehiclePose], list[tuple[float, int]]]:
        """`take_poses` of the vehicles for a step at `now_ns` [ns]."""
        with self.lock:
            return take_poses(self._by_name, now_ns)

    def flow(self) -> tuple[bool, int | None]:
        """`pose_flow` of the vehicles."""
        with self.lock:
            return pose_flow(self._by_name)

    def count_skipped(self, skipped: Iterable[tuple[str, Any]]) -> None:
        """Count the (vehicle, reason) pairs the simulation did not use in `skipped_by_core`."""
        with self.lock:
            for name, _ in skipped:
                if name in self._by_name:
                    self._by_name[name].counts['skipped_by_core'] += 1

    def reports(self) -> dict[str, dict]:
        """Per-vehicle input counters (`PoseGate.report()`) by name."""
        with self.lock:
            return {name: state.gate.report() for name, state in self._by_name.items()}


class ViewpointInput:
    """The viewpoint of the levels of detail as an input: the parameters' point, the latest
    pose of the viewpoint topic or the followed vehicle's pose (`choose_viewpoint`)."""

    def __init__(self) -> None:
        self.topic_pose: tuple[float, float, float] | None = None
        """Latest (x [m], y [m], heading [rad]) from the viewpoint topic, map frame."""
        self.moved = False
        """Whether a topic pose came that the simulation has not been given yet."""

    def offer(self, msg: PoseStamped, settings: params.NodeSettings) -> bool:
        """Keep the pose of a viewpoint message (dropped in another frame or not finite);
        returns whether the simulation's viewpoint is to move (mode `topic`)."""
        view = viewpoint_from_message(msg, settings.frame_id)
        if view is None:
            return False
        self.topic_pose = view
        if settings.viewpoint.mode == 'topic':
            self.moved = True
            return True
        return False

    def take_moved(self) -> bool:
        """Whether the viewpoint moved since the last call."""
        moved, self.moved = self.moved, False
        return moved

    def choose(self, viewpoint: params.Viewpoint, sim: Any) -> tuple[float, float, float]:
        """Viewpoint (x [m], y [m], heading [rad]) of the level of detail, map frame, for the
        `viewpoint.*` settings and `sim` (a `Simulation`: the followed vehicle's pose)."""
        vehicle = sim.vehicle_pose(viewpoint.vehicle) if viewpoint.mode == 'vehicle' else None
        return choose_viewpoint(viewpoint, vehicle, self.topic_pose)
