# SPDX-License-Identifier: Apache-2.0
"""`grass-sim play BAG`: publish a bag's messages on live topics, like `ros2 bag play --clock`.

* Messages are read with `grass_sim.io.bag_reader` (so damaged bags play what is readable) and
  published raw (`Publisher.publish(bytes)`: the recorded CDR, unchanged) at their original
  log-time spacing divided by `rate`.
* Each topic's publisher QoS comes from the bag's `offered_qos_profiles`, adapted the way
  rosbag2's player does: reliable only if every recorded publisher offered reliable,
  transient local only if every one offered it (so latched maps stay latched); history keep
  last with the recorded depth (10 when unknown). A bag without profiles gets reliable,
  volatile, keep last 10.
* `/clock` (`rosgraph_msgs/msg/Clock`, keep last 1, best effort like rclcpp's ClockQoS) is
  published `clock_hz` times per wall second, holding bag time: the first message's log time
  at the start, advancing `rate` times faster than the wall clock. A node with
  `use_sim_time:=true` then runs on bag time. With `loop` the bag starts again at its end,
  and the clock jumps back to the start (the node resets its grass on that jump).
* Message classes are resolved from the type names with importlib (`pkg/msg/Type` ->
  `pkg.msg.Type`); topics whose package is not installed are skipped with a warning.
* Ctrl-C (or SIGTERM, which shuts the rclpy context down) stops playback and exits cleanly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import importlib
import os
import sys
import threading
import time
from typing import Any, Iterable, Mapping, Sequence

import rclpy
from rclpy.context import Context
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from grass_sim.errors import BagError, GrassSimError, ParameterError
from grass_sim.io.bag_reader import BagMessage, open_bag, TopicInfo
from grass_sim.io.ros_types import split_type_name

CLOCK_TOPIC = '/clock'
CLOCK_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                       reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE)
"""QoS of `/clock`: rclcpp's ClockQoS, as `ros2 bag play --clock` publishes it."""
DEFAULT_DEPTH = 10
"""Publisher depth when the bag records none (rosbag2's default)."""
_POLL_S = 0.05
"""Longest single sleep, so Ctrl-C, SIGTERM and `stop` are noticed promptly [s]."""


def message_class(type_name: str) -> type:
    """The Python message class of `pkg/msg/Type` (importlib); `GrassSimError` if absent."""
    package, namespace, name = split_type_name(type_name)
    try:
        return getattr(importlib.import_module(f'{package}.{namespace}'), name)
    except (ImportError, AttributeError):
        raise GrassSimError(f'message type {type_name} is not installed '
                            f'(no Python module {package}.{namespace}.{name})') from None


def publisher_qos(profiles: Sequence[Mapping[str, Any]]) -> QoSProfile:
    """Publisher QoS for a topic from its recorded offered profiles (rosbag2's adaptation)."""
    if not profiles:
        return QoSProfile(depth=DEFAULT_DEPTH)
    reliable = all(p.get('reliability') == 'reliable' for p in profiles)
    latched = all(p.get('durability') == 'transient_local' for p in profiles)
    depths = [int(p.get('depth', 0)) for p in profiles if p.get('history') == 'keep_last']
    history = (HistoryPolicy.KEEP_ALL if all(p.get('history') == 'keep_all' for p in profiles)
               else HistoryPolicy.KEEP_LAST)
    return QoSProfile(
        history=history, depth=max(depths + [0]) or DEFAULT_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                    else DurabilityPolicy.VOLATILE))


@dataclass
class PlayReport:
    """What a playback did."""

    messages: int = 0
    """Messages published (all passes)."""
    passes: int = 0
    """Times the bag was started (more than 1 with `loop`)."""
    clock_messages: int = 0
    """`/clock` messages published."""
    wall_s: float = 0.0
    """Wall time of the playback, start delay excluded [s]."""
    interrupted: bool = False
    """Stopped by `stop`, Ctrl-C or a context shutdown before the end."""
    warnings: list[str] = field(default_factory=list)


def _select(topics: Mapping[str, TopicInfo], wanted: Iterable[str] | None,
            warnings: list[str]) -> dict[str, type]:
    """Message class per topic to play; missing or uninstalled topics become warnings."""
    chosen = sorted(topics) if wanted is None else list(dict.fromkeys(wanted))
    classes = {}
    for topic in chosen:
        info = topics.get(topic)
        if info is None:
            warnings.append(f'topic {topic} is not in the bag; skipped')
            continue
        if not info.type_name or info.message_encoding not in ('cdr', ''):
            warnings.append(f'topic {topic} has no usable ROS 2 type '
                            f'({info.type_name or "no schema"}, {info.message_encoding}); skipped')
            continue
        try:
            classes[topic] = message_class(info.type_name)
        except GrassSimError as exc:
            warnings.append(f'topic {topic}: {exc}; skipped')
    return classes


class BagPlayer:
    """Publishes one bag on live topics; `run()` blocks until the end (or forever with loop)."""

    def __init__(self, bag: str | os.PathLike, *, rate: float = 1.0, loop: bool = False,
                 topics: Iterable[str] | None = None, clock_hz: float = 40.0,
                 context: Context | None = None, node_name: str = 'grass_sim_player') -> None:
        """Read the bag and create a node with one publisher per topic (and `/clock`).

        Args:
            bag: rosbag2 MCAP file or bag directory.
            rate: Playback speed factor (> 0): 2.0 plays twice as fast.
            loop: Start again at the end of the bag, until stopped.
            topics: Only these topics (default: every topic with an installed type).
            clock_hz: `/clock` messages per wall second; 0 publishes no clock.
            context: rclpy context, already initialised (default: the global one).
            node_name: Name of the player node.

        Raises:
            BagError: The bag is unreadable, or no message of a playable topic is in it.
            ParameterError: `rate` or `clock_hz` is out of range.
        """
        if not (rate > 0.0 and rate < float('inf')):
            raise ParameterError(f'--rate must be a finite number > 0, got {rate}')
        if not clock_hz >= 0.0:
            raise ParameterError(f'--clock-hz must be >= 0 Hz, got {clock_hz}')
        contents = open_bag(bag)
        self.warnings = list(contents.warnings)
        classes = _select(contents.topics, topics, self.warnings)
        self.messages: list[BagMessage] = [m for m in contents.messages if m.topic in classes]
        if not self.messages:
            raise BagError(f'{bag}: nothing to play: no readable messages on a topic with an '
                           f'installed type (topics: {", ".join(sorted(contents.topics))})')
        self.rate, self.loop, self.clock_hz = float(rate), bool(loop), float(clock_hz)
        self.start_ns = self.messages[0].log_time_ns
        self.end_ns = self.messages[-1].log_time_ns
        self.node = Node(node_name, context=context)
        self.publishers = {
            topic: self.node.create_publisher(cls, topic, publisher_qos(
                contents.topics[topic].qos_profiles))
            for topic, cls in classes.items()}
        self.clock_publisher = (self.node.create_publisher(Clock, CLOCK_TOPIC, CLOCK_QOS)
                                if self.clock_hz > 0.0 else None)
        self._context = self.node.context

    @property
    def duration_s(self) -> float:
        """Bag time from the first to the last played message [s]."""
        return (self.end_ns - self.start_ns) / 1e9

    def _publish_clock(self, bag_ns: int, report: PlayReport) -> None:
        if self.clock_publisher is None:
            return
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), 1_000_000_000)
        self.clock_publisher.publish(msg)
        report.clock_messages += 1

    def _running(self, stop: threading.Event | None) -> bool:
        return self._context.ok() and not (stop is not None and stop.is_set())

    def _wait_until(self, wall: float, stop: threading.Event | None) -> bool:
        """Sleep until monotonic time `wall`; False when stopped first."""
        while self._running(stop):
            left = wall - time.monotonic()
            if left <= 0.0:
                return True
            if stop is not None:
                stop.wait(min(left, _POLL_S))
            else:
                time.sleep(min(left, _POLL_S))
        return False

    def _play_pass(self, stop: threading.Event | None, report: PlayReport) -> bool:
        """One pass through the bag; False when stopped before its end."""
        w0 = time.monotonic()
        period = 1.0 / self.clock_hz if self.clock_hz > 0.0 else None
        next_clock = w0
        report.passes += 1
        for message in self.messages:
            due = w0 + (message.log_time_ns - self.start_ns) / 1e9 / self.rate
            while period is not None and next_clock <= due:
                if not self._wait_until(next_clock, stop):
                    return False
                now = time.monotonic()
                bag_ns = self.start_ns + int((now - w0) * self.rate * 1e9)
                self._publish_clock(min(bag_ns, message.log_time_ns), report)
                next_clock = max(next_clock + period, now - period)
            if not self._wait_until(due, stop):
                return False
            self.publishers[message.topic].publish(message.data)
            report.messages += 1
        self._publish_clock(self.end_ns, report)
        return True

    def run(self, stop: threading.Event | None = None, delay_s: float = 0.0) -> PlayReport:
        """Play (all passes); returns when done, on `stop`, or when the context shuts down.

        Args:
            stop: Set it (from another thread) to stop playback.
            delay_s: Wait this long before the first message, for discovery [s]; the clock
                holds the bag's start time meanwhile.
        """
        report = PlayReport(warnings=list(self.warnings))
        self._publish_clock(self.start_ns, report)
        if delay_s > 0.0 and not self._wait_until(time.monotonic() + delay_s, stop):
            report.interrupted = True
            return report
        t0 = time.monotonic()
        try:
            while True:
                if not self._play_pass(stop, report):
                    report.interrupted = True
                    break
                if not (self.loop and self._running(stop)):
                    break
        finally:
            report.wall_s = time.monotonic() - t0
        return report

    def destroy(self) -> None:
        """Destroy the node and its publishers."""
        self.node.destroy_node()


def run_play(bag: str | os.PathLike, *, rate: float = 1.0, loop: bool = False,
             topics: Iterable[str] | None = None, clock_hz: float = 40.0,
             delay_s: float = 0.5) -> int:
    """`grass-sim play`: init rclpy, play the bag, shut down; 0 also after Ctrl-C.

    Raises:
        GrassSimError: The bag cannot be played (the CLI prints it as one line, exit 2).
    """
    context = Context()
    rclpy.init(context=context)
    player = None
    try:
        player = BagPlayer(bag, rate=rate, loop=loop, topics=topics, clock_hz=clock_hz,
                           context=context)
        for line in player.warnings:
            print(f'grass-sim: warning: {line}', file=sys.stderr)
        print(f'grass-sim play: {len(player.messages)} messages on '
              f'{len(player.publishers)} topics, {player.duration_s:.2f} s of bag time at '
              f'rate {rate:g}{" (loop)" if loop else ""}; Ctrl-C stops', file=sys.stderr)
        report = player.run(delay_s=delay_s)
    except KeyboardInterrupt:
        report = None
    finally:
        if player is not None:
            player.destroy()
        context.try_shutdown()
    if report is not None:
        print(f'grass-sim play: published {report.messages} messages in {report.wall_s:.2f} s'
              f'{" (stopped)" if report.interrupted else ""}', file=sys.stderr)
    return 0
