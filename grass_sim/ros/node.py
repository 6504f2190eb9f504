# SPDX-License-Identifier: Apache-2.0
"""The grass_sim ROS 2 node: vehicle poses in, trampling map, markers and stats out.

`GrassSimNode` is a thin adapter around `grass_sim.core.simulation.Simulation`:

* inputs: one `geometry_msgs/PoseStamped` or `nav_msgs/Odometry` topic per vehicle (sensor-data
  QoS, overridable through `qos_overrides.*` parameters), received as raw CDR and deserialized
  here; the latest pose per vehicle is kept, older stamps are dropped, poses in a frame other
  than `frame_id` are skipped (there is no tf2 here), non-finite poses and zero quaternions are
  rejected; so are speeds and angular rates above `max_speed` and `max_yaw_rate`, poses stamped
  more than `future_tolerance_s` ahead of the clock are dropped, and a pose that jumps farther
  than the vehicle could move is a teleport that re-seeds it (the rules and counters:
  `grass_sim.core.inputs.PoseGate`). Optionally a PoseStamped viewpoint.
* steps at `sim_rate_hz` on the node clock (so `use_sim_time` and `/clock` work), on a worker
  thread: a fresh pose steps at once once 3/4 of a period has passed since the last step (one
  that comes sooner steps when that much has passed), and the timer steps whenever poses do
  not come, so a pose does not wait for the next tick. Every
  step gets the latest pose of every vehicle seen so far, with the Odometry twist rotated into
  the map frame as velocity, or no velocity for PoseStamped (the core derives it). A backward
  time jump (a bag loop) resets the grass. The outputs are built on a second worker thread;
  the ROS callbacks only hand work over, so a SingleThreadedExecutor (what `grass_node` uses)
  never waits on a step.
* levels of detail (`lod.*`, on by default): the simulation is built with a
  `grass_sim.core.lod.LodConfig` and gets the viewpoint (x, y, heading) before every step. With
  `lod.blades_near_vehicles` (default) the trampling map is the same as without levels.
* `~/trampling_map` (`nav_msgs/OccupancyGrid`, KeepLast(1), reliable, transient local) after
  every step that changed it (and after a reset), and at `map_rate_hz` in any case;
  `~/markers` (`visualization_msgs/MarkerArray`, built as CDR bytes with numpy by
  `grass_sim.ros.markers` and published raw) at `marker_rate_hz`, following the levels;
  `~/stats` (`std_msgs/String` holding one JSON object) at 1 Hz. The periodic map, marker and
  stats timers run on the steady clock.
* recording (`record.path`): the session goes to a rosbag2-compatible MCAP file through
  `grass_sim.io.recorder.SessionRecorder`: every vehicle input as received (raw bytes; log time
  = receive time, or the node clock under `use_sim_time`), every published map, markers
  (`record.markers`, at most `record.marker_rate_hz`), stats, `/clock` under sim time and the
  parameters in effect at start (parameter-file YAML). Nothing is recorded while the node
  clock reads 0 (sim time before the first `/clock`). The file is closed on shutdown
  (SIGINT, SIGTERM, `destroy_node`); chunks close at least once a second, so after `kill -9`
  the file is readable up to its last complete chunk.

Run it with `grass_node` (or `ros2 run grass_sim grass_node`); `grass_node --help` lists the
parameters.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
import json
import math
import os
from pathlib import Path
import queue
import re
import signal
import struct
import sys
import threading
import time
from typing import Any, Callable, Sequence

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import OccupancyGrid, Odometry
import numpy as np
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockChange, ClockType, JumpThreshold, TimeJump
from rclpy.duration import Duration
from rclpy.exceptions import NameValidationException, ParameterException
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    qos_profile_sensor_data,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from rclpy.timer import Timer
from rosgraph_msgs.msg import Clock as ClockMessage
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray
import yaml

from grass_sim.config import precision_name
from grass_sim.core.control import VehiclePose
from grass_sim.core.inputs import held_still, pose_from_fields, POSE_TIMEOUT_S, PoseGate
from grass_sim.core.simulation import Simulation
from grass_sim.errors import debug_wanted, error_line, GrassSimError, ParameterError
from grass_sim.io import cdr
from grass_sim.io import qos as bag_qos
from grass_sim.io.recorder import RecorderTopics, SessionRecorder
from grass_sim.ros import markers, params

NODE_NAME = 'grass_sim'
"""Default node name: outputs are /grass_sim/trampling_map, /grass_sim/markers, ..."""

BACKWARD_JUMP = Duration(nanoseconds=-1_000_000)
"""Smallest backward clock jump that resets the grass (1 ms)."""

LEFTOVER_TOLERANCE_NS = 500_000_000
"""After a backward jump, until the clock is back where it was, a pose stamped more than this
ahead of the clock [ns] is a leftover from before the jump and is dropped."""

STATS_WINDOW = 500
"""Steps (and poses) the timing statistics are taken over: 10 s at 50 Hz."""

RATE_WINDOW_NS = 2_000_000_000
"""The achieved step rate (`step_rate_hz` in the stats) is counted over this much of the node
clock [ns]."""

BEHIND_SHARE = 0.9
"""The node is `behind` when it achieves less than this share of `sim_rate_hz`."""

ERROR_REPORT_S = 5.0
"""A worker error that keeps recurring is logged again at most this often [s], with the count."""

SWITCH_INTERVAL_S = 0.001
"""Python thread switch interval `grass_node` runs with [s] (default 0.005): a step's kernel
launches get the GIL back sooner while the output worker builds markers."""

TICK_SLACK = 0.9
"""A sim tick steps only if at least this share of a period passed since the last step."""

PUBLICATION_MODE_ENV = 'RMW_FASTRTPS_PUBLICATION_MODE'
"""Fast DDS publication mode variable; `grass_node` sets it to ASYNCHRONOUS unless it is set."""

POSE_STEP_AFTER = 0.75
"""A fresh pose steps at once if at least this share of a period passed since the last step."""

FLOWING_PERIODS = 1.5
"""Poses flow while one came within this many sim periods; ticks then step only after as
many periods without a step."""


MAP_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
"""Trampling map QoS, as Nav2's map_server: late subscribers get the last map."""

MARKER_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
"""MarkerArray QoS: reliable, volatile, one message of history (they are large)."""

STATS_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
"""Stats QoS."""

RELIABLE_INPUT_QOS = QoSProfile(depth=5, history=HistoryPolicy.KEEP_LAST,
                                reliability=ReliabilityPolicy.RELIABLE)
"""Input QoS for `vehicles.<name>.qos: reliable`."""

RECORD_BACKLOG_BYTES = 512 * 1024 * 1024
"""Most bytes of messages waiting for the recording's writer thread; beyond, new ones drop."""

LATENCY_LOG_LIMIT = 1_000_000
"""Most (pose stamp, map stamp) pairs `GrassSimNode.latency_log` collects."""

CLOCK_INPUT_QOS = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.BEST_EFFORT)
"""QoS of the recorder's own `/clock` subscription (accepts best-effort ClockQoS)."""

MESSAGE_TYPE_NAMES = {PoseStamped: 'geometry_msgs/msg/PoseStamped',
                      Odometry: 'nav_msgs/msg/Odometry'}


# ---- helpers --------------------------------------------------------------------------------

def _mean(values: np.ndarray) -> float:
    return float(np.mean(values)) if len(values) else 0.0


def _p99(values: np.ndarray) -> float:
    return float(np.percentile(values, 99)) if len(values) else 0.0


def _max(values: np.ndarray) -> float:
    return float(np.max(values)) if len(values) else 0.0


# ---- inputs ---------------------------------------------------------------------------------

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


def offered_profiles(node: Node, topic: str) -> list[dict]:
    """Return the QoS offered by the publishers of `topic` now, as rosbag2 profile dicts."""
    profiles = []
    for info in node.get_publishers_info_by_topic(topic):
        q = info.qos_profile
        durations = {key: min(getattr(q, key).nanoseconds, bag_qos.INFINITE_NS)
                     for key in ('deadline', 'lifespan', 'liveliness_lease_duration')}
        profiles.append(bag_qos.make_profile(
            history=int(q.history), depth=q.depth, reliability=int(q.reliability),
            durability=int(q.durability), liveliness=int(q.liveliness),
            deadline_ns=durations['deadline'], lifespan_ns=durations['lifespan'],
            liveliness_lease_duration_ns=durations['liveliness_lease_duration'],
            avoid_ros_namespace_conventions=q.avoid_ros_namespace_conventions))
    return profiles


# ---- recording ------------------------------------------------------------------------------

class NodeRecording:
    """The node's session recording: a `SessionRecorder` plus the node's rules (issue 4).

    Log times are the node clock (ROS time, so sim time under `use_sim_time`), except that
    inputs under wall time are logged at their rmw receive time; nothing is written while the
    clock reads 0. The parameters in effect at start are written before the first message.
    The writes (and the chunk compression they trigger: some 25 ms for a default MarkerArray)
    happen on a writer thread of their own, in call order, so neither the executor nor the
    step waits for them. Thread-safe.
    """

    def __init__(self, node: Node, settings: params.Recording, parameters_yaml: str) -> None:
        """Create (truncate) the file `settings.path` (parent folders too).

        Raises:
            GrassSimError: The file cannot be created.
        """
        path = Path(settings.path).expanduser()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise GrassSimError(
                f'record.path: cannot create {path.parent} ({exc.strerror})') from None
        self.recorder = SessionRecorder(
            path, topics=RecorderTopics.for_node(node.get_fully_qualified_name()),
            marker_period_s=0.0)
        self.settings = settings
        """Current recording settings (`markers` and `marker_rate_hz` change at run time)."""
        self._errors = 0
        self._node = node
        self._parameters: str | None = parameters_yaml
        self._lock = threading.Lock()
        self._inputs: set[str] = set()
        self._last_marker_ns: int | None = None
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._queued_bytes = 0
        self._closed = False
        self._writer = threading.Thread(target=self._drain, name='grass_sim recorder',
                                        daemon=True)
        self._writer.start()

    @property
    def path(self) -> Path:
        """The file being written."""
        return self.recorder.path

    @property
    def errors(self) -> int:
        """Writes that failed (logged), were dropped because the writer fell behind, or were
        lost to a write error of the file (disk full: `SessionWriter.lost_messages`)."""
        return self._errors + self.recorder.writer.lost_messages

    def now(self) -> int | None:
        """Node-clock time [ns], or None while it reads 0 (then nothing is recorded)."""
        now = self._node.get_clock().now().nanoseconds
        return now if now > 0 and not self._closed else None

    def _submit(self, log_ns: int, write: Callable[..., Any], *args: Any, size: int = 0) -> None:
        """Queue a recorder call for a message logged at `log_ns` [ns].

        The start parameters are queued first, logged at the first message's time. A message
        is dropped (and counted in `errors`) while RECORD_BACKLOG_BYTES wait to be written.
        """
        with self._lock:
            if self._closed:
                return
            if size and self._queued_bytes + size > RECORD_BACKLOG_BYTES:
                self._errors += 1
                self._node.get_logger().warning(
                    'recording: the writer is behind; a message was dropped',
                    throttle_duration_sec=5.0)
                return
            self._queued_bytes += size
            if self._parameters is not None:
                self._queue.put((self.recorder.record_parameters, (self._parameters, log_ns), 0))
                self._parameters = None
            self._queue.put((write, args, size))

    def _drain(self) -> None:
        while True:
            write, args, size = self._queue.get()
            if write is None:
                return
            try:
                write(*args)
            except (GrassSimError, OSError, ValueError) as exc:
                self._errors += 1
                self._node.get_logger().error(f'recording: {exc}', throttle_duration_sec=5.0)
            with self._lock:
                self._queued_bytes -= size

    def input(self, topic: str, type_name: str, data: bytes, info: dict) -> None:
        """Record one vehicle input as received (raw CDR, rmw message info)."""
        now = self.now()
        if now is None:
            return
        received = int(info.get('received_timestamp') or 0)
        sim_time = self._node.get_clock().ros_time_is_active
        log = now if sim_time or received <= 0 else received
        source = int(info.get('source_timestamp') or 0)
        if topic not in self._inputs:
            self._inputs.add(topic)
            self._submit(log, self.recorder.add_input, topic, type_name,
                         offered_profiles(self._node, topic))
        self._submit(log, self.recorder.record_input, topic, data, log,
                     source if source > 0 else None, size=len(data))

    def clock(self, data: bytes) -> None:
        """Record a received `/clock` message (only while the node runs on sim time)."""
        if not self._node.get_clock().ros_time_is_active or len(data) < 12:
            return
        sec, nanosec = struct.unpack_from('<iI', data, 4)
        stamp = sec * 1_000_000_000 + nanosec
        if stamp > 0 and self.now() is not None:
            self._submit(stamp, self.recorder.record_clock, stamp, size=len(data))

    def map(self, data: bytes, stamp: int) -> None:
        """Record a published OccupancyGrid (its CDR) stamped `stamp` [ns]."""
        if stamp > 0 and self.now() is not None:
            self._submit(stamp, self.recorder.record_map, data, stamp, size=len(data))

    def markers_due(self) -> bool:
        """Whether a MarkerArray published now would be recorded."""
        now = self.now()
        if not self.settings.markers or now is None:
            return False
        rate, last = self.settings.marker_rate_hz, self._last_marker_ns
        # 10 % slack, so that publishing at exactly the recording rate records every one.
        return rate <= 0.0 or last is None or now < last or now - last >= 0.9e9 / rate

    def markers(self, data: bytes) -> bool:
        """Record a published MarkerArray if due; returns whether it was queued."""
        now = self.now()
        if now is None or not self.markers_due():
            return False
        self._last_marker_ns = now
        self._submit(now, self.recorder.record_markers, data, now, size=len(data))
        return True

    def stats(self, text: str) -> None:
        """Record the stats JSON."""
        now = self.now()
        if now is not None:
            self._submit(now, self.recorder.record_stats, text, now, size=len(text))

    def finish(self, timeout_s: float = 30.0) -> None:
        """Write what is queued, then the summary, and close the file (idempotent)."""
        with self._lock:
            self._closed = True
        self._queue.put((None, (), 0))
        self._writer.join(timeout_s)
        self.recorder.finish()


# ---- worker threads -------------------------------------------------------------------------

class RepeatedErrors:
    """Logs each kind of error the first time it happens, then at most once per `interval_s`
    with how often it recurred meanwhile, so that a failure repeated every step neither floods
    the log nor hides behind a throttle."""

    def __init__(self, log: Callable[[str], None], interval_s: float = ERROR_REPORT_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._log, self._interval_s, self._clock = log, interval_s, clock
        self._seen: dict[str, tuple[float, int]] = {}   # text -> (last logged [s], unlogged)
        self._lock = threading.Lock()
        self.total = 0
        """Errors reported since the start."""

    def report(self, text: str) -> None:
        """Count one error; log it unless the same text was logged less than interval_s ago."""
        now = self._clock()
        with self._lock:
            self.total += 1
            last, unlogged = self._seen.get(text, (None, 0))
            if last is not None and now - last < self._interval_s:
                self._seen[text] = (last, unlogged + 1)
                return
            self._seen[text] = (now, 0)
        again = f' (and {unlogged} more times in the last {now - last:.0f} s)' if unlogged else ''
        self._log(text + again)


class Worker:
    """A daemon thread that runs `job()` after `wake()` (wake-ups while it runs coalesce).

    The node's timers and subscriptions only set flags and wake a worker, so no executor
    callback runs long. (A long callback makes rclpy 7.1.6's executors spin on the ready
    timers of its busy callback group, holding the GIL, which stretched 5 ms steps to hundreds
    of milliseconds.)
    """

    def __init__(self, name: str, job: Callable[[], None],
                 on_error: Callable[[Exception], None]) -> None:
        """Start the thread `name`; it runs `job`, passing its exceptions to `on_error`."""
        self._job, self._on_error = job, on_error
        self._event = threading.Event()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def wake(self) -> None:
        """Run the job (again) as soon as the thread is free."""
        self._event.set()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Let the running job finish, then end the thread."""
        self._stopping = True
        self._event.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            self._event.wait()
            self._event.clear()
            if self._stopping:
                return
            try:
                self._job()
            except Exception as exc:  # noqa: BLE001 - a worker must survive and report
                self._on_error(exc)


# ---- the node -------------------------------------------------------------------------------

class GrassSimNode(Node):
    """ROS 2 node around one `Simulation`; see the module docstring for topics and QoS."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        """Declare the parameters, build the simulation and create topics and timers.

        Args:
            node_name: Node name; outputs are `~/trampling_map`, `~/markers`, `~/stats`.
            **kwargs: Passed to `rclpy.node.Node` (namespace, context, parameter_overrides, ...).

        Raises:
            grass_sim.errors.ParameterError: A parameter is invalid (the message names it).
            rclpy.exceptions.ParameterException: A value is out of its declared range or has the
                wrong type.
            grass_sim.errors.MeshError, FieldTooLargeError: The simulation cannot be built.
        """
        super().__init__(node_name, **kwargs)
        self._param_names = params.declare_parameters(self)
        self._warn_unknown_overrides()
        self._settings = params.settings_from_values(self._values())
        s = self._settings
        self._sim = Simulation(s.field, list(s.vehicles), s.solver, device=s.device,
                               map_resolution=s.map_resolution,
                               lod=s.lod if s.lod_enabled else None, limits=s.inputs)
        self._markers = markers.GrassMarkers(self._sim, float(np.mean(s.field.width_range)))
        self._sim_lock = threading.Lock()
        self._map_lock = threading.Lock()
        self._input_lock = threading.Lock()
        # The step and the outputs run on worker threads (see `Worker`); the callbacks only
        # hand work over. Separate groups keep that true under a MultiThreadedExecutor too.
        self._sim_group = MutuallyExclusiveCallbackGroup()
        self._output_group = MutuallyExclusiveCallbackGroup()
        self._input_group = MutuallyExclusiveCallbackGroup()
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._init_state()
        self._recording = (NodeRecording(self, s.record, self.parameters_yaml())
                           if s.record.path else None)
        self._create_publishers()
        self._create_inputs()
        self._gs_timers: dict[str, Timer | None] = {'sim': None, 'map': None, 'markers': None}
        self._pending: set[str] = set()
        self._markers_after_step = False
        self._last_step_mono = 0.0
        self._sim_worker = Worker('grass_sim step', self._sim_job, self._worker_error)
        self._output_worker = Worker('grass_sim outputs', self._output_job, self._worker_error)
        self._make_timers(s.rates, None)
        self.create_timer(1.0, self._output_tick('stats'), self._output_group,
                          clock=self._steady)
        self._jump_handle = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=BACKWARD_JUMP, on_clock_change=True),
            post_callback=self._on_time_jump)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._publish_map()
        self._log_ready()

    # -- set-up -------------------------------------------------------------------------------

    def _init_state(self) -> None:
        self._last_step_ns: int | None = None
        self._sim_tick = False
        self._reset_pending = False
        self._leftover_until_ns: int | None = None
        self._resets = 0
        self._steps = 0
        self._step_times: collections.deque[float] = collections.deque(maxlen=STATS_WINDOW)
        self._step_clock: collections.deque[int] = collections.deque(maxlen=STATS_WINDOW)
        self._errors = RepeatedErrors(self.get_logger().error)
        self._latencies: collections.deque[float] = collections.deque(maxlen=STATS_WINDOW)
        self._last_report = None
        self._marker_ms = 0.0
        self._marker_points = 0
        self._maps_published = 0
        self._map_version_published: int | None = None
        self._markers_published = 0
        self._map_load_ns = self.get_clock().now().nanoseconds
        self._viewpoint_pose: tuple[float, float, float] | None = None
        self._record_errors = 0
        self.latency_log: list[tuple[int, int]] | None = None
        """Set to a list to collect (pose header stamp, map header stamp) [ns] for every pose
        a step used before a map was published (the benchmark's end-to-end latency)."""

    def _create_publishers(self) -> None:
        self._map_pub = self.create_publisher(OccupancyGrid, '~/trampling_map', MAP_QOS)
        self._marker_pub = self.create_publisher(MarkerArray, '~/markers', MARKER_QOS)
        self._stats_pub = self.create_publisher(String, '~/stats', STATS_QOS)

    def _create_inputs(self) -> None:
        self._inputs: dict[str, VehicleInput] = {}
        for vehicle in self._settings.vehicles:
            odometry = vehicle.extra['type'] == 'Odometry'
            qos = (qos_profile_sensor_data if vehicle.extra['qos'] == 'sensor_data'
                   else RELIABLE_INPUT_QOS)
            kind = Odometry if odometry else PoseStamped
            sub = self.create_subscription(
                kind, vehicle.extra['topic'], self._pose_callback(vehicle.name, kind), qos,
                callback_group=self._input_group, raw=True,
                qos_overriding_options=QoSOverridingOptions.with_default_policies())
            self._inputs[vehicle.name] = VehicleInput(
                vehicle.name, sub.topic_name, odometry,
                PoseGate(self._settings.frame_id, self._settings.inputs))
        if self._recording is not None:
            self.create_subscription(ClockMessage, '/clock', self._on_clock_bytes,
                                     CLOCK_INPUT_QOS, callback_group=self._input_group,
                                     raw=True)
        self._viewpoint_sub = self.create_subscription(
            PoseStamped, self._settings.viewpoint.topic, self._on_viewpoint,
            qos_profile_sensor_data, callback_group=self._input_group)

    def _make_timers(self, rates: params.Rates, old: params.Rates | None) -> None:
        """(Re)create the timers whose rate changed; a rate of 0 leaves that timer off."""
        specs: dict[str, tuple[float, Callable[[], None], Clock | None, Any]] = {
            'sim': (rates.sim_hz, self._on_sim_tick, None, self._sim_group),
            'map': (rates.map_hz, self._output_tick('map'), self._steady, self._output_group),
            'markers': (rates.marker_hz, self._on_markers_tick, self._steady,
                        self._output_group)}
        old_hz = {'sim': old.sim_hz, 'map': old.map_hz, 'markers': old.marker_hz} if old else {}
        for key, (hz, callback, clock, group) in specs.items():
            if old is not None and old_hz[key] == hz:
                continue
            if self._gs_timers[key] is not None:
                self.destroy_timer(self._gs_timers[key])
                self._gs_timers[key] = None
            if hz > 0.0:
                self._gs_timers[key] = self.create_timer(
                    1.0 / hz, callback, group, clock=clock)

    def _warn_unknown_overrides(self) -> None:
        for name in params.unknown_overrides(self, self._param_names):
            if name.startswith('vehicles.'):
                self.get_logger().info(f'ignoring {name}: that vehicle is not in "vehicles"')
            else:
                self.get_logger().warning(f'ignoring unknown parameter {name}')

    def _log_ready(self) -> None:
        s = self._settings
        inputs = ', '.join(f'{i.name} <- {i.topic} '
                           f'({"Odometry" if i.odometry else "PoseStamped"})'
                           for i in self._inputs.values())
        self.get_logger().info(
            f'ready: {s.field.blade_count} blades on {self._sim.device}, '
            f'{s.field.size[0]:g} m x {s.field.size[1]:g} m in frame "{s.frame_id}"; '
            f'inputs: {inputs or "none"}; outputs: {self._map_pub.topic_name}, '
            f'{self._marker_pub.topic_name}, {self._stats_pub.topic_name}; levels of detail '
            f'{"on" if s.lod_enabled else "off (markers only)"}'
            + (f'; recording to {self._recording.path}' if self._recording else ''))

    # -- public helpers -----------------------------------------------------------------------

    @property
    def simulation(self) -> Simulation:
        """The simulation this node drives (hold no reference across parameter changes)."""
        return self._sim

    @property
    def settings(self) -> params.NodeSettings:
        """The settings currently applied."""
        return self._settings

    def timer_period_s(self, key: str) -> float | None:
        """Period of the `sim`, `map` or `markers` timer [s], or None when it is off."""
        timer = self._gs_timers[key]
        return None if timer is None else timer.timer_period_ns * 1e-9

    # -- parameters ---------------------------------------------------------------------------

    def _values(self) -> dict[str, Any]:
        return params.parameter_values(self, self._param_names)

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """On-set callback: check the proposed values together, with no side effects."""
        values = self._values()
        values.update({p.name: p.value for p in parameters if p.name in values})
        try:
            params.settings_from_values(values, self._settings.solver)
        except (GrassSimError, TypeError, ValueError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        """Post-set callback: apply the (already validated) new settings."""
        if not any(p.name in params.STATIC_NAMES for p in parameters):
            return
        try:
            new = params.settings_from_values(self._values(), self._settings.solver)
        except GrassSimError as exc:       # validated before, so this is a bug
            self.get_logger().error(f'parameter change not applied: {exc}')
            return
        old, self._settings = self._settings, new
        if new.solver != old.solver:
            with self._sim_lock:
                self._sim.set_solver_config(new.solver)
        if new.rates != old.rates:
            self._make_timers(new.rates, old.rates)
        if new.record != old.record and self._recording is not None:
            self._recording.settings = new.record
        names = ', '.join(f'{p.name}={p.value!r}' for p in parameters)
        self.get_logger().info(f'applied {names}')

    # -- inputs -------------------------------------------------------------------------------

    def _pose_callback(self, name: str, kind: type) -> Callable[[bytes, dict], None]:
        """Subscription callback of a vehicle: raw CDR and rmw message info."""
        type_name = MESSAGE_TYPE_NAMES[kind]

        def callback(data: bytes, info: dict) -> None:
            if self._recording is not None:
                self._record(self._recording.input, self._inputs[name].topic, type_name, data,
                             info)
            try:
                msg = deserialize_message(data, kind)
            except Exception as exc:  # noqa: BLE001 - rclpy raises bare exceptions here
                with self._input_lock:
                    self._inputs[name].counts['received'] += 1
                    self._inputs[name].counts['rejected'] += 1
                self.get_logger().warning(f'{name}: undecodable message dropped: {exc}',
                                          throttle_duration_sec=5.0)
                return
            self._on_pose(name, msg)
        return callback

    def _on_clock_bytes(self, data: bytes) -> None:
        self._record(self._recording.clock, data)

    def _on_pose(self, name: str, msg: PoseStamped | Odometry) -> None:
        """Keep the newest usable pose of a vehicle, counting what is dropped or rejected
        (the rules: `grass_sim.core.inputs.PoseGate`; the node clock is its now, none before the
        first /clock under sim time)."""
        state = self._inputs[name]
        stamp = stamp_ns(msg)
        frame = msg.header.frame_id
        pose, angular = pose_from_message(msg)
        with self._input_lock:
            now = self.get_clock().now().nanoseconds
            decision = state.gate.offer(pose, stamp, frame, now if now > 0 else None,
                                        angular_velocity=angular,
                                        leftover=self._is_leftover(stamp))
            if decision.accepted:
                state.received_at_ns = now
                state.arrived_s = time.monotonic()
        if decision.accepted:
            self._sim_worker.wake()
        self._log_input_problem(name, frame, 'teleport' if decision.teleport else decision.reason)

    def _is_leftover(self, stamp: int) -> bool:
        """Whether a pose stamp [ns] dates from before the last backward clock jump."""
        until = self._leftover_until_ns
        if until is None:
            return False
        now = self.get_clock().now().nanoseconds
        if now >= until:
            self._leftover_until_ns = None
            return False
        return stamp > now + LEFTOVER_TOLERANCE_NS

    def _log_input_problem(self, name: str, frame: str, reason: str | None) -> None:
        logger = self.get_logger()
        if reason == 'frame':
            logger.warning(f'{name}: pose in frame "{frame}", expected "{self._settings.frame_id}"'
                           ' (no tf2 here): skipped', throttle_duration_sec=5.0)
        elif reason == 'stale':
            logger.warning(f'{name}: pose older than the last one: dropped',
                           throttle_duration_sec=5.0)
        elif reason == 'leftover':
            logger.warning(f'{name}: pose stamped before the clock jumped back: dropped',
                           throttle_duration_sec=5.0)
        elif reason == 'future':
            logger.warning(f'{name}: pose stamped more than future_tolerance_s '
                           f'({self._settings.inputs.future_tolerance_s:g} s) after the clock:'
                           ' dropped', throttle_duration_sec=5.0)
        elif reason == 'teleport':
            logger.warning(f'{name}: pose jumped farther than max_speed '
                           f'({self._settings.inputs.max_speed:g} m/s) allows: re-seeded there'
                           ' (teleport)', throttle_duration_sec=5.0)
        elif reason is not None:
            logger.warning(f'{name}: pose rejected: {reason}', throttle_duration_sec=5.0)

    def _on_viewpoint(self, msg: PoseStamped) -> None:
        p, q = msg.pose.position, msg.pose.orientation
        yaw = yaw_of((q.x, q.y, q.z, q.w))
        if msg.header.frame_id == self._settings.frame_id and math.isfinite(p.x + p.y + yaw):
            self._viewpoint_pose = (p.x, p.y, yaw)

    def _take_poses(self, now_ns: int
                    ) -> tuple[dict[str, VehiclePose], list[tuple[float, int]]]:
        """The latest pose of every vehicle seen so far; one silent too long is held still.

        Returns:
            The poses by vehicle, and (monotonic arrival time [s], header stamp [ns]) of those
            not used before.
        """
        poses, arrivals = {}, []
        with self._input_lock:
            for name, state in self._inputs.items():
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

    # -- simulation ---------------------------------------------------------------------------

    def _on_sim_tick(self) -> None:
        """Sim timer (node clock): have the step worker step."""
        self._sim_tick = True
        self._sim_worker.wake()

    def _output_tick(self, job: str) -> Callable[[], None]:
        """Timer callback that has the output worker run `job` (map, markers or stats)."""
        def tick() -> None:
            with self._input_lock:
                self._pending.add(job)
            self._output_worker.wake()
        return tick

    def _on_markers_tick(self) -> None:
        """Markers timer: build them right after the next step, so that the build shares the
        cores with a step as little as possible; at once when steps have stopped."""
        period = 1.0 / self._settings.rates.sim_hz
        if time.monotonic() - self._last_step_mono > 2.0 * period:
            self._output_tick('markers')()
        else:
            self._markers_after_step = True

    def _hand_over_markers(self) -> None:
        """After a step: give the output worker the markers a tick asked for."""
        if self._markers_after_step:
            self._markers_after_step = False
            self._output_tick('markers')()

    def _output_job(self) -> None:
        with self._input_lock:
            jobs, self._pending = self._pending, set()
        for name, run in (('map', self._publish_map), ('markers', self._publish_markers),
                          ('stats', self._publish_stats)):
            if name in jobs:
                run()

    def _worker_error(self, exc: Exception) -> None:
        self._errors.report(f'{type(exc).__name__}: {exc}')

    def _sim_job(self) -> None:
        """Step by the node-clock time since the last step (see `_due`)."""
        tick, self._sim_tick = self._sim_tick, False
        now = self.get_clock().now().nanoseconds
        if now == 0:                       # use_sim_time before the first /clock
            return
        last = self._last_step_ns
        if last is not None and now - last < BACKWARD_JUMP.nanoseconds:
            self._reset(f'clock went back by {(last - now) * 1e-9:.3f} s', last)
        if self._reset_pending:
            with self._sim_lock:
                self._reset_now()
        period_ns = 1e9 / self._settings.rates.sim_hz
        if self._due(now, period_ns, tick):
            self._step(now, period_ns * 1e-9)
            return
        early = self._early_pose_s(now, period_ns)
        if early is not None:
            # A fresh pose came too soon after the last step for the sim rate: step it as soon
            # as the rate allows instead of at the next tick. The steps then move to the poses'
            # phase (each wait is shorter than the last) instead of locking onto the timer's.
            time.sleep(early)
            self._sim_worker.wake()

    def _due(self, now: int, period_ns: float, tick: bool) -> bool:
        """Whether to step at node-clock time `now` [ns]: on poses as they come, else on ticks.

        A fresh pose steps once POSE_STEP_AFTER of a period has passed since the last step,
        so it need not wait for the next tick. While poses flow (one came within
        FLOWING_PERIODS periods), a tick steps only if no step happened for that long; else
        a tick steps after TICK_SLACK of a period. With poses at the sim rate, the steps
        follow the poses instead of beating against the timer.
        """
        last = self._last_step_ns
        if last is None or self._reset_pending:
            return True
        since = now - last
        fresh, newest = self._pose_flow()
        if fresh and since >= POSE_STEP_AFTER * period_ns:
            return True
        if not tick:
            return False
        flowing = newest is not None and now - newest < FLOWING_PERIODS * period_ns
        return since >= (FLOWING_PERIODS if flowing else TICK_SLACK) * period_ns

    def _pose_flow(self) -> tuple[bool, int | None]:
        """(whether a pose not stepped yet waits, node-clock time [ns] the newest pose came)."""
        with self._input_lock:
            states = list(self._inputs.values())
            return (any(state.fresh for state in states),
                    max((state.received_at_ns for state in states if state.pose is not None),
                        default=None))

    def _early_pose_s(self, now: int, period_ns: float) -> float | None:
        """Seconds until a fresh pose may step (POSE_STEP_AFTER of a period after the last
        step, on the node clock, slept as wall time), or None when no pose waits."""
        last = self._last_step_ns
        if last is None or not self._pose_flow()[0]:
            return None
        wait_ns = last + POSE_STEP_AFTER * period_ns - now
        return min(max(wait_ns, 0.0), period_ns) * 1e-9

    def _step(self, now: int, period: float) -> None:
        """One simulation step to node-clock time `now` [ns], then the map if it changed."""
        last = self._last_step_ns
        dt = period if last is None else min((now - last) * 1e-9, max(0.1, 2.0 * period))
        if dt <= 0.0:
            return
        self._last_step_ns = now
        poses, arrivals = self._take_poses(now)
        with self._sim_lock:
            self._sim.set_viewpoint(*self._viewpoint())   # no-op unless the core has a lod
            report = self._sim.step(poses, dt)
            grid = self._sim.trampling_map()
        published = self._publish_map(grid, if_changed=True)
        self._last_step_mono = time.monotonic()
        self._hand_over_markers()
        if published is not None:
            done = time.monotonic()
            self._latencies.extend((done - a) * 1e3 for a, _ in arrivals)
            log = self.latency_log
            if log is not None and len(log) < LATENCY_LOG_LIMIT:
                log.extend((stamp, published) for _, stamp in arrivals)
        self._note_step(report, now)

    def _note_step(self, report: Any, now: int) -> None:
        self._steps += 1
        self._step_times.append(report.step_ms)
        self._step_clock.append(now)
        self._last_report = report
        if report.skipped:
            with self._input_lock:
                for name, _ in report.skipped:
                    if name in self._inputs:
                        self._inputs[name].counts['skipped_by_core'] += 1

    def _on_time_jump(self, jump: TimeJump) -> None:
        """Clock jump callback: a backward jump resets the grass; a clock change re-times."""
        if jump.clock_change in (ClockChange.ROS_TIME_ACTIVATED,
                                 ClockChange.ROS_TIME_DEACTIVATED):
            self._last_step_ns = None
            return
        if jump.delta.nanoseconds <= BACKWARD_JUMP.nanoseconds:
            before = self.get_clock().now().nanoseconds - jump.delta.nanoseconds
            self._reset(f'clock jumped back by {-jump.delta.nanoseconds * 1e-9:.3f} s', before)

    def _reset(self, why: str, before_ns: int) -> None:
        """Reset the grass now if the simulation is free, else at the start of the next step.

        Args:
            why: What happened, for the log.
            before_ns: Clock time before the jump [ns]; until the clock is back there, poses
                stamped ahead of it are leftovers from before the jump.
        """
        self.get_logger().info(f'{why}: resetting the grass')
        self._leftover_until_ns = before_ns
        self._reset_pending = True
        self._last_step_ns = None
        if self._sim_lock.acquire(blocking=False):
            try:
                self._reset_now()
            finally:
                self._sim_lock.release()
        else:
            # A step is running: the worker resets after it. Wake it, since under sim time
            # no tick may come (the clock can stop right after the jump).
            self._sim_worker.wake()

    def _reset_now(self) -> None:
        """Reset the simulation and input stamps (caller holds the sim lock or is the step)."""
        if not self._reset_pending:
            return
        self._reset_pending = False
        self._sim.reset()
        self._step_clock.clear()        # the clock jumped: the rate starts again
        with self._input_lock:
            for state in self._inputs.values():
                state.pose, state.stamp_ns, state.fresh = None, None, False
        self._resets += 1
        self._map_load_ns = self.get_clock().now().nanoseconds
        self._publish_map(self._sim.trampling_map())

    # -- outputs ------------------------------------------------------------------------------

    def _header(self) -> cdr.HeaderSpec:
        return cdr.HeaderSpec.from_nanoseconds(self.get_clock().now().nanoseconds,
                                               self._settings.frame_id)

    def _publish_map(self, grid: Any = None, if_changed: bool = False) -> int | None:
        """Publish (and record) the trampling map as raw OccupancyGrid CDR.

        Maps go out in version order: one older than the last published is dropped.

        Args:
            grid: The map (a `TramplingMap`) to publish; None takes the simulation's now
                (the caller must then not hold the simulation lock).
            if_changed: Publish only if the map's version differs from the last one published.

        Returns:
            The header stamp [ns] of the published map, or None when none was published.
        """
        if grid is None:
            with self._sim_lock:
                grid = self._sim.trampling_map()
        with self._map_lock:
            last = self._map_version_published
            if last is not None and (grid.version < last or (if_changed and grid.version == last)):
                return None
            self._map_version_published = grid.version
            stamp = self.get_clock().now().nanoseconds
            origin = cdr.PoseSpec((float(grid.origin[0]), float(grid.origin[1]), 0.0))
            data = cdr.encode_occupancy_grid(
                cdr.HeaderSpec.from_nanoseconds(stamp, self._settings.frame_id), grid.data,
                resolution=grid.resolution, origin=origin,
                map_load_time=divmod(self._map_load_ns, 1_000_000_000))
            self._map_pub.publish(data)
            self._maps_published += 1
            if self._recording is not None:
                self._record(self._recording.map, data, stamp)
        return stamp

    def _viewpoint(self) -> tuple[float, float, float]:
        """Viewpoint (x [m], y [m], heading [rad]) of the level of detail, map frame."""
        vp = self._settings.viewpoint
        if vp.mode == 'vehicle':
            pose = self._sim.vehicle_pose(vp.vehicle)
            if pose is not None:
                return (float(pose.position[0]), float(pose.position[1]),
                        yaw_of(pose.orientation))
        elif vp.mode == 'topic' and self._viewpoint_pose is not None:
            return self._viewpoint_pose
        return vp.point[0], vp.point[1], vp.yaw

    def marker_scene(self) -> markers.MarkerScene:
        """Copy what one MarkerArray draws from the simulation (under its lock)."""
        s = self._settings
        with self._sim_lock:
            view = self._viewpoint()
            self._sim.set_viewpoint(*view)     # what the next step uses anyway
            return self._markers.capture(self._sim, s.lod, view, s.markers.max_blades)

    def marker_specs(self) -> list[cdr.MarkerSpec]:
        """Build the markers of one MarkerArray: DELETEALL, blades, billboards, ground, vehicles.

        What goes where follows the levels of detail (see `grass_sim.ros.markers`); layers
        with nothing to draw are left out; ids are stable (0 per layer, the vehicle index for
        vehicles).
        """
        scene = self.marker_scene()
        return self._markers.specs(scene, self._header())

    def _publish_markers(self) -> None:
        """Build the MarkerArray as CDR bytes with numpy, publish it raw, maybe record it."""
        t0 = time.perf_counter()
        specs = self.marker_specs()
        data = cdr.encode_marker_array(specs)
        self._marker_pub.publish(data)
        self._marker_ms = (time.perf_counter() - t0) * 1e3
        self._marker_points = sum(len(s.points) for s in specs)
        self._markers_published += 1
        if self._recording is not None:
            self._record(self._recording.markers, data)

    def step_rate(self, now: int | None = None) -> tuple[float, bool]:
        """(steps per second of node clock over the last RATE_WINDOW_NS, whether that is
        short of BEHIND_SHARE of `sim_rate_hz`: the steps cannot keep up).

        Counted on the node clock, so under `use_sim_time` a stopped clock is not "behind".
        Until the clock has run a whole window since the first step, the rate is over the
        time since then.
        """
        now = self.get_clock().now().nanoseconds if now is None else now
        stamps = list(self._step_clock)
        if not stamps:
            return 0.0, False
        start = max(now - RATE_WINDOW_NS, stamps[0])
        span_ns = now - start
        if span_ns <= 0:
            return 0.0, False
        count = sum(1 for t in stamps if t > start)
        rate = count * 1e9 / span_ns
        target = self._settings.rates.sim_hz
        full = now - stamps[0] >= RATE_WINDOW_NS
        return rate, bool(full and rate < BEHIND_SHARE * target)

    def stats(self) -> dict[str, Any]:
        """Counters since the start, timings over the last STATS_WINDOW steps [ms]."""
        times, latencies = np.array(self._step_times), np.array(self._latencies)
        rate, behind = self.step_rate()
        report = self._last_report
        with self._input_lock:
            vehicles = {}
            for name, state in self._inputs.items():
                vehicles[name] = state.gate.report()
        return {
            'stamp_ns': self.get_clock().now().nanoseconds,
            'device': self._sim.device,
            'precision': precision_name(self._settings.solver.precision),
            'steps': self._steps,
            'step_rate_hz': round(rate, 2),
            'behind': behind,
            'worker_errors': self._errors.total,
            'step_ms': report.step_ms if report else 0.0,
            'step_ms_mean': _mean(times),
            'step_ms_p99': _p99(times),
            'step_ms_max': _max(times),
            'active_blades': report.active_blades if report else 0,
            'resets': self._resets,
            'repaired_patches': self._sim.repaired_patches,
            'maps_published': self._maps_published,
            'markers_published': self._markers_published,
            'marker_ms': self._marker_ms,
            'marker_points': self._marker_points,
            'pose_to_map_ms_mean': _mean(latencies),
            'pose_to_map_ms_p99': _p99(latencies),
            'pose_to_map_ms_max': _max(latencies),
            'vehicles': vehicles,
            'lod': self._settings.lod_enabled,
            'recorded': (dict(self._recording.recorder.counts) if self._recording is not None
                         else None),
            'record_errors': self._record_errors + (self._recording.errors
                                                    if self._recording is not None else 0),
        }

    def _publish_stats(self) -> None:
        text = json.dumps(self.stats(), sort_keys=True)
        self._stats_pub.publish(String(data=text))
        if self._recording is not None:
            self._record(self._recording.stats, text)

    # -- recording ----------------------------------------------------------------------------

    @property
    def recording(self) -> NodeRecording | None:
        """The session recording, or None when `record.path` is empty."""
        return self._recording

    def parameters_yaml(self) -> str:
        """The current parameter values as a parameter file (`/<node>: ros__parameters:`)."""
        values = self._values()
        values['use_sim_time'] = self.get_parameter('use_sim_time').value
        section = {self.get_fully_qualified_name(): {'ros__parameters': values}}
        return yaml.safe_dump(section, sort_keys=False, default_flow_style=None)

    def _record(self, write: Callable[..., Any], *args: Any) -> None:
        """Call a recording method; an error (disk full, file closed) is logged, not raised."""
        try:
            write(*args)
        except (GrassSimError, OSError, ValueError) as exc:
            self._record_errors += 1
            self.get_logger().error(f'recording: {exc}', throttle_duration_sec=5.0)

    def destroy_node(self) -> None:
        """Stop the workers, close the recording, drop the jump callback, destroy the node."""
        for worker in (getattr(self, '_sim_worker', None), getattr(self, '_output_worker', None)):
            if worker is not None:
                worker.stop()
        recording = getattr(self, '_recording', None)
        if recording is not None and not recording.recorder.finished:
            try:
                recording.finish()
                counts = recording.recorder.counts
                self.get_logger().info(
                    f'recorded {sum(counts.values())} messages to {recording.path}')
            except (GrassSimError, OSError) as exc:
                self.get_logger().error(f'recording: cannot close {recording.path}: {exc}')
        if getattr(self, '_jump_handle', None) is not None:
            self._jump_handle.unregister()
            self._jump_handle = None
        super().destroy_node()


# ---- entry point ----------------------------------------------------------------------------

STARTUP_ERRORS = (GrassSimError, ParameterException, NameValidationException)
"""Errors that stop the node at startup with a one-line message (exit code 1)."""


def usage() -> str:
    """Text of `grass_node --help`: how to run it and every parameter with its default."""
    lines = [
        'usage: grass_node [--ros-args [--params-file FILE] [-p NAME:=VALUE] ...]',
        '',
        'Simulates grass trampled by vehicles (grass_sim). Subscribes to the PoseStamped or',
        'Odometry topic of each vehicle; publishes ~/trampling_map (nav_msgs/OccupancyGrid,',
        'transient local), ~/markers (visualization_msgs/MarkerArray) and ~/stats',
        '(std_msgs/String, JSON). Without --params-file the installed default file is loaded',
        f'({params.default_params_file() or "not installed"}).',
        '',
        'parameters (read-only ones marked *; vehicles.<name>.* shown for "tank"):',
    ]
    for p in params.all_params(['tank']):
        mark = '*' if p.read_only else ' '
        lines.append(f'  {mark} {p.name} = {p.default!r}\n        {p.description}')
    return '\n'.join(lines)


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _shutdown_executor(executor: Executor) -> None:
    """Stop the executor and wait until no callback runs any more.

    rclpy 7.1.6's `Executor.shutdown` returns without waiting for running callbacks, so the
    worker pool is also shut down (queued callbacks dropped, running ones awaited) before the
    node's publishers are destroyed under them.
    """
    executor.shutdown(timeout_sec=10.0)
    pool = getattr(executor, '_executor', None)
    if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)


def _wants_help(argv: Sequence[str]) -> bool:
    user = list(argv[1:])
    if '--ros-args' in user:
        user = user[:user.index('--ros-args')]
    return '-h' in user or '--help' in user


def with_default_params_file(argv: Sequence[str]) -> list[str]:
    """Return argv with the installed default parameter file first, unless one is given.

    The default file comes first so that `-p` and a user's own `--params-file` still win.
    """
    argv = list(argv)
    path = params.default_params_file()
    if path is None or '--params-file' in argv[1:]:
        return argv
    return argv[:1] + ['--ros-args', '--params-file', str(path), '--'] + argv[1:]


def use_async_publication() -> None:
    """Have Fast DDS deliver from its own thread unless the user chose a mode (call before
    `rclpy.init`). Jazzy's default is synchronous: `publish` of a 12 MB MarkerArray then waits
    for the delivery to every subscriber (about 5 ms here) instead of one copy (2-3 ms)."""
    os.environ.setdefault(PUBLICATION_MODE_ENV, 'ASYNCHRONOUS')


def check_params_files(argv: Sequence[str]) -> None:
    """Read every `--params-file` of a command line before rclpy does (rcl's parser fails with
    a C-level trace): it must exist and hold a YAML mapping.

    Raises:
        ParameterError: One line naming the file and what is wrong with it.
    """
    for flag, path in zip(argv, argv[1:]):
        if flag != '--params-file':
            continue
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise ParameterError(f'cannot read parameter file {path}: '
                                 f'{exc.strerror or exc}') from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            mark = getattr(exc, 'problem_mark', None)
            where = f' (line {mark.line + 1})' if mark is not None else ''
            raise ParameterError(f'parameter file {path} is not valid YAML{where}: '
                                 f'{getattr(exc, "problem", None) or exc}') from None
        if not isinstance(data, dict):
            raise ParameterError(f'parameter file {path} must map node names to '
                                 '"ros__parameters", got '
                                 f'{type(data).__name__}')


def rcl_error_line(exc: Exception) -> str:
    """rcl's error text without its C source locations (', at /project/src/...')."""
    text = str(exc).replace('failed to initialize rcl: ', '')
    return re.split(r', at /\S+:\d+', text, maxsplit=1)[0]


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or an external shutdown.

    Args:
        args: Command line including the program name; default `sys.argv`.

    Returns:
        0 on a clean exit; 2 when the command line or a parameter file is bad, 1 when the
        node could not start or failed (one line; the traceback with `--debug` before
        `--ros-args`, or GRASS_SIM_DEBUG=1).
    """
    argv = list(sys.argv if args is None else args) or ['grass_node']
    if _wants_help(argv):
        print(usage())
        return 0
    cut = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    own = argv[1:cut]                      # the program's own arguments, before --ros-args
    debug = debug_wanted(own)
    argv = argv[:1] + [a for a in own if a != '--debug'] + argv[cut:]
    full_argv = with_default_params_file(argv)
    # rclpy's own handlers shut the context down inside the signal handler, under callbacks
    # still running on the executor's threads. Instead, SIGINT and SIGTERM raise
    # KeyboardInterrupt here, and the executor, node and context are shut down in order.
    use_async_publication()
    try:
        check_params_files(full_argv)
        rclpy.init(args=full_argv, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - rcl raises RCLError for any bad argument
        if debug:
            raise
        line = str(exc) if isinstance(exc, GrassSimError) else rcl_error_line(exc)
        print(f'grass_node: error: {line}', file=sys.stderr)
        return 2
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    signal.signal(signal.SIGINT, _interrupt)       # also when started with SIGINT ignored
    signal.signal(signal.SIGTERM, _interrupt)
    node, executor = None, None
    try:
        if full_argv != argv:
            rclpy.logging.get_logger(NODE_NAME).info(
                f'using the default parameter file {full_argv[3]}')
        node = GrassSimNode()
        executor = SingleThreadedExecutor()   # every callback is short: see `Worker`
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except STARTUP_ERRORS as exc:
        if debug:
            raise
        rclpy.logging.get_logger(NODE_NAME).fatal(f'cannot start: {exc}')
        return 1
    except Exception as exc:  # noqa: BLE001 - one line for the user, see error_line
        if debug:
            raise
        rclpy.logging.get_logger(NODE_NAME).fatal(error_line('grass_node', exc))
        return 1
    finally:
        if executor is not None:
            _shutdown_executor(executor)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
