# SPDX-License-Identifier: Apache-2.0
"""What a `SessionWriter` has written: per topic, the messages handed to the mcap writer, those
in chunks known to be on disk and those in the chunk in progress, with their log-time ranges.

From it come the Statistics record and the rosbag2 metadata of what is on disk, which the
writer needs when a write error makes it rebuild the summary (see `mcap_writer`). Times are
integer nanoseconds.
"""

from dataclasses import dataclass, field
from typing import Any

from mcap.records import Statistics

from grass_sim.io.bag_metadata import bag_metadata


@dataclass
class TopicEntry:
    """One registered topic: its channel and what the bag metadata needs about it."""

    channel_id: int
    type_name: str
    qos_profiles: list[dict[str, Any]]
    type_hash: str
    message_count: int = 0  # handed to the mcap writer
    committed: int = 0  # of those, in chunks known to be on disk
    pending: int = 0  # in the chunk in progress
    sequence: int = 0


@dataclass
class SessionLedger:
    """The counts and time ranges of one session file (not thread-safe: the writer locks)."""

    schemas: dict[str, int] = field(default_factory=dict)
    """Type name -> schema id."""
    topics: dict[str, TopicEntry] = field(default_factory=dict)
    """Topic name -> its entry, in registration order."""
    times: list[int] = field(default_factory=list)
    """[first, last] log time of the messages on disk [ns], or empty."""
    pending_times: list[int] = field(default_factory=list)
    """[first, last] log time of the chunk in progress [ns], or empty."""
    lost: int = 0
    """Messages not in the file because of a write error."""

    @property
    def handed(self) -> int:
        """Messages handed to the mcap writer."""
        return sum(t.message_count for t in self.topics.values())

    @property
    def committed(self) -> int:
        """Messages in chunks known to be on disk."""
        return sum(t.committed for t in self.topics.values())

    def note_time(self, log_time: int) -> None:
        """Widen the chunk in progress's time range by one message logged at `log_time` [ns]."""
        if not self.pending_times:
            self.pending_times = [log_time, log_time]
        else:
            self.pending_times = [min(self.pending_times[0], log_time),
                                  max(self.pending_times[1], log_time)]

    def commit(self) -> None:
        """The chunk in progress is on disk: its messages count as kept."""
        for topic in self.topics.values():
            topic.committed += topic.pending
            topic.pending = 0
        if self.pending_times:
            times = self.times + self.pending_times
            self.times = [min(times), max(times)]
            self.pending_times = []

    def drop_pending(self) -> int:
        """The chunk in progress will never be written: count its messages as lost.

        Returns:
            How many messages that was.
        """
        pending = sum(t.pending for t in self.topics.values())
        for topic in self.topics.values():
            topic.pending = 0
        self.pending_times = []
        self.lost += pending
        return pending

    def statistics(self) -> Statistics:
        """Statistics of the messages on disk (the other counts are set by rewind_writer)."""
        start, end = self.times if self.times else (0, 0)
        return Statistics(
            message_count=self.committed,
            schema_count=len(self.schemas), channel_count=len(self.topics),
            attachment_count=0, metadata_count=0, chunk_count=0,
            message_start_time=start, message_end_time=end,
            channel_message_counts={t.channel_id: t.committed for t in self.topics.values()
                                    if t.committed})

    def bag_metadata(self, file_name: str, ros_distro: str,
                     pending: bool = False) -> dict[str, Any]:
        """rosbag2 metadata of the messages on disk (and, if `pending`, the open chunk's).

        Args:
            file_name: The file's name, as the metadata lists it.
            ros_distro: Stored in the metadata.
            pending: Also count the chunk in progress (it is about to be written).
        """
        counts = {name: t.committed + (t.pending if pending else 0)
                  for name, t in self.topics.items()}
        times = self.times + (self.pending_times if pending else [])
        start, end = (min(times), max(times)) if times else (0, 0)
        files = [{'path': file_name, 'start_ns': start, 'end_ns': end,
                  'message_count': sum(counts.values())}]
        topics = [{'name': name, 'type': t.type_name, 'qos_profiles': t.qos_profiles,
                   'type_hash': t.type_hash, 'message_count': counts[name]}
                  for name, t in self.topics.items()]
        return bag_metadata(files, topics, ros_distro=ros_distro)
