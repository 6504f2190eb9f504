# SPDX-License-Identifier: Apache-2.0
"""The rover's side of the ROS graph, and grass_node started beside it as its own process.

`RoverGraph` is one rclpy node (`mujoco_rover`) in a context of its own, spun on a thread:
it publishes `/clock` (rosgraph_msgs/Clock, ClockQoS), `/rover/odom` (nav_msgs/Odometry,
frame `map`, child frame `rover/base_link`, twist in the child frame as REP 105 says) and
`/rover/wheel_contacts` (geometry_msgs/PoseArray, frame `map`: MuJoCo's wheel-ground contact
points), and listens to grass_node's `/grass_sim/trampling_map` and `/grass_sim/stats`.
`start_grass_node` runs `grass_node` (`python -m grass_sim.ros.node`) with a parameter file,
as a user would (`ros2 run grass_sim grass_node --ros-args --params-file FILE`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Sequence

from geometry_msgs.msg import Pose, PoseArray
from nav_msgs.msg import OccupancyGrid, Odometry
import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String
import yaml

from grass_sim.core.trampling_map import TramplingMap
from grass_sim.errors import GrassSimError
from grass_sim.ros.outputs import MAP_QOS, STATS_QOS
from grass_sim.ros.play import CLOCK_QOS

ODOM_TOPIC = '/rover/odom'
CONTACTS_TOPIC = '/rover/wheel_contacts'
MAP_TOPIC = '/grass_sim/trampling_map'
STATS_TOPIC = '/grass_sim/stats'
FRAME = 'map'
CHILD_FRAME = 'rover/base_link'
VEHICLE = 'rover'
"""The rover's name in grass_node's `vehicles`."""
ODOM_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
"""Reliable, keep last 10 (grass_node subscribes reliable too: `vehicles.rover.qos`)."""


def _stamp(msg_stamp: Any, t_ns: int) -> None:
    msg_stamp.sec, msg_stamp.nanosec = divmod(int(t_ns), 1_000_000_000)


def grid_of(msg: OccupancyGrid) -> TramplingMap:
    """The trampling map of an OccupancyGrid (row-major, row = y; -1 = no grass)."""
    info = msg.info
    data = np.asarray(msg.data, dtype=np.int8).reshape(info.height, info.width)
    return TramplingMap(data, (info.origin.position.x, info.origin.position.y),
                        float(info.resolution))


class RoverGraph:
    """The rover's publishers and the listeners of grass_node's outputs (see the module)."""

    def __init__(self) -> None:
        """Init a private rclpy context (the environment's ROS domain) and spin it."""
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('mujoco_rover', context=self.context)
        self.clock_pub = self.node.create_publisher(Clock, '/clock', CLOCK_QOS)
        self.odom_pub = self.node.create_publisher(Odometry, ODOM_TOPIC, ODOM_QOS)
        self.contacts_pub = self.node.create_publisher(PoseArray, CONTACTS_TOPIC, 10)
        self._lock = threading.Lock()
        self.map_msg: OccupancyGrid | None = None
        self.stats: dict | None = None
        self.node.create_subscription(OccupancyGrid, MAP_TOPIC, self._on_map, MAP_QOS)
        self.node.create_subscription(String, STATS_TOPIC, self._on_stats, STATS_QOS)
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name='mujoco_rover ros', daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while self.context.ok():
            try:
                self._executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - shutting down under the spin
                return

    def _on_map(self, msg: OccupancyGrid) -> None:
        with self._lock:
            self.map_msg = msg

    def _on_stats(self, msg: String) -> None:
        with self._lock:
            self.stats = json.loads(msg.data)

    def latest(self) -> tuple[OccupancyGrid | None, dict | None]:
        """The last map and stats received from grass_node."""
        with self._lock:
            return self.map_msg, self.stats

    def publish_clock(self, t_ns: int) -> None:
        """`/clock` at simulation time `t_ns` [ns]."""
        msg = Clock()
        _stamp(msg.clock, t_ns)
        self.clock_pub.publish(msg)

    def publish_odom(self, t_ns: int, position: Sequence[float], quat_wxyz: Sequence[float],
                     linear_body: Sequence[float], angular_body: Sequence[float]) -> None:
        """Odometry at `t_ns` [ns]: pose in `map` [m], twist in the child frame [m/s, rad/s]."""
        msg = Odometry()
        _stamp(msg.header.stamp, t_ns)
        msg.header.frame_id, msg.child_frame_id = FRAME, CHILD_FRAME
        p, o = msg.pose.pose.position, msg.pose.pose.orientation
        p.x, p.y, p.z = (float(v) for v in position)
        o.w, o.x, o.y, o.z = (float(v) for v in quat_wxyz)
        lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
        lin.x, lin.y, lin.z = (float(v) for v in linear_body)
        ang.x, ang.y, ang.z = (float(v) for v in angular_body)
        self.odom_pub.publish(msg)

    def publish_contacts(self, t_ns: int, points: np.ndarray) -> None:
        """The contact points (K, 3) in `map` [m] as a PoseArray (identity orientations)."""
        msg = PoseArray()
        _stamp(msg.header.stamp, t_ns)
        msg.header.frame_id = FRAME
        for x, y, z in points:
            pose = Pose()
            pose.position.x, pose.position.y, pose.position.z = float(x), float(y), float(z)
            msg.poses.append(pose)
        self.contacts_pub.publish(msg)

    def wait_for(self, done: Callable[[], bool], timeout_s: float,
                 alive: Callable[[], bool] = lambda: True) -> bool:
        """Poll `done()` every 20 ms until it holds, `alive()` fails or `timeout_s` [s]."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and alive():
            if done():
                return True
            time.sleep(0.02)
        return done()

    def close(self) -> None:
        """Destroy the node and shut the context down."""
        self.context.try_shutdown()
        self._thread.join(timeout=5.0)
        self.node.destroy_node()


def write_node_params(path: Path, *, mesh: Path, device: str, record: Path | None,
                      extra: dict[str, Any] | None = None) -> Path:
    """grass_node's parameter file: the rover (Odometry on ODOM_TOPIC, its mesh), sim time."""
    values: dict[str, Any] = {
        'use_sim_time': True,
        'vehicles': [VEHICLE],
        f'vehicles.{VEHICLE}.topic': ODOM_TOPIC,
        f'vehicles.{VEHICLE}.type': 'Odometry',
        f'vehicles.{VEHICLE}.qos': 'reliable',
        f'vehicles.{VEHICLE}.mesh': str(mesh),
        'frame_id': FRAME,
        'device': device,
        # precision: the default, `auto` (boxes no longer than a blade; blades pressed into a
        # wheel are laid down by the penetration pass), as a user would run it
    }
    if record is not None:
        values['record.path'] = str(record)
    values.update(extra or {})
    path.write_text(yaml.safe_dump({'grass_sim': {'ros__parameters': values}},
                                   default_flow_style=None))
    return path


def start_grass_node(params_file: Path, log: Path) -> subprocess.Popen:
    """Start `grass_node --ros-args --params-file FILE` (this Python); its output to `log`."""
    package_root = str(Path(__file__).resolve().parents[3])
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(p for p in (package_root, env.get('PYTHONPATH')) if p)
    with open(log, 'wb') as out:
        return subprocess.Popen(
            [sys.executable, '-m', 'grass_sim.ros.node', '--ros-args', '--params-file',
             str(params_file)], env=env, stdout=out, stderr=subprocess.STDOUT)


def stop_grass_node(proc: subprocess.Popen, timeout_s: float = 60.0) -> int:
    """SIGINT (Ctrl-C) grass_node, which closes its recording; kill it after `timeout_s`."""
    import signal

    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise GrassSimError(f'grass_node did not stop within {timeout_s:g} s of SIGINT; '
                            'killed') from None


def log_tail(log: Path, lines: int = 5) -> str:
    """The last lines of grass_node's output (for an error message)."""
    try:
        text = log.read_text(errors='replace').strip().splitlines()
    except OSError:
        return ''
    return ' | '.join(text[-lines:])
