# SPDX-License-Identifier: Apache-2.0
"""The grass_sim ROS 2 node: vehicle poses in, trampling map, markers and stats out.

`GrassSimNode` is a thin adapter around `grass_sim.core.simulation.Simulation`:

* inputs: one `geometry_msgs/PoseStamped` or `nav_msgs/Odometry` topic per vehicle (sensor-data
  QoS, overridable through `qos_overrides.*` parameters), received as raw CDR and deserialized
  here (`grass_sim.ros.inputs`); the latest usable pose per vehicle is kept, by the rules and
  counters of `grass_sim.core.inputs.PoseGate` (stale, future, foreign-frame, non-finite,
  too fast, teleport). Optionally a PoseStamped viewpoint.
* steps at `sim_rate_hz` on the node clock (so `use_sim_time` and `/clock` work), on a worker
  thread, when `grass_sim.ros.scheduler.StepScheduler` says: a fresh pose steps at once once
  3/4 of a period has passed since the last step, and the timer steps whenever poses do not
  come. Every step gets the latest pose of every vehicle seen so far. A backward time jump (a
  bag loop) resets the grass. The outputs are built on a second worker thread
  (`grass_sim.ros.workers`); the ROS callbacks only hand work over, so a
  SingleThreadedExecutor (what `grass_node` uses) never waits on a step.
* levels of detail (`lod.*`, on by default): the simulation is built with a
  `grass_sim.core.lod.LodConfig`. The viewpoint (x, y, heading) is an input: set from the
  parameters when they change, from the viewpoint topic as it comes, and from the followed
  vehicle around every step; the markers draw from it but never set it. With
  `lod.blades_near_vehicles` (default) the trampling map is the same as without levels.
* `~/trampling_map` (`nav_msgs/OccupancyGrid`, KeepLast(1), reliable, transient local) after
  every step that changed it (and after a reset), and at `map_rate_hz` in any case;
  `~/markers` (`visualization_msgs/MarkerArray`, built as CDR bytes with numpy by
  `grass_sim.ros.markers` and published raw) at `marker_rate_hz`, following the levels;
  `~/stats` (`std_msgs/String` holding one JSON object, `grass_sim.ros.stats`) at 1 Hz. The
  periodic map, marker and stats timers run on the steady clock.
* recording (`record.path`): the session goes to a rosbag2-compatible MCAP file
  (`grass_sim.ros.recording.NodeRecording`: inputs as received, maps, markers, stats, `/clock`
  and the parameters in effect at start), closed on shutdown (SIGINT, SIGTERM,
  `destroy_node`).

Run it with `grass_node` (or `ros2 run grass_sim grass_node`, `grass_sim.ros.main`);
`grass_node --help` lists the parameters.
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any, Callable

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import OccupancyGrid, Odometry
import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockChange, ClockType, JumpThreshold, TimeJump
from rclpy.duration import Duration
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
from rclpy.timer import Timer
from rosgraph_msgs.msg import Clock as ClockMessage
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray
import yaml

from grass_sim.config import precision_name
from grass_sim.core.inputs import PoseGate
from grass_sim.core.simulation import Simulation
from grass_sim.errors import GrassSimError
from grass_sim.io import cdr
from grass_sim.ros import inputs, markers, params
from grass_sim.ros.inputs import MESSAGE_TYPE_NAMES, RELIABLE_INPUT_QOS, VehicleInput
from grass_sim.ros.main import main
from grass_sim.ros.recording import CLOCK_INPUT_QOS, NodeRecording
from grass_sim.ros.scheduler import StepScheduler
from grass_sim.ros.stats import node_stats, NodeCounters
from grass_sim.ros.workers import RepeatedErrors, Worker

__all__ = ['GrassSimNode', 'main', 'MAP_QOS', 'MARKER_QOS', 'NODE_NAME', 'STATS_QOS']

NODE_NAME = 'grass_sim'
"""Default node name: outputs are /grass_sim/trampling_map, /grass_sim/markers, ..."""

BACKWARD_JUMP = Duration(nanoseconds=-1_000_000)
"""Smallest backward clock jump that resets the grass (1 ms)."""

LEFTOVER_TOLERANCE_NS = 500_000_000
"""After a backward jump, until the clock is back where it was, a pose stamped more than this
ahead of the clock [ns] is a leftover from before the jump and is dropped."""

LATENCY_LOG_LIMIT = 1_000_000
"""Most (pose stamp, map stamp) pairs `GrassSimNode.latency_log` collects."""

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
        self._apply_viewpoint()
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
        self._scheduler = StepScheduler()
        self._counts = NodeCounters()
        self._sim_tick = False
        self._reset_pending = False
        self._leftover_until_ns: int | None = None
        self._errors = RepeatedErrors(self.get_logger().error)
        self._map_version_published: int | None = None
        self._map_load_ns = self.get_clock().now().nanoseconds
        self._viewpoint_pose: tuple[float, float, float] | None = None
        self._viewpoint_moved = False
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
        names = ', '.join(f'{i.name} <- {i.topic} '
                          f'({"Odometry" if i.odometry else "PoseStamped"})'
                          for i in self._inputs.values())
        self.get_logger().info(
            f'ready: {s.field.blade_count} blades on {self._sim.device}, '
            f'{s.field.size[0]:g} m x {s.field.size[1]:g} m in frame "{s.frame_id}"; '
            f'inputs: {names or "none"}; outputs: {self._map_pub.topic_name}, '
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
        if new.viewpoint != old.viewpoint:
            with self._sim_lock:
                self._apply_viewpoint()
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
        stamp = inputs.stamp_ns(msg)
        frame = msg.header.frame_id
        pose, angular = inputs.pose_from_message(msg)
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
        text = inputs.problem_text(name, frame, 'teleport' if decision.teleport else
                                   decision.reason, self._settings.frame_id,
                                   self._settings.inputs)
        if text is not None:
            self.get_logger().warning(text, throttle_duration_sec=5.0)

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

    def _on_viewpoint(self, msg: PoseStamped) -> None:
        """Viewpoint topic: keep the pose; the step worker hands it to the simulation."""
        view = inputs.viewpoint_from_message(msg, self._settings.frame_id)
        if view is not None:
            self._viewpoint_pose = view
            if self._settings.viewpoint.mode == 'topic':
                self._viewpoint_moved = True
                self._sim_worker.wake()

    def _viewpoint(self) -> tuple[float, float, float]:
        """Viewpoint (x [m], y [m], heading [rad]) of the level of detail, map frame."""
        vp = self._settings.viewpoint
        vehicle = self._sim.vehicle_pose(vp.vehicle) if vp.mode == 'vehicle' else None
        return inputs.choose_viewpoint(vp, vehicle, self._viewpoint_pose)

    def _apply_viewpoint(self) -> None:
        """Give the simulation the viewpoint (caller holds the sim lock; no-op without lod)."""
        self._sim.set_viewpoint(*self._viewpoint())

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

    def _pose_flow(self) -> tuple[bool, int | None]:
        with self._input_lock:
            return inputs.pose_flow(self._inputs)

    def _sim_job(self) -> None:
        """Step when the scheduler says so, by the node-clock time since the last step."""
        tick, self._sim_tick = self._sim_tick, False
        if self._viewpoint_moved:
            self._viewpoint_moved = False
            with self._sim_lock:
                self._apply_viewpoint()
        now = self.get_clock().now().nanoseconds
        if now == 0:                       # use_sim_time before the first /clock
            return
        last = self._scheduler.last_step_ns
        if last is not None and now - last < BACKWARD_JUMP.nanoseconds:
            self._reset(f'clock went back by {(last - now) * 1e-9:.3f} s', last)
        if self._reset_pending:
            with self._sim_lock:
                self._reset_now()
        sim_hz = self._settings.rates.sim_hz
        fresh, newest = self._pose_flow()
        if self._scheduler.due(now, sim_hz, tick=tick, pose_waits=fresh, newest_pose_ns=newest,
                               reset_pending=self._reset_pending):
            self._step(now, sim_hz)
            return
        early = self._scheduler.early_wait_s(now, sim_hz, pose_waits=self._pose_flow()[0])
        if early is not None:
            # A fresh pose came too soon after the last step for the sim rate: step it as soon
            # as the rate allows instead of at the next tick. The steps then move to the poses'
            # phase (each wait is shorter than the last) instead of locking onto the timer's.
            time.sleep(early)
            self._sim_worker.wake()

    def _step(self, now: int, sim_hz: float) -> None:
        """One simulation step to node-clock time `now` [ns], then the map if it changed."""
        dt = self._scheduler.begin_step(now, sim_hz)
        if dt is None:
            return
        with self._input_lock:
            poses, arrivals = inputs.take_poses(self._inputs, now)
        with self._sim_lock:
            self._apply_viewpoint()            # no-op unless the core has a lod
            report = self._sim.step(poses, dt)
            self._apply_viewpoint()            # a followed vehicle moved
            grid = self._sim.trampling_map()
        published = self._publish_map(grid, if_changed=True)
        self._last_step_mono = time.monotonic()
        self._hand_over_markers()
        if published is not None:
            done = time.monotonic()
            self._counts.latencies.extend((done - a) * 1e3 for a, _ in arrivals)
            log = self.latency_log
            if log is not None and len(log) < LATENCY_LOG_LIMIT:
                log.extend((stamp, published) for _, stamp in arrivals)
        self._counts.stepped(report)
        self._scheduler.stepped(now)
        if report.skipped:
            with self._input_lock:
                for name, _ in report.skipped:
                    if name in self._inputs:
                        self._inputs[name].counts['skipped_by_core'] += 1

    def _on_time_jump(self, jump: TimeJump) -> None:
        """Clock jump callback: a backward jump resets the grass; a clock change re-times."""
        if jump.clock_change in (ClockChange.ROS_TIME_ACTIVATED,
                                 ClockChange.ROS_TIME_DEACTIVATED):
            self._scheduler.last_step_ns = None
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
        self._scheduler.last_step_ns = None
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
        self._apply_viewpoint()            # a followed vehicle has no pose any more
        self._scheduler.restart_rate()     # the clock jumped: the rate starts again
        with self._input_lock:
            for state in self._inputs.values():
                state.pose, state.stamp_ns, state.fresh = None, None, False
        self._counts.resets += 1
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
            self._counts.maps_published += 1
            if self._recording is not None:
                self._record(self._recording.map, data, stamp)
        return stamp

    def marker_scene(self) -> markers.MarkerScene:
        """Copy what one MarkerArray draws from the simulation (under its lock); the
        viewpoint is read, not set: the inputs and the step set it."""
        s = self._settings
        with self._sim_lock:
            return self._markers.capture(self._sim, s.lod, self._viewpoint(),
                                         s.markers.max_blades)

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
        self._counts.marker_ms = (time.perf_counter() - t0) * 1e3
        self._counts.marker_points = sum(len(s.points) for s in specs)
        self._counts.markers_published += 1
        if self._recording is not None:
            self._record(self._recording.markers, data)

    def step_rate(self, now: int | None = None) -> tuple[float, bool]:
        """(steps per second of node clock [Hz], whether that is short of `sim_rate_hz`);
        see `StepScheduler.rate`. `now` defaults to the node clock [ns]."""
        now = self.get_clock().now().nanoseconds if now is None else now
        return self._scheduler.rate(now, self._settings.rates.sim_hz)

    def stats(self) -> dict[str, Any]:
        """Counters since the start, timings over the last STATS_WINDOW steps [ms]."""
        rate, behind = self.step_rate()
        with self._input_lock:
            vehicles = {name: state.gate.report() for name, state in self._inputs.items()}
        recording = self._recording
        return node_stats(
            self._counts, stamp_ns=self.get_clock().now().nanoseconds, device=self._sim.device,
            precision=precision_name(self._settings.solver.precision), step_rate_hz=rate,
            behind=behind, worker_errors=self._errors.total,
            repaired_patches=self._sim.repaired_patches, vehicles=vehicles,
            lod=self._settings.lod_enabled,
            recorded=dict(recording.recorder.counts) if recording is not None else None,
            record_errors=self._counts.record_errors + (recording.errors
                                                        if recording is not None else 0))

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
            self._counts.record_errors += 1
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


if __name__ == '__main__':
    raise SystemExit(main())
