# SPDX-License-Identifier: Apache-2.0
"""Benchmark scenarios of the ROS 2 node: `markers` and `pose_to_map` (`node_load`, the node
under load, is `grass_sim.ros.bench_load`'s).

Registered with `grass_sim.bench.registry` on import (listed in its SCENARIO_MODULES).
Both run the node in this process, in a private rclpy context on its own ROS domain with
localhost-only discovery, so they neither see nor disturb a running graph.

* `markers`: the default node (default field, `markers.max_blades` 25,000 = 100,000 segments)
  after the tank drove 3 m into the field; then `bytes_per_s`: the tank drives on at 5 m/s
  for 4 s of simulated time at the default rates (50 Hz steps, markers at 10 Hz, the
  viewpoint following it) and the serialized bytes of the MarkerArrays published on ~/markers
  for a viewer joining at the start (marker tiles: full refreshes every `markers.refresh_s`
  of simulated time and changed markers between) per simulated second, independent of wall
  time; `ms_build_drive_median` is the tiles' update per MarkerArray during that drive; then
  `GrassSimNode._publish_markers` (capture under the simulation lock, numpy geometry, tile
  update, CDR, `publish(bytes)`) timed at 10 Hz with the tank still, with one raw
  subscriber in another process (as RViz would be) receiving them; also the median of each
  phase. `ms_per_step_*` holds the same figures as `ms_per_marker_*`; `blade_segments` and
  `points` are those of a full one-marker redraw (`marker_specs`).
* `pose_to_map`: the default node spun by a SingleThreadedExecutor with the thread switch
  interval `grass_node` sets (as `grass_node` runs it), a probe node on its own executor
  thread publishing tank poses at 50 Hz (a 10 m circle at 5 m/s) and receiving the maps.
  The latency of a pose is from its publication to the reception of the first map published
  after a step that used it (the node logs which poses each map follows,
  `GrassSimNode.latency_log`); poses superseded before a step, or followed by a step that
  left the map unchanged, have no sample. Rows with the default markers (10 Hz)
  and with markers off. `ms_per_step_*` holds the pose-to-map latency.

Quick mode: a 12 m x 12 m field at 256 blades per cell, shorter runs.
"""

from __future__ import annotations

import contextlib
import math
import os
import struct
import sys
import threading
import time
from typing import Any, Callable, Iterator

import numpy as np

from grass_sim.bench.registry import scenario, summarize

MARKER_RATE_HZ = 10.0
"""Rate the markers are built and published at in `markers` [Hz]."""
POSE_RATE_HZ = 50.0
"""Rate of the probe's poses in `pose_to_map` [Hz]."""
SPEED = 5.0
"""Tank speed [m/s]."""
CIRCLE_RADIUS = 10.0
"""Radius of the tank's circle in `pose_to_map` [m] (quick: 3 m)."""
WARMUP_S = 1.0
"""Start of a `pose_to_map` run left out of the figures [s]."""


@contextlib.contextmanager
def private_context() -> Iterator[Any]:
    """An initialised rclpy context on a domain of its own, localhost-only discovery, with the
    Fast DDS publication mode `grass_node` uses (`use_async_publication`)."""
    import rclpy

    from grass_sim.ros.main import PUBLICATION_MODE_ENV, use_async_publication

    names = ('ROS_AUTOMATIC_DISCOVERY_RANGE', PUBLICATION_MODE_ENV)
    saved = {name: os.environ.get(name) for name in names}
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    use_async_publication()
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=120 + os.getpid() % 90)
    try:
        yield context
    finally:
        context.try_shutdown()
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


@contextlib.contextmanager
def restore_switch(interval: float) -> Iterator[None]:
    """Set the thread switch interval back to `interval` [s] on exit."""
    try:
        yield
    finally:
        sys.setswitchinterval(interval)


def node_overrides(device: str, quick: bool, **extra: Any) -> list:
    """Parameter overrides: the defaults, on `device`; quick: the small field."""
    from rclpy.parameter import Parameter

    values: dict[str, Any] = {'device': device}
    if quick:
        values.update({'field.size': [12.0, 12.0], 'field.blades_per_cell': 256})
    values.update(extra)
    return [Parameter(name, value=value) for name, value in values.items()]


def _stamp_of(data: bytes) -> int:
    """Header stamp [ns] of raw CDR whose first field is a std_msgs/Header."""
    sec, nanosec = struct.unpack_from('<iI', data, 4)
    return sec * 1_000_000_000 + nanosec


# ---- markers --------------------------------------------------------------------------------

def _drive_in(node: Any, metres: float = 3.0) -> None:
    """Step the node's simulation with the tank driving `metres` in from the field's west edge."""
    from grass_sim.core.control import VehiclePose

    sim = node.simulation
    x0 = sim.field.origin[0] + 1.0
    steps = int(round(metres / (SPEED * 0.02)))
    for k in range(steps + 1):
        pose = VehiclePose.from_xy_yaw(x0 + SPEED * 0.02 * k, 0.0, 0.0, speed=SPEED)
        sim.step({name: pose for name in sim.vehicle_names}, 0.02)


def _time_markers(node: Any, count: int) -> list[float]:
    """Build and publish `count` MarkerArrays as the node does, at MARKER_RATE_HZ.

    Returns:
        The wall time of each [ms].
    """
    times = []
    for _ in range(count):
        start = time.perf_counter()
        node._publish_markers()    # noqa: SLF001 - the node's own timer callback
        times.append((time.perf_counter() - start) * 1e3)
        time.sleep(max(0.0, 1.0 / MARKER_RATE_HZ - (time.perf_counter() - start)))
    return times


def _time_phases(node: Any, count: int) -> dict[str, float]:
    """Median time [ms] of each phase of the marker path over `count` arrays at 10 Hz."""
    from grass_sim.io import cdr

    phases: dict[str, list[float]] = {'capture': [], 'geometry': [], 'encode': [],
                                      'publish': []}
    markers = node._markers    # noqa: SLF001
    for _ in range(count):
        t0 = time.perf_counter()
        scene = node.marker_scene()
        t1 = time.perf_counter()
        header = node._outputs.header()    # noqa: SLF001
        [specs] = markers.stream_specs(scene, header, node._marker_tiles,    # noqa: SLF001
                                       [node._marker_streams['live']],     # noqa: SLF001
                                       header.sec * 1_000_000_000 + header.nanosec)
        t2 = time.perf_counter()
        data = cdr.encode_marker_array(specs)
        t3 = time.perf_counter()
        node._outputs.marker_pub.publish(data)    # noqa: SLF001
        t4 = time.perf_counter()
        for key, (a, b) in zip(phases, ((t0, t1), (t1, t2), (t2, t3), (t3, t4))):
            phases[key].append((b - a) * 1e3)
        time.sleep(max(0.0, 1.0 / MARKER_RATE_HZ - (time.perf_counter() - t0)))
    return {f'ms_{key}_median': round(float(np.median(v)), 3) for key, v in phases.items()}


def _drive_bytes(node: Any, seconds: float) -> dict[str, Any]:
    """Drive the tank on at SPEED [m/s] for `seconds` of simulated time at the default rates
    (a step every 1 / sim_rate_hz, markers every 1 / MARKER_RATE_HZ of simulated time,
    viewpoint following the tank), the markers built and published as the node does for a
    viewer joining at the start of the drive (its own `TileStream`: a full refresh first,
    then every `markers.refresh_s` of simulated time). Everything runs on simulated time, so
    a loaded machine changes no byte count.

    Returns:
        bytes_per_s (serialized MarkerArray bytes published on ~/markers per simulated
        second), full_refreshes, message sizes, and ms_build_drive_median (the tiles' update
        and the messages' specs per update, `GrassMarkers.stream_specs`, during the drive).
    """
    from grass_sim.core.control import VehiclePose
    from grass_sim.io import cdr
    from grass_sim.ros.marker_tiles import TileStream

    sim = node.simulation
    dt = 1.0 / node.settings.rates.sim_hz
    per_marker = int(round(1.0 / (MARKER_RATE_HZ * dt)))
    stream = TileStream(node.settings.markers.refresh_s)
    x = float(sim.vehicle_pose(sim.vehicle_names[0]).position[0])
    sizes, build_ms = [], []
    steps = int(round(seconds / dt))
    for k in range(steps):
        x += SPEED * dt
        pose = VehiclePose.from_xy_yaw(x, 0.0, 0.0, speed=SPEED)
        with node._sim_lock:    # noqa: SLF001
            sim.step({name: pose for name in sim.vehicle_names}, dt)
            node._markers.note_step(sim)    # noqa: SLF001 - as the node's step does
            node._apply_viewpoint()    # noqa: SLF001
        if (k + 1) % per_marker == 0:
            scene = node.marker_scene()
            header = node._outputs.header()    # noqa: SLF001
            t0 = time.perf_counter()
            [specs] = node._markers.stream_specs(    # noqa: SLF001
                scene, header, node._marker_tiles, [stream],    # noqa: SLF001
                int(round((k + 1) * dt * 1e9)))
            build_ms.append((time.perf_counter() - t0) * 1e3)
            data = cdr.encode_marker_array(specs)
            node._outputs.marker_pub.publish(data)    # noqa: SLF001
            sizes.append(len(data))
    drive_s = steps * dt
    return {'bytes_per_s': int(round(sum(sizes) / drive_s)),
            'drive_s': round(drive_s, 3), 'drive_messages': len(sizes),
            'full_refreshes': stream.full_refreshes,
            'message_bytes_median': int(np.median(sizes)), 'message_bytes_max': max(sizes),
            'ms_build_drive_median': round(float(np.median(build_ms)), 3)}


LISTENER = """
import signal, sys, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from visualization_msgs.msg import MarkerArray
rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
node = rclpy.create_node('markers_listener')
sizes, stop = [], []
node.create_subscription(MarkerArray, sys.argv[1], lambda data: sizes.append(len(data)),
                         QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE), raw=True)
signal.signal(signal.SIGINT, lambda *a: stop.append(1))
while not stop:
    rclpy.spin_once(node, timeout_sec=0.05)
print(len(sizes), max(sizes, default=0), flush=True)
"""
"""A subscriber process (as RViz would be): counts the MarkerArrays, prints count and size."""


@contextlib.contextmanager
def probe_process(context: Any, script: str, args: list[str],
                  parse: Callable[[str], dict]) -> Iterator[dict]:
    """Run a Python `script` (a subscriber or publisher as another program would be) with
    `args` in the context's ROS domain; at exit it gets SIGINT, and the yielded dict gets
    `parse(its stdout)`, or stays empty when it does not answer."""
    import signal
    import subprocess

    env = dict(os.environ, ROS_DOMAIN_ID=str(context.get_domain_id()))
    proc = subprocess.Popen([sys.executable, '-c', script, *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    result: dict = {}
    try:
        yield result
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=10)
            result.update(parse(out))
        except (subprocess.TimeoutExpired, ValueError, IndexError):
            proc.kill()
            proc.communicate()


def listener_process(context: Any, topic: str):
    """LISTENER on `topic`; the dict gets `received` and `message_bytes` at exit."""
    def parse(out: str) -> dict:
        count, size = (int(v) for v in out.split()[-2:])
        return {'received': count, 'message_bytes': size}

    return probe_process(context, LISTENER, [topic], parse)


@scenario('markers', needs=('rclpy',))
def bench_markers(device: str, quick: bool) -> list[dict]:
    """Time the default node's MarkerArray after a drive: build + publish, and its size.

    A subscriber in another process receives them.
    """
    from grass_sim.ros.node import GrassSimNode

    with private_context() as context:
        node = GrassSimNode(context=context, parameter_overrides=node_overrides(
            device, quick, marker_rate_hz=0.0, map_rate_hz=0.0))
        topic = node.get_fully_qualified_name() + '/markers'
        try:
            with listener_process(context, topic) as received:
                _drive_in(node)
                deadline = time.monotonic() + 20.0
                while (node._outputs.marker_pub.get_subscription_count() < 1    # noqa: SLF001
                       and time.monotonic() < deadline):
                    time.sleep(0.05)
                _time_markers(node, 3)                          # warm-up
                driven = _drive_bytes(node, 1.0 if quick else 4.0)
                times = _time_markers(node, 20 if quick else 100)
                phases = _time_phases(node, 10 if quick else 30)
                specs = node.marker_specs()
                time.sleep(0.5)
        finally:
            node.destroy_node()
    blades = next((s for s in specs if s.ns == 'blades'), None)
    t = np.asarray(times)
    sim = node.simulation
    return [summarize('markers_default_field', sim.field.blade_count, sim.device, times,
                      ms_per_marker_median=round(float(np.median(t)), 3),
                      ms_per_marker_p99=round(float(np.percentile(t, 99)), 3),
                      blade_segments=0 if blades is None else len(blades.points) // 2,
                      points=sum(len(s.points) for s in specs), rate_hz=MARKER_RATE_HZ,
                      **driven, **received, **phases)]


# ---- pose to map ----------------------------------------------------------------------------

class _Listener:
    """A probe node spun by its own single-threaded executor on a background thread."""

    def __init__(self, context: Any, name: str) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.node = rclpy.create_node(name, context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.executor.context.ok():
            self.executor.spin_once(timeout_sec=0.01)

    def wait_matched(self, publisher: Any, count: int, timeout_s: float = 5.0) -> None:
        """Wait until `publisher` has `count` subscriptions (discovery)."""
        deadline = time.monotonic() + timeout_s
        while publisher.get_subscription_count() < count and time.monotonic() < deadline:
            time.sleep(0.01)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown()


class _PoseProbe(_Listener):
    """Publishes tank poses on a circle at POSE_RATE_HZ and receives the node's maps."""

    def __init__(self, context: Any, node: Any, radius: float) -> None:
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import OccupancyGrid
        from rclpy.clock import Clock, ClockType

        from grass_sim.ros.node import MAP_QOS

        super().__init__(context, 'pose_probe')
        self.radius = radius
        self.sent: dict[int, float] = {}
        self.received: dict[int, float] = {}
        self._pub = self.node.create_publisher(PoseStamped, '/tank/pose', 10)
        self.node.create_subscription(OccupancyGrid, node.get_fully_qualified_name()
                                      + '/trampling_map', self._on_map, MAP_QOS, raw=True)
        self._msg_type = PoseStamped
        self._t0: float | None = None
        self.wait_matched(self._pub, 1)
        self.node.create_timer(1.0 / POSE_RATE_HZ, self._publish,
                               clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _on_map(self, data: bytes) -> None:
        self.received.setdefault(_stamp_of(data), time.monotonic())

    def _publish(self) -> None:
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        angle = SPEED * (now - self._t0) / self.radius
        msg = self._msg_type()
        msg.header.frame_id = 'map'
        stamp = self.node.get_clock().now()
        msg.header.stamp = stamp.to_msg()
        msg.pose.position.x = self.radius * math.cos(angle)
        msg.pose.position.y = self.radius * math.sin(angle)
        yaw = angle + 0.5 * math.pi
        msg.pose.orientation.z, msg.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
        self.sent[stamp.nanoseconds] = time.monotonic()
        self._pub.publish(msg)


def _run_pose_to_map(device: str, quick: bool, marker_hz: float) -> dict:
    """One run of the node with the probe; the row of the figures."""
    from rclpy.executors import SingleThreadedExecutor

    from grass_sim.ros.main import _shutdown_executor, SWITCH_INTERVAL_S
    from grass_sim.ros.node import GrassSimNode

    duration = 3.0 if quick else 20.0
    switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)           # as grass_node runs
    with private_context() as context, restore_switch(switch):
        node = GrassSimNode(context=context, parameter_overrides=node_overrides(
            device, quick, marker_rate_hz=marker_hz))
        node.latency_log = []
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        probe = _PoseProbe(context, node, 3.0 if quick else CIRCLE_RADIUS)
        try:
            time.sleep(duration + 0.3)
        finally:
            probe.close()
            stats = node.stats()
            _shutdown_executor(executor)
            spinner.join(timeout=5.0)
            node.destroy_node()
    start = min(probe.sent.values(), default=0.0) + WARMUP_S
    latencies = [(probe.received[m] - probe.sent[p]) * 1e3 for p, m in node.latency_log
                 if p in probe.sent and m in probe.received and probe.sent[p] >= start]
    used = sum(1 for t in probe.sent.values() if t >= start)
    sim = node.simulation
    name = 'pose_to_map_50hz' + ('' if marker_hz > 0 else '_no_markers')
    return summarize(
        name, sim.field.blade_count, sim.device, latencies or [float('nan')],
        pose_to_map_ms_median=round(float(np.median(latencies)), 3) if latencies else None,
        pose_to_map_ms_p99=round(float(np.percentile(latencies, 99)), 3) if latencies else None,
        pose_to_map_ms_max=round(float(np.max(latencies)), 3) if latencies else None,
        poses_sent=used, poses_with_map=len(latencies), marker_rate_hz=marker_hz,
        step_ms_mean=round(stats['step_ms_mean'], 3), step_ms_p99=round(stats['step_ms_p99'], 3),
        node_pose_to_map_ms_p99=round(stats['pose_to_map_ms_p99'], 3),
        node_steps=stats['steps'], duration_s=duration)


@scenario('pose_to_map', needs=('rclpy',))
def bench_pose_to_map(device: str, quick: bool) -> list[dict]:
    """Pose in to map out through ROS at 50 Hz: with the default markers, and without."""
    return [_run_pose_to_map(device, quick, MARKER_RATE_HZ), _run_pose_to_map(device, quick, 0.0)]
