# SPDX-License-Identifier: Apache-2.0
"""Salvage the records of a damaged MCAP chunk instead of dropping the whole chunk.

A chunk whose CRC fails (a few flipped bytes) usually still decompresses, and most of its
records still parse: dropping it costs every message in it (some 24 s of a default recording).
`salvage_chunk` decompresses the chunk without the CRC check and reads its Schema, Channel and
Message records one by one. A record is taken only if it is plausible: a known opcode, a
length that fits, a body that parses, a Message on a channel known to the file or to the
chunk with a log time inside the chunk's time range, and the next record start also
plausible (or the end of the chunk). Where that fails the reader moves on one byte at a time
to the next plausible record, so a damaged record header costs only the records around it.
Message payloads are not checked here (CDR decoding validates them, see `pose_topics`).
Times are integer nanoseconds; offsets are bytes into the uncompressed chunk.
"""

from collections.abc import Container
from dataclasses import dataclass, field
import io
import struct
import zlib

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import get_chunk_data_stream

_HEAD = 9  # opcode (1 byte) + record length (8 bytes)
_INNER = frozenset((int(Opcode.SCHEMA), int(Opcode.CHANNEL), int(Opcode.MESSAGE)))
_MESSAGE_HEAD = 22  # channel id, sequence, log time, publish time


@dataclass
class SalvagedChunk:
    """What `salvage_chunk` could read from one chunk."""

    records: list[Schema | Channel | Message] = field(default_factory=list)
    crc_ok: bool = True  # the uncompressed data matches the chunk's CRC (or it has none)
    skipped: int = 0  # damaged stretches skipped (each costs one or a few records)
    skipped_bytes: int = 0  # bytes of the uncompressed chunk in those stretches

    @property
    def messages(self) -> int:
        """Number of messages salvaged."""
        return sum(isinstance(r, Message) for r in self.records)


def chunk_bytes(chunk: Chunk) -> bytes:
    """The uncompressed records of `chunk`, without the CRC check.

    Raises:
        Exception: The data does not decompress (zstd/lz4 errors pass through).
    """
    stream, length = get_chunk_data_stream(chunk, validate_crc=False)
    return bytes(stream.read(length))


def salvage_chunk(chunk: Chunk, channels: Container[int]) -> SalvagedChunk:
    """Every plausible record of `chunk` (see the module docstring).

    Args:
        chunk: The chunk record (its compressed data and header fields).
        channels: Channel ids known from outside the chunk (ids defined inside count too).

    Returns:
        The records in file order, whether the CRC matched and how much was skipped.

    Raises:
        Exception: The chunk does not decompress; nothing in it can be read.
    """
    data = chunk_bytes(chunk)
    result = SalvagedChunk(crc_ok=chunk.uncompressed_crc in (0, zlib.crc32(data)))
    local: set[int] = set()
    times = (chunk.message_start_time, chunk.message_end_time)
    check_time = times[0] <= times[1]
    offset, bad_from = 0, None
    while offset < len(data):
        record = _record_at(data, offset)
        if record is not None and _plausible(record[0], channels, local, times, check_time) \
                and _starts(data, record[1]):
            if bad_from is not None:
                result.skipped += 1
                result.skipped_bytes += offset - bad_from
                bad_from = None
            if isinstance(record[0], Channel):
                local.add(record[0].id)
            result.records.append(record[0])
            offset = record[1]
        else:
            bad_from = offset if bad_from is None else bad_from
            offset += 1
    if bad_from is not None:
        result.skipped += 1
        result.skipped_bytes += len(data) - bad_from
    return result


def _record_at(data: bytes, offset: int) -> tuple[object, int] | None:
    """(record, offset after it) of the Schema/Channel/Message starting at `offset`, if any."""
    if offset + _HEAD > len(data) or data[offset] not in _INNER:
        return None
    opcode, length = struct.unpack_from('<BQ', data, offset)
    end = offset + _HEAD + length
    if end > len(data):
        return None
    body = data[offset + _HEAD:end]
    try:
        stream = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.MESSAGE:
            if length < _MESSAGE_HEAD:
                return None
            record = Message.read(stream, length)
        elif opcode == Opcode.CHANNEL:
            record = Channel.read(stream)
        else:
            record = Schema.read(stream)
    except Exception:  # noqa: BLE001 - does not parse: not a record start
        return None
    if opcode != Opcode.MESSAGE and stream.count != length:
        return None  # a Schema/Channel body must use exactly its length
    return record, end


def _plausible(record: object, channels: Container[int], local: set[int],
               times: tuple[int, int], check_time: bool) -> bool:
    """A Message needs a known channel and a log time in the chunk's range [ns]."""
    if isinstance(record, Message):
        channel_known = record.channel_id in local or record.channel_id in channels
        return channel_known and (not check_time or times[0] <= record.log_time <= times[1])
    return True


def _starts(data: bytes, offset: int) -> bool:
    """Whether `offset` is the end of `data` or looks like the start of a chunk record."""
    if offset == len(data):
        return True
    if offset + _HEAD > len(data) or data[offset] not in _INNER:
        return False
    (length,) = struct.unpack_from('<Q', data, offset + 1)
    return length <= len(data) - offset - _HEAD
