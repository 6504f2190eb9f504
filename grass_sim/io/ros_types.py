"""ROS 2 message definitions and type hashes read from the installed `share/` files, no rclpy.

`message_definition` rebuilds the concatenated `ros2msg` text that rosbag2 Jazzy stores as an
MCAP schema (rosbag2_cpp `LocalMessageDefinitionSource::get_full_text`):

* the root type's `.msg` file verbatim (comments included), with no delimiter before it;
* then, depth first, for each dependency not yet written: a newline, a line of 80 `=`, a line
  `MSG: <dep>` and that dependency's `.msg` text, followed at once by its own dependencies;
* a type's dependencies are the non-primitive field types its text names (same regular
  expression as rosbag2), qualified with the type's own package when written bare, visited in
  sorted order (rosbag2 keeps them in a `std::set`); every dependency is written only once;
* `<dep>` is spelled as the field type is (`std_msgs/Header`, not `std_msgs/msg/Header`).

Files are looked up under `<prefix>/share/<pkg>/msg/` for each `AMENT_PREFIX_PATH` entry, then
`sys.prefix` (the PyPI wheels install there and do not set `AMENT_PREFIX_PATH`).
"""

import functools
import json
import os
from pathlib import Path
import re
import sys

from grass_sim.errors import GrassSimError

DELIMITER = '=' * 80 + '\n'
MAX_DEPTH = 50

# rosbag2's MSG_FIELD_TYPE_REGEX: the type at the start of each line ("foo_msgs/Bar[] bar").
_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_PRIMITIVES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string',
})
_ROS_NAME = '[a-zA-Z][a-zA-Z0-9_]*'
_TYPE_NAME = re.compile(f'^({_ROS_NAME})/(?:({_ROS_NAME})/)?({_ROS_NAME})$')


def split_type_name(type_name: str) -> tuple[str, str, str]:
    """Split `pkg/msg/Type` or `pkg/Type` into (package, namespace, name).

    Args:
        type_name: A ROS 2 interface name such as `geometry_msgs/msg/PoseStamped`.

    Returns:
        (package, namespace, name); the namespace defaults to `msg`.

    Raises:
        GrassSimError: The name is not of either form.
    """
    match = _TYPE_NAME.match(type_name or '')
    if match is None:
        raise GrassSimError(f'not a ROS 2 type name: {type_name!r} (expected pkg/msg/Type)')
    package, namespace, name = match.groups()
    return package, namespace or 'msg', name


def normalize_type_name(type_name: str) -> str:
    """Return the `pkg/msg/Type` spelling of `type_name` (used for schema and topic types)."""
    package, namespace, name = split_type_name(type_name)
    return f'{package}/{namespace}/{name}'


def share_dirs() -> list[Path]:
    """The `share/` directories searched, in order: `AMENT_PREFIX_PATH` entries, `sys.prefix`."""
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    dirs: list[Path] = []
    for prefix in prefixes:
        share = Path(prefix) / 'share'
        if share not in dirs:
            dirs.append(share)
    return dirs


def _interface_file(type_name: str, suffix: str) -> Path:
    """Find `share/<pkg>/<ns>/<Type><suffix>`; raise `GrassSimError` naming the type if absent."""
    package, namespace, name = split_type_name(type_name)
    relative = Path(package) / namespace / f'{name}{suffix}'
    for share in share_dirs():
        candidate = share / relative
        if candidate.is_file():
            return candidate
    searched = ', '.join(str(d) for d in share_dirs())
    raise GrassSimError(
        f'unknown ROS type {type_name!r}: no {relative} under {searched} '
        '(is its *_msgs package installed?)')


@functools.lru_cache(maxsize=None)
def _msg_text(type_name: str) -> str:
    """The `.msg` file text of `type_name`, verbatim."""
    return _interface_file(type_name, '.msg').read_text(encoding='utf-8')


def msg_dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types named in a `.msg` text, rosbag2-style, sorted and unique.

    Args:
        text: The `.msg` file text.
        package: The package of the type that `text` defines; qualifies bare type names.

    Returns:
        Dependency names spelled `pkg/Type` (or as written when already qualified).
    """
    dependencies = set()
    for match in _FIELD_TYPE.finditer(text):
        field_type = match.group(1)
        if field_type in _PRIMITIVES:
            continue
        dependencies.add(field_type if '/' in field_type else f'{package}/{field_type}')
    return sorted(dependencies)


def _append_recursive(type_name: str, seen: set[str], depth: int) -> str:
    """The text of `type_name` plus every dependency not in `seen` (which it updates)."""
    if depth <= 0:
        raise GrassSimError(f'message definition of {type_name!r} nests too deeply')
    text = _msg_text(normalize_type_name(type_name))
    result = text
    for dependency in msg_dependencies(text, split_type_name(type_name)[0]):
        if dependency in seen:
            continue
        seen.add(dependency)
        result += '\n' + DELIMITER + f'MSG: {dependency}\n'
        result += _append_recursive(dependency, seen, depth - 1)
    return result


@functools.lru_cache(maxsize=None)
def _definition(type_name: str) -> str:
    return _append_recursive(type_name, set(), MAX_DEPTH)


def message_definition(type_name: str) -> str:
    """The concatenated `ros2msg` definition rosbag2 Jazzy would store for `type_name`.

    Args:
        type_name: `pkg/msg/Type` (or `pkg/Type`), e.g. `geometry_msgs/msg/PoseStamped`.

    Returns:
        The schema text (cached per type).

    Raises:
        GrassSimError: The type or one of its dependencies has no installed `.msg` file.
    """
    return _definition(normalize_type_name(type_name))


@functools.lru_cache(maxsize=None)
def _hash(type_name: str) -> str:
    path = _interface_file(type_name, '.json')
    try:
        description = json.loads(path.read_text(encoding='utf-8'))
        entry = description['type_hashes'][0]
        hash_string = entry['hash_string']
    except (OSError, ValueError, KeyError, IndexError, TypeError) as exc:
        raise GrassSimError(f'{path}: no type_hashes[0].hash_string ({exc})') from None
    if entry.get('type_name', type_name) != type_name or not hash_string.startswith('RIHS01_'):
        raise GrassSimError(f'{path}: first type hash is not an RIHS01 hash of {type_name}')
    return hash_string


def type_hash(type_name: str) -> str:
    """The RIHS01 type hash of `type_name` from `share/<pkg>/msg/<Type>.json` (cached).

    Args:
        type_name: `pkg/msg/Type` (or `pkg/Type`).

    Returns:
        A string such as `RIHS01_10f3...` (what rosbag2 stores as `topic_type_hash`).

    Raises:
        GrassSimError: The type is not installed or its `.json` file holds no RIHS01 hash.
    """
    return _hash(normalize_type_name(type_name))
