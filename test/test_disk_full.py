# SPDX-License-Identifier: Apache-2.0
"""SessionWriter on a disk that fills up (issue 11, item 6).

A fake disk of fixed capacity stands in for the file system: writes past the capacity write
what fits, then raise ENOSPC; truncating frees the space. Expectations come from a dry run of
the same data on an unlimited disk (chunks close by size only, so the bytes are the same up to
the failure), read with mcap's seeking reader; the damaged run is read with mcap's seeking
reader, rosbags' AnyReader and mcap's StreamReader.
"""

import errno
import io
import logging
import threading
import time

from bag_support import load_make_bags
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
import pytest
from rosbags.highlevel import AnyReader

from grass_sim.io import bag_reader, mcap_writer, qos
from grass_sim.io.mcap_writer import SessionWriter
from grass_sim.io.write_guard import writer_state_known

T0 = 1_700_000_000 * 10**9
POSE = 'geometry_msgs/msg/PoseStamped'
make_bags = load_make_bags()
encode_pose = make_bags.encoder(POSE)


class FakeDisk:
    """An unbuffered file on a disk with room for `capacity` bytes (None: unlimited)."""

    def __init__(self, raw, capacity: int | None = None) -> None:
        self.raw, self.capacity, self.refused = raw, capacity, 0

    def write(self, data) -> int:
        room = None if self.capacity is None else self.capacity - self.raw.tell()
        if room is not None and room <= 0:
            self.refused += 1
            raise OSError(errno.ENOSPC, 'No space left on device')
        view = memoryview(data)
        return self.raw.write(view if room is None else view[:room])

    def __getattr__(self, name):
        return getattr(self.raw, name)


@pytest.fixture
def disk(monkeypatch):
    """The FakeDisk of the next SessionWriter (capacity settable before or after opening)."""
    holder = {}

    def open_raw(path):
        holder['disk'] = FakeDisk(open(path, 'wb', buffering=0),  # noqa: SIM115
                                  holder.get('capacity'))
        return holder['disk']

    monkeypatch.setattr(mcap_writer, '_open_raw', open_raw)
    return holder


@pytest.fixture
def thread_errors(monkeypatch):
    """Exceptions that escape any thread during the test."""
    caught = []
    monkeypatch.setattr(threading, 'excepthook', lambda args: caught.append(args.exc_value))
    return caught


def pose(k: int) -> bytes:
    stamp = T0 + k * 1_000_000
    return encode_pose(make_bags.pose_stamped(stamp, 'map', (float(k), 0.5 * k, 0.0), 0.01 * k))


def write_poses(writer: SessionWriter, ks) -> None:
    for k in ks:
        writer.write('/tank/pose', pose(k), T0 + k * 1_000_000)


def streamed(path) -> list[Message]:
    found = []
    try:
        for record in StreamReader(io.BytesIO(path.read_bytes())).records:
            if isinstance(record, Message):
                found.append(record)
    except EndOfFile:
        pass
    return found


def seeking(path) -> tuple:
    with open(path, 'rb') as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        messages = [m for _, _, m in reader.iter_messages(log_time_order=True)]
    return summary, messages


def rosbags_messages(path) -> list[tuple[str, int, bytes]]:
    with AnyReader([path]) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


N = 3000


def dry_run(path) -> list[tuple[int, int, int]]:
    """(chunk start, end of its message indexes, messages so far) of the unlimited run."""
    with SessionWriter(path, chunk_interval_s=None, chunk_size=32 * 1024) as writer:
        writer.add_topic('/tank/pose', POSE, [qos.SENSOR_DATA])
        write_poses(writer, range(N))
    with open(path, 'rb') as stream:
        reader = make_reader(stream)
        indexes = reader.get_summary().chunk_indexes
        counts = [len(list(reader.iter_messages(starting_at=c.message_start_time,
                                                ending_at=c.message_end_time)))
                  for c in indexes]
    total, out = 0, []
    for index, count in zip(indexes, counts):
        total += count
        out.append((index.chunk_start_offset,
                    index.chunk_start_offset + index.chunk_length + index.message_index_length,
                    total))
    return out


def test_disk_full_mid_chunk_keeps_every_chunk_before_and_finishes_the_file(
        tmp_path, disk, thread_errors, caplog) -> None:
    chunks = dry_run(tmp_path / 'dry.mcap')
    assert len(chunks) >= 6
    _, kept_end, kept = chunks[2]
    next_start, next_end, _ = chunks[3]
    disk['capacity'] = next_start + (next_end - next_start) * 9 // 10  # fails inside chunk 3
    path = tmp_path / 'full.mcap'
    caplog.set_level(logging.INFO, logger='grass_sim.io.mcap_writer')
    lines = []
    writer = SessionWriter(path, chunk_interval_s=None, chunk_size=32 * 1024,
                           on_error=lines.append)
    writer.add_topic('/tank/pose', POSE, [qos.SENSOR_DATA])
    write_poses(writer, range(N))                       # no exception, though the disk is full
    writer.add_metadata('late', {'a': 'b'})
    writer.finish()
    assert disk['disk'].refused >= 1
    assert thread_errors == []
    assert writer.lost_messages == N - kept and writer.message_count == kept
    assert len(lines) == 1 and 'No space left' in lines[0] and '\n' not in lines[0]
    errors = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(errors) == 1 and errors[0].exc_info is None
    expected = [pose(k) for k in range(kept)]
    summary, messages = seeking(path)                  # summary and footer are there
    assert summary.statistics.message_count == kept
    assert len(summary.chunk_indexes) == 3
    assert [bytes(m.data) for m in messages] == expected
    assert [(t, d) for _, t, d in rosbags_messages(path)] == [
        (T0 + k * 1_000_000, d) for k, d in enumerate(expected)]
    assert path.stat().st_size > kept_end
    contents = bag_reader.open_bag(path)
    assert contents.complete and len(contents.messages) == kept


def test_the_closer_thread_meets_the_full_disk_and_space_comes_back(
        tmp_path, disk, thread_errors) -> None:
    path = tmp_path / 'closer.mcap'
    lines = []
    writer = SessionWriter(path, chunk_interval_s=0.05, on_error=lines.append)
    writer.add_topic('/tank/pose', POSE, [qos.SENSOR_DATA])
    write_poses(writer, range(200))
    writer.close_chunk()
    disk['disk'].capacity = disk['disk'].raw.tell() + 100    # the disk fills up now
    write_poses(writer, range(200, 260))
    deadline = time.monotonic() + 10.0
    while writer.write_error is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert writer.write_error is not None, 'the closer thread did not close the chunk'
    write_poses(writer, range(260, 270))
    disk['disk'].capacity = None                             # space is freed
    writer.finish()
    assert thread_errors == []
    assert len(lines) == 1
    assert writer.lost_messages == 70
    expected = [pose(k) for k in range(200)]
    _, messages = seeking(path)
    assert [bytes(m.data) for m in messages] == expected
    assert [d for _, _, d in rosbags_messages(path)] == expected


def test_a_disk_that_stays_full_leaves_the_file_readable_to_its_last_chunk(
        tmp_path, disk, thread_errors, caplog) -> None:
    path = tmp_path / 'stuck.mcap'
    lines = []
    writer = SessionWriter(path, chunk_interval_s=None, on_error=lines.append)
    writer.add_topic('/tank/pose', POSE, [qos.SENSOR_DATA])
    write_poses(writer, range(150))
    writer.close_chunk()
    disk['disk'].capacity = disk['disk'].raw.tell() + 10
    write_poses(writer, range(150, 300))
    writer.finish()
    assert thread_errors == []
    assert len(lines) == 2 and 'streaming readers' in lines[1] and 'recover' in lines[1]
    assert writer.lost_messages == 150
    assert [bytes(m.data) for m in streamed(path)] == [pose(k) for k in range(150)]
    contents = bag_reader.open_bag(path)
    assert len(contents.messages) == 150 and not contents.complete


def test_rewind_writer_knows_the_mcap_writer(tmp_path) -> None:
    """Pins the mcap writer's private state that the finish after a write error relies on."""
    from mcap.writer import Writer
    with open(tmp_path / 'x.mcap', 'wb') as stream:
        assert writer_state_known(Writer(stream))
