# SPDX-License-Identifier: Apache-2.0
"""SessionRecorder: a grass_sim session (inputs, maps, markers, stats, clock) to one MCAP file.

The recording rules in one rclpy-free class that the node and the offline replay
share (`SessionWriter` does the rosbag2-compatible MCAP: profile `ros2`, `ros2msg` schemas,
`cdr`, QoS and type-hash channel metadata, zstd chunks, Statistics, summary):

* every input is written as received: raw CDR bytes under its own topic name, log time = the
  time the caller received it (the node: receive time, or sim time under `use_sim_time`; the
  replay: the original log time), publish time = its source time when known;
* outputs go under the node's topics (default node `/grass_sim`): `/grass_sim/trampling_map`
  (`nav_msgs/msg/OccupancyGrid`, offered latched like Nav2's map_server),
  `/grass_sim/damage_map` and `/grass_sim/track_age_map` (the same type and QoS, on the
  trampling map's grid),
  `/grass_sim/local_trampling_map` (the same type, offered reliable volatile keep-last 1,
  `qos.LOCAL_MAP`), `/grass_sim/markers`
  (`visualization_msgs/msg/MarkerArray`, optionally rate-limited in log time, or off),
  `/grass_sim/stats` (`std_msgs/msg/String`, one JSON object) and `/clock`
  (`rosgraph_msgs/msg/Clock`, only when the caller records it, i.e. under sim time);
* the parameters in effect at start, as the YAML text of a parameter file, are written twice
  on purpose: as one `std_msgs/msg/String` message on `/grass_sim/parameters` (offered
  transient local, so `ros2 bag play`, `ros2 topic echo`, rosbags and Foxglove's message panels
  all see it) and as an MCAP Metadata record `grass_sim.parameters` with key `yaml` (what
  `mcap info`-style tools and Foxglove's metadata panel show without reading messages).

Writes are incremental; the chunk in progress is closed at least every `chunk_interval_s`
(1 s by default) of wall time, so a killed process loses at most that much. `finish()` (or
leaving the `with` block) writes the summary; call it from the SIGINT/SIGTERM path.
All times are integer nanoseconds. Thread-safe.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
import json
import os
import struct
import threading
from typing import Any

from grass_sim.core.trampling_map import TramplingMap
from grass_sim.errors import GrassSimError
from grass_sim.io import cdr
from grass_sim.io.mcap_writer import DEFAULT_CHUNK_SIZE, SessionWriter
from grass_sim.io.qos import (
    LOCAL_MAP,
    make_profile,
    MAP_LATCHED,
    RELIABLE_VOLATILE,
    SENSOR_DATA,
)

OCCUPANCY_GRID = 'nav_msgs/msg/OccupancyGrid'
MARKER_ARRAY = 'visualization_msgs/msg/MarkerArray'
STRING = 'std_msgs/msg/String'
CLOCK = 'rosgraph_msgs/msg/Clock'
PARAMETERS_METADATA = 'grass_sim.parameters'
"""Name of the MCAP Metadata record holding the parameters YAML (key `yaml`)."""

MARKER_QOS = make_profile(depth=1, reliability='reliable', durability='volatile')
"""Offered QoS of the markers (the node's: reliable, volatile, keep last 1)."""
STATS_QOS = RELIABLE_VOLATILE(10)
"""Offered QoS of the stats."""
PARAMETERS_QOS = MAP_LATCHED
"""Offered QoS of the parameters message: keep last 1, reliable, transient local."""
CLOCK_QOS = make_profile(depth=1, reliability='best_effort', durability='volatile')
"""Offered QoS of `/clock` (rclcpp's ClockQoS, what `ros2 bag play --clock` offers)."""


@dataclass(frozen=True)
class RecorderTopics:
    """Topic names of the recorded outputs."""

    map: str = '/grass_sim/trampling_map'
    local_map: str = '/grass_sim/local_trampling_map'
    damage_map: str = '/grass_sim/damage_map'
    track_age_map: str = '/grass_sim/track_age_map'
    markers: str = '/grass_sim/markers'
    stats: str = '/grass_sim/stats'
    parameters: str = '/grass_sim/parameters'
    clock: str = '/clock'

    @classmethod
    def for_node(cls, node_name: str) -> 'RecorderTopics':
        """Topics of a node with this fully qualified name, e.g. `/ns/grass_sim` (`~/x`)."""
        base = '/' + node_name.strip('/')
        return cls(map=f'{base}/trampling_map', local_map=f'{base}/local_trampling_map',
                   damage_map=f'{base}/damage_map', track_age_map=f'{base}/track_age_map',
                   markers=f'{base}/markers',
                   stats=f'{base}/stats', parameters=f'{base}/parameters')


# -- CDR of the small messages ----------------------------------------------------------------


def string_bytes(text: str) -> bytes:
    """CDR bytes of a `std_msgs/msg/String` (little endian, as rmw_fastrtps writes it)."""
    data = text.encode('utf-8') + b'\x00'
    return cdr.ENCAPSULATION_CDR_LE + struct.pack('<I', len(data)) + data


def clock_bytes(time_ns: int) -> bytes:
    """CDR bytes of a `rosgraph_msgs/msg/Clock` holding `time_ns` [ns]."""
    sec, nanosec = divmod(int(time_ns), 1_000_000_000)
    return cdr.ENCAPSULATION_CDR_LE + struct.pack('<iI', sec, nanosec)


def occupancy_grid_bytes(grid: TramplingMap, stamp_ns: int, frame_id: str = 'map',
                         map_load_time_ns: int = 0) -> bytes:
    """CDR bytes of the `nav_msgs/msg/OccupancyGrid` of a trampling map.

    Args:
        grid: The map; cell (row, col) is `data[row * width + col]`, row index = y.
        stamp_ns: Header stamp [ns].
        frame_id: Header frame (the field frame).
        map_load_time_ns: `info.map_load_time` [ns], when the grid was last reset.
    """
    origin = cdr.PoseSpec((float(grid.origin[0]), float(grid.origin[1]), 0.0))
    return cdr.encode_occupancy_grid(
        cdr.HeaderSpec.from_nanoseconds(stamp_ns, frame_id), grid.data,
        resolution=grid.resolution, origin=origin,
        map_load_time=divmod(int(map_load_time_ns), 1_000_000_000))


# -- the recorder -----------------------------------------------------------------------------


class SessionRecorder:
    """Records one session into a rosbag2-compatible MCAP file (see the module docstring)."""

    def __init__(self, path: str | os.PathLike, *, topics: RecorderTopics | None = None,
                 marker_period_s: float | None = 0.0, chunk_interval_s: float | None = 1.0,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, fsync: bool = False) -> None:
        """Create (truncate) `path`; each output topic is registered when first written.

        Args:
            path: The `.mcap` file to write.
            topics: Output topic names; default the `/grass_sim` node's.
            marker_period_s: Least log-time spacing of recorded markers [s]; 0 records every
                call, None records none.
            chunk_interval_s: Close the chunk in progress after this much wall time [s];
                None closes chunks by size only (output then depends on the data alone).
            chunk_size: Close a chunk at this many uncompressed bytes.
            fsync: Also fsync at every chunk close.

        Raises:
            GrassSimError: The file cannot be created, or a period is negative.
        """
        if marker_period_s is not None and not marker_period_s >= 0.0:
            raise GrassSimError(f'marker_period_s must be >= 0 s or None, got {marker_period_s}')
        self.topics = topics or RecorderTopics()
        try:
            self._writer = SessionWriter(path, chunk_interval_s=chunk_interval_s,
                                         chunk_size=chunk_size, fsync=fsync)
        except OSError as exc:
            raise GrassSimError(f'{path}: cannot create the recording ({exc.strerror})') from None
        self._lock = threading.Lock()
        self._marker_period_ns = (None if marker_period_s is None
                                  else int(round(marker_period_s * 1e9)))
        self._last_marker_ns: int | None = None
        self._inputs: set[str] = set()
        self._outputs: set[str] = set()
        self.counts = {'inputs': 0, 'maps': 0, 'local_maps': 0, 'damage_maps': 0,
                       'track_age_maps': 0, 'markers': 0, 'stats': 0, 'clock': 0,
                       'parameters': 0}
        """Messages recorded per kind."""

    def _write(self, topic: str, type_name: str, qos_profile: dict, data: bytes,
               time_ns: int, kind: str) -> None:
        """Write an output message; its topic is registered on first use."""
        if topic not in self._outputs:
            self._writer.add_topic(topic, type_name, [qos_profile])
            self._outputs.add(topic)
        self._writer.write(topic, data, time_ns)
        self._count(kind)

    # -- properties ---------------------------------------------------------------------------

    @property
    def path(self):
        """The file being written (a `pathlib.Path`)."""
        return self._writer.path

    @property
    def writer(self) -> SessionWriter:
        """The underlying writer (for extra topics or attachments)."""
        return self._writer

    @property
    def finished(self) -> bool:
        """True once `finish()` has run."""
        return self._writer.finished

    # -- inputs -------------------------------------------------------------------------------

    def add_input(self, topic: str, type_name: str,
                  qos_profiles: Iterable[Mapping[str, Any]] = (SENSOR_DATA,)) -> None:
        """Register an input topic (once; repeated calls with the same type are no-ops).

        Args:
            topic: Resolved topic name, e.g. `/tank/pose`.
            type_name: `pkg/msg/Type`, e.g. `geometry_msgs/msg/PoseStamped`.
            qos_profiles: QoS offered by its publishers (what `ros2 bag play` will offer).
        """
        self._writer.add_topic(topic, type_name, qos_profiles)
        self._inputs.add(topic)

    def record_input(self, topic: str, data: bytes, log_time_ns: int,
                     publish_time_ns: int | None = None) -> None:
        """Write one input message as received (raw CDR).

        Args:
            topic: A topic registered with `add_input`.
            data: The serialized message, unchanged.
            log_time_ns: Receive time, or sim time under `use_sim_time` [ns].
            publish_time_ns: Source (publish) time [ns]; default the log time.
        """
        if topic not in self._inputs:
            raise GrassSimError(f'{self.path}: input topic {topic} was not added')
        self._writer.write(topic, data, log_time_ns, publish_time_ns)
        self._count('inputs')

    # -- outputs ------------------------------------------------------------------------------

    def _record_grid(self, topic: str, qos_profile: dict, kind: str,
                     grid: TramplingMap | bytes, time_ns: int, frame_id: str,
                     map_load_time_ns: int) -> None:
        """Write an OccupancyGrid: a `TramplingMap` (encoded here, stamped `time_ns`) or the
        CDR the node published (written as it is)."""
        data = grid if isinstance(grid, (bytes, bytearray, memoryview)) else \
            occupancy_grid_bytes(grid, time_ns, frame_id, map_load_time_ns)
        self._write(topic, OCCUPANCY_GRID, qos_profile, bytes(data), time_ns, kind)

    def record_map(self, grid: TramplingMap | bytes, time_ns: int, *, frame_id: str = 'map',
                   map_load_time_ns: int = 0) -> None:
        """Write the trampling map: a `TramplingMap` (encoded here, stamped `time_ns`) or the
        OccupancyGrid CDR the node published (written as it is)."""
        self._record_grid(self.topics.map, MAP_LATCHED, 'maps', grid, time_ns, frame_id,
                          map_load_time_ns)

    def record_local_map(self, grid: TramplingMap | bytes, time_ns: int, *,
                         frame_id: str = 'map', map_load_time_ns: int = 0) -> None:
        """Write the local (rolling) trampling map, as `record_map` does the global one."""
        self._record_grid(self.topics.local_map, LOCAL_MAP, 'local_maps', grid, time_ns,
                          frame_id, map_load_time_ns)

    def record_damage_map(self, grid: TramplingMap | bytes, time_ns: int, *,
                          frame_id: str = 'map', map_load_time_ns: int = 0) -> None:
        """Write the damage map (on the trampling map's grid, offered with its QoS), as
        `record_map` does the trampling map."""
        self._record_grid(self.topics.damage_map, MAP_LATCHED, 'damage_maps', grid, time_ns,
                          frame_id, map_load_time_ns)

    def record_track_age_map(self, grid: TramplingMap | bytes, time_ns: int, *,
                             frame_id: str = 'map', map_load_time_ns: int = 0) -> None:
        """Write the quantised track age map (`trampling_map.quantise_track_age`, on the
        trampling map's grid, offered with its QoS), as `record_map` does the trampling map."""
        self._record_grid(self.topics.track_age_map, MAP_LATCHED, 'track_age_maps', grid,
                          time_ns, frame_id, map_load_time_ns)

    def markers_due(self, time_ns: int) -> bool:
        """Whether a MarkerArray at `time_ns` would be recorded (lets callers skip building it)."""
        if self._marker_period_ns is None:
            return False
        with self._lock:
            last = self._last_marker_ns
        return last is None or time_ns < last or time_ns - last >= self._marker_period_ns

    def record_markers(self, data: bytes, time_ns: int) -> bool:
        """Write a MarkerArray (CDR) unless the rate limit or `marker_period_s=None` says no.

        A log time earlier than the last recorded one (a bag loop) restarts the rate limit.

        Returns:
            True when the message was written.
        """
        if not self.markers_due(time_ns):
            return False
        with self._lock:
            self._last_marker_ns = int(time_ns)
        self._write(self.topics.markers, MARKER_ARRAY, MARKER_QOS, bytes(data), time_ns,
                    'markers')
        return True

    def record_stats(self, stats: Mapping[str, Any] | str, time_ns: int) -> None:
        """Write the stats as `std_msgs/String`: a JSON text, or a mapping dumped as JSON."""
        text = stats if isinstance(stats, str) else json.dumps(stats, sort_keys=True)
        self._write(self.topics.stats, STRING, STATS_QOS, string_bytes(text), time_ns, 'stats')

    def record_clock(self, time_ns: int, log_time_ns: int | None = None) -> None:
        """Write one `/clock` message holding `time_ns` (log time: the same, by default)."""
        log = time_ns if log_time_ns is None else log_time_ns
        self._write(self.topics.clock, CLOCK, CLOCK_QOS, clock_bytes(time_ns), log, 'clock')

    def record_parameters(self, yaml_text: str, time_ns: int) -> None:
        """Write the parameters in effect (parameter-file YAML) as a message and a metadata
        record (see the module docstring)."""
        self._writer.add_metadata(PARAMETERS_METADATA, {'yaml': yaml_text})
        self._write(self.topics.parameters, STRING, PARAMETERS_QOS, string_bytes(yaml_text),
                    time_ns, 'parameters')

    # -- closing ------------------------------------------------------------------------------

    def close_chunk(self) -> None:
        """Close the chunk in progress now (e.g. before a risky operation)."""
        self._writer.close_chunk()

    def finish(self) -> None:
        """Write the summary and close the file (idempotent)."""
        self._writer.finish()

    def __enter__(self) -> 'SessionRecorder':
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.finish()

    def _count(self, kind: str) -> None:
        with self._lock:
            self.counts[kind] += 1
