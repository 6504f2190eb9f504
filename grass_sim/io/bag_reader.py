"""Read any rosbag2 MCAP (file or bag directory) robustly, and turn pose topics into tracks.

No rclpy: records are read with `mcap`'s record classes and CDR is decoded with
`mcap_ros2.decoder.DecoderFactory` from the schema text stored in the bag (falling back to the
installed `.msg` files when a bag lacks a usable schema).

The file is read front to back, one record at a time, instead of through the summary: a
killed writer leaves no summary, and a seeking reader gives up on such a file. What happens
with damaged input (each case adds one line naming the file to `BagContents.warnings`):

* missing, empty or non-MCAP file (bad magic): `BagError`;
* truncated file: every message of every complete chunk before the cut is used;
* a chunk whose CRC fails or whose records do not parse: it is salvaged record by record
  (`salvage`): every plausible record is kept, damaged stretches are skipped and counted
  (`skipped_records`), and a chunk read despite its CRC counts in `salvaged_chunks`, its
  messages listed in `salvaged_messages` (their bytes may differ; CDR decoding of pose
  messages drops what does not decode); a chunk that does not decompress is skipped;
* a record whose length runs past the end of the file (cut, or a flipped length byte):
  reading stops there; if the file still ends in a valid footer, the chunk index in its
  summary is used to pick up the chunks after the damage;
* fewer messages than the summary's Statistics count: reported.

Messages come out in log-time order (stable for equal times). Times are integer nanoseconds.
"""

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
import io
import os
from pathlib import Path
import struct
from typing import Any, BinaryIO, NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    ChunkIndex,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
    Statistics,
)
from mcap.stream_reader import breakup_chunk
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import yaml

from grass_sim.errors import BagError, GrassSimError
from grass_sim.io.qos import parse_offered_qos
from grass_sim.io.ros_types import message_definition, normalize_type_name
from grass_sim.io.salvage import salvage_chunk

MAGIC = b'\x89MCAP0\r\n'
POSE_STAMPED = 'geometry_msgs/msg/PoseStamped'
ODOMETRY = 'nav_msgs/msg/Odometry'
POSE_TYPES = (POSE_STAMPED, ODOMETRY)
_FRAME_HEAD = 9  # opcode (1 byte) + record length (8 bytes)
_FOOTER_SIZE = _FRAME_HEAD + 20
_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)


class BagMessage(NamedTuple):
    """One message as stored: raw CDR plus its topic, type and times (ns)."""

    topic: str
    type_name: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes


@dataclass
class TopicInfo:
    """What the bag says about one topic."""

    topic: str
    type_name: str
    message_encoding: str
    qos_profiles: list[dict[str, Any]]
    type_hash: str
    message_count: int = 0


@dataclass
class BagContents:
    """Everything readable in a bag; `warnings` lists what could not be read, one line each."""

    path: Path
    files: list[Path]
    profile: str
    library: str
    topics: dict[str, TopicInfo]
    messages: list[BagMessage]
    schemas: dict[str, tuple[str, str]]  # type name -> (schema encoding, schema text)
    metadata: dict[str, dict[str, str]]
    attachments: list[tuple[str, str, bytes]]  # (name, media type, data)
    warnings: list[str]
    complete: bool  # every file ended in a footer and nothing was skipped
    expected_message_count: int | None  # from Statistics, when a summary was read
    salvaged_chunks: int = 0  # chunks read despite a failed CRC (their messages may differ)
    skipped_records: int = 0  # damaged stretches skipped inside chunks (a record or a few)
    salvaged_messages: list[BagMessage] = field(default_factory=list)
    """The messages (also in `messages`) from chunks whose CRC failed: bytes may differ."""


@dataclass
class PoseTrack:
    """The poses of one PoseStamped or Odometry topic, in log-time order.

    Attributes:
        t_ns: (K,) int64 header stamp in ns, or the log time where the stamp is zero.
        log_time_ns: (K,) int64 log (receive) time in ns.
        position: (K, 3) float64 metres in `frame_id`.
        orientation: (K, 4) float64 unit quaternions, x y z w.
        velocity: (K, 3) float64 m/s in `frame_id` (Odometry twist.linear, given in
            `child_frame_id`, rotated by the pose orientation), or None for PoseStamped.
    """

    topic: str
    type_name: str
    frame_id: str
    child_frame_id: str
    t_ns: np.ndarray
    log_time_ns: np.ndarray
    position: np.ndarray
    orientation: np.ndarray
    velocity: np.ndarray | None

    def __len__(self) -> int:
        """Number of poses K."""
        return int(self.t_ns.shape[0])


@dataclass
class _Scan:
    """Records collected from one file while reading it front to back."""

    path: Path
    size: int
    warnings: list[str]
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    raw: list[Message] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[tuple[str, str, bytes]] = field(default_factory=list)
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    statistics: Statistics | None = None
    footer: Footer | None = None
    data_end_seen: bool = False
    stop_offset: int | None = None
    chunk_offsets: set[int] = field(default_factory=set)  # chunks tried, good or bad
    chunks_read: int = 0
    damaged: bool = False
    salvaged_chunks: int = 0  # chunks read despite a CRC mismatch
    skipped_records: int = 0  # damaged stretches skipped inside chunks
    suspect: set[int] = field(default_factory=set)  # id() of messages from salvaged chunks
    weak_schemas: dict[int, Schema] = field(default_factory=dict)  # from CRC-failed chunks
    weak_channels: dict[int, Channel] = field(default_factory=dict)  # (an intact copy wins)

    def note(self, text: str) -> None:
        """Record a one-line warning naming the file."""
        self.warnings.append(f'{self.path}: {_one_line(text)}')

    def warn(self, text: str) -> None:
        """Record a warning about damage (the bag is then not `complete`)."""
        self.note(text)
        self.damaged = True


def _one_line(text: object) -> str:
    return ' '.join(str(text).split())


# -- opening files --------------------------------------------------------------------------


def _check_file(path: Path) -> int:
    """Size of `path` after checking that it is a non-empty MCAP file; else `BagError`."""
    if not path.exists():
        raise BagError(f'{path}: no such file')
    if not path.is_file():
        raise BagError(f'{path}: not a regular file')
    size = path.stat().st_size
    if size == 0:
        raise BagError(f'{path}: empty file (0 bytes), not an MCAP bag')
    with open(path, 'rb') as stream:
        magic = stream.read(len(MAGIC))
    if magic != MAGIC:
        raise BagError(f'{path}: not an MCAP file (bad magic bytes {magic[:8]!r})')
    return size


def _bag_files(directory: Path, warnings: list[str]) -> list[Path]:
    """The `.mcap` files of a bag directory: `metadata.yaml` order, else sorted by name."""
    listed: list[Path] = []
    meta = directory / 'metadata.yaml'
    if meta.is_file():
        try:
            info = yaml.safe_load(meta.read_text(encoding='utf-8'))
            names = info['rosbag2_bagfile_information']['relative_file_paths']
            listed = [directory / Path(str(n)).name for n in names]
        except (OSError, yaml.YAMLError, KeyError, TypeError) as exc:
            warnings.append(f'{meta}: unreadable ({_one_line(exc)}); using *.mcap files')
    missing = [p for p in listed if not p.is_file()]
    for path in missing:
        warnings.append(f'{directory}: {path.name} is listed in metadata.yaml but missing')
    files = [p for p in listed if p.is_file()] or sorted(directory.glob('*.mcap'))
    if not files:
        raise BagError(f'{directory}: bag directory without .mcap files')
    return files


# -- reading records ------------------------------------------------------------------------


def _frames(stream: BinaryIO, scan: _Scan, start: int, end: int) -> Iterator[tuple]:
    """(offset, opcode, body) of each record from `start` to `end`; stops at damage or footer."""
    offset = start
    stream.seek(start)
    while offset < end:
        head = stream.read(_FRAME_HEAD)
        if len(head) < _FRAME_HEAD:
            scan.stop_offset = offset
            return
        opcode, length = struct.unpack('<BQ', head)
        if length > end - offset - _FRAME_HEAD:
            scan.stop_offset = offset
            return
        yield offset, opcode, stream.read(length)
        offset += _FRAME_HEAD + length
        if opcode == Opcode.FOOTER and offset >= end - len(MAGIC):
            return  # the footer that ends the file (one elsewhere is damage: read on)
    scan.stop_offset = offset


def _body(data: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(data))


def _handle_record(scan: _Scan, offset: int, opcode: int, body: bytes) -> None:
    """Parse one top-level record into `scan`; a record that does not parse is skipped."""
    try:
        _dispatch(scan, offset, opcode, body)
    except Exception as exc:  # noqa: BLE001 - any parse failure means "skip this record"
        name = Opcode(opcode).name if opcode in _KNOWN_OPCODES else f'0x{opcode:02x}'
        scan.warn(f'{name} record at byte {offset} does not parse ({exc}); skipped')


def _dispatch(scan: _Scan, offset: int, opcode: int, body: bytes) -> None:
    if opcode == Opcode.CHUNK:
        scan.chunk_offsets.add(offset)
        _handle_chunk(scan, offset, Chunk.read(_body(body)))
    elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
        _add_inner(scan, _inner_record(opcode, body))
    elif opcode == Opcode.HEADER:
        scan.header = scan.header or Header.read(_body(body))  # the first one is the file's
    elif opcode == Opcode.METADATA:
        record = Metadata.read(_body(body))
        scan.metadata[record.name] = dict(record.metadata)
    elif opcode == Opcode.ATTACHMENT:
        record = Attachment.read(_body(body))
        scan.attachments.append((record.name, record.media_type, bytes(record.data)))
    else:
        _dispatch_summary(scan, offset, opcode, body)


def _dispatch_summary(scan: _Scan, offset: int, opcode: int, body: bytes) -> None:
    if opcode == Opcode.CHUNK_INDEX:
        scan.chunk_indexes.append(ChunkIndex.read(_body(body)))
    elif opcode == Opcode.STATISTICS:
        scan.statistics = Statistics.read(_body(body))
    elif opcode == Opcode.DATA_END:
        scan.data_end_seen = True
    elif opcode == Opcode.FOOTER:
        scan.footer = Footer.read(_body(body))
    elif opcode not in _KNOWN_OPCODES and opcode < 0x80:
        scan.warn(f'unknown record opcode 0x{opcode:02x} at byte {offset}; skipped')


def _inner_record(opcode: int, body: bytes) -> Schema | Channel | Message:
    if opcode == Opcode.SCHEMA:
        return Schema.read(_body(body))
    if opcode == Opcode.CHANNEL:
        return Channel.read(_body(body))
    return Message.read(_body(body), len(body))


def _add_inner(scan: _Scan, record: object) -> None:
    """Keep a schema, channel or message record.

    The first record of an id wins: ids are unique per file and the summary's repeated
    copies come last, so damage there cannot replace a good record.
    """
    if isinstance(record, Schema):
        scan.schemas.setdefault(record.id, record)
    elif isinstance(record, Channel):
        scan.channels.setdefault(record.id, record)
    elif isinstance(record, Message):
        scan.raw.append(record)


def _handle_chunk(scan: _Scan, offset: int, chunk: Chunk) -> None:
    """Add a chunk's records; a damaged chunk is salvaged record by record (`salvage`)."""
    try:
        records = breakup_chunk(chunk, validate_crc=True)
    except Exception:  # noqa: BLE001 - CRC, zstd/lz4 or struct errors: salvage below
        _salvage(scan, offset, chunk)
        return
    for record in records:
        _add_inner(scan, record)
    scan.chunks_read += 1


def _salvage(scan: _Scan, offset: int, chunk: Chunk) -> None:
    try:
        salvaged = salvage_chunk(chunk, scan.channels.keys() | scan.weak_channels.keys())
    except Exception as exc:  # noqa: BLE001 - zstd/lz4 errors: nothing is readable
        scan.warn(f'chunk at byte {offset} is corrupt (it does not decompress: {exc}); '
                  'its messages are skipped')
        return
    for record in salvaged.records:
        if salvaged.crc_ok or isinstance(record, Message):
            _add_inner(scan, record)
            if not salvaged.crc_ok:
                scan.suspect.add(id(record))
        elif isinstance(record, Schema):
            scan.weak_schemas.setdefault(record.id, record)
        else:
            scan.weak_channels.setdefault(record.id, record)
    scan.chunks_read += 1
    scan.skipped_records += salvaged.skipped
    skipped = (f'; {salvaged.skipped} damaged stretches ({salvaged.skipped_bytes} bytes) '
               'skipped' if salvaged.skipped else '')
    if not salvaged.crc_ok:
        scan.salvaged_chunks += 1
        scan.warn(f'chunk at byte {offset} is corrupt (CRC mismatch); salvaged '
                  f'{salvaged.messages} messages from it, whose bytes may be damaged{skipped}')
    else:
        scan.warn(f'chunk at byte {offset} has records that do not parse; read '
                  f'{salvaged.messages} messages from it{skipped}')


def _read_sequential(stream: BinaryIO, scan: _Scan) -> None:
    for offset, opcode, body in _frames(stream, scan, len(MAGIC), scan.size):
        _handle_record(scan, offset, opcode, body)
    if scan.footer is None and scan.stop_offset is not None:
        scan.warn(
            f'reading stopped at byte {scan.stop_offset} of {scan.size}: the file is truncated '
            '(or its writer was killed) or a record length is corrupt; read '
            f'{len(scan.raw)} messages from {scan.chunks_read} complete chunks before it')


def _read_footer(stream: BinaryIO, size: int) -> Footer | None:
    """The footer at the end of the file, if the file ends in footer + magic."""
    if size < len(MAGIC) * 2 + _FOOTER_SIZE:
        return None
    stream.seek(size - len(MAGIC) - _FOOTER_SIZE)
    tail = stream.read(_FOOTER_SIZE + len(MAGIC))
    opcode, length = struct.unpack('<BQ', tail[:_FRAME_HEAD])
    if opcode != Opcode.FOOTER or length != 20 or tail[-len(MAGIC):] != MAGIC:
        return None
    return Footer.read(_body(tail[_FRAME_HEAD:_FOOTER_SIZE]))


def _recover_after_damage(stream: BinaryIO, scan: _Scan) -> None:
    """Read the chunks not reached sequentially through the summary's chunk index, if any."""
    footer = _read_footer(stream, scan.size)
    if footer is None or not 0 < footer.summary_start < scan.size:
        return
    summary = _Scan(scan.path, scan.size, [])
    end = scan.size - len(MAGIC) - _FOOTER_SIZE
    for offset, opcode, body in _frames(stream, summary, footer.summary_start, end):
        _handle_record(summary, offset, opcode, body)
    scan.schemas = {**summary.schemas, **scan.schemas}
    scan.channels = {**summary.channels, **scan.channels}
    scan.statistics = scan.statistics or summary.statistics
    later = [c for c in summary.chunk_indexes if c.chunk_start_offset not in scan.chunk_offsets]
    for index in later:
        _read_indexed_chunk(stream, scan, index)
    if later:
        scan.note(f'read {len(later)} more chunks after the damage through the chunk index '
                  'in the summary')


def _read_indexed_chunk(stream: BinaryIO, scan: _Scan, index: ChunkIndex) -> None:
    offset = index.chunk_start_offset
    stream.seek(offset)
    head = stream.read(_FRAME_HEAD)
    if len(head) == _FRAME_HEAD and head[0] == Opcode.CHUNK:
        (length,) = struct.unpack('<Q', head[1:])
        if length <= scan.size - offset - _FRAME_HEAD:
            _handle_record(scan, offset, Opcode.CHUNK, stream.read(length))
            return
    scan.warn(f'chunk index points at byte {offset}, where no readable chunk is; skipped')


def _scan_file(path: Path) -> _Scan:
    """Read every usable record of one MCAP file."""
    scan = _Scan(path, _check_file(path), [])
    with open(path, 'rb') as stream:
        _read_sequential(stream, scan)
        if scan.stop_offset is not None and not scan.data_end_seen:
            _recover_after_damage(stream, scan)
    scan.schemas = {**scan.weak_schemas, **scan.schemas}
    scan.channels = {**scan.weak_channels, **scan.channels}
    return scan


# -- assembling contents --------------------------------------------------------------------


def _type_name(schema: Schema | None) -> str:
    if schema is None or not schema.name:
        return ''
    try:
        return normalize_type_name(schema.name)
    except GrassSimError:
        return schema.name


def _topic_info(channel: Channel, type_name: str) -> TopicInfo:
    return TopicInfo(
        topic=channel.topic, type_name=type_name, message_encoding=channel.message_encoding,
        qos_profiles=parse_offered_qos(channel.metadata.get('offered_qos_profiles')),
        type_hash=channel.metadata.get('topic_type_hash', ''))


def _collect_topics(scan: _Scan, contents: BagContents) -> dict[int, tuple[str, str]]:
    """Fill `contents.topics`/`schemas` from the channels; return channel id -> (topic, type)."""
    by_channel: dict[int, tuple[str, str]] = {}
    for channel_id, channel in scan.channels.items():
        schema = scan.schemas.get(channel.schema_id)
        type_name = _type_name(schema)
        if not type_name:
            scan.note(f'topic {channel.topic} has no schema (unknown message type)')
        elif type_name not in contents.schemas and schema is not None:
            contents.schemas[type_name] = (schema.encoding, schema.data.decode('utf-8', 'replace'))
        known = contents.topics.get(channel.topic)
        if known is None:
            contents.topics[channel.topic] = _topic_info(channel, type_name)
        elif known.type_name != type_name:
            scan.warn(f'topic {channel.topic} is both {known.type_name} and {type_name}')
        by_channel[channel_id] = (channel.topic, type_name)
    return by_channel


def _collect_messages(scan: _Scan, contents: BagContents) -> None:
    by_channel = _collect_topics(scan, contents)
    orphans = 0
    for record in scan.raw:
        topic_type = by_channel.get(record.channel_id)
        if topic_type is None:
            orphans += 1
            continue
        topic, type_name = topic_type
        contents.topics[topic].message_count += 1
        message = BagMessage(
            topic, type_name, record.log_time, record.publish_time, bytes(record.data))
        contents.messages.append(message)
        if id(record) in scan.suspect:
            contents.salvaged_messages.append(message)
    if orphans:
        scan.warn(f'{orphans} messages on channels whose Channel record was lost; skipped')


def _check_count(scan: _Scan) -> None:
    if scan.statistics is None:
        return
    expected = scan.statistics.message_count
    if len(scan.raw) < expected:
        scan.warn(f'read {len(scan.raw)} of the {expected} messages its Statistics list')


def _merge_scan(scan: _Scan, contents: BagContents) -> None:
    if scan.header is not None and not contents.profile:
        contents.profile, contents.library = scan.header.profile, scan.header.library
    _check_count(scan)
    _collect_messages(scan, contents)
    contents.metadata.update(scan.metadata)
    contents.attachments.extend(scan.attachments)
    contents.warnings.extend(scan.warnings)
    contents.salvaged_chunks += scan.salvaged_chunks
    contents.skipped_records += scan.skipped_records
    contents.complete = contents.complete and scan.footer is not None and not scan.damaged
    if scan.statistics is not None:
        contents.expected_message_count = (
            (contents.expected_message_count or 0) + scan.statistics.message_count)


def open_bag(path: str | os.PathLike) -> BagContents:
    """Read every usable message of an MCAP file or rosbag2 bag directory.

    Args:
        path: A `.mcap` file, or a directory with `.mcap` files (and maybe `metadata.yaml`).

    Returns:
        The contents; `warnings` names each problem met, one line each, with the file.

    Raises:
        BagError: The path is missing, empty, not MCAP, or a directory without `.mcap` files.
    """
    path = Path(path)
    warnings: list[str] = []
    files = _bag_files(path, warnings) if path.is_dir() else [path]
    contents = BagContents(
        path=path, files=files, profile='', library='', topics={}, messages=[], schemas={},
        metadata={}, attachments=[], warnings=warnings, complete=True,
        expected_message_count=None)
    for file in files:
        _merge_scan(_scan_file(file), contents)
    contents.messages.sort(key=lambda m: m.log_time_ns)
    return contents


def iter_messages(
        path: str | os.PathLike, topics: Iterable[str] | str | None = None,
) -> Iterator[BagMessage]:
    """Messages of a bag in log-time order, optionally only those on `topics`.

    The bag is read when this is called (so `BagError` is raised here, not on iteration);
    use `open_bag` to see the warnings.

    Yields:
        `BagMessage(topic, type_name, log_time_ns, publish_time_ns, data)`.
    """
    contents = open_bag(path)
    wanted = None if topics is None else ({topics} if isinstance(topics, str) else set(topics))
    return iter([m for m in contents.messages if wanted is None or m.topic in wanted])


# -- pose tracks ----------------------------------------------------------------------------


def _decoder(contents: BagContents, type_name: str, schema_id: int):
    """A CDR decoder for `type_name`: the bag's schema, else the installed definition."""
    factory = DecoderFactory()
    encoding, text = contents.schemas.get(type_name, ('', ''))
    if encoding == 'ros2msg' and text:
        try:
            schema = Schema(id=schema_id, name=type_name, encoding='ros2msg',
                            data=text.encode('utf-8'))
            decoder = factory.decoder_for('cdr', schema)
            if decoder is not None:
                return decoder
        except Exception as exc:  # noqa: BLE001 - bad schema text: fall back below
            contents.warnings.append(
                f'{contents.path}: schema of {type_name} does not parse ({_one_line(exc)}); '
                'using the installed definition')
    try:
        local = Schema(id=schema_id, name=type_name, encoding='ros2msg',
                       data=message_definition(type_name).encode('utf-8'))
        return factory.decoder_for('cdr', local)
    except GrassSimError as exc:
        contents.warnings.append(f'{contents.path}: cannot decode {type_name}: {exc}')
        return None


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _pose_row(msg: Any, type_name: str) -> tuple:
    """(stamp ns, frame, child frame, position, quaternion xyzw, body linear velocity|None)."""
    pose = msg.pose.pose if type_name == ODOMETRY else msg.pose
    p, q = pose.position, pose.orientation
    velocity = None
    child = ''
    if type_name == ODOMETRY:
        v = msg.twist.twist.linear
        velocity = (v.x, v.y, v.z)
        child = msg.child_frame_id
    return (_stamp_ns(msg.header), msg.header.frame_id, child, (p.x, p.y, p.z),
            (q.x, q.y, q.z, q.w), velocity)


def rotate_by_quaternion(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors `v` (K, 3) by unit quaternions `q` (K, 4, x y z w): q v q*."""
    u, w = q[:, :3], q[:, 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _unit_quaternions(q: np.ndarray) -> tuple[np.ndarray, int]:
    """Normalised quaternions; zero or non-finite ones become identity. Returns (q, #bad)."""
    norm = np.linalg.norm(q, axis=1)
    bad = ~(np.isfinite(norm) & (norm > 1e-12))
    out = np.divide(q, np.where(bad, 1.0, norm)[:, None])
    out[bad] = (0.0, 0.0, 0.0, 1.0)
    return out, int(bad.sum())


def _decode_rows(contents: BagContents, topic: str, type_name: str, schema_id: int) -> tuple:
    """Decoded pose rows of one topic and their log times; undecodable messages are counted."""
    decode = _decoder(contents, type_name, schema_id)
    rows, log_times, failed = [], [], 0
    if decode is None:
        return rows, log_times
    for message in contents.messages:
        if message.topic != topic:
            continue
        try:
            rows.append(_pose_row(decode(message.data), type_name))
            log_times.append(message.log_time_ns)
        except Exception:  # noqa: BLE001 - corrupt payload: skip the message
            failed += 1
    if failed:
        contents.warnings.append(
            f'{contents.path}: {failed} messages on {topic} do not decode as {type_name}; '
            'skipped')
    return rows, log_times


def _build_track(contents: BagContents, topic: str, type_name: str, rows: list,
                 log_times: list) -> PoseTrack | None:
    log_ns = np.asarray(log_times, dtype=np.int64)
    stamps = np.asarray([r[0] for r in rows], dtype=np.int64)
    position = np.asarray([r[3] for r in rows], dtype=np.float64).reshape(-1, 3)
    keep = np.isfinite(position).all(axis=1)
    if not keep.all():
        contents.warnings.append(
            f'{contents.path}: {int((~keep).sum())} poses on {topic} are not finite; dropped')
    if not keep.any():
        return None
    quat = np.asarray([r[4] for r in rows], dtype=np.float64).reshape(-1, 4)[keep]
    quat, bad = _unit_quaternions(quat)
    if bad:
        contents.warnings.append(
            f'{contents.path}: {bad} orientations on {topic} are zero or not finite; '
            'identity used')
    velocity = None
    if type_name == ODOMETRY:
        body = np.asarray([r[5] for r in rows], dtype=np.float64).reshape(-1, 3)[keep]
        velocity = rotate_by_quaternion(quat, np.nan_to_num(body))
    frames = [r[1] for r, k in zip(rows, keep) if k]
    if len(set(frames)) > 1:
        contents.warnings.append(
            f'{contents.path}: {topic} changes frame_id ({sorted(set(frames))}); '
            f'using {frames[0]!r}')
    stamps, log_ns = stamps[keep], log_ns[keep]
    return PoseTrack(
        topic=topic, type_name=type_name, frame_id=frames[0],
        child_frame_id=next((r[2] for r in rows if r[2]), ''),
        t_ns=np.where(stamps != 0, stamps, log_ns), log_time_ns=log_ns,
        position=position[keep], orientation=quat, velocity=velocity)


def _skip_note(contents: BagContents, skipped: list[str]) -> None:
    if skipped:
        contents.warnings.append(
            f'{contents.path}: skipped {len(skipped)} non-pose topics: {", ".join(skipped)}')


def pose_tracks(
        contents: BagContents, topics: Iterable[str] | None = None) -> dict[str, PoseTrack]:
    """Tracks of every PoseStamped/Odometry topic of opened `contents` (or of `topics`).

    Problems are appended to `contents.warnings`; topics with nothing usable are left out.
    """
    wanted = None if topics is None else ({topics} if isinstance(topics, str) else set(topics))
    for topic in sorted((wanted or set()) - set(contents.topics)):
        contents.warnings.append(f'{contents.path}: requested topic {topic} is not in the bag')
    tracks: dict[str, PoseTrack] = {}
    skipped = []
    for index, (topic, info) in enumerate(sorted(contents.topics.items()), start=1):
        if wanted is not None and topic not in wanted:
            continue
        if info.type_name not in POSE_TYPES:
            skipped.append(f'{topic} ({info.type_name or "no schema"})')
            continue
        rows, log_times = _decode_rows(contents, topic, info.type_name, index)
        track = _build_track(contents, topic, info.type_name, rows, log_times) if rows else None
        if track is not None:
            tracks[topic] = track
    _skip_note(contents, skipped)
    return tracks


class PoseMessage(NamedTuple):
    """One PoseStamped or Odometry message as decoded, before any rule is applied.

    The fields are those of the message: nothing is dropped, normalised or rotated here, so
    that the replay applies the node's own input rules (`grass_sim.core.inputs`) to each message.
    """

    log_time_ns: int
    """Log (receive) time [ns]."""
    stamp_ns: int
    """Header stamp [ns] (0 when unset)."""
    frame_id: str
    """Header frame."""
    position: tuple[float, float, float]
    """Pose position in `frame_id` [m]."""
    orientation: tuple[float, float, float, float]
    """Pose orientation quaternion x y z w, as stored."""
    body_velocity: tuple[float, float, float] | None
    """Odometry twist.linear in the child frame [m/s]; None for PoseStamped."""
    body_angular: tuple[float, float, float] | None = None
    """Odometry twist.angular in the child frame [rad/s]; None for PoseStamped."""
    error: str | None = None
    """Why the message does not decode (the other fields are then empty), or None."""


def pose_messages(contents: BagContents, topic: str) -> list[PoseMessage]:
    """Every message of a PoseStamped or Odometry `topic`, decoded, in log-time order; an
    undecodable one is kept with its `error` (the node counts such a message as rejected)."""
    info = contents.topics.get(topic)
    if info is None or info.type_name not in POSE_TYPES:
        return []
    index = sorted(contents.topics).index(topic) + 1
    decode = _decoder(contents, info.type_name, index)
    out = []
    for message in contents.messages:
        if message.topic != topic:
            continue
        try:
            if decode is None:
                raise ValueError(f'no decoder for {info.type_name}')
            msg = decode(message.data)
            stamp, frame, _child, position, orientation, velocity = _pose_row(
                msg, info.type_name)
            angular = None
            if info.type_name == ODOMETRY:
                a = msg.twist.twist.angular
                angular = (a.x, a.y, a.z)
            out.append(PoseMessage(message.log_time_ns, stamp, frame, position, orientation,
                                   velocity, angular))
        except Exception as exc:  # noqa: BLE001 - corrupt payload: counted by the caller
            out.append(PoseMessage(message.log_time_ns, 0, '', (0.0, 0.0, 0.0),
                                   (0.0, 0.0, 0.0, 1.0), None, None, _one_line(exc)))
    return out


def read_pose_tracks(
        path: str | os.PathLike, topics: Iterable[str] | None = None,
        warnings: list[str] | None = None) -> dict[str, PoseTrack]:
    """Pose tracks of every PoseStamped and Odometry topic of a bag (file or directory).

    Args:
        path: The bag.
        topics: Only these topics (default: every pose topic).
        warnings: If given, the bag's warnings are appended to it.

    Returns:
        Topic -> PoseTrack, for every topic with at least one usable pose.

    Raises:
        BagError: The bag cannot be opened, or has no usable pose message at all.
    """
    contents = open_bag(path)
    tracks = pose_tracks(contents, topics)
    if warnings is not None:
        warnings.extend(contents.warnings)
    if not tracks:
        found = ', '.join(f'{t} ({i.type_name or "?"})' for t, i in contents.topics.items())
        problems = f'; {len(contents.warnings)} warnings, first: {contents.warnings[0]}' \
            if contents.warnings else ''
        raise BagError(
            f'{path}: no usable geometry_msgs/msg/PoseStamped or nav_msgs/msg/Odometry '
            f'messages (topics: {found or "none"}){problems}')
    return tracks
