"""Crash-safe, thread-safe MCAP session files that rosbag2 Jazzy and Foxglove can open.

What a rosbag2 Jazzy MCAP holds and `SessionWriter` writes (rosbag2_storage_mcap
`mcap_storage.cpp`; mcap `spec/registry.md`):

* header profile `ros2`; one schema per message type, named `pkg/msg/Type`, encoding `ros2msg`,
  data = `ros_types.message_definition`; one channel per topic with `message_encoding` `cdr`
  and metadata `offered_qos_profiles` (rosbag2 v9 YAML, see `qos`) and `topic_type_hash`
  (RIHS01); zstd chunks with message indexes, chunk indexes, Statistics and summary;
* at `finish()`, a Metadata record named `rosbag2` whose `serialized_metadata` is the bag
  metadata YAML (version 9) as rosbag2's `update_metadata` writes it: when that record is
  absent rosbag2 assumes the default metadata version for decoding the channels' QoS YAML.

Crash safety: the chunk in progress is closed (compressed, written, the file flushed) once it
has held messages for `chunk_interval_s` of wall time, checked on every write and by a small
daemon thread, so a killed process leaves a file that a streaming reader (see `bag_reader`)
reads up to its last complete chunk. Times are integer nanoseconds.
"""

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
import os
from pathlib import Path
import threading
import time
from typing import Any, BinaryIO

from mcap import __version__ as mcap_version
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
import yaml

from grass_sim import __version__ as grass_sim_version
from grass_sim.errors import GrassSimError
from grass_sim.io.qos import offered_qos_yaml, parse_offered_qos
from grass_sim.io.ros_types import message_definition, normalize_type_name, type_hash

LIBRARY = f'grass_sim/{grass_sim_version} mcap/{mcap_version}'
METADATA_VERSION = 9
DEFAULT_CHUNK_SIZE = 1024 * 1024


@dataclass
class _Topic:
    """One registered topic: its channel and what the bag metadata needs about it."""

    channel_id: int
    type_name: str
    qos_profiles: list[dict[str, Any]]
    type_hash: str
    message_count: int = 0
    sequence: int = 0


def bag_metadata(
        files: list[dict[str, Any]], topics: list[dict[str, Any]], *,
        ros_distro: str = 'jazzy') -> dict[str, Any]:
    """rosbag2 version-9 BagMetadata as a dict (the body of `rosbag2_bagfile_information`).

    Args:
        files: Per file: `path` (relative), `start_ns`, `end_ns`, `message_count`.
        topics: Per topic: `name`, `type`, `qos_profiles` (list of dicts), `type_hash`,
            `message_count`.
        ros_distro: Stored as `ros_distro`.

    Returns:
        A dict with rosbag2's keys in rosbag2's order (QoS profiles as a YAML list, v9).
    """
    counted = [f for f in files if f['message_count']]
    start = min((f['start_ns'] for f in counted), default=0)
    end = max((f['end_ns'] for f in counted), default=start)
    return {
        'version': METADATA_VERSION,
        'storage_identifier': 'mcap',
        'duration': {'nanoseconds': end - start},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': sum(f['message_count'] for f in files),
        'topics_with_message_count': [_topic_entry(t) for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [f['path'] for f in files],
        'files': [_file_entry(f) for f in files],
        'custom_data': None,
        'ros_distro': ros_distro,
    }


def _topic_entry(topic: Mapping[str, Any]) -> dict[str, Any]:
    return {
        'topic_metadata': {
            'name': topic['name'],
            'type': topic['type'],
            'serialization_format': 'cdr',
            'offered_qos_profiles': list(topic['qos_profiles']),
            'type_description_hash': topic['type_hash'],
        },
        'message_count': topic['message_count'],
    }


def _file_entry(info: Mapping[str, Any]) -> dict[str, Any]:
    start = info['start_ns'] if info['message_count'] else 0
    end = info['end_ns'] if info['message_count'] else 0
    return {
        'path': info['path'],
        'starting_time': {'nanoseconds_since_epoch': start},
        'duration': {'nanoseconds': end - start},
        'message_count': info['message_count'],
    }


def _dump_yaml(data: Any) -> str:
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=False)


class SessionWriter:
    """Writes one rosbag2-compatible `.mcap` file incrementally; safe to share between threads.

    Use as a context manager, or call `finish()`; until then the file has no summary but is
    readable by a streaming reader up to its last closed chunk.
    """

    def __init__(
            self, path: str | os.PathLike, *, chunk_interval_s: float | None = 1.0,
            chunk_size: int = DEFAULT_CHUNK_SIZE, fsync: bool = False,
            ros_distro: str = 'jazzy') -> None:
        """Create (truncate) `path` and write the MCAP header.

        Args:
            path: The `.mcap` file to write.
            chunk_interval_s: Close the chunk in progress once it is this many seconds of wall
                time old; None disables time-based closing (chunks close by size only, which
                makes output depend on the data alone, e.g. for committed fixtures).
            chunk_size: Close a chunk when its uncompressed records exceed this many bytes.
            fsync: Also `os.fsync` after closing each chunk (survives power loss, not only a
                killed process; costs a disk flush per chunk).
            ros_distro: Stored in the `rosbag2` metadata record.
        """
        if chunk_interval_s is not None and not chunk_interval_s > 0:
            raise GrassSimError(f'chunk_interval_s must be > 0 or None, got {chunk_interval_s}')
        self._path = Path(path)
        self._interval = chunk_interval_s
        self._fsync = fsync
        self._ros_distro = ros_distro
        self._lock = threading.RLock()
        self._file: BinaryIO = open(self._path, 'wb')
        self._writer = Writer(
            self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile='ros2', library=LIBRARY)
        self._file.flush()
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, _Topic] = {}
        self._times: list[int] = []  # [first, last] log time
        self._pending_since: float | None = None
        self._finished = False
        self._stop = threading.Event()
        self._thread = self._start_closer() if chunk_interval_s is not None else None

    # -- public API ---------------------------------------------------------------------------

    @property
    def path(self) -> Path:
        """The file being written."""
        return self._path

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        with self._lock:
            return sum(t.message_count for t in self._topics.values())

    @property
    def finished(self) -> bool:
        """True once `finish()` has run."""
        return self._finished

    def add_topic(self, topic: str, type_name: str, qos_profiles: Iterable[Mapping]) -> int:
        """Register `topic` (once; later calls with the same type return the same channel).

        Args:
            topic: Topic name, e.g. `/tank/pose`.
            type_name: `pkg/msg/Type`; its schema is registered once per type.
            qos_profiles: Offered QoS profiles (dicts, see `qos`), stored as channel metadata.

        Returns:
            The MCAP channel id.

        Raises:
            GrassSimError: Unknown type, the topic exists with another type, or finished.
        """
        type_name = normalize_type_name(type_name)
        with self._lock:
            self._check_open('add_topic')
            known = self._topics.get(topic)
            if known is not None:
                if known.type_name != type_name:
                    raise GrassSimError(
                        f'{self._path}: topic {topic} already has type {known.type_name}, '
                        f'not {type_name}')
                return known.channel_id
            return self._register_topic(topic, type_name, list(qos_profiles))

    def write(
            self, topic: str, data: bytes, log_time_ns: int,
            publish_time_ns: int | None = None) -> None:
        """Append one CDR message.

        Args:
            topic: A topic registered with `add_topic`.
            data: The serialized (CDR) message.
            log_time_ns: Receive/log time in nanoseconds (rosbag2's `recv_timestamp`).
            publish_time_ns: Publish time in nanoseconds; defaults to `log_time_ns`.

        Raises:
            GrassSimError: The topic is unknown, a time is negative, or the writer finished.
        """
        log_time = int(log_time_ns)
        publish_time = log_time if publish_time_ns is None else int(publish_time_ns)
        if log_time < 0 or publish_time < 0:
            raise GrassSimError(f'{self._path}: negative message time on {topic}')
        with self._lock:
            self._check_open('write')
            info = self._topics.get(topic)
            if info is None:
                raise GrassSimError(f'{self._path}: write to unregistered topic {topic}')
            self._writer.add_message(
                channel_id=info.channel_id, log_time=log_time, data=bytes(data),
                publish_time=publish_time, sequence=info.sequence)
            info.sequence = (info.sequence + 1) % 2**32
            info.message_count += 1
            self._note_time(log_time)
            self._close_chunk_if_due()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP Metadata record `name` with string keys and values."""
        record = {str(k): str(v) for k, v in data.items()}
        with self._lock:
            self._check_open('add_metadata')
            self._writer.add_metadata(name, record)

    def add_attachment(
            self, name: str, data: bytes, media_type: str, log_time_ns: int | None = None,
            create_time_ns: int | None = None) -> None:
        """Write an MCAP Attachment (e.g. the config used); times default to the wall clock."""
        now = time.time_ns()
        with self._lock:
            self._check_open('add_attachment')
            self._writer.add_attachment(
                create_time=now if create_time_ns is None else int(create_time_ns),
                log_time=now if log_time_ns is None else int(log_time_ns),
                name=name, media_type=media_type, data=bytes(data))

    def close_chunk(self) -> None:
        """Close the chunk in progress now (no-op without messages, or once finished)."""
        with self._lock:
            if not self._finished:
                self._end_chunk()

    def finish(self) -> None:
        """Write the `rosbag2` metadata, summary and footer, and close the file (idempotent)."""
        with self._lock:
            if self._finished:
                return
            self._finished = True
            self._stop.set()
            try:
                self._writer.add_metadata('rosbag2', {
                    'serialized_metadata': _dump_yaml(self._bag_metadata())})
                self._writer.finish()
                self._file.flush()
                if self._fsync:
                    os.fsync(self._file.fileno())
            finally:
                self._file.close()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)

    def __enter__(self) -> 'SessionWriter':
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.finish()

    # -- internals ----------------------------------------------------------------------------

    def _check_open(self, what: str) -> None:
        if self._finished:
            raise GrassSimError(f'{self._path}: {what} after finish(); the file is closed')

    def _register_topic(self, topic: str, type_name: str, qos_profiles: list) -> int:
        definition, hash_string = message_definition(type_name), type_hash(type_name)
        try:
            qos_text = offered_qos_yaml(qos_profiles)
        except (ValueError, TypeError, KeyError) as exc:
            raise GrassSimError(f'{self._path}: bad QoS profile for {topic}: {exc}') from None
        schema_id = self._schemas.get(type_name)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                type_name, 'ros2msg', definition.encode('utf-8'))
            self._schemas[type_name] = schema_id
        channel_id = self._writer.register_channel(
            topic, 'cdr', schema_id,
            {'offered_qos_profiles': qos_text, 'topic_type_hash': hash_string})
        self._topics[topic] = _Topic(
            channel_id, type_name, parse_offered_qos(qos_text), hash_string)
        return channel_id

    def _note_time(self, log_time: int) -> None:
        if not self._times:
            self._times = [log_time, log_time]
        else:
            self._times = [min(self._times[0], log_time), max(self._times[1], log_time)]
        if self._pending_since is None:
            self._pending_since = time.monotonic()

    def _close_chunk_if_due(self) -> None:
        if self._interval is None or self._pending_since is None:
            return
        if time.monotonic() - self._pending_since >= self._interval:
            self._end_chunk()

    def _end_chunk(self) -> None:
        """Compress and write the chunk in progress, its message indexes, and flush the file.

        mcap >= 1.2 has the public `Writer.flush()` for this; older releases only had the
        private `__finalize_chunk`, used here as a fallback (pinned by test_io_mcap).
        """
        if hasattr(self._writer, 'flush'):
            self._writer.flush()
        else:  # pragma: no cover - old mcap
            self._writer._Writer__finalize_chunk()  # noqa: SLF001
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._pending_since = None

    def _start_closer(self) -> threading.Thread:
        thread = threading.Thread(
            target=self._closer_loop, name=f'SessionWriter({self._path.name})', daemon=True)
        thread.start()
        return thread

    def _closer_loop(self) -> None:
        """Close chunks that have waited `chunk_interval_s`, even when no write comes."""
        poll = max(0.005, min(0.1, self._interval / 10.0))
        while not self._stop.wait(poll):
            with self._lock:
                if self._finished:
                    return
                self._close_chunk_if_due()

    def _bag_metadata(self) -> dict[str, Any]:
        count = sum(t.message_count for t in self._topics.values())
        start, end = self._times if self._times else (0, 0)
        files = [{'path': self._path.name, 'start_ns': start, 'end_ns': end,
                  'message_count': count}]
        topics = [{'name': name, 'type': t.type_name, 'qos_profiles': t.qos_profiles,
                   'type_hash': t.type_hash, 'message_count': t.message_count}
                  for name, t in self._topics.items()]
        return bag_metadata(files, topics, ros_distro=self._ros_distro)


def _file_summary(path: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """File entry and per-topic entries of one finished MCAP, from its summary section."""
    with open(path, 'rb') as stream:
        summary = make_reader(stream).get_summary()
    if summary is None or summary.statistics is None:
        raise GrassSimError(f'{path}: no summary/statistics (unfinished file?)')
    stats = summary.statistics
    info = {'path': path.name, 'start_ns': stats.message_start_time,
            'end_ns': stats.message_end_time, 'message_count': stats.message_count}
    topics = []
    for channel_id, channel in summary.channels.items():
        schema = summary.schemas.get(channel.schema_id)
        topics.append({
            'name': channel.topic,
            'type': schema.name if schema else '',
            'qos_profiles': parse_offered_qos(channel.metadata.get('offered_qos_profiles')),
            'type_hash': channel.metadata.get('topic_type_hash', ''),
            'message_count': stats.channel_message_counts.get(channel_id, 0),
        })
    return info, topics


def _merge_topics(per_file: list[list[dict[str, Any]]]) -> list[dict[str, Any]]:
    merged: dict[str, dict[str, Any]] = {}
    for topics in per_file:
        for topic in topics:
            if topic['name'] in merged:
                merged[topic['name']]['message_count'] += topic['message_count']
            else:
                merged[topic['name']] = dict(topic)
    return list(merged.values())


def write_metadata_yaml(
        bag_dir: str | os.PathLike, *, ros_distro: str = 'jazzy') -> Path:
    """Write `metadata.yaml` (rosbag2 version 9) for the finished `*.mcap` files in `bag_dir`.

    rosbag2 (and rosbags) open a bag *directory* only through this file; a single `.mcap`
    needs none. Files are listed in sorted name order; QoS profiles are a YAML list (v9).

    Args:
        bag_dir: Directory holding the `.mcap` files.
        ros_distro: Stored as `ros_distro`.

    Returns:
        The path of the written `metadata.yaml`.

    Raises:
        GrassSimError: No `.mcap` file, or one without a summary (not finished).
    """
    bag_dir = Path(bag_dir)
    paths = sorted(bag_dir.glob('*.mcap'))
    if not paths:
        raise GrassSimError(f'{bag_dir}: no .mcap files to describe')
    summaries = [_file_summary(p) for p in paths]
    metadata = bag_metadata(
        [s[0] for s in summaries], _merge_topics([s[1] for s in summaries]),
        ros_distro=ros_distro)
    target = bag_dir / 'metadata.yaml'
    target.write_text(_dump_yaml({'rosbag2_bagfile_information': metadata}), encoding='utf-8')
    return target
