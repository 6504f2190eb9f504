# SPDX-License-Identifier: Apache-2.0
"""What reading a bag gives: its messages as stored, its topics, and what could not be read.

`bag_reader.open_bag` fills a `BagContents`; `pose_topics` decodes its pose topics. Times are
integer nanoseconds.
"""

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple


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
    decoded: dict[str, list] = field(default_factory=dict, repr=False)
    """Per pose topic, each message decoded once: (message, decoded message or the exception
    that decoding raised) (`io.pose_topics`: the tracks and the per-message path share it)."""
