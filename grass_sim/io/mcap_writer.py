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

Write errors (disk full, I/O error): the first one stops the writing (no exception leaves
`write`, the closer thread or `finish`); one line goes to the `grass_sim.io.mcap_writer`
logger (and to `on_error`), every message not on disk by then, or written later, is counted in
`lost_messages`, and `finish()` cuts the file back to the end of its last complete chunk and
writes the summary and footer there. If even that fails the file stays readable by streaming
readers up to that chunk, and a second line says so (`recover_bag` makes it complete).
"""

from collections.abc import Callable, Iterable, Mapping
import logging
import os
from pathlib import Path
import threading
import time
from typing import BinaryIO

from mcap import __version__ as mcap_version
from mcap.writer import CompressionType, Writer

from grass_sim import __version__ as grass_sim_version
from grass_sim.errors import GrassSimError
from grass_sim.io.bag_metadata import (  # noqa: F401 - write_metadata_yaml re-exported
    dump_yaml,
    METADATA_VERSION,
    write_metadata_yaml,
)
from grass_sim.io.chunk_timer import ChunkTimer
from grass_sim.io.qos import offered_qos_yaml, parse_offered_qos
from grass_sim.io.ros_types import message_definition, normalize_type_name, type_hash
from grass_sim.io.session_ledger import SessionLedger, TopicEntry
from grass_sim.io.write_guard import drop_chunk_in_progress, finish_at_good_end, GuardedFile

_LOG = logging.getLogger(__name__)
LIBRARY = f'grass_sim/{grass_sim_version} mcap/{mcap_version}'
DEFAULT_CHUNK_SIZE = 1024 * 1024


class SessionWriter:
    """Writes one rosbag2-compatible `.mcap` file incrementally; safe to share between threads.

    Use as a context manager, or call `finish()`; until then the file has no summary but is
    readable by a streaming reader up to its last closed chunk.
    """

    def __init__(
            self, path: str | os.PathLike, *, chunk_interval_s: float | None = 1.0,
            chunk_size: int = DEFAULT_CHUNK_SIZE, fsync: bool = False,
            ros_distro: str = 'jazzy', on_error: Callable[[str], None] | None = None) -> None:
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
            on_error: Also called with the one-line message of a write error (and of a close
                that could not write the summary); it must not raise.

        Raises:
            OSError: The file cannot be created or its header written.
        """
        if chunk_interval_s is not None and not chunk_interval_s > 0:
            raise GrassSimError(f'chunk_interval_s must be > 0 or None, got {chunk_interval_s}')
        self._path = Path(path)
        self._fsync = fsync
        self._ros_distro = ros_distro
        self._on_error = on_error
        self._lock = threading.RLock()
        self._file = GuardedFile(_open_raw(self._path))
        self._writer = Writer(
            self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        try:
            self._writer.start(profile='ros2', library=LIBRARY)
        except OSError:
            self._file.close()
            raise
        self._file.commit()
        self._ledger = SessionLedger()
        self._error_text: str | None = None
        self._finished = False
        self._timer = ChunkTimer(chunk_interval_s, self._lock, self._close_chunk_if_due,
                                 f'SessionWriter({self._path.name})')
        self._timer.start()

    # -- public API ---------------------------------------------------------------------------

    @property
    def path(self) -> Path:
        """The file being written."""
        return self._path

    @property
    def message_count(self) -> int:
        """Messages written so far (after a write error: those on disk)."""
        with self._lock:
            if self._error_text is not None:
                return self._ledger.committed
            return self._ledger.handed

    @property
    def lost_messages(self) -> int:
        """Messages not in the file because of a write error (0 while all is well)."""
        with self._lock:
            return self._ledger.lost

    @property
    def write_error(self) -> str | None:
        """The one-line message of the first write error, or None."""
        return self._error_text

    @property
    def finished(self) -> bool:
        """True once `finish()` has run."""
        return self._finished

    def add_topic(self, topic: str, type_name: str, qos_profiles: Iterable[Mapping], *,
                  schema: tuple[str, str] | None = None, type_hash_rihs: str | None = None,
                  ) -> int:
        """Register `topic` (once; later calls with the same type return the same channel).

        Args:
            topic: Topic name, e.g. `/tank/pose`.
            type_name: `pkg/msg/Type`; its schema is registered once per type.
            qos_profiles: Offered QoS profiles (dicts, see `qos`), stored as channel metadata.
            schema: (encoding `ros2msg`/`ros2idl`, text) to store instead of the installed
                definition (e.g. the schema of a bag being copied); used for the type's first
                topic only.
            type_hash_rihs: `topic_type_hash` to store instead of the installed one.

        Returns:
            The MCAP channel id.

        Raises:
            GrassSimError: Unknown type, the topic exists with another type, or finished.
        """
        type_name = normalize_type_name(type_name)
        with self._lock:
            self._check_open('add_topic')
            known = self._ledger.topics.get(topic)
            if known is not None:
                if known.type_name != type_name:
                    raise GrassSimError(
                        f'{self._path}: topic {topic} already has type {known.type_name}, '
                        f'not {type_name}')
                return known.channel_id
            return self._register_topic(topic, type_name, list(qos_profiles), schema,
                                        type_hash_rihs)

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
            info = self._ledger.topics.get(topic)
            if info is None:
                raise GrassSimError(f'{self._path}: write to unregistered topic {topic}')
            if self._error_text is not None:
                self._ledger.lost += 1
                return
            info.sequence = (info.sequence + 1) % 2**32
            info.message_count += 1
            info.pending += 1
            self._ledger.note_time(log_time)
            self._timer.note_message()
            before = self._file.tell()
            try:
                self._writer.add_message(
                    channel_id=info.channel_id, log_time=log_time, data=bytes(data),
                    publish_time=publish_time, sequence=(info.sequence - 1) % 2**32)
            except OSError as exc:
                self._fail('writing a chunk', exc)
                return
            if self._file.tell() != before:  # the chunk filled up and was written
                self._commit()
            self._close_chunk_if_due()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP Metadata record `name` with string keys and values."""
        record = {str(k): str(v) for k, v in data.items()}
        with self._lock:
            self._check_open('add_metadata')
            if self._error_text is None:
                try:
                    self._writer.add_metadata(name, record)
                    self._file.commit()
                except OSError as exc:
                    self._fail(f'writing metadata {name!r}', exc)

    def add_attachment(
            self, name: str, data: bytes, media_type: str, log_time_ns: int | None = None,
            create_time_ns: int | None = None) -> None:
        """Write an MCAP Attachment (e.g. the config used); times default to the wall clock."""
        now = time.time_ns()
        with self._lock:
            self._check_open('add_attachment')
            if self._error_text is not None:
                return
            try:
                self._writer.add_attachment(
                    create_time=now if create_time_ns is None else int(create_time_ns),
                    log_time=now if log_time_ns is None else int(log_time_ns),
                    name=name, media_type=media_type, data=bytes(data))
                self._file.commit()
            except OSError as exc:
                self._fail(f'writing attachment {name!r}', exc)

    def close_chunk(self) -> None:
        """Close the chunk in progress now (no-op without messages, or once finished)."""
        with self._lock:
            if not self._finished:
                self._end_chunk()

    def finish(self) -> None:
        """Write the `rosbag2` metadata, summary and footer, and close the file (idempotent).

        Never raises for a write error: see the module docstring.
        """
        with self._lock:
            if self._finished:
                return
            self._finished = True
            self._timer.stop()
            try:
                if self._error_text is None:
                    self._finish_file()
                if self._error_text is not None:
                    self._finish_after_error()
            finally:
                self._close_quietly()
        self._timer.join()

    def __enter__(self) -> 'SessionWriter':
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.finish()

    # -- internals ----------------------------------------------------------------------------

    def _finish_file(self) -> None:
        """The `rosbag2` record (counting the chunk in progress), last chunk, summary, footer.

        Nothing here is committed: if any of it fails, `_finish_after_error` cuts the file
        back to before the record and writes it again with the counts of what is on disk.
        """
        try:
            self._writer.add_metadata('rosbag2', self._rosbag2_record(pending=True))
            self._writer.finish()
            if self._fsync:
                os.fsync(self._file.fileno())
        except OSError as exc:
            self._fail('writing the summary', exc)

    def _finish_after_error(self) -> None:
        """Cut the file back to its last complete record and write summary and footer there."""
        end = self._file.good_end
        try:
            finish_at_good_end(self._writer, self._file, self._ledger.statistics(),
                               {'rosbag2': self._rosbag2_record()}, self._fsync)
            _LOG.info('%s: closed after the write error with summary and footer; %d messages '
                      'kept, %d lost', self._path, self.message_count, self._ledger.lost)
        except OSError as exc:
            self._report(
                f'{self._path}: no summary could be written ({exc.strerror or exc}); the file '
                f'is readable by streaming readers up to its last complete chunk (byte {end}); '
                '`grass-sim recover` makes it complete')

    def _fail(self, what: str, exc: OSError) -> None:
        """The first write error: stop writing, count what is lost, log one line."""
        if self._error_text is not None:
            return
        pending = self._ledger.drop_pending()
        self._timer.clear()
        drop_chunk_in_progress(self._writer)
        self._error_text = (
            f'{self._path}: {what} failed ({exc.strerror or exc}); recording stopped, '
            f'{pending} messages not yet on disk are lost and later ones will be; the file '
            f'keeps its first {self._file.good_end} bytes')
        self._report(self._error_text)

    def _report(self, text: str) -> None:
        _LOG.error(text)
        if self._on_error is not None:
            self._on_error(text)

    def _close_quietly(self) -> None:
        try:
            self._file.close()
        except OSError as exc:
            self._report(f'{self._path}: closing the file failed ({exc.strerror or exc})')

    def _commit(self) -> None:
        """The chunk in progress is on disk: its messages count as kept."""
        self._file.commit()
        self._ledger.commit()

    def _check_open(self, what: str) -> None:
        if self._finished:
            raise GrassSimError(f'{self._path}: {what} after finish(); the file is closed')

    def _register_topic(self, topic: str, type_name: str, qos_profiles: list,
                        schema: tuple[str, str] | None, hash_string: str | None) -> int:
        encoding, definition = schema or ('ros2msg', message_definition(type_name))
        if encoding not in ('ros2msg', 'ros2idl'):
            raise GrassSimError(f'{self._path}: schema encoding {encoding!r} of {type_name} '
                                'is not ros2msg or ros2idl')
        if hash_string is None:
            hash_string = type_hash(type_name)
        try:
            qos_text = offered_qos_yaml(qos_profiles)
        except (ValueError, TypeError, KeyError) as exc:
            raise GrassSimError(f'{self._path}: bad QoS profile for {topic}: {exc}') from None
        schemas, topics = self._ledger.schemas, self._ledger.topics
        schema_id = schemas.get(type_name)
        if schema_id is None:
            schema_id = len(schemas) + 1  # the mcap writer's numbering
            try:
                self._writer.register_schema(type_name, encoding, definition.encode('utf-8'))
            except OSError as exc:  # a full chunk was written: the schema is registered
                self._fail('writing a chunk', exc)
            schemas[type_name] = schema_id
        channel_id = len(topics) + 1
        try:
            self._writer.register_channel(
                topic, 'cdr', schema_id,
                {'offered_qos_profiles': qos_text, 'topic_type_hash': hash_string})
        except OSError as exc:
            self._fail('writing a chunk', exc)
        topics[topic] = TopicEntry(
            channel_id, type_name, parse_offered_qos(qos_text), hash_string)
        return channel_id

    def _close_chunk_if_due(self) -> None:
        if self._timer.due():
            self._end_chunk()

    def _end_chunk(self) -> None:
        """Compress and write the chunk in progress and its message indexes (and fsync).

        mcap >= 1.2 has the public `Writer.flush()` for this; older releases only had the
        private `__finalize_chunk`, used here as a fallback (pinned by test_io_mcap). A write
        error is handled by `_fail`, not raised.
        """
        if self._error_text is not None:
            return
        try:
            if hasattr(self._writer, 'flush'):
                self._writer.flush()
            else:  # pragma: no cover - old mcap
                self._writer._Writer__finalize_chunk()  # noqa: SLF001
            if self._fsync:
                os.fsync(self._file.fileno())
        except OSError as exc:
            self._fail('writing a chunk', exc)
            return
        self._commit()
        self._timer.clear()

    def _rosbag2_record(self, pending: bool = False) -> dict[str, str]:
        """The `rosbag2` Metadata record: the bag metadata YAML of the messages on disk (and,
        if `pending`, of the chunk in progress)."""
        metadata = self._ledger.bag_metadata(self._path.name, self._ros_distro, pending)
        return {'serialized_metadata': dump_yaml(metadata)}


def _open_raw(path: Path) -> BinaryIO:
    """The unbuffered output file (tests replace this to simulate a full disk)."""
    return open(path, 'wb', buffering=0)
