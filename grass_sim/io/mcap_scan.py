# SPDX-License-Identifier: Apache-2.0
"""Read one MCAP file front to back, record by record, keeping whatever survives damage.

No rclpy and no summary needed: records are parsed with `mcap`'s record classes as they come,
because a killed writer leaves no summary and a seeking reader gives up on such a file.
`scan_file` returns a `FileScan` (the file's schemas, channels, raw messages, metadata,
attachments and what its summary said); `bag_reader` turns the scans of a bag's files into
`BagContents`. What happens with damaged input (each case adds one line naming the file to
`FileScan.warnings`):

* missing, empty or non-MCAP file (bad magic): `BagError`;
* truncated file: every message of every complete chunk before the cut is used;
* a chunk whose CRC fails or whose records do not parse: it is salvaged record by record
  (`salvage`): every plausible record is kept, damaged stretches are skipped and counted
  (`skipped_records`), and a chunk read despite its CRC counts in `salvaged_chunks`, its
  messages marked in `suspect` (their bytes may differ); a chunk that does not decompress is
  skipped;
* a record whose length runs past the end of the file (cut, or a flipped length byte):
  reading stops there; if the file still ends in a valid footer, the chunk index in its
  summary is used to pick up the chunks after the damage.

Times are integer nanoseconds; offsets are bytes from the start of the file.
"""

from collections.abc import Iterator
from dataclasses import dataclass, field
import io
from pathlib import Path
import struct
from typing import BinaryIO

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

from grass_sim.errors import BagError
from grass_sim.io.salvage import salvage_chunk

MAGIC = b'\x89MCAP0\r\n'
_FRAME_HEAD = 9  # opcode (1 byte) + record length (8 bytes)
_FOOTER_SIZE = _FRAME_HEAD + 20
_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)

@dataclass
class FileScan:
    """Records collected from one file while reading it front to back (offsets in bytes)."""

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
        self.warnings.append(f'{self.path}: {one_line(text)}')

    def warn(self, text: str) -> None:
        """Record a warning about damage (the bag is then not `complete`)."""
        self.note(text)
        self.damaged = True


def one_line(text: object) -> str:
    """`text` on one line: runs of whitespace (newlines included) become one space."""
    return ' '.join(str(text).split())


# -- checking the file -----------------------------------------------------------------------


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


# -- reading records ------------------------------------------------------------------------


def _frames(stream: BinaryIO, scan: FileScan, start: int, end: int) -> Iterator[tuple]:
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


def _handle_record(scan: FileScan, offset: int, opcode: int, body: bytes) -> None:
    """Parse one top-level record into `scan`; a record that does not parse is skipped."""
    try:
        _dispatch(scan, offset, opcode, body)
    except Exception as exc:  # noqa: BLE001 - any parse failure means "skip this record"
        name = Opcode(opcode).name if opcode in _KNOWN_OPCODES else f'0x{opcode:02x}'
        scan.warn(f'{name} record at byte {offset} does not parse ({exc}); skipped')


def _dispatch(scan: FileScan, offset: int, opcode: int, body: bytes) -> None:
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


def _dispatch_summary(scan: FileScan, offset: int, opcode: int, body: bytes) -> None:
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


def _add_inner(scan: FileScan, record: object) -> None:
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


def _handle_chunk(scan: FileScan, offset: int, chunk: Chunk) -> None:
    """Add a chunk's records; a damaged chunk is salvaged record by record (`salvage`)."""
    try:
        records = breakup_chunk(chunk, validate_crc=True)
    except Exception:  # noqa: BLE001 - CRC, zstd/lz4 or struct errors: salvage below
        _salvage(scan, offset, chunk)
        return
    for record in records:
        _add_inner(scan, record)
    scan.chunks_read += 1


def _salvage(scan: FileScan, offset: int, chunk: Chunk) -> None:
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


def _read_sequential(stream: BinaryIO, scan: FileScan) -> None:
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


def _recover_after_damage(stream: BinaryIO, scan: FileScan) -> None:
    """Read the chunks not reached sequentially through the summary's chunk index, if any."""
    footer = _read_footer(stream, scan.size)
    if footer is None or not 0 < footer.summary_start < scan.size:
        return
    summary = FileScan(scan.path, scan.size, [])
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


def _read_indexed_chunk(stream: BinaryIO, scan: FileScan, index: ChunkIndex) -> None:
    offset = index.chunk_start_offset
    stream.seek(offset)
    head = stream.read(_FRAME_HEAD)
    if len(head) == _FRAME_HEAD and head[0] == Opcode.CHUNK:
        (length,) = struct.unpack('<Q', head[1:])
        if length <= scan.size - offset - _FRAME_HEAD:
            _handle_record(scan, offset, Opcode.CHUNK, stream.read(length))
            return
    scan.warn(f'chunk index points at byte {offset}, where no readable chunk is; skipped')


def scan_file(path: Path) -> FileScan:
    """Read every usable record of one MCAP file (see the module docstring).

    Raises:
        BagError: The file is missing, empty or not MCAP.
    """
    scan = FileScan(path, _check_file(path), [])
    with open(path, 'rb') as stream:
        _read_sequential(stream, scan)
        if scan.stop_offset is not None and not scan.data_end_seen:
            _recover_after_damage(stream, scan)
    scan.schemas = {**scan.weak_schemas, **scan.schemas}
    scan.channels = {**scan.weak_channels, **scan.channels}
    return scan
