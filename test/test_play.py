# SPDX-License-Identifier: Apache-2.0
"""grass_sim.ros.play: a small bag published into an in-process subscriber.

Runs on its own ROS domain (from the process id) restricted to localhost, in a private rclpy
context, so it neither sees nor disturbs other tests' graphs. Every spin loop has a deadline.
"""

import os

DOMAIN_ID = 150 + os.getpid() % 80
os.environ['ROS_DOMAIN_ID'] = str(DOMAIN_ID)  # before any rclpy.init in this process
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

from pathlib import Path  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402

rclpy = pytest.importorskip('rclpy')

from geometry_msgs.msg import PoseStamped  # noqa: E402, I100
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from ros_support import spin_until  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from grass_sim.apps import cli  # noqa: E402
from grass_sim.io import qos  # noqa: E402
from grass_sim.io.mcap_writer import SessionWriter  # noqa: E402
from grass_sim.ros.play import BagPlayer  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000 * 10**9
DURATION_NS = 1_500_000_000
TOPICS = {'/tank/pose': PoseStamped, '/rover/odom': Odometry, '/latched': String}


def _pose(t: int, x: float) -> bytes:
    msg = PoseStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t, 10**9)
    msg.header.frame_id = 'map'
    msg.pose.position.x = x
    msg.pose.orientation.w = 1.0
    return serialize_message(msg)


def _odom(t: int, y: float) -> bytes:
    msg = Odometry()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t, 10**9)
    msg.header.frame_id, msg.child_frame_id = 'map', 'rover'
    msg.pose.pose.position.y = y
    msg.pose.pose.orientation.w = 1.0
    msg.twist.twist.linear.x = 1.25
    return serialize_message(msg)


@pytest.fixture(scope='module')
def bag(tmp_path_factory) -> tuple[Path, dict[str, list[bytes]]]:
    """1.5 s: /tank/pose at 20 Hz, /rover/odom at 10 Hz, one latched String at the start."""
    path = tmp_path_factory.mktemp('play') / 'small.mcap'
    written: dict[str, list[bytes]] = {t: [] for t in TOPICS}
    with SessionWriter(path, chunk_interval_s=None) as writer:
        writer.add_topic('/tank/pose', 'geometry_msgs/msg/PoseStamped',
                         [qos.RELIABLE_VOLATILE(10)])
        writer.add_topic('/rover/odom', 'nav_msgs/msg/Odometry', [qos.RELIABLE_VOLATILE(10)])
        writer.add_topic('/latched', 'std_msgs/msg/String', [qos.MAP_LATCHED])
        data = serialize_message(String(data='latched hello'))
        writer.write('/latched', data, T0)
        written['/latched'].append(data)
        for k in range(31):
            t = T0 + k * 50_000_000
            data = _pose(t, 0.1 * k)
            writer.write('/tank/pose', data, t)
            written['/tank/pose'].append(data)
            if k % 2 == 0:
                data = _odom(t, -0.2 * k)
                writer.write('/rover/odom', data, t)
                written['/rover/odom'].append(data)
    return path, written


@pytest.fixture(scope='module')
def context():
    ctx = Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    yield ctx
    ctx.try_shutdown()


class _Listener:
    """Raw subscriptions to the bag's topics and a typed /clock subscription."""

    def __init__(self, context: Context) -> None:
        self.node = Node('play_listener', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.received: dict[str, list[bytes]] = {t: [] for t in TOPICS}
        self.clock: list[tuple[float, int]] = []  # (wall s, clock ns)
        for topic, cls in TOPICS.items():
            profile = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=(DurabilityPolicy.TRANSIENT_LOCAL
                                             if topic == '/latched' else
                                             DurabilityPolicy.VOLATILE))
            self.node.create_subscription(cls, topic, self._keep(topic), profile, raw=True)
        self.node.create_subscription(Clock, '/clock', self._on_clock, QoSProfile(
            depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))

    def _keep(self, topic: str):
        return lambda data: self.received[topic].append(bytes(data))

    def _on_clock(self, msg: Clock) -> None:
        self.clock.append((time.monotonic(), msg.clock.sec * 10**9 + msg.clock.nanosec))

    def spin_until(self, done, timeout_s: float) -> bool:
        return spin_until(self.executor, done, timeout_s)

    def close(self) -> None:
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        self.executor.shutdown()


def _play(context, bag_path: Path, *, rate: float = 1.0, loop: bool = False,
          stop_when=None, timeout_s: float = 10.0):
    """Play the bag into a fresh listener; returns (listener, player, report)."""
    listener = _Listener(context)
    player = BagPlayer(bag_path, rate=rate, loop=loop, context=context, clock_hz=40.0)
    pubs = list(player.publishers.values()) + [player.clock_publisher]
    matched = listener.spin_until(lambda: all(p.get_subscription_count() >= 1 for p in pubs),
                                  5.0)
    assert matched, 'discovery did not match the publishers within 5 s'
    stop = threading.Event()
    result = {}
    thread = threading.Thread(target=lambda: result.update(report=player.run(stop=stop)))
    thread.start()
    try:
        listener.spin_until(lambda: not thread.is_alive() or (
            stop_when is not None and stop_when(listener)), timeout_s)
    finally:
        stop.set()
        thread.join(timeout=5.0)
    listener.spin_until(lambda: False, 0.3)  # drain what is in flight
    player.destroy()
    listener.close()
    return listener, player, result['report']


def test_every_message_arrives_byte_identical(context, bag):
    path, written = bag
    listener, player, report = _play(context, path)
    assert report.messages == 48 and report.passes == 1 and not report.interrupted
    assert listener.received == written
    latched = player.publishers['/latched'].qos_profile
    assert latched.durability == DurabilityPolicy.TRANSIENT_LOCAL and latched.depth == 1
    tank = player.publishers['/tank/pose'].qos_profile
    assert tank.reliability == ReliabilityPolicy.RELIABLE
    assert tank.durability == DurabilityPolicy.VOLATILE


def test_clock_follows_bag_time(context, bag):
    listener, _, report = _play(context, bag[0])
    values = [c for _, c in listener.clock]
    assert len(values) >= 20, values  # 40 Hz for 1.5 s, best effort
    assert values[0] == T0 and values[-1] == T0 + DURATION_NS
    assert all(b >= a for a, b in zip(values, values[1:]))
    walls = [w for w, _ in listener.clock]
    slope = (values[-1] - values[0]) / 1e9 / (walls[-1] - walls[0])
    assert 0.7 < slope < 1.4, slope
    assert 1.3 < report.wall_s < 2.5


def test_rate_two_halves_the_wall_time(context, bag):
    _, _, normal = _play(context, bag[0], rate=1.0)
    listener, _, fast = _play(context, bag[0], rate=2.0)
    assert 0.35 < fast.wall_s / normal.wall_s < 0.7, (fast.wall_s, normal.wall_s)
    assert listener.received['/tank/pose'] == bag[1]['/tank/pose']


def test_loop_jumps_the_clock_back(context, bag):
    def jumped(listener) -> bool:
        values = [c for _, c in listener.clock]
        return any(b < a for a, b in zip(values, values[1:]))

    listener, _, report = _play(context, bag[0], rate=4.0, loop=True, stop_when=jumped,
                                timeout_s=8.0)
    assert jumped(listener), listener.clock
    assert report.passes >= 2 and report.interrupted
    assert len(listener.received['/tank/pose']) > 31


def test_bad_bag_is_one_line_error(tmp_path, capsys):
    empty = tmp_path / 'empty.mcap'
    empty.write_bytes(b'')
    assert cli.main(['play', str(empty)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f'grass-sim: error: {empty}: empty file (0 bytes), not an MCAP bag']


def test_ctrl_c_exits_cleanly(bag):
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, '-m', 'grass_sim.apps.cli', 'play', str(bag[0]), '--loop', '--delay',
         '0'],
        stderr=subprocess.PIPE, stdout=subprocess.PIPE, env=env, cwd=REPO, text=True)
    try:
        line = proc.stderr.readline()
        assert 'Ctrl-C stops' in line, line
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)   # generous: a loaded machine is slow
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert 'Traceback' not in err
