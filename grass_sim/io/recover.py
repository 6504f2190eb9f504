# SPDX-License-Identifier: Apache-2.0
"""Turn a cut or damaged MCAP recording into a complete one (`grass-sim recover`).

A recording cut by SIGKILL or a full disk ends without summary and footer, so rosbags'
`AnyReader`, mcap's seeking reader, `ros2 bag play` and Foxglove's indexed loading refuse it
("File end magic is invalid"); a flipped byte makes a chunk fail its CRC. `recover_bag` reads
every message that can be read (`bag_reader.open_bag`: complete chunks before a cut, chunks
after damage through the old chunk index, salvaged chunks) and writes them with
`SessionWriter` into a new file: header with the `ros2` profile, the bag's own schemas, one
channel per topic with `offered_qos_profiles` and `topic_type_hash`, the bag's Metadata
records (a fresh `rosbag2` one), attachments, zstd chunks with message indexes, chunk
indexes, Statistics, summary and footer. No rclpy. Times are integer nanoseconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import os
from pathlib import Path

import yaml

from grass_sim.errors import BagError, GrassSimError
from grass_sim.io.bag_reader import BagContents, open_bag
from grass_sim.io.mcap_writer import SessionWriter
from grass_sim.io.ros_types import type_hash


@dataclass
class RecoverReport:
    """What `recover_bag` wrote, and what it could not keep.

    Attributes:
        source: The damaged input file.
        output: The complete file written.
        messages: Messages written to `output`.
        topics: Topics (channels) written.
        metadata_records: Metadata records copied (the `rosbag2` record is written anew).
        attachments: Attachments copied.
        salvaged_chunks: Input chunks read despite a failed CRC (their bytes may differ).
        skipped_records: Damaged stretches skipped inside input chunks.
        dropped_messages: Readable messages left out (topics without a usable type or a
            non-CDR encoding); each such topic has a warning.
        input_complete: The input already had its summary and no damage.
        expected_messages: Message count of the input's Statistics, when it had one.
        warnings: One line per problem met, reading and writing.
    """

    source: Path
    output: Path
    messages: int = 0
    topics: int = 0
    metadata_records: int = 0
    attachments: int = 0
    salvaged_chunks: int = 0
    skipped_records: int = 0
    dropped_messages: int = 0
    input_complete: bool = False
    expected_messages: int | None = None
    warnings: list[str] = field(default_factory=list)

    def summary_line(self) -> str:
        """One line for the CLI, e.g. `IN -> OUT: 1234 messages on 5 topics (...)`."""
        extra = [f'{n} {what}' for n, what in (
            (self.salvaged_chunks, 'chunks salvaged despite a bad CRC'),
            (self.skipped_records, 'damaged stretches skipped'),
            (self.dropped_messages, 'messages dropped'),
            (len(self.warnings), 'warnings')) if n]
        if self.expected_messages is not None:
            extra.insert(0, f'the input listed {self.expected_messages}')
        tail = f' ({"; ".join(extra)})' if extra else ''
        return (f'{self.source} -> {self.output}: {self.messages} messages on {self.topics} '
                f'topics{tail}')


def recover_bag(src: str | os.PathLike, dst: str | os.PathLike, *,
                warnings: list[str] | None = None) -> RecoverReport:
    """Write every readable message of the MCAP file `src` into a complete MCAP file `dst`.

    `dst` is written as `dst.partial` and renamed at the end, so it is either complete or
    untouched; an existing `dst` is replaced. The messages keep their topic, log and publish
    times [ns] and bytes, in log-time order; sequence numbers are renumbered per topic.

    Args:
        src: The cut or damaged recording (one `.mcap` file, not a bag directory).
        dst: The file to write; must not be `src`.
        warnings: If given, every warning (reading and writing) is appended to it too.

    Returns:
        A `RecoverReport`; `report.summary_line()` is what the CLI should print.

    Raises:
        BagError: `dst` is `src` (or the same file), `src` is missing, a directory, empty or
            not MCAP, nothing in it is readable, or `dst` cannot be written; one line each.
    """
    src, dst = Path(src), Path(dst)
    _check_paths(src, dst)
    contents = open_bag(src)
    report = RecoverReport(
        source=src, output=dst, salvaged_chunks=contents.salvaged_chunks,
        skipped_records=contents.skipped_records, input_complete=contents.complete,
        expected_messages=contents.expected_message_count, warnings=list(contents.warnings))
    if not contents.messages:
        first = f'; first problem: {contents.warnings[0]}' if contents.warnings else ''
        raise BagError(f'{src}: nothing readable to recover (no complete message){first}')
    partial = dst.with_name(dst.name + '.partial')
    try:
        _write(contents, partial, report)
        os.replace(partial, dst)
    except OSError as exc:
        raise BagError(f'{dst}: cannot write the recovered bag ({exc.strerror or exc})') \
            from None
    finally:
        if partial.exists():
            partial.unlink()
    if warnings is not None:
        warnings.extend(report.warnings)
    return report


def _check_paths(src: Path, dst: Path) -> None:
    if src.is_dir():
        raise BagError(f'{src}: is a directory; recover its .mcap files one at a time')
    if dst.is_dir():
        raise BagError(f'{dst}: is a directory; give the output .mcap file')
    same = src.resolve() == dst.resolve()
    if not same and src.exists() and dst.exists():
        same = os.path.samefile(src, dst)
    if same:
        raise BagError(f'{dst}: the output must be a new file, not the recording being '
                       'recovered')


def _ros_distro(contents: BagContents) -> str:
    text = contents.metadata.get('rosbag2', {}).get('serialized_metadata', '')
    try:
        info = yaml.safe_load(text) if text else None
        distro = info.get('ros_distro') if isinstance(info, dict) else None
    except yaml.YAMLError:
        distro = None
    return str(distro) if distro else 'jazzy'


def _write(contents: BagContents, path: Path, report: RecoverReport) -> None:
    """Write `contents` to `path` with SessionWriter; fills the counts of `report`."""
    errors: list[str] = []
    writer = SessionWriter(path, chunk_interval_s=None, ros_distro=_ros_distro(contents),
                           on_error=errors.append)
    try:
        usable = _add_topics(writer, contents, report)
        for name, record in contents.metadata.items():
            if name != 'rosbag2':  # written anew by finish(), with the recovered counts
                writer.add_metadata(name, record)
                report.metadata_records += 1
        first = contents.messages[0].log_time_ns
        for name, media_type, data in contents.attachments:
            writer.add_attachment(name, data, media_type, log_time_ns=first,
                                  create_time_ns=first)
            report.attachments += 1
        for message in contents.messages:
            if message.topic in usable:
                writer.write(message.topic, message.data, message.log_time_ns,
                             message.publish_time_ns)
            else:
                report.dropped_messages += 1
    finally:
        writer.finish()
    if errors:
        raise OSError(0, errors[0])
    report.messages = writer.message_count


def _installed_hash(type_name: str) -> str:
    try:
        return type_hash(type_name)
    except GrassSimError:
        return ''


def _add_topics(writer: SessionWriter, contents: BagContents,
                report: RecoverReport) -> set[str]:
    """Register every topic that can be written; returns their names."""
    usable: set[str] = set()
    for topic, info in contents.topics.items():
        if not info.message_count:
            continue
        if info.message_encoding != 'cdr':
            report.warnings.append(f'{contents.path}: {topic} has message encoding '
                                   f'{info.message_encoding!r}, not cdr; its messages are '
                                   'left out')
            continue
        try:
            writer.add_topic(topic, info.type_name, info.qos_profiles,
                             schema=contents.schemas.get(info.type_name),
                             type_hash_rihs=info.type_hash or _installed_hash(info.type_name))
        except GrassSimError as exc:
            report.warnings.append(f'{contents.path}: {topic} cannot be written ({exc}); its '
                                   f'{info.message_count} messages are left out')
            continue
        usable.add(topic)
    report.topics = len(usable)
    return usable
