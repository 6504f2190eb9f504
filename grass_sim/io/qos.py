"""QoS profiles as plain dicts, in the YAML form rosbag2 Jazzy stores as `offered_qos_profiles`.

rosbag2 Jazzy (metadata version 9, `rosbag2_storage/src/rosbag2_storage/qos.cpp`) writes a
YAML sequence with one mapping per publisher, keys in this order::

    - history: keep_last          # rmw_qos_history_policy_to_str, or "unknown"
      depth: 10
      reliability: reliable       # reliable | best_effort | system_default | best_available
      durability: volatile        # volatile | transient_local | system_default | best_available
      deadline: {sec: 9223372036, nsec: 854775807}
      lifespan: {sec: 9223372036, nsec: 854775807}
      liveliness: automatic       # automatic | manual_by_topic | system_default | best_available
      liveliness_lease_duration: {sec: 9223372036, nsec: 854775807}
      avoid_ros_namespace_conventions: false

Versions <= 8 (Humble, Iron) wrote the rmw enum integers instead; `parse_offered_qos` reads
both. Durations are `rmw_time_t` {sec, nsec}; RMW_DURATION_INFINITE is (2**63 - 1) ns.

The presets describe what grass_sim's publishers offer, spelled the way Fast DDS reports an
endpoint to `get_publishers_info_by_topic` (measured with rclpy 7.1.6: liveliness
`automatic`, every duration infinite), except that history and depth are kept as configured
(discovery reports them as `unknown`/0, which is also what `ros2 bag record` then stores).
Treat the preset dicts as read-only; `make_profile` builds new ones.
"""

from collections.abc import Iterable, Mapping
from typing import Any

import yaml

INFINITE_NS = 2**63 - 1
KEYS = (
    'history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan', 'liveliness',
    'liveliness_lease_duration', 'avoid_ros_namespace_conventions',
)
_DURATION_KEYS = ('deadline', 'lifespan', 'liveliness_lease_duration')

# rmw enum values (rmw/types.h) -> names rosbag2 v9 writes.
HISTORY = {0: 'system_default', 1: 'keep_last', 2: 'keep_all', 3: 'unknown'}
RELIABILITY = {
    0: 'system_default', 1: 'reliable', 2: 'best_effort', 3: 'unknown', 4: 'best_available'}
DURABILITY = {
    0: 'system_default', 1: 'transient_local', 2: 'volatile', 3: 'unknown',
    4: 'best_available'}
LIVELINESS = {
    0: 'system_default', 1: 'automatic', 3: 'manual_by_topic', 4: 'unknown',
    5: 'best_available'}
_POLICIES = {
    'history': HISTORY, 'reliability': RELIABILITY, 'durability': DURABILITY,
    'liveliness': LIVELINESS,
}

# Infinity as Foxy-era RMWs reported it; rosbag2 reads these as RMW_DURATION_INFINITE.
_FOXY_INFINITE = {(9223372036, 854775807), (0x7FFFFFFF, 0xFFFFFFFF), (0x7FFFFFFF, 0x7FFFFFFF)}


def duration(ns: int) -> dict[str, int]:
    """An `rmw_time_t` mapping {sec, nsec} for a non-negative duration in nanoseconds."""
    ns = int(ns)
    if ns < 0:
        raise ValueError(f'QoS durations are non-negative, got {ns} ns')
    return {'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}


def duration_ns(value: Any) -> int:
    """Nanoseconds of a {sec, nsec} mapping (Foxy infinities become INFINITE_NS)."""
    sec, nsec = int(value['sec']), int(value['nsec'])
    if (sec, nsec) in _FOXY_INFINITE:
        return INFINITE_NS
    return min(sec * 1_000_000_000 + nsec, INFINITE_NS)


def policy_name(kind: str, value: Any) -> str:
    """Normalise an rmw policy given as int (rosbag2 <= v8) or name (v9) to its v9 name.

    Args:
        kind: One of `history`, `reliability`, `durability`, `liveliness`.
        value: The enum integer or a name in any case (`KEEP_LAST`, `keep_last`).

    Returns:
        The lower-case name, or `unknown` for anything not recognised.
    """
    names = _POLICIES[kind]
    if isinstance(value, bool):
        return 'unknown'
    if isinstance(value, int):
        return names.get(value, 'unknown')
    text = str(value).strip().lower()
    return text if text in names.values() else 'unknown'


def make_profile(
        *, history: int | str = 'keep_last', depth: int = 10,
        reliability: int | str = 'reliable', durability: int | str = 'volatile',
        deadline_ns: int = INFINITE_NS, lifespan_ns: int = INFINITE_NS,
        liveliness: int | str = 'automatic', liveliness_lease_duration_ns: int = INFINITE_NS,
        avoid_ros_namespace_conventions: bool = False) -> dict[str, Any]:
    """Build one QoS profile dict with rosbag2's keys, in rosbag2's order.

    Policies may be rmw enum integers (so rclpy's IntEnum policies pass straight through) or
    names. Durations are nanoseconds; INFINITE_NS is `rmw`'s infinite duration.

    Returns:
        A new dict ready for `offered_qos_yaml`.
    """
    if int(depth) < 0:
        raise ValueError(f'QoS depth must be >= 0, got {depth}')
    return {
        'history': policy_name('history', history),
        'depth': int(depth),
        'reliability': policy_name('reliability', reliability),
        'durability': policy_name('durability', durability),
        'deadline': duration(deadline_ns),
        'lifespan': duration(lifespan_ns),
        'liveliness': policy_name('liveliness', liveliness),
        'liveliness_lease_duration': duration(liveliness_lease_duration_ns),
        'avoid_ros_namespace_conventions': bool(avoid_ros_namespace_conventions),
    }


def RELIABLE_VOLATILE(depth: int = 10) -> dict[str, Any]:  # noqa: N802 (reads as a preset)
    """Reliable, volatile, keep-last `depth`: rclpy's default publisher QoS."""
    return make_profile(depth=depth, reliability='reliable', durability='volatile')


# rclpy.qos.qos_profile_sensor_data: keep_last 5, best_effort, volatile.
SENSOR_DATA = make_profile(depth=5, reliability='best_effort', durability='volatile')
# Maps, the Nav2 map_server way: keep_last 1, reliable, transient_local ("latched").
MAP_LATCHED = make_profile(depth=1, reliability='reliable', durability='transient_local')
# The local (rolling) map: keep_last 1, reliable, volatile. A rolling window is stale as soon
# as the vehicle moves, so late joiners get the next one (at map_rate_hz) rather than an old
# one; reliable, since Nav2's StaticLayer subscribes reliable (volatile unless
# map_subscribe_transient_local) and a best-effort publisher would not match it.
LOCAL_MAP = make_profile(depth=1, reliability='reliable', durability='volatile')


def normalize_profile(profile: Mapping[str, Any]) -> dict[str, Any]:
    """A complete profile dict from a possibly partial or v8-encoded mapping.

    Missing keys take `make_profile`'s defaults; enum integers become names; durations given
    as {sec, nsec} mappings are kept (Foxy infinities become RMW_DURATION_INFINITE).

    Raises:
        ValueError, TypeError, KeyError: A value cannot be interpreted.
    """
    kwargs: dict[str, Any] = {}
    for key in ('history', 'reliability', 'durability', 'liveliness'):
        if key in profile:
            kwargs[key] = profile[key]
    if 'depth' in profile:
        kwargs['depth'] = int(profile['depth'])
    for key in _DURATION_KEYS:
        if key in profile:
            kwargs[f'{key}_ns'] = duration_ns(profile[key])
    if 'avoid_ros_namespace_conventions' in profile:
        kwargs['avoid_ros_namespace_conventions'] = profile['avoid_ros_namespace_conventions']
    return make_profile(**kwargs)


def offered_qos_yaml(profiles: Iterable[Mapping[str, Any]]) -> str:
    """The `offered_qos_profiles` channel-metadata string for a list of profiles.

    Args:
        profiles: Profile mappings (e.g. the presets); each is normalised first.

    Returns:
        Block-style YAML as rosbag2 writes it (no trailing newline); `[]` for no profiles.
    """
    items = [normalize_profile(p) for p in profiles]
    if not items:
        return '[]'
    text = yaml.safe_dump(items, sort_keys=False, default_flow_style=False)
    return text.rstrip('\n')


def parse_offered_qos(yaml_text: str | None) -> list[dict[str, Any]]:
    """Parse an `offered_qos_profiles` value (v9 names or v8 integers) tolerantly.

    Args:
        yaml_text: The YAML string from MCAP channel metadata (or a v<=8 metadata.yaml).

    Returns:
        Normalised profile dicts; an empty list for empty, malformed or non-list input.
        Entries that are not mappings or cannot be interpreted are dropped.
    """
    if not yaml_text or not isinstance(yaml_text, str):
        return []
    try:
        items = yaml.safe_load(yaml_text)
    except yaml.YAMLError:
        return []
    if isinstance(items, Mapping):
        items = [items]
    if not isinstance(items, list):
        return []
    profiles = []
    for item in items:
        if not isinstance(item, Mapping):
            continue
        try:
            profiles.append(normalize_profile(item))
        except (ValueError, TypeError, KeyError):
            continue
    return profiles
