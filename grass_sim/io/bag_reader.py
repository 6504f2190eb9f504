# SPDX-License-Identifier: Apache-2.0
"""Read any rosbag2 MCAP (file or bag directory) robustly, and turn pose topics into tracks.

No rclpy. Each file is read front to back, one record at a time (`mcap_scan`, which also says
what happens with damaged input); this module joins the files of a bag into one `BagContents`
(each problem adds one line naming the file to `BagContents.warnings`) and also reports
fewer messages than the summary's Statistics count. Pose topics are decoded by `pose_topics`;
its names are importable from here too.

Messages come out in log-time order (stable for equal times). Times are integer nanoseconds.
"""

from collections.abc import Iterable, Iterator
import os
from pathlib import Path

from mcap.records import Channel, Schema
import yaml

from grass_sim.errors import BagError, GrassSimError
from grass_sim.io.bag_contents import BagContents, BagMessage, TopicInfo
from grass_sim.io.mcap_scan import FileScan, MAGIC, one_line, scan_file
from grass_sim.io.pose_topics import (
    ODOMETRY,
    pose_messages,
    POSE_STAMPED,
    pose_tracks,
    POSE_TYPES,
    PoseMessage,
    PoseTrack,
    rotate_by_quaternion,
)
from grass_sim.io.qos import parse_offered_qos
from grass_sim.io.ros_types import normalize_type_name

__all__ = [
    'BagContents', 'BagMessage', 'iter_messages', 'MAGIC', 'ODOMETRY', 'open_bag',
    'pose_messages', 'POSE_STAMPED', 'POSE_TYPES', 'pose_tracks', 'PoseMessage', 'PoseTrack',
    'read_pose_tracks', 'rotate_by_quaternion', 'TopicInfo',
]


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
            warnings.append(f'{meta}: unreadable ({one_line(exc)}); using *.mcap files')
    missing = [p for p in listed if not p.is_file()]
    for path in missing:
        warnings.append(f'{directory}: {path.name} is listed in metadata.yaml but missing')
    files = [p for p in listed if p.is_file()] or sorted(directory.glob('*.mcap'))
    if not files:
        raise BagError(f'{directory}: bag directory without .mcap files')
    return files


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


def _collect_topics(scan: FileScan, contents: BagContents) -> dict[int, tuple[str, str]]:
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


def _collect_messages(scan: FileScan, contents: BagContents) -> None:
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


def _check_count(scan: FileScan) -> None:
    if scan.statistics is None:
        return
    expected = scan.statistics.message_count
    if len(scan.raw) < expected:
        scan.warn(f'read {len(scan.raw)} of the {expected} messages its Statistics list')


def _merge_scan(scan: FileScan, contents: BagContents) -> None:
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
        _merge_scan(scan_file(file), contents)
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


# -- pose tracks of a bag on disk -----------------------------------------------------------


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
