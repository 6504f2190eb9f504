# SPDX-License-Identifier: Apache-2.0
"""The node's ROS parameters: each `grass_sim.core.parameters.ParamDef` declared with a
`ParameterDescriptor` (description, range, read-only for the structural ones), so rclpy itself
rejects an out-of-range or mistyped value at startup and at run time. The conversion to the
core configs is `grass_sim.core.settings.settings_from_values`, shared with the replay; its
names are re-exported here for the node.
"""

from __future__ import annotations

from pathlib import Path
import sys
from typing import Any, Iterable

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.node import Node
from rclpy.parameter import Parameter
import yaml

from grass_sim.config import SolverConfig
from grass_sim.core.parameters import (
    all_params,
    MESSAGE_TYPES,
    ParamDef,
    QOS_CHOICES,
    STATIC_NAMES,
    STATIC_PARAMS,
    vehicle_params,
    VIEWPOINT_MODES,
)
from grass_sim.core.settings import (
    field_from_values,
    lod_from_values,
    MarkerLod,
    NodeSettings,
    Rates,
    Recording,
    settings_from_values,
    solver_from_values,
    vehicle_from_values,
    vehicle_names,
    Viewpoint,
)
from grass_sim.errors import GrassSimError

__all__ = ['all_params', 'check_change', 'declare_parameters', 'default_params_file', 'descriptor',
           'field_from_values', 'lod_from_values', 'MarkerLod', 'MESSAGE_TYPES', 'NodeSettings',
           'package_share_directory', 'parameter_values', 'parameters_yaml', 'ParamDef',
           'QOS_CHOICES', 'Rates', 'Recording', 'settings_from_values', 'solver_from_values',
           'STATIC_NAMES', 'STATIC_PARAMS', 'unknown_overrides', 'vehicle_from_values',
           'vehicle_names', 'vehicle_params', 'Viewpoint', 'VIEWPOINT_MODES',
           'warn_unknown_overrides']

PACKAGE = 'grass_sim'
"""Package name, used for the share directory."""

DEFAULT_PARAMS_FILE = Path('config') / 'grass_sim.yaml'
"""Default parameter file, relative to the package's share directory."""

def descriptor(param: ParamDef) -> ParameterDescriptor:
    """The `ParameterDescriptor` to declare `param` with."""
    out = ParameterDescriptor(
        name=param.name, description=param.description, read_only=param.read_only,
        dynamic_typing=param.dynamic_typing)
    if param.float_range is not None:
        out.floating_point_range = [FloatingPointRange(
            from_value=float(param.float_range[0]), to_value=float(param.float_range[1]))]
    if param.int_range is not None:
        out.integer_range = [IntegerRange(
            from_value=int(param.int_range[0]), to_value=int(param.int_range[1]))]
    return out


def declare_parameters(node: Node) -> list[str]:
    """Declare every node parameter on `node` and return the full names.

    The vehicle list is declared first; its names are validated before the per-vehicle
    parameters are declared.

    Raises:
        ParameterError: The vehicle list is invalid.
        rclpy.exceptions.InvalidParameterValueException: A value is out of its range.
        rclpy.exceptions.InvalidParameterTypeException: A value has the wrong type (e.g. an
            integer written for a double: write `1.0`, not `1`).
    """
    for param in STATIC_PARAMS:
        node.declare_parameter(param.name, param.default, descriptor(param))
    names = vehicle_names({'vehicles': node.get_parameter('vehicles').value})
    for name in names:
        for param in vehicle_params(name):
            node.declare_parameter(param.name, param.default, descriptor(param))
    return [p.name for p in all_params(names)]


def parameter_values(node: Node, names: Iterable[str]) -> dict[str, Any]:
    """Return the current value of each named parameter of `node`."""
    return {name: node.get_parameter(name).value for name in names}


def check_change(values: dict[str, Any], parameters: Iterable[Parameter],
                 solver: SolverConfig) -> SetParametersResult:
    """Whether the current `values` changed by `parameters` make valid settings together (the
    node's on-set callback: no side effects); `solver` is the solver config in effect."""
    values = dict(values)
    values.update({p.name: p.value for p in parameters if p.name in values})
    try:
        settings_from_values(values, solver)
    except (GrassSimError, TypeError, ValueError) as exc:
        return SetParametersResult(successful=False, reason=str(exc))
    return SetParametersResult(successful=True)


def parameters_yaml(node: Node, names: Iterable[str]) -> str:
    """The current values of the named parameters and `use_sim_time` of `node` as a parameter
    file (`/<node>: ros__parameters:`)."""
    values = parameter_values(node, names)
    values['use_sim_time'] = node.get_parameter('use_sim_time').value
    section = {node.get_fully_qualified_name(): {'ros__parameters': values}}
    return yaml.safe_dump(section, sort_keys=False, default_flow_style=None)


def warn_unknown_overrides(node: Node, declared: Iterable[str]) -> None:
    """Log each `unknown_overrides` name: per-vehicle keys of a vehicle not in `vehicles` at
    info level, the others as warnings."""
    for name in unknown_overrides(node, declared):
        if name.startswith('vehicles.'):
            node.get_logger().info(f'ignoring {name}: that vehicle is not in "vehicles"')
        else:
            node.get_logger().warning(f'ignoring unknown parameter {name}')


def unknown_overrides(node: Node, declared: Iterable[str]) -> list[str]:
    """Return override names (from `--params-file` or `-p`) that were never declared.

    These are usually typos or per-vehicle keys of a vehicle missing from `vehicles`.
    """
    overrides = getattr(node, '_parameter_overrides', {}) or {}
    known = set(declared) | {'use_sim_time', 'start_type_description_service'}
    return sorted(name for name in overrides if name not in known and not name.startswith('qos_'))


def package_share_directory() -> Path:
    """Return the package's share directory, through the ament index if it is set up.

    Falls back to `<sys.prefix>/share/grass_sim` when `AMENT_PREFIX_PATH` is unset or does not
    list the package (as with a plain pip install of the PyPI ROS wheels).
    """
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory(PACKAGE))
    except (ImportError, LookupError, OSError, ValueError):
        return Path(sys.prefix) / 'share' / PACKAGE


def default_params_file() -> Path | None:
    """Return the installed default parameter file, or None if it is not installed."""
    path = package_share_directory() / DEFAULT_PARAMS_FILE
    return path if path.is_file() else None
