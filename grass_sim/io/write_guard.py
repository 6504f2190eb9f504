# SPDX-License-Identifier: Apache-2.0
"""A write error (disk full, I/O error) must not cost the part of a recording already on disk.

`GuardedFile` is the stream `SessionWriter` hands to `mcap.writer.Writer`: unbuffered (every
write of the mcap writer is one whole record group, a few per chunk), it remembers the byte
offset after the last complete write (`good_end`) and refuses every write after the first
error, so the file holds complete records up to `good_end` plus, at most, one partly written
chunk. `rewind_writer` then cuts the file back to `good_end` and makes the mcap writer's
summary describe only what is there, so `Writer.finish()` can still write a valid summary and
footer; `finish_at_good_end` does both and finishes the file. Offsets are bytes from the start
of the file.
"""

from __future__ import annotations

from collections.abc import Mapping
import errno
import os
from typing import Any, BinaryIO

from mcap import __version__ as mcap_version
from mcap.data_stream import RecordBuilder
from mcap.records import Statistics
from mcap.writer import Writer

# mcap.writer.Writer keeps its summary material in name-mangled attributes; pinned by
# test_io_mcap (test_rewind_writer_knows_the_mcap_writer).
_WRITER_STATE = ('_Writer__chunk_indices', '_Writer__metadata_indexes',
                 '_Writer__attachment_indexes', '_Writer__statistics', '_Writer__chunk_builder',
                 '_Writer__record_builder', '_Writer__summary_offsets')


class GuardedFile:
    """An unbuffered binary output that stops at the first write error.

    After an `OSError` every further `write` raises again (without touching the file), so a
    writer cannot append records after a hole.
    """

    def __init__(self, raw: BinaryIO) -> None:
        """Wrap `raw`, an unbuffered file opened for writing (e.g. `open(p, 'wb', 0)`)."""
        self._raw = raw
        self._pos = raw.tell()
        self.good_end = self._pos
        """Byte offset just after the last write that completed before any error."""
        self.error: OSError | None = None
        """The first write error, or None."""

    def write(self, data: Any) -> int:
        """Write all of `data` (a bytes-like object) or raise `OSError`; returns its length."""
        if self.error is not None:
            raise OSError(self.error.errno, 'writing stopped after an earlier write error')
        view = memoryview(data).cast('B')
        try:
            while view.nbytes:
                written = self._raw.write(view)
                if not written:
                    raise OSError(errno.EIO, 'the file accepted no more bytes')
                self._pos += written
                view = view[written:]
        except OSError as exc:
            self.error = exc
            raise
        return len(data)

    def commit(self) -> None:
        """Mark everything written so far as complete (call at record boundaries)."""
        if self.error is None:
            self.good_end = self._pos

    def tell(self) -> int:
        """Bytes written so far (what the mcap writer uses for record offsets)."""
        return self._pos

    def flush(self) -> None:
        """Nothing to do: the output is unbuffered."""

    def fileno(self) -> int:
        """The file descriptor (for `os.fsync`)."""
        return self._raw.fileno()

    def cut_to_good_end(self) -> None:
        """Truncate the file to `good_end`, drop the error, and continue writing there."""
        self._raw.truncate(self.good_end)
        self._raw.seek(self.good_end)
        self._pos = self.good_end
        self.error = None

    def close(self) -> None:
        """Close the file."""
        self._raw.close()

    def seekable(self) -> bool:
        """Only appends are made; the mcap writer asks nothing more."""
        return False

    def writable(self) -> bool:
        """Always True."""
        return True


def writer_state_known(writer: Writer) -> bool:
    """Whether this mcap release keeps its summary material where `rewind_writer` looks."""
    return all(hasattr(writer, name) for name in _WRITER_STATE)


def drop_chunk_in_progress(writer: Writer) -> None:
    """Forget the messages of the chunk in progress (after a write error), so that no later
    call of `writer` tries to write that chunk again."""
    if writer_state_known(writer):
        writer._Writer__chunk_builder.reset()


def rewind_writer(writer: Writer, good_end: int, statistics: Statistics) -> None:
    """Make `writer` describe only the records that end at or before byte `good_end`.

    Drops the chunk in progress and any buffered record, the chunk/metadata/attachment index
    entries of records not wholly before `good_end`, and puts `statistics` (the counts of the
    messages in the kept chunks) in place of the writer's own. The file itself must already
    be cut back to `good_end` (`GuardedFile.cut_to_good_end`); `writer.finish()` then writes
    DataEnd, the summary and the footer from there.
    """
    chunks = writer._Writer__chunk_indices
    chunks[:] = [c for c in chunks
                 if c.chunk_start_offset + c.chunk_length + c.message_index_length <= good_end]
    for name in ('_Writer__metadata_indexes', '_Writer__attachment_indexes'):
        indexes = getattr(writer, name)
        indexes[:] = [i for i in indexes if i.offset + i.length <= good_end]
    statistics.chunk_count = len(chunks)
    statistics.metadata_count = len(writer._Writer__metadata_indexes)
    statistics.attachment_count = len(writer._Writer__attachment_indexes)
    writer._Writer__statistics = statistics
    writer._Writer__chunk_builder.reset()
    writer._Writer__record_builder = RecordBuilder()
    writer._Writer__summary_offsets = []


def finish_at_good_end(writer: Writer, file: GuardedFile, statistics: Statistics,
                       metadata: Mapping[str, Mapping[str, str]], fsync: bool = False) -> None:
    """Cut the file back to `file.good_end` and finish it there after a write error.

    Writes the Metadata records `metadata` (name -> string keys and values), then DataEnd, a
    summary that describes only the records kept (`rewind_writer`, with `statistics`) and the
    footer; with `fsync`, also `os.fsync` the file.

    Raises:
        OSError: That failed too, or this mcap release keeps its summary state elsewhere; the
            file is then cut back to `good_end` again where possible.
    """
    end = file.good_end
    try:
        if not writer_state_known(writer):
            raise OSError(0, f'mcap {mcap_version} keeps its summary state elsewhere')
        file.cut_to_good_end()
        rewind_writer(writer, end, statistics)
        for name, record in metadata.items():
            writer.add_metadata(name, dict(record))
        writer.finish()
        if fsync:
            os.fsync(file.fileno())
    except OSError:
        try:
            file.cut_to_good_end()
        except OSError:
            pass
        raise
