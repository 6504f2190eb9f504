# SPDX-License-Identifier: Apache-2.0
"""rosbag2 Jazzy bag metadata (version 9): the `rosbag2` Metadata record and `metadata.yaml`.

Times are integer nanoseconds; QoS profiles are YAML lists (v9), as
`rosbag2_storage/yaml.hpp@jazzy` writes them.
"""

from collections.abc import Mapping
import os
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
import yaml

from grass_sim.errors import GrassSimError
from grass_sim.io.qos import parse_offered_qos

METADATA_VERSION = 9


def bag_metadata(
        files: list[dict[str, Any]], topics: list[dict[str, Any]], *,
        ros_distro: str = 'jazzy') -> dict[str, Any]:
    """rosbag2 version-9 BagMetadata as a dict (the body of `rosbag2_bagfile_information`).

    Args:
        files: Per file: `path` (relative), `start_ns`, `end_ns`, `message_count`.
        topics: Per topic: `name`, `type`, `qos_profiles` (list of dicts), `type_hash`,
            `message_count`.
        ros_distro: Stored as `ros_distro`.

    Returns:
        A dict with rosbag2's keys in rosbag2's order (QoS profiles as a YAML list, v9).
    """
    counted = [f for f in files if f['message_count']]
    start = min((f['start_ns'] for f in counted), default=0)
    end = max((f['end_ns'] for f in counted), default=start)
    return {
        'version': METADATA_VERSION,
        'storage_identifier': 'mcap',
        'duration': {'nanoseconds': end - start},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': sum(f['message_count'] for f in files),
        'topics_with_message_count': [_topic_entry(t) for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [f['path'] for f in files],
        'files': [_file_entry(f) for f in files],
        'custom_data': None,
        'ros_distro': ros_distro,
    }


def _topic_entry(topic: Mapping[str, Any]) -> dict[str, Any]:
    return {
        'topic_metadata': {
            'name': topic['name'],
            'type': topic['type'],
            'serialization_format': 'cdr',
            'offered_qos_profiles': list(topic['qos_profiles']),
            'type_description_hash': topic['type_hash'],
        },
        'message_count': topic['message_count'],
    }


def _file_entry(info: Mapping[str, Any]) -> dict[str, Any]:
    start = info['start_ns'] if info['message_count'] else 0
    end = info['end_ns'] if info['message_count'] else 0
    return {
        'path': info['path'],
        'starting_time': {'nanoseconds_since_epoch': start},
        'duration': {'nanoseconds': end - start},
        'message_count': info['message_count'],
    }


def dump_yaml(data: Any) -> str:
    """`data` as block-style YAML, keys in insertion order."""
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=False)


def _file_summary(path: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """File entry and per-topic entries of one finished MCAP, from its summary section."""
    with open(path, 'rb') as stream:
        summary = make_reader(stream).get_summary()
    if summary is None or summary.statistics is None:
        raise GrassSimError(f'{path}: no summary/statistics (unfinished file?)')
    stats = summary.statistics
    info = {'path': path.name, 'start_ns': stats.message_start_time,
            'end_ns': stats.message_end_time, 'message_count': stats.message_count}
    topics = []
    for channel_id, channel in summary.channels.items():
        schema = summary.schemas.get(channel.schema_id)
        topics.append({
            'name': channel.topic,
            'type': schema.name if schema else '',
            'qos_profiles': parse_offered_qos(channel.metadata.get('offered_qos_profiles')),
            'type_hash': channel.metadata.get('topic_type_hash', ''),
            'message_count': stats.channel_message_counts.get(channel_id, 0),
        })
    return info, topics


def _merge_topics(per_file: list[list[dict[str, Any]]]) -> list[dict[str, Any]]:
    merged: dict[str, dict[str, Any]] = {}
    for topics in per_file:
        for topic in topics:
            if topic['name'] in merged:
                merged[topic['name']]['message_count'] += topic['message_count']
            else:
                merged[topic['name']] = dict(topic)
    return list(merged.values())


def write_metadata_yaml(
        bag_dir: str | os.PathLike, *, ros_distro: str = 'jazzy') -> Path:
    """Write `metadata.yaml` (rosbag2 version 9) for the finished `*.mcap` files in `bag_dir`.

    rosbag2 (and rosbags) open a bag *directory* only through this file; a single `.mcap`
    needs none. Files are listed in sorted name order; QoS profiles are a YAML list (v9).

    Args:
        bag_dir: Directory holding the `.mcap` files.
        ros_distro: Stored as `ros_distro`.

    Returns:
        The path of the written `metadata.yaml`.

    Raises:
        GrassSimError: No `.mcap` file, or one without a summary (not finished).
    """
    bag_dir = Path(bag_dir)
    paths = sorted(bag_dir.glob('*.mcap'))
    if not paths:
        raise GrassSimError(f'{bag_dir}: no .mcap files to describe')
    summaries = [_file_summary(p) for p in paths]
    metadata = bag_metadata(
        [s[0] for s in summaries], _merge_topics([s[1] for s in summaries]),
        ros_distro=ros_distro)
    target = bag_dir / 'metadata.yaml'
    target.write_text(dump_yaml({'rosbag2_bagfile_information': metadata}), encoding='utf-8')
    return target
