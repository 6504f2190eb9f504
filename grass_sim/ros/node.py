# SPDX-License-Identifier: Apache-2.0
"""The grass_sim ROS 2 node: vehicle poses in, trampling map, markers and stats out.

`GrassSimNode` is a thin adapter around `grass_sim.simulation.Simulation`:

* inputs: one `geometry_msgs/PoseStamped` or `nav_msgs/Odometry` topic per vehicle (sensor-data
  QoS, overridable through `qos_overrides.*` parameters); the latest pose per vehicle is kept,
  older stamps are dropped, poses in a frame other than `frame_id` are skipped (there is no tf2
  here), non-finite poses and zero quaternions are rejected. Optionally a PoseStamped viewpoint.
* a simulation timer at `sim_rate_hz` on the node clock (so `use_sim_time` and `/clock` work);
  every step gets the latest pose of every vehicle seen so far, with the Odometry twist rotated
  into the map frame as velocity, or no velocity for PoseStamped (the core derives it). A
  backward time jump (a bag loop) resets the grass.
* `~/trampling_map` (`nav_msgs/OccupancyGrid`, KeepLast(1), reliable, transient local) after
  every step that changed it (and after a reset), and at `map_rate_hz` in any case;
  `~/markers` (`visualization_msgs/MarkerArray`, built as CDR bytes with numpy and published
  raw) at `marker_rate_hz`; `~/stats` (`std_msgs/String` holding one JSON object) at 1 Hz.
  The periodic map, marker and stats timers run on the steady clock.

Run it with `grass_node` (or `ros2 run grass_sim grass_node`); `grass_node --help` lists the
parameters.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
import functools
import json
import math
import signal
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
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, qos_profile_sensor_data, QoSProfile,
                       ReliabilityPolicy)
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.signals import SignalHandlerOptions
from rclpy.timer import Timer
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from grass_sim.config import precision_name
from grass_sim.control import VehiclePose
from grass_sim.errors import GrassSimError
from grass_sim.ros import cdr, params
from grass_sim.simulation import Simulation

NODE_NAME = 'grass_sim'
"""Default node name: outputs are /grass_sim/trampling_map, /grass_sim/markers, ..."""

BACKWARD_JUMP = Duration(nanoseconds=-1_000_000)
"""Smallest backward clock jump that resets the grass (1 ms)."""

LEFTOVER_TOLERANCE_NS = 500_000_000
"""After a backward jump, until the clock is back where it was, a pose stamped more than this
ahead of the clock [ns] is a leftover from before the jump and is dropped."""

STATS_WINDOW = 500
"""Steps (and poses) the timing statistics are taken over: 10 s at 50 Hz."""

POSE_TIMEOUT_S = 0.5
"""After this long without a new pose [s] a vehicle is held still (velocity 0) where it is."""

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

# Colours (r, g, b, a) of the markers.
ROOT_COLOR = np.array([0.10, 0.28, 0.05, 1.0], np.float32)
UPRIGHT_COLOR = np.array([0.35, 0.75, 0.20, 1.0], np.float32)
FLATTENED_COLOR = np.array([0.80, 0.72, 0.38, 1.0], np.float32)
VEHICLE_COLOR = (0.33, 0.38, 0.24, 1.0)
COLOR_LEVELS = 64
"""Steps of the flattening colour scale of the blades."""
GROUND_CELLS = 64
"""Most ground quads along each axis."""


# ---- marker geometry (numpy in, numpy out) ---------------------------------------------------

def grass_color(flattened: np.ndarray) -> np.ndarray:
    """Tip colour of grass by flattened fraction: (..., 4) float32 from (...,) in [0, 1]."""
    f = np.clip(np.asarray(flattened, np.float32), 0.0, 1.0)[..., None]
    return (1.0 - f) * UPRIGHT_COLOR + f * FLATTENED_COLOR


@functools.lru_cache(maxsize=4)
def _blade_line_table(nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex order of a polyline's LINE_LIST, and its colours per flattening level.

    Returns:
        (2 (nodes - 1),) vertex indices 0, 1, 1, 2, ..., and (COLOR_LEVELS, 2 (nodes - 1), 4)
        float32 colours shading from the root colour to the tip colour of each level.
    """
    order = np.repeat(np.arange(nodes), 2)[1:-1]
    s = np.linspace(0.0, 1.0, nodes, dtype=np.float32)[None, :, None]
    tips = grass_color(np.linspace(0.0, 1.0, COLOR_LEVELS, dtype=np.float32))[:, None, :]
    table = (1.0 - s) * ROOT_COLOR + s * tips
    return order, np.ascontiguousarray(table[:, order], dtype=np.float32)


def blade_lines(points: np.ndarray, flattened: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LINE_LIST vertices and colours of blade polylines.

    Args:
        points: (k, n + 1, 3) blade vertices, root first, map frame [m].
        flattened: (k,) flattened fraction per blade in [0, 1].

    Returns:
        (2 k n, 3) segment end points (dtype of `points`) and (2 k n, 4) float32 colours,
        shading from the root colour to the tip colour (flattening in COLOR_LEVELS steps).
    """
    k, nodes, _ = points.shape
    if k == 0 or nodes < 2:
        return np.zeros((0, 3), np.float32), np.zeros((0, 4), np.float32)
    order, table = _blade_line_table(nodes)
    level = (np.clip(flattened, 0.0, 1.0) * (COLOR_LEVELS - 1) + 0.5).astype(np.intp)
    pairs = np.take(points, order, axis=1).reshape(-1, 3)
    colors = np.take(table, level, axis=0).reshape(-1, 4)
    return pairs, colors


def _quads(corners: np.ndarray, corner_colors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two triangles per quad from (q, 4, 3) corners (bl, br, tr, tl) and (q, 4, 4) colours."""
    order = np.array([0, 1, 2, 0, 2, 3])
    return (np.take(corners, order, axis=1).reshape(-1, 3),
            np.take(corner_colors, order, axis=1).reshape(-1, 4))


def billboards(centers: np.ndarray, size: float, flattened: np.ndarray, heights: np.ndarray,
               view_xy: Sequence[float], inner: float, outer: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """TRIANGLE_LIST of one upright quad per patch, facing the viewpoint.

    Patches whose centre is further than `inner` and at most `outer` from the viewpoint get a
    quad as wide as the patch and as high as its mean rest height, lowered as it flattens.

    Args:
        centers: (P, 2) patch centres, map frame [m].
        size: Patch edge [m].
        flattened: (P,) flattened fraction per patch in [0, 1].
        heights: (P,) mean rest height per patch [m].
        view_xy: Viewpoint (x, y), map frame [m].
        inner: Radius inside which blades are drawn instead [m].
        outer: Radius beyond which only the ground is drawn [m].

    Returns:
        (6 q, 3) float32 vertices and (6 q, 4) float32 colours.
    """
    view = np.asarray(view_xy, np.float32)[:2]
    offset = np.asarray(centers, np.float32) - view
    distance2 = np.einsum('ij,ij->i', offset, offset)
    keep = np.flatnonzero((distance2 > inner * inner) & (distance2 <= outer * outer))
    if len(keep) == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 4), np.float32)
    o = offset[keep]
    f = np.clip(flattened[keep], 0.0, 1.0)
    half = (0.5 * size / np.sqrt(distance2[keep]))[:, None] * np.stack([-o[:, 1], o[:, 0]], 1)
    c = o + view
    corners = np.empty((len(keep), 4, 3), np.float32)
    corners[:, 0, :2] = c - half
    corners[:, 1, :2] = c + half
    corners[:, 2, :2] = c + half
    corners[:, 3, :2] = c - half
    corners[:, :2, 2] = 0.0
    corners[:, 2:, 2] = (heights[keep] * (1.0 - 0.9 * f))[:, None]
    colors = np.empty((len(keep), 4, 4), np.float32)
    colors[:, :2] = ROOT_COLOR
    colors[:, 2:] = grass_color(f)[:, None, :]
    return _quads(corners, colors)


def ground(data: np.ndarray, origin: Sequence[float], resolution: float,
           max_cells: int = GROUND_CELLS) -> tuple[np.ndarray, np.ndarray]:
    """TRIANGLE_LIST of a coarse ground coloured by the trampling map, at z = 0.

    Args:
        data: (height, width) int8 map, row = y, 0..100 flattened, -1 no grass.
        origin: Map-frame (x, y) of the lower-left corner of cell (0, 0) [m].
        resolution: Map cell edge [m].
        max_cells: Most ground quads along each axis; map cells are averaged in blocks.

    Returns:
        (6 q, 3) float32 vertices and (6 q, 4) float32 colours, one quad per block that
        holds grass.
    """
    rows, cols = data.shape
    if rows == 0 or cols == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 4), np.float32)
    block = max(1, math.ceil(max(rows, cols) / max_cells))
    br, bc = math.ceil(rows / block), math.ceil(cols / block)
    padded = np.full((br * block, bc * block), -1, np.int16)
    padded[:rows, :cols] = data
    blocks = padded.reshape(br, block, bc, block).transpose(0, 2, 1, 3).reshape(br, bc, -1)
    valid = blocks >= 0
    count = valid.sum(axis=2)
    mean = np.where(valid, blocks, 0).sum(axis=2) / np.maximum(count, 1)
    r, c = np.nonzero(count > 0)
    edge = block * resolution
    x0, y0 = origin[0] + c * edge, origin[1] + r * edge
    x1 = np.minimum(x0 + edge, origin[0] + cols * resolution)
    y1 = np.minimum(y0 + edge, origin[1] + rows * resolution)
    corners = np.zeros((len(r), 4, 3), np.float32)
    corners[:, 0, 0], corners[:, 0, 1] = x0, y0
    corners[:, 1, 0], corners[:, 1, 1] = x1, y0
    corners[:, 2, 0], corners[:, 2, 1] = x1, y1
    corners[:, 3, 0], corners[:, 3, 1] = x0, y1
    color = 0.75 * grass_color(mean[r, c] / 100.0)
    color[:, 3] = 1.0
    return _quads(corners, np.broadcast_to(color[:, None, :], (len(r), 4, 4)))


def _mean(values: np.ndarray) -> float:
    return float(np.mean(values)) if len(values) else 0.0


def _p99(values: np.ndarray) -> float:
    return float(np.percentile(values, 99)) if len(values) else 0.0


def _max(values: np.ndarray) -> float:
    return float(np.max(values)) if len(values) else 0.0


# ---- inputs ---------------------------------------------------------------------------------

@dataclass
class VehicleInput:
    """Latest pose and counters of one vehicle's input topic."""

    name: str
    """Vehicle name."""
    topic: str
    """Resolved topic name."""
    odometry: bool
    """True for nav_msgs/Odometry, False for geometry_msgs/PoseStamped."""
    pose: VehiclePose | None = None
    """Latest accepted pose (map frame)."""
    stamp_ns: int | None = None
    """Header stamp of the latest accepted pose [ns]."""
    received_at_ns: int = 0
    """Node-clock time the latest accepted pose arrived [ns]."""
    arrived_s: float = 0.0
    """Monotonic wall time the latest accepted pose arrived [s] (for the latency stats)."""
    fresh: bool = False
    """Whether `pose` has not been used by a step yet."""
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ('received', 'applied', 'superseded', 'dropped_stale', 'dropped_frame', 'rejected',
         'skipped_by_core'), 0))
    """Counters reported in the stats."""


def pose_from_message(msg: PoseStamped | Odometry) -> tuple[VehiclePose, str | None]:
    """Convert a pose message to a `VehiclePose` and say what is wrong with it, if anything.

    The Odometry twist is given in the child (vehicle) frame (REP 105); it is rotated into the
    header frame to become the velocity. A PoseStamped gives velocity None.

    Returns:
        The pose and None, or the pose and the reason it cannot be used (non-finite values or
        a zero quaternion).
    """
    pose = msg.pose.pose if isinstance(msg, Odometry) else msg.pose
    p, q = pose.position, pose.orientation
    result = VehiclePose((p.x, p.y, p.z), (q.x, q.y, q.z, q.w), None)
    problem = result.problem()
    if problem is None and isinstance(msg, Odometry):
        linear = msg.twist.twist.linear
        body = np.array([linear.x, linear.y, linear.z], np.float64)
        velocity = result.rotation() @ body if np.all(np.isfinite(body)) else body
        result = VehiclePose(result.position, result.orientation,
                             tuple(float(v) for v in velocity))
        problem = result.problem()
    return result, problem


def stamp_ns(msg: Any) -> int:
    """Header stamp of a message in integer nanoseconds."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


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
                               map_resolution=s.map_resolution)
        self._sim_lock = threading.Lock()
        self._input_lock = threading.Lock()
        # One group for the simulation step, one for the outputs (they read the simulation
        # under `_sim_lock`) and one for the inputs, so that a slow step starves neither the
        # outputs nor the pose intake under a MultiThreadedExecutor.
        self._sim_group = MutuallyExclusiveCallbackGroup()
        self._output_group = MutuallyExclusiveCallbackGroup()
        self._input_group = MutuallyExclusiveCallbackGroup()
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._init_state()
        self._create_publishers()
        self._create_inputs()
        self._gs_timers: dict[str, Timer | None] = {'sim': None, 'map': None, 'markers': None}
        self._make_timers(s.rates, None)
        self.create_timer(1.0, self._publish_stats, self._output_group, clock=self._steady)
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
        self._reset_pending = False
        self._leftover_until_ns: int | None = None
        self._resets = 0
        self._steps = 0
        self._step_times: collections.deque[float] = collections.deque(maxlen=STATS_WINDOW)
        self._latencies: collections.deque[float] = collections.deque(maxlen=STATS_WINDOW)
        self._last_report = None
        self._marker_ms = 0.0
        self._marker_points = 0
        self._maps_published = 0
        self._map_version_published: int | None = None
        self._markers_published = 0
        self._map_load_ns = self.get_clock().now().nanoseconds
        self._viewpoint_xy: tuple[float, float] | None = None
        self._vehicle_points = {
            v.name: np.ascontiguousarray(self._sim.vehicle_triangles(v.name).reshape(-1, 3),
                                         np.float64)
            for v in self._settings.vehicles}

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
            sub = self.create_subscription(
                Odometry if odometry else PoseStamped, vehicle.extra['topic'],
                self._pose_callback(vehicle.name), qos, callback_group=self._input_group,
                qos_overriding_options=QoSOverridingOptions.with_default_policies())
            self._inputs[vehicle.name] = VehicleInput(vehicle.name, sub.topic_name, odometry)
        self._viewpoint_sub = self.create_subscription(
            PoseStamped, self._settings.viewpoint.topic, self._on_viewpoint,
            qos_profile_sensor_data, callback_group=self._input_group)

    def _make_timers(self, rates: params.Rates, old: params.Rates | None) -> None:
        """(Re)create the timers whose rate changed; a rate of 0 leaves that timer off."""
        specs: dict[str, tuple[float, Callable[[], None], Clock | None, Any]] = {
            'sim': (rates.sim_hz, self._on_sim_timer, None, self._sim_group),
            'map': (rates.map_hz, self._publish_map, self._steady, self._output_group),
            'markers': (rates.marker_hz, self._publish_markers, self._steady,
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
            f'{self._marker_pub.topic_name}, {self._stats_pub.topic_name}')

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
        names = ', '.join(f'{p.name}={p.value!r}' for p in parameters)
        self.get_logger().info(f'applied {names}')

    # -- inputs -------------------------------------------------------------------------------

    def _pose_callback(self, name: str) -> Callable[[Any], None]:
        def callback(msg: Any) -> None:
            self._on_pose(name, msg)
        return callback

    def _on_pose(self, name: str, msg: PoseStamped | Odometry) -> None:
        """Keep the newest usable pose of a vehicle, counting what is dropped or rejected."""
        state = self._inputs[name]
        stamp = stamp_ns(msg)
        frame = msg.header.frame_id
        with self._input_lock:
            state.counts['received'] += 1
            if frame != self._settings.frame_id:
                state.counts['dropped_frame'] += 1
                reason = 'frame'
            elif state.stamp_ns is not None and stamp < state.stamp_ns:
                state.counts['dropped_stale'] += 1
                reason = 'stale'
            elif self._is_leftover(stamp):
                state.counts['dropped_stale'] += 1
                reason = 'leftover'
            else:
                pose, problem = pose_from_message(msg)
                if problem is not None:
                    state.counts['rejected'] += 1
                    reason = problem
                else:
                    reason = None
                    if state.fresh:
                        state.counts['superseded'] += 1
                    state.pose, state.stamp_ns, state.fresh = pose, stamp, True
                    state.received_at_ns = self.get_clock().now().nanoseconds
                    state.arrived_s = time.monotonic()
        self._log_input_problem(name, frame, reason)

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
        elif reason is not None:
            logger.warning(f'{name}: pose rejected: {reason}', throttle_duration_sec=5.0)

    def _on_viewpoint(self, msg: PoseStamped) -> None:
        p = msg.pose.position
        if msg.header.frame_id == self._settings.frame_id and math.isfinite(p.x + p.y):
            self._viewpoint_xy = (p.x, p.y)

    def _take_poses(self, now_ns: int) -> tuple[dict[str, VehiclePose], list[float]]:
        """The latest pose of every vehicle seen so far; one silent too long is held still.

        Returns:
            The poses by vehicle, and the monotonic arrival times [s] of those not used before.
        """
        poses, arrivals = {}, []
        with self._input_lock:
            for name, state in self._inputs.items():
                if state.pose is None:
                    continue
                if state.fresh:
                    state.counts['applied'] += 1
                    state.fresh = False
                    arrivals.append(state.arrived_s)
                pose = state.pose
                if now_ns - state.received_at_ns > POSE_TIMEOUT_S * 1e9:
                    pose = VehiclePose(pose.position, pose.orientation, (0.0, 0.0, 0.0))
                poses[name] = pose
        return poses, arrivals

    # -- simulation ---------------------------------------------------------------------------

    def _on_sim_timer(self) -> None:
        """Step the simulation by the node-clock time since the last step."""
        now = self.get_clock().now().nanoseconds
        if now == 0:                       # use_sim_time before the first /clock
            return
        if self._last_step_ns is not None and now - self._last_step_ns < BACKWARD_JUMP.nanoseconds:
            self._reset('clock went back by '
                        f'{(self._last_step_ns - now) * 1e-9:.3f} s', self._last_step_ns)
        if self._reset_pending:
            with self._sim_lock:
                self._reset_now()
        period = 1.0 / self._settings.rates.sim_hz
        if self._last_step_ns is None:
            dt = period
        else:
            dt = min((now - self._last_step_ns) * 1e-9, max(0.1, 2.0 * period))
        if dt <= 0.0:
            return
        self._last_step_ns = now
        poses, arrivals = self._take_poses(now)
        with self._sim_lock:
            self._sim.set_viewpoint(*self._viewpoint())   # no-op unless the core has a lod
            report = self._sim.step(poses, dt)
            published = self._publish_map(locked=True, if_changed=True)
        if published:
            done = time.monotonic()
            self._latencies.extend((done - a) * 1e3 for a in arrivals)
        self._record_step(report)

    def _record_step(self, report: Any) -> None:
        self._steps += 1
        self._step_times.append(report.step_ms)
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

    def _reset_now(self) -> None:
        """Reset the simulation and input stamps (caller holds the sim lock or is the step)."""
        if not self._reset_pending:
            return
        self._reset_pending = False
        self._sim.reset()
        with self._input_lock:
            for state in self._inputs.values():
                state.pose, state.stamp_ns, state.fresh = None, None, False
        self._resets += 1
        self._map_load_ns = self.get_clock().now().nanoseconds
        self._publish_map(locked=True)

    # -- outputs ------------------------------------------------------------------------------

    def _header(self) -> cdr.HeaderSpec:
        return cdr.HeaderSpec.from_nanoseconds(self.get_clock().now().nanoseconds,
                                               self._settings.frame_id)

    def _publish_map(self, locked: bool = False, if_changed: bool = False) -> bool:
        """Publish the trampling map as raw OccupancyGrid CDR.

        Args:
            locked: The caller holds the simulation lock.
            if_changed: Publish only if the map's version differs from the last one published.

        Returns:
            Whether a map was published.
        """
        if locked:
            grid = self._sim.trampling_map()
        else:
            with self._sim_lock:
                grid = self._sim.trampling_map()
        if if_changed and grid.version == self._map_version_published:
            return False
        self._map_version_published = grid.version
        origin = cdr.PoseSpec((float(grid.origin[0]), float(grid.origin[1]), 0.0))
        load = divmod(self._map_load_ns, 1_000_000_000)
        self._map_pub.publish(cdr.encode_occupancy_grid(
            self._header(), grid.data, resolution=grid.resolution, origin=origin,
            map_load_time=load))
        self._maps_published += 1
        return True

    def _viewpoint(self) -> tuple[float, float]:
        """Viewpoint (x, y) of the level of detail in the map frame [m]."""
        vp = self._settings.viewpoint
        if vp.mode == 'vehicle':
            pose = self._sim.vehicle_pose(vp.vehicle)
            if pose is not None:
                return float(pose.position[0]), float(pose.position[1])
        elif vp.mode == 'topic' and self._viewpoint_xy is not None:
            return self._viewpoint_xy
        return vp.point[0], vp.point[1]

    def marker_specs(self) -> list[cdr.MarkerSpec]:
        """Build the markers of one MarkerArray: DELETEALL, blades, billboards, ground, vehicles.

        Layers with nothing to draw are left out; ids are stable (0 per layer, the vehicle
        index for vehicles).
        """
        lod, header = self._settings.markers, self._header()
        with self._sim_lock:
            view = self._viewpoint()
            blades = self._sim.blade_segments(view, lod.blade_radius, lod.max_blades)
            patches = self._sim.patch_state()
            grid = self._sim.trampling_map()
            poses = {n: self._sim.vehicle_pose(n) for n in self._vehicle_points}
        specs = [cdr.MarkerSpec(header=header, action=cdr.DELETEALL)]
        width = float(np.mean(self._settings.field.width_range))
        layers = [
            ('blades', cdr.LINE_LIST, (width, 0.0, 0.0), blade_lines(*blades)),
            ('billboards', cdr.TRIANGLE_LIST, (1.0, 1.0, 1.0),
             billboards(*patches, view, lod.blade_radius, lod.billboard_radius)),
            ('ground', cdr.TRIANGLE_LIST, (1.0, 1.0, 1.0),
             ground(grid.data, grid.origin, grid.resolution)),
        ]
        for ns, kind, scale, (points, colors) in layers:
            if len(points):
                specs.append(cdr.MarkerSpec(header=header, ns=ns, id=0, type=kind, scale=scale,
                                            points=points, colors=colors))
        for index, (name, pose) in enumerate(poses.items()):
            if pose is not None:
                specs.append(cdr.MarkerSpec(
                    header=header, ns='vehicles', id=index, type=cdr.TRIANGLE_LIST,
                    pose=cdr.PoseSpec(tuple(map(float, pose.position)),
                                      tuple(map(float, pose.orientation))),
                    color=VEHICLE_COLOR, points=self._vehicle_points[name]))
        return specs

    def _publish_markers(self) -> None:
        """Build the MarkerArray as CDR bytes with numpy and publish it raw."""
        t0 = time.perf_counter()
        specs = self.marker_specs()
        self._marker_pub.publish(cdr.encode_marker_array(specs))
        self._marker_ms = (time.perf_counter() - t0) * 1e3
        self._marker_points = sum(len(s.points) for s in specs)
        self._markers_published += 1

    def stats(self) -> dict[str, Any]:
        """Counters since the start, timings over the last STATS_WINDOW steps [ms]."""
        times, latencies = np.array(self._step_times), np.array(self._latencies)
        report = self._last_report
        with self._input_lock:
            vehicles = {}
            for name, state in self._inputs.items():
                counts = dict(state.counts)
                counts['dropped'] = counts['dropped_stale'] + counts['dropped_frame']
                vehicles[name] = counts
        return {
            'stamp_ns': self.get_clock().now().nanoseconds,
            'device': self._sim.device,
            'precision': precision_name(self._settings.solver.precision),
            'steps': self._steps,
            'step_ms': report.step_ms if report else 0.0,
            'step_ms_mean': _mean(times),
            'step_ms_p99': _p99(times),
            'step_ms_max': _max(times),
            'active_blades': report.active_blades if report else 0,
            'resets': self._resets,
            'maps_published': self._maps_published,
            'markers_published': self._markers_published,
            'marker_ms': self._marker_ms,
            'marker_points': self._marker_points,
            'pose_to_map_ms_mean': _mean(latencies),
            'pose_to_map_ms_p99': _p99(latencies),
            'pose_to_map_ms_max': _max(latencies),
            'vehicles': vehicles,
        }

    def _publish_stats(self) -> None:
        self._stats_pub.publish(String(data=json.dumps(self.stats(), sort_keys=True)))

    def destroy_node(self) -> None:
        """Remove the clock jump callback, then destroy the node."""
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


def _shutdown_executor(executor: MultiThreadedExecutor) -> None:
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


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or an external shutdown.

    Args:
        args: Command line including the program name; default `sys.argv`.

    Returns:
        0 on a clean exit, 1 when the node could not start (the reason is logged).
    """
    argv = list(sys.argv if args is None else args) or ['grass_node']
    if _wants_help(argv):
        print(usage())
        return 0
    full_argv = with_default_params_file(argv)
    # rclpy's own handlers shut the context down inside the signal handler, under callbacks
    # still running on the executor's threads. Instead, SIGINT and SIGTERM raise
    # KeyboardInterrupt here, and the executor, node and context are shut down in order.
    rclpy.init(args=full_argv, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, _interrupt)       # also when started with SIGINT ignored
    signal.signal(signal.SIGTERM, _interrupt)
    node, executor = None, None
    try:
        if full_argv != argv:
            rclpy.logging.get_logger(NODE_NAME).info(
                f'using the default parameter file {full_argv[3]}')
        node = GrassSimNode()
        executor = MultiThreadedExecutor(num_threads=3)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except STARTUP_ERRORS as exc:
        rclpy.logging.get_logger(NODE_NAME).fatal(f'cannot start: {exc}')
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
