# SPDX-License-Identifier: Apache-2.0
"""The node's outputs: the trampling map, the markers and the stats, published and recorded.

* `~/trampling_map` (`nav_msgs/OccupancyGrid`, MAP_QOS) encoded as CDR bytes and published
  raw, in version order: a map older than the last one published is dropped.
* `~/local_trampling_map` (`nav_msgs/OccupancyGrid`, LOCAL_MAP_QOS): the rolling window
  around one vehicle, encoded and published the same way.
* `~/damage_map` and `~/track_age_map` (`nav_msgs/OccupancyGrid`, MAP_QOS, the trampling map's
  grid and frame): percent damaged (0..100, -1 no grass) and whole hours since the last
  contact (0..100, 100 = 100 h or more, -1 never touched or no grass;
  `grass_sim.core.trampling_map.quantise_track_age`).
* `~/markers` (`visualization_msgs/MarkerArray`, MARKER_QOS) encoded from `cdr.MarkerSpec`s
  and published raw: marker tiles, changed ones only between full refreshes
  (`grass_sim.ros.marker_tiles`); the recording gets a delta stream of its own.
* `~/stats` (`std_msgs/String`, STATS_QOS): one JSON object with sorted keys.

With a `NodeRecording`, each published message is recorded too; a failing recording call is
counted and logged, never raised. Headers are stamped with the node clock [ns] in the map
frame `frame_id`.
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any, Callable

from nav_msgs.msg import OccupancyGrid
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from grass_sim.errors import GrassSimError
from grass_sim.io import cdr
from grass_sim.ros.recording import NodeRecording
from grass_sim.ros.stats import NodeCounters

MAP_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
"""Trampling map QoS, as Nav2's map_server: late subscribers get the last map."""

LOCAL_MAP_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                           reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.VOLATILE)
"""Local (rolling) map QoS (`grass_sim.io.qos.LOCAL_MAP`): reliable, as Nav2's StaticLayer
subscribes; volatile, since an old window is of no use to a rolling costmap (it matches the
StaticLayer's subscription with `map_subscribe_transient_local: false`)."""

MARKER_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
"""MarkerArray QoS: reliable, volatile, one message of history (they are large)."""

STATS_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
"""Stats QoS."""


class NodeOutputs:
    """The node's publishers, with the map's version order, the counters and the recording.

    Thread-safe for the map (its own lock); the markers and stats are published by one thread
    at a time (the node's output worker).
    """

    def __init__(self, node: Node, frame_id: Callable[[], str], counts: NodeCounters,
                 recording: NodeRecording | None) -> None:
        """Create `~/trampling_map`, `~/local_trampling_map`, `~/damage_map`,
        `~/track_age_map`, `~/markers` and `~/stats` on `node`.

        Args:
            node: The node publishing (its clock stamps the headers [ns]).
            frame_id: The map frame the headers name, as currently set.
            counts: The node's counters (maps, markers, record errors).
            recording: The session recording, None when not recording.
        """
        self._node, self._frame_id, self._counts = node, frame_id, counts
        self.recording = recording
        self.map_pub = node.create_publisher(OccupancyGrid, '~/trampling_map', MAP_QOS)
        self.local_map_pub = node.create_publisher(OccupancyGrid, '~/local_trampling_map',
                                                   LOCAL_MAP_QOS)
        self.damage_map_pub = node.create_publisher(OccupancyGrid, '~/damage_map', MAP_QOS)
        self.track_age_map_pub = node.create_publisher(OccupancyGrid, '~/track_age_map',
                                                       MAP_QOS)
        self.marker_pub = node.create_publisher(MarkerArray, '~/markers', MARKER_QOS)
        self.stats_pub = node.create_publisher(String, '~/stats', STATS_QOS)
        self._map_lock = threading.Lock()
        self._map_version_published: int | None = None
        self.map_load_ns = self._now()
        """The maps' `map_load_time` [ns]: the start, or the last reset of the grass."""
        self.marker_bytes = 0
        """Serialized bytes of every MarkerArray published on `~/markers` so far."""

    def _now(self) -> int:
        return self._node.get_clock().now().nanoseconds

    def header(self) -> cdr.HeaderSpec:
        """A header stamped now (node clock) in the map frame."""
        return cdr.HeaderSpec.from_nanoseconds(self._now(), self._frame_id())

    def map_loaded(self) -> None:
        """The grass was reset: the maps' `map_load_time` is now."""
        self.map_load_ns = self._now()

    def publish_map(self, grid: Any, if_changed: bool = False) -> int | None:
        """Publish (and record) the trampling map as raw OccupancyGrid CDR.

        Maps go out in version order: one older than the last published is dropped.

        Args:
            grid: The map (a `TramplingMap`) to publish.
            if_changed: Publish only if the map's version differs from the last one published.

        Returns:
            The header stamp [ns] of the published map, or None when none was published.
        """
        with self._map_lock:
            last = self._map_version_published
            if last is not None and (grid.version < last or (if_changed and grid.version == last)):
                return None
            self._map_version_published = grid.version
            stamp = self._now()
            data = self._grid_bytes(grid, stamp)
            self.map_pub.publish(data)
            self._counts.maps_published += 1
            if self.recording is not None:
                self.record(self.recording.map, data, stamp)
        return stamp

    def publish_local_map(self, grid: Any) -> int:
        """Publish (and record) the local trampling map (a `TramplingMap`) as raw
        OccupancyGrid CDR; returns its header stamp [ns]."""
        with self._map_lock:
            stamp = self._now()
            self._publish_grid(self.local_map_pub, 'local_map', grid, stamp)
        return stamp

    def publish_slow_maps(self, damage: Any, track_age: Any) -> int:
        """Publish (and record) the damage and the quantised track age maps (each a
        `TramplingMap` on the trampling map's grid, `trampling_map.slow_maps_on`) as raw
        OccupancyGrid CDR, both stamped now; returns that stamp [ns]."""
        with self._map_lock:
            stamp = self._now()
            self._publish_grid(self.damage_map_pub, 'damage_map', damage, stamp)
            self._publish_grid(self.track_age_map_pub, 'track_age_map', track_age, stamp)
            self._counts.slow_maps_published += 1
        return stamp

    def _publish_grid(self, pub: Any, record: str, grid: Any, stamp: int) -> None:
        """Encode `grid` stamped `stamp` [ns], publish it on `pub`, record it with the
        recording's method `record` (caller holds the map lock)."""
        data = self._grid_bytes(grid, stamp)
        pub.publish(data)
        if self.recording is not None:
            self.record(getattr(self.recording, record), data, stamp)

    def _grid_bytes(self, grid: Any, stamp: int) -> bytes:
        origin = cdr.PoseSpec((float(grid.origin[0]), float(grid.origin[1]), 0.0))
        return cdr.encode_occupancy_grid(
            cdr.HeaderSpec.from_nanoseconds(stamp, self._frame_id()), grid.data,
            resolution=grid.resolution, origin=origin,
            map_load_time=divmod(self.map_load_ns, 1_000_000_000))

    def publish_markers(self, build: Callable[[bool], list[list[cdr.MarkerSpec]]]) -> bool:
        """Build the markers with `build(record)`, encode them as MarkerArray CDR with numpy,
        publish them raw and maybe record them; `marker_ms` [ms] times all of it.

        `build(record)` returns the live topic's markers first and, when `record` is true (a
        recording wants a MarkerArray now), the recording's second (the marker tiles keep
        one delta stream per viewer, `grass_sim.ros.marker_tiles`). `marker_bytes` counts
        the serialized bytes published on `~/markers`.

        Returns:
            Whether the recording's markers were queued (False when none were asked for, or
            the recording refused them: its stream must then start again with a full one).
        """
        t0 = time.perf_counter()
        record = self.recording is not None and self.recording.markers_due()
        built = build(record)
        specs = built[0]
        data = cdr.encode_marker_array(specs)
        self.marker_pub.publish(data)
        self.marker_bytes += len(data)
        self._counts.marker_ms = (time.perf_counter() - t0) * 1e3
        self._counts.marker_points = sum(len(s.points) for s in specs)
        self._counts.markers_published += 1
        if record and len(built) > 1:
            return bool(self.record(self.recording.markers,
                                    cdr.encode_marker_array(built[1])))
        return False

    def publish_stats(self, stats: dict[str, Any]) -> None:
        """Publish (and record) the stats object as JSON with sorted keys."""
        text = json.dumps(stats, sort_keys=True)
        self.stats_pub.publish(String(data=text))
        if self.recording is not None:
            self.record(self.recording.stats, text)

    def record(self, write: Callable[..., Any], *args: Any) -> Any:
        """Call a recording method and return its result; an error (disk full, file closed)
        is logged, not raised (then None is returned)."""
        try:
            return write(*args)
        except (GrassSimError, OSError, ValueError) as exc:
            self._counts.record_errors += 1
            self._node.get_logger().error(f'recording: {exc}', throttle_duration_sec=5.0)
            return None


def finish_recording(recording: NodeRecording | None, logger: Any) -> None:
    """Close a recording not closed yet and log how many messages it holds (or why it could
    not be closed)."""
    if recording is None or recording.recorder.finished:
        return
    try:
        recording.finish()
        counts = recording.recorder.counts
        logger.info(f'recorded {sum(counts.values())} messages to {recording.path}')
    except (GrassSimError, OSError) as exc:
        logger.error(f'recording: cannot close {recording.path}: {exc}')
