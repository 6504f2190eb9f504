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


def load_param_yaml(path: str | os.PathLike) -> dict[str, Any]:
    """The YAML mapping of a ROS 2 parameter file (node names to `ros__parameters`).

    Raises:
        ParameterError: One line naming the file: unreadable, not UTF-8 text, not valid YAML
            (with the line), or not a mapping.
    """
    try:
        text = Path(path).read_text(encoding='utf-8')
    except OSError as exc:
        raise ParameterError(f'cannot read parameter file {path}: '
                             f'{exc.strerror or exc}') from None
    except UnicodeDecodeError as exc:
        raise ParameterError(f'parameter file {path} is not a text file (byte {exc.start} '
                             'is not UTF-8)') from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' (line {mark.line + 1})' if mark is not None else ''
        problem = getattr(exc, 'problem', None) or ' '.join(str(exc).split())
        raise ParameterError(f'parameter file {path} is not valid YAML{where}: '
                             f'{problem}') from None
    if not isinstance(data, dict):
        raise ParameterError(f'parameter file {path} must map node names to '
                             f'"ros__parameters", got {type(data).__name__}')
    return data


def read_param_file(path: str | os.PathLike) -> dict[str, Any]:
    """Flat parameter values for node `grass_sim` from a ROS 2 parameter file.

    Wildcard sections (`/**`, `/*`) are applied first, then sections for `grass_sim` (also
    `/grass_sim` or `/ns/grass_sim`), so the node's own values win.

    Raises:
        ParameterError: Unreadable file, bad YAML (`load_param_yaml`), or no section for this
            node.
    """
    sections = _node_sections(load_param_yaml(path))
    wild = [v for p, v in sections if '*' in p]
    mine = [v for p, v in sections if '*' not in p and p.split('/')[-1] == 'grass_sim']
    if not wild and not mine:
        raise ParameterError(
            f'{path}: no "grass_sim:" or "/**:" section with "ros__parameters:"')
    values: dict[str, Any] = {}
    for section in wild + mine:
        values.update(_flatten(section))
    return values
