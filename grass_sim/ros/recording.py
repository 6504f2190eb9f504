# SPDX-License-Identifier: Apache-2.0
"""The node's session recording: what goes into the MCAP file, logged when, on its own thread.

With `record.path` set, the session goes to a rosbag2-compatible MCAP file through
`grass_sim.io.recorder.SessionRecorder`: every vehicle input as received (raw bytes; log time
= receive time, or the node clock under `use_sim_time`), every published map (trampling,
local, damage, track age), markers
(`record.markers`, at most `record.marker_rate_hz`), stats, `/clock` under sim time and the
parameters in effect at start (parameter-file YAML). Nothing is recorded while the node
clock reads 0 (sim time before the first `/clock`). The node closes the file on shutdown;
chunks close at least once a second, so after `kill -9` the file is readable up to its last
complete chunk.
"""

from __future__ import annotations

from pathlib import Path
import queue
import struct
import threading
from typing import Any, Callable

from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from grass_sim.errors import GrassSimError
from grass_sim.io import qos as bag_qos
from grass_sim.io.recorder import RecorderTopics, SessionRecorder
from grass_sim.ros import params

RECORD_BACKLOG_BYTES = 512 * 1024 * 1024
"""Most bytes of messages waiting for the recording's writer thread; beyond, new ones drop."""

CLOCK_INPUT_QOS = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.BEST_EFFORT)
"""QoS of the recorder's own `/clock` subscription (accepts best-effort ClockQoS)."""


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


class NodeRecording:
    """The node's session recording: a `SessionRecorder` plus the node's rules.

    Log times are the node clock (ROS time, so sim time under `use_sim_time`), except that
    inputs under wall time are logged at their rmw receive time; nothing is written while the
    clock reads 0. The parameters in effect at start are written before the first message.
    The writes (and the chunk compression they trigger) happen on a writer thread of their
    own, in call order, so neither the executor nor the step waits for them. Thread-safe.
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

    def _grid(self, write: Callable[..., Any], data: bytes, stamp: int) -> None:
        if stamp > 0 and self.now() is not None:
            self._submit(stamp, write, data, stamp, size=len(data))

    def map(self, data: bytes, stamp: int) -> None:
        """Record a published OccupancyGrid (its CDR) stamped `stamp` [ns]."""
        self._grid(self.recorder.record_map, data, stamp)

    def local_map(self, data: bytes, stamp: int) -> None:
        """Record a published local OccupancyGrid (its CDR) stamped `stamp` [ns]."""
        self._grid(self.recorder.record_local_map, data, stamp)

    def damage_map(self, data: bytes, stamp: int) -> None:
        """Record a published damage map (OccupancyGrid CDR) stamped `stamp` [ns]."""
        self._grid(self.recorder.record_damage_map, data, stamp)

    def track_age_map(self, data: bytes, stamp: int) -> None:
        """Record a published track age map (OccupancyGrid CDR) stamped `stamp` [ns]."""
        self._grid(self.recorder.record_track_age_map, data, stamp)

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
