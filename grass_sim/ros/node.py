# SPDX-License-Identifier: Apache-2.0
"""The grass_sim ROS 2 node: vehicle poses in, trampling map, markers and stats out.

`GrassSimNode` is a thin adapter around `grass_sim.core.simulation.Simulation`:

* inputs: one `geometry_msgs/PoseStamped` or `nav_msgs/Odometry` topic per vehicle (sensor-data
  QoS, overridable through `qos_overrides.*` parameters), received as raw CDR and deserialized
  by `grass_sim.ros.inputs.VehicleInputs`; the latest usable pose per vehicle is kept, by the
  rules and counters of `grass_sim.core.inputs.PoseGate` (stale, future, foreign-frame,
  non-finite, too fast, teleport). Optionally a PoseStamped viewpoint.
* steps at `sim_rate_hz` on the node clock (so `use_sim_time` and `/clock` work), on a worker
  thread, when `grass_sim.ros.scheduler.StepScheduler` says: a fresh pose steps at once once
  3/4 of a period has passed since the last step, and the timer steps whenever poses do not
  come. Every step gets the latest pose of every vehicle seen so far. A backward time jump (a
  bag loop) resets the grass. The outputs are built on a second worker thread
  (`grass_sim.ros.workers`); the ROS callbacks only hand work over, so a
  SingleThreadedExecutor (what `grass_node` uses) never waits on a step.
* slow time (`recovery.time_scale`, default 1, run time): while no vehicle drives (every pose
  older than 0.5 s, or none yet), a step of dt of node clock lets dt x time_scale of simulated
  time pass for the slow state (`grass_sim.core.slow_time.scaled_step`), so a night of
  re-erection plays in a minute at 600; vehicles always run in clock time. Under
  `use_sim_time` dt is sim-clock time (a paused clock pauses the grass).
* levels of detail (`lod.*`, on by default): the simulation is built with a
  `grass_sim.core.lod.LodConfig`. The viewpoint (x, y, heading) is an input: set from the
  parameters when they change, from the viewpoint topic as it comes, and from the followed
  vehicle around every step; the markers draw from it but never set it. With
  `lod.blades_near_vehicles` (default) the trampling map is the same as without levels.
* `~/trampling_map` (`nav_msgs/OccupancyGrid`, KeepLast(1), reliable, transient local) after
  every step that changed it (and after a reset), and at `map_rate_hz` in any case: the
  trampled area in whole tiles, at most `map.max_cells` cells (coarser beyond,
  `Simulation.trampling_map`); `~/local_trampling_map` (the same type, KeepLast(1), reliable,
  volatile) at `map_rate_hz` (after every step that changed the map when that is 0): a
  `map.local_size` square at `map.resolution` centred on `map.local_vehicle`, once that
  vehicle has a pose (`Simulation.local_trampling_map`);
  `~/damage_map` and `~/track_age_map` (the same type, QoS, frame and grid as
  `~/trampling_map`, at `map_rate_hz`, after every step that changed the map when that is 0,
  and after a reset): `Simulation.damage_map()` (percent damaged, 0..100) and
  `Simulation.track_age_map()` quantised to whole hours since the last contact, 0..100
  (100 = 100 h or more), -1 never touched or no grass (`slow_maps`);
  `~/markers` (`visualization_msgs/MarkerArray`, built as CDR bytes with numpy by
  `grass_sim.ros.markers` and published raw) at `marker_rate_hz`, following the levels;
  `~/stats` (`std_msgs/String` holding one JSON object, `grass_sim.ros.stats`) at 1 Hz, all
  published by `grass_sim.ros.outputs`. The periodic map, marker and stats timers run on the
  steady clock.
* recording (`record.path`): the session goes to a rosbag2-compatible MCAP file
  (`grass_sim.ros.recording.NodeRecording`: inputs as received, maps, markers, stats, `/clock`
  and the parameters in effect at start), closed on shutdown (SIGINT, SIGTERM,
  `destroy_node`).

Run it with `grass_node` (or `ros2 run grass_sim grass_node`, `grass_sim.ros.main`);
`grass_node --help` lists the parameters.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from geometry_msgs.msg import PoseStamped
import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockChange, ClockType, JumpThreshold, TimeJump
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from rosgraph_msgs.msg import Clock as ClockMessage

from grass_sim.config import precision_name
from grass_sim.core.inputs import POSE_TIMEOUT_S
from grass_sim.core.simulation import Simulation
from grass_sim.core.slow_time import is_idle, scaled_step
from grass_sim.errors import GrassSimError
from grass_sim.io import cdr
from grass_sim.ros import inputs, marker_tiles, markers, params
from grass_sim.ros.main import main
from grass_sim.ros.outputs import (
    finish_recording,
    LOCAL_MAP_QOS,
    MAP_QOS,
    MARKER_QOS,
    NodeOutputs,
    STATS_QOS,
)
from grass_sim.ros.recording import CLOCK_INPUT_QOS, NodeRecording
from grass_sim.ros.scheduler import StepScheduler
from grass_sim.ros.stats import node_stats, NodeCounters
from grass_sim.ros.workers import OutputJobs, RateTimers, RepeatedErrors, Worker

__all__ = ['GrassSimNode', 'LOCAL_MAP_QOS', 'main', 'MAP_QOS', 'MARKER_QOS', 'NODE_NAME',
           'STATS_QOS']

NODE_NAME = 'grass_sim'
"""Default node name: outputs are /grass_sim/trampling_map, /grass_sim/markers, ..."""

BACKWARD_JUMP = Duration(nanoseconds=-1_000_000)
"""Smallest backward clock jump that resets the grass (1 ms)."""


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
        params.warn_unknown_overrides(self, self._param_names)
        self._settings = params.settings_from_values(self._values())
        s = self._settings
        self._sim = Simulation(s.field, list(s.vehicles), s.solver, device=s.device,
                               map_resolution=s.map_resolution,
                               lod=s.lod if s.lod_enabled else None, limits=s.inputs,
                               map_max_cells=s.maps.max_cells)
        self._sim.real_time = True      # steps of about time_step, never more than keep up
        self._markers = markers.GrassMarkers(self._sim, float(np.mean(s.field.width_range)))
        self._marker_tiles = marker_tiles.TileContents()
        self._marker_streams = {key: marker_tiles.TileStream(s.markers.refresh_s)
                                for key in ('live', 'record')}
        self._sim_lock = threading.Lock()
        # The step and the outputs run on worker threads (see `Worker`); the callbacks only
        # hand work over. Separate groups keep that true under a MultiThreadedExecutor too.
        self._sim_group = MutuallyExclusiveCallbackGroup()
        self._output_group = MutuallyExclusiveCallbackGroup()
        self._input_group = MutuallyExclusiveCallbackGroup()
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._init_state()
        self._apply_viewpoint()
        # A lazily resident field: the tiles around the viewpoint planted before the node is
        # ready (as a field resident whole is), not in its first steps.
        self._sim.plant_viewpoint()
        self._recording = (NodeRecording(self, s.record, self.parameters_yaml())
                           if s.record.path else None)
        self._outputs = NodeOutputs(self, lambda: self._settings.frame_id, self._counts,
                                    self._recording)
        self._create_inputs()
        self._rate_timers = RateTimers(self, ('sim', 'map', 'markers'))
        self._last_step_mono = 0.0
        self._sim_worker = Worker('grass_sim step', self._sim_job, self._worker_error)
        self._output_jobs = OutputJobs({'map': self._publish_maps,
                                        'markers': self._publish_markers,
                                        'stats': self._publish_stats}, self._worker_error)
        self._make_timers(s.rates)
        self.create_timer(1.0, self._output_jobs.tick('stats'), self._output_group,
                          clock=self._steady)
        self._jump_handle = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=BACKWARD_JUMP, on_clock_change=True),
            post_callback=self._on_time_jump)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._publish_map()
        self._publish_slow_maps()
        self._log_ready()

    # -- set-up -------------------------------------------------------------------------------

    def _init_state(self) -> None:
        self._scheduler = StepScheduler()
        self._counts = NodeCounters()
        self._sim_tick = False
        self._reset_pending = False
        self._errors = RepeatedErrors(self.get_logger().error)
        self._view = inputs.ViewpointInput()
        self.latency_log: list[tuple[int, int]] | None = None
        """Set to a list to collect (pose header stamp, map header stamp) [ns] for every pose
        a step used before a map was published (the benchmark's end-to-end latency)."""

    def _create_inputs(self) -> None:
        self._inputs = inputs.VehicleInputs(lambda: self.get_clock().now().nanoseconds,
                                            self.get_logger(), lambda: self._settings,
                                            lambda: self._sim_worker.wake())
        self._input_lock = self._inputs.lock
        self._inputs.subscribe(self, self._input_group, None if self._recording is None else (
            lambda *args: self._outputs.record(self._recording.input, *args)))
        if self._recording is not None:
            self.create_subscription(ClockMessage, '/clock', self._on_clock_bytes,
                                     CLOCK_INPUT_QOS, callback_group=self._input_group,
                                     raw=True)
        self._viewpoint_sub = self.create_subscription(
            PoseStamped, self._settings.viewpoint.topic, self._on_viewpoint,
            qos_profile_sensor_data, callback_group=self._input_group)

    def _make_timers(self, rates: params.Rates) -> None:
        """(Re)create the timers whose rate changed; a rate of 0 leaves that timer off."""
        self._rate_timers.update({
            'sim': (rates.sim_hz, self._on_sim_tick, None, self._sim_group),
            'map': (rates.map_hz, self._output_jobs.tick('map'), self._steady,
                    self._output_group),
            'markers': (rates.marker_hz, self._on_markers_tick, self._steady,
                        self._output_group)})

    def _log_ready(self) -> None:
        s, out = self._settings, self._outputs
        self.get_logger().info(
            f'ready: {s.field.blade_count:,} blades ('
            f'{"lazily resident" if self._sim.residency == "lazy" else "resident whole"}) on '
            f'{self._sim.device}, '
            f'{s.field.size[0]:g} m x {s.field.size[1]:g} m in frame "{s.frame_id}"; '
            f'inputs: {self._inputs.describe()}; outputs: {out.map_pub.topic_name}, '
            f'{out.marker_pub.topic_name}, {out.stats_pub.topic_name}; levels of detail '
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
        return self._rate_timers.period_s(key)

    # -- parameters ---------------------------------------------------------------------------

    def _values(self) -> dict[str, Any]:
        return params.parameter_values(self, self._param_names)

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """On-set callback: check the proposed values together, with no side effects."""
        return params.check_change(self._values(), parameters, self._settings.solver)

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
            self._make_timers(new.rates)
        if new.record != old.record and self._recording is not None:
            self._recording.settings = new.record
        names = ', '.join(f'{p.name}={p.value!r}' for p in parameters)
        self.get_logger().info(f'applied {names}')

    # -- inputs -------------------------------------------------------------------------------

    def _on_clock_bytes(self, data: bytes) -> None:
        self._outputs.record(self._recording.clock, data)

    def _on_viewpoint(self, msg: PoseStamped) -> None:
        """Viewpoint topic: keep the pose; the step worker hands it to the simulation."""
        if self._view.offer(msg, self._settings):
            self._sim_worker.wake()

    def _viewpoint(self) -> tuple[float, float, float]:
        """Viewpoint (x [m], y [m], heading [rad]) of the level of detail, map frame."""
        return self._view.choose(self._settings.viewpoint, self._sim)

    def _apply_viewpoint(self) -> None:
        """Give the simulation the viewpoint (caller holds the sim lock; no-op without lod)."""
        self._sim.set_viewpoint(*self._viewpoint())

    # -- simulation ---------------------------------------------------------------------------

    def _on_sim_tick(self) -> None:
        """Sim timer (node clock): have the step worker step."""
        self._sim_tick = True
        self._sim_worker.wake()

    def _on_markers_tick(self) -> None:
        """Markers timer: build them right after the next step, so that the build shares the
        cores with a step as little as possible; at once when steps have stopped."""
        period = 1.0 / self._settings.rates.sim_hz
        if time.monotonic() - self._last_step_mono > 2.0 * period:
            self._output_jobs.ask('markers')
        else:
            self._output_jobs.defer('markers')

    def _worker_error(self, exc: Exception) -> None:
        self._errors.report(f'{type(exc).__name__}: {exc}')

    def _sim_job(self) -> None:
        """Step when the scheduler says so, by the node-clock time since the last step."""
        tick, self._sim_tick = self._sim_tick, False
        if self._view.take_moved():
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
        fresh, newest = self._inputs.flow()
        if self._scheduler.due(now, sim_hz, tick=tick, pose_waits=fresh, newest_pose_ns=newest,
                               reset_pending=self._reset_pending):
            self._step(now, sim_hz)
            return
        early = self._scheduler.early_wait_s(now, sim_hz, pose_waits=self._inputs.flow()[0])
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
        poses, arrivals = self._inputs.take(now)
        idle = is_idle(self._inputs.flow()[1], now, POSE_TIMEOUT_S)
        with self._sim_lock:
            self._apply_viewpoint()            # no-op unless the core has a lod
            # Idle, the slow state runs at recovery.time_scale (grass_sim.core.slow_time).
            report = scaled_step(self._sim, poses, dt, self._settings.time_scale, idle)
            self._markers.note_step(self._sim)   # the marker tiles to rebuild
            self._apply_viewpoint()            # a followed vehicle moved
            grid = self._sim.trampling_map()
        published = self._publish_map(grid, if_changed=True)
        self._last_step_mono = time.monotonic()
        self._output_jobs.stepped()
        if published is not None:
            self._counts.map_followed(arrivals, published, self.latency_log)
            if self._settings.rates.map_hz == 0.0:
                self._publish_local_map()
                self._publish_slow_maps()
        self._counts.stepped(report)
        self._scheduler.stepped(now)
        if report.skipped:
            self._inputs.count_skipped(report.skipped)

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
        self._inputs.jumped_back(before_ns)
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
        self._markers.forget_steps()
        self._apply_viewpoint()            # a followed vehicle has no pose any more
        self._scheduler.restart_rate()     # the clock jumped: the rate starts again
        self._inputs.forget_poses()
        self._counts.resets += 1
        self._outputs.map_loaded()
        self._publish_map(self._sim.trampling_map())
        self._outputs.publish_slow_maps(*self._slow_maps_locked())

    # -- outputs ------------------------------------------------------------------------------

    def _publish_map(self, grid: Any = None, if_changed: bool = False) -> int | None:
        """Publish (and record) the trampling map (`NodeOutputs.publish_map`); `grid` None
        takes the simulation's now (the caller must then not hold the simulation lock).
        Returns the header stamp [ns] of the published map, None when none was published."""
        if grid is None:
            with self._sim_lock:
                grid = self._sim.trampling_map()
        return self._outputs.publish_map(grid, if_changed)

    def _publish_maps(self) -> None:
        """The periodic map job: the global map, the local one, the damage and track age
        maps."""
        self._publish_map()
        self._publish_local_map()
        self._publish_slow_maps()

    def _slow_maps_locked(self) -> tuple[Any, Any]:
        """(damage, quantised track age) on the grid of the trampling map now (caller holds
        the simulation lock); see `slow_maps`."""
        return self._sim.slow_maps(self._sim.trampling_map())

    def slow_maps(self) -> tuple[Any, Any]:
        """What `~/damage_map` and `~/track_age_map` publish now, each a `TramplingMap` on the
        grid of `~/trampling_map` (`Simulation.slow_maps`, its window alone): damage
        0..100 percent, track age in whole hours 0..100 (100 = 100 h or more); -1 no grass
        (and never touched for the age). The caller must not hold the simulation lock."""
        with self._sim_lock:
            return self._slow_maps_locked()

    def _publish_slow_maps(self) -> int:
        """Publish (and record) the damage and track age maps; returns their stamp [ns]."""
        return self._outputs.publish_slow_maps(*self.slow_maps())

    def local_map(self) -> Any:
        """The local trampling map around `map.local_vehicle` (a `TramplingMap`), or None
        while that vehicle has no pose (the caller must not hold the simulation lock)."""
        maps = self._settings.maps
        with self._sim_lock:
            pose = self._sim.vehicle_pose(maps.local_vehicle) if maps.local_vehicle else None
            if pose is None:
                return None
            return self._sim.local_trampling_map(pose.position[:2], maps.local_size)

    def _publish_local_map(self) -> int | None:
        """Publish (and record) the local map; None when there is none yet."""
        grid = self.local_map()
        return None if grid is None else self._outputs.publish_local_map(grid)

    def marker_scene(self) -> markers.MarkerScene:
        """Copy what one MarkerArray draws from the simulation (under its lock, taken only
        while the simulation is read: `GrassMarkers.capture` computes the drawn window's
        levels and the blade selection without it, so that a step does not wait for them);
        the viewpoint is read, not set: the inputs and the step set it."""
        s = self._settings
        return self._markers.capture(self._sim, s.lod, self._viewpoint, s.markers.max_blades,
                                     lock=self._sim_lock)

    def marker_specs(self) -> list[cdr.MarkerSpec]:
        """Build the markers of one MarkerArray: DELETEALL, blades, billboards, ground, vehicles.

        What goes where follows the levels of detail (see `grass_sim.ros.markers`); layers
        with nothing to draw are left out; ids are stable (0 per layer, the vehicle index for
        vehicles).
        """
        scene = self.marker_scene()
        return self._markers.specs(scene, self._outputs.header())

    def marker_updates(self, record: bool = False) -> list[list[cdr.MarkerSpec]]:
        """The markers of one update in tiles: the live topic's, then (with `record`) the
        recording's; each is a full refresh (DELETEALL, every tile) every
        `markers.refresh_s` of node clock and at its first, else the changed tiles and a
        DELETE per tile no longer drawn; vehicles are MESH_RESOURCE markers
        (`GrassMarkers.stream_specs`)."""
        scene = self.marker_scene()
        header = self._outputs.header()
        refresh = self._settings.markers.refresh_s
        keys = ('live', 'record') if record else ('live',)
        for key in keys:
            self._marker_streams[key].refresh_s = refresh
        return self._markers.stream_specs(
            scene, header, self._marker_tiles, [self._marker_streams[k] for k in keys],
            header.sec * 1_000_000_000 + header.nanosec)

    def _publish_markers(self) -> None:
        """Build the marker updates, publish them raw, maybe record them (`NodeOutputs`);
        a recording that refused its update starts again with a full refresh."""
        recorded = self._outputs.publish_markers(self.marker_updates)
        if not recorded and self._recording is not None and self._recording.markers_due():
            self._marker_streams['record'] = marker_tiles.TileStream(
                self._settings.markers.refresh_s)

    def step_rate(self, now: int | None = None) -> tuple[float, bool]:
        """(steps per second of node clock [Hz], whether that is short of `sim_rate_hz`);
        see `StepScheduler.rate`. `now` defaults to the node clock [ns]."""
        now = self.get_clock().now().nanoseconds if now is None else now
        return self._scheduler.rate(now, self._settings.rates.sim_hz)

    def stats(self) -> dict[str, Any]:
        """Counters since the start, timings over the last STATS_WINDOW steps [ms]."""
        rate, behind = self.step_rate()
        vehicles = self._inputs.reports()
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
        self._outputs.publish_stats(self.stats())

    # -- recording ----------------------------------------------------------------------------

    @property
    def recording(self) -> NodeRecording | None:
        """The session recording, or None when `record.path` is empty."""
        return self._recording

    def parameters_yaml(self) -> str:
        """The current parameter values as a parameter file (`/<node>: ros__parameters:`)."""
        return params.parameters_yaml(self, self._param_names)

    def destroy_node(self) -> None:
        """Stop the workers, close the recording, drop the jump callback, destroy the node."""
        for worker in (getattr(self, '_sim_worker', None), getattr(self, '_output_jobs', None)):
            if worker is not None:
                worker.stop()
        finish_recording(getattr(self, '_recording', None), self.get_logger())
        if getattr(self, '_jump_handle', None) is not None:
            self._jump_handle.unregister()
            self._jump_handle = None
        super().destroy_node()


if __name__ == '__main__':
    raise SystemExit(main())
