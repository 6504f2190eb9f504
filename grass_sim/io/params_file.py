"""ROS 2 parameter files read without ROS: the flat `name: value` parameters of one node, as
`--params-file` would give them (the replay reads the node's parameters from one)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import yaml

from grass_sim.errors import ParameterError


def _node_sections(data: Any, path: tuple[str, ...] = ()) -> list[tuple[str, dict]]:
    """(node path, ros__parameters) of every section of a parameter file."""
    sections = []
    if isinstance(data, dict):
        for key, value in data.items():
            if key == 'ros__parameters' and isinstance(value, dict):
                sections.append(('/'.join(path), value))
            elif isinstance(value, dict):
                sections.extend(_node_sections(value, path + (str(key).strip('/'),)))
    return sections


def _flatten(values: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
    """Nested parameter dicts to dotted names (`field: {size: ..}` -> `field.size`)."""
    flat: dict[str, Any] = {}
    for key, value in values.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            flat.update(_flatten(value, name + '.'))
        else:
            flat[name] = value
    return flat


def read_param_file(path: str | os.PathLike) -> dict[str, Any]:
    """Flat parameter values for node `grass_sim` from a ROS 2 parameter file.

    Wildcard sections (`/**`, `/*`) are applied first, then sections for `grass_sim` (also
    `/grass_sim` or `/ns/grass_sim`), so the node's own values win.

    Raises:
        ParameterError: Unreadable file, bad YAML, or no section for this node.
    """
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding='utf-8'))
    except OSError as exc:
        raise ParameterError(f'{path}: cannot read the parameter file ({exc.strerror})') from None
    except UnicodeDecodeError as exc:
        raise ParameterError(f'{path}: not a text file (byte {exc.start} is not UTF-8)') from None
    except yaml.YAMLError as exc:
        raise ParameterError(f'{path}: not valid YAML ({" ".join(str(exc).split())})') from None
    sections = _node_sections(data)
    wild = [v for p, v in sections if '*' in p]
    mine = [v for p, v in sections if '*' not in p and p.split('/')[-1] == 'grass_sim']
    if not wild and not mine:
        raise ParameterError(
            f'{path}: no "grass_sim:" or "/**:" section with "ros__parameters:"')
    values: dict[str, Any] = {}
    for section in wild + mine:
        values.update(_flatten(section))
    return values
