# SPDX-License-Identifier: Apache-2.0
"""The node's ROS parameters: declarations with descriptors, and conversion to the core configs.

Every parameter is declared with a `ParameterDescriptor` (description, range, read-only for the
structural ones), so rclpy itself rejects an out-of-range or mistyped value at startup and at
run time. Cross-parameter rules live in the config dataclasses and in `settings_from_values`,
a pure function from parameter names to values: the node calls it on the proposed values in its
on-set callback (validation, no side effects) and applies the result in its post-set callback.

Per-vehicle parameters are named `vehicles.<name>.<key>`; in a parameter file write them with
dotted keys beside the `vehicles` list, e.g. `vehicles.tank.topic: tank/pose`.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from pathlib import Path
import re
import sys
from typing import Any, Iterable, Mapping

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node

from grass_sim.config import FieldConfig, parse_precision, SolverConfig, VehicleSpec
from grass_sim.core.inputs import InputLimits
from grass_sim.core.lod import LodConfig
from grass_sim.errors import ParameterError

PACKAGE = 'grass_sim'
"""Package name, used for the share directory."""

DEFAULT_PARAMS_FILE = Path('config') / 'grass_sim.yaml'
"""Default parameter file, relative to the package's share directory."""

MESSAGE_TYPES = ('PoseStamped', 'Odometry')
"""Accepted values of `vehicles.<name>.type`."""

QOS_CHOICES = ('sensor_data', 'reliable')
"""Accepted values of `vehicles.<name>.qos`."""

VIEWPOINT_MODES = ('vehicle', 'point', 'topic')
"""Accepted values of `viewpoint.mode`."""

_NAME_RE = re.compile(r'^[A-Za-z][A-Za-z0-9_]*$')
_DEVICE_RE = re.compile(r'^(auto|cpu|cuda(:[0-9]+)?)$')

_SOLVER_FIELD_PARAMS = {
    'attenuation': 'propagation.attenuation', 'life_threshold': 'propagation.life_threshold',
    'max_generations': 'propagation.max_generations', 'bend_gain': 'bending.gain',
    'weight_': 'bending.weights', 'spring_tau': 'bending.spring_tau',
    'plasticity': 'bending.plasticity'}
"""SolverConfig field (prefix of its error messages) -> parameter name."""

_FIELD = FieldConfig()
_SOLVER = SolverConfig()
_VEHICLE = VehicleSpec()
_LOD = LodConfig()
_LIMITS = InputLimits()
_LOD_ON = True
"""Default of `lod.enabled`: on, since with `lod.blades_near_vehicles` (the default) the map is
the same as without levels of detail, while the simulation skips far patches."""
_LOD_RO = ' Read-only: the simulation cannot change its levels of detail in place.'
TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class ParamDef:
    """One declared parameter: name, default and what its descriptor says."""

    name: str
    """Full parameter name, e.g. `field.size`."""
    default: Any
    """Default value; its Python type fixes the parameter type (unless dynamically typed)."""
    description: str
    """One line for `ros2 param describe`, with the unit."""
    read_only: bool = False
    """Structural parameters can only be set at startup."""
    float_range: tuple[float, float] | None = None
    """Inclusive range of a double parameter."""
    int_range: tuple[int, int] | None = None
    """Inclusive range of an integer parameter."""
    dynamic_typing: bool = False
    """Whether the value may change type (precision: `3` or `exact`)."""

    def descriptor(self) -> ParameterDescriptor:
        """Return the `ParameterDescriptor` to declare this parameter with."""
        descriptor = ParameterDescriptor(
            name=self.name, description=self.description, read_only=self.read_only,
            dynamic_typing=self.dynamic_typing)
        if self.float_range is not None:
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=float(self.float_range[0]), to_value=float(self.float_range[1]))]
        if self.int_range is not None:
            descriptor.integer_range = [IntegerRange(
                from_value=int(self.int_range[0]), to_value=int(self.int_range[1]))]
        return descriptor


def _floats(values: Iterable[float]) -> list[float]:
    return [float(v) for v in values]


STATIC_PARAMS: tuple[ParamDef, ...] = (
    # Field layout: structural, read-only.
    ParamDef('field.size', _floats(_FIELD.size),
             'Field extent along x and y [m], rounded up to whole cells.', True),
    ParamDef('field.center', _floats(_FIELD.center), 'Field centre (x, y) in frame_id [m].', True),
    ParamDef('field.cell_size', _FIELD.cell_size, 'Edge of a square culling cell [m].', True,
             float_range=(0.05, 100.0)),
    ParamDef('field.patches_per_cell', _FIELD.patches_per_cell,
             'Patches along each cell edge.', True, int_range=(1, 64)),
    ParamDef('field.blades_per_cell', _FIELD.blades_per_cell,
             'Blades per cell; a square (patches_per_cell * k)^2.', True,
             int_range=(1, 1_048_576)),
    ParamDef('field.segments', _FIELD.segments, 'Skeleton segments per blade.', True,
             int_range=(1, 16)),
    ParamDef('field.height_range', _floats(_FIELD.height_range),
             'Blade rest height (min, max) [m].', True),
    ParamDef('field.width_range', _floats(_FIELD.width_range),
             'Blade width (min, max) [m], drawing only.', True),
    ParamDef('field.stiffness_range', _floats(_FIELD.stiffness_range),
             'Relative blade stiffness (min, max), 1 = nominal.', True),
    ParamDef('field.lean_max', _FIELD.lean_max, 'Largest random rest lean from vertical [rad].',
             True, float_range=(0.0, 1.5)),
    ParamDef('field.seed', _FIELD.seed, 'Random seed for planting.', True,
             int_range=(0, 2**31 - 1)),
    ParamDef('vehicles', [_VEHICLE.name],
             'Vehicle names; each has vehicles.<name>.{topic,type,mesh,scale,offset,qos}.', True),
    # Solver: may change at run time.
    ParamDef('precision', _SOLVER.precision,
             'Collision precision: OBB-tree depth 0..8 or "exact" (triangles).',
             dynamic_typing=True),
    ParamDef('propagation.attenuation', _SOLVER.attenuation,
             'att: share of the parent force a child blade receives.', float_range=(0.0, 1.0)),
    ParamDef('propagation.life_threshold', _SOLVER.life_threshold,
             'L: a blade whose force magnitude is <= L stops propagating [m/s].',
             float_range=(0.0, 100.0)),
    ParamDef('propagation.max_generations', _SOLVER.max_generations,
             'Most generations the force spreads from directly hit blades.', int_range=(0, 64)),
    ParamDef('bending.gain', _SOLVER.bend_gain,
             'Scale from force [m/s] to base offset [m] per step; > 0.',
             float_range=(0.0, 10.0)),
    ParamDef('bending.weights',
             _floats((_SOLVER.weight_m, _SOLVER.weight_a, _SOLVER.weight_b, _SOLVER.weight_c)),
             'Weights (m, a, b, c) of P(s) = m s^3 / 6 + a s^2 + b s + c.'),
    ParamDef('bending.spring_tau', _SOLVER.spring_tau,
             'Time constant of the elastic spring-back [s]; > 0.', float_range=(0.0, 1000.0)),
    ParamDef('bending.plasticity', _SOLVER.plasticity,
             'Share of a contact tilt kept as lodging after the vehicle left.',
             float_range=(0.0, 1.0)),
    # Rates: may change at run time; 0 turns the periodic output off.
    ParamDef('sim_rate_hz', 50.0, 'Simulation step rate [Hz].', float_range=(1.0, 1000.0)),
    ParamDef('map_rate_hz', 2.0,
             'Periodic trampling map publish rate [Hz]; it is also published after every step'
             ' that changed it; 0 = only then.', float_range=(0.0, 100.0)),
    ParamDef('marker_rate_hz', 10.0, 'MarkerArray publish rate [Hz]; 0 = off.',
             float_range=(0.0, 100.0)),
    # Structural output settings.
    ParamDef('map.resolution', 0.25, 'Trampling map cell edge [m].', True,
             float_range=(0.01, 10.0)),
    ParamDef('frame_id', 'map', 'Field frame; poses in other frames are skipped.', True),
    # Input bounds (grass_sim.core.inputs): structural.
    ParamDef('max_speed', _LIMITS.max_speed,
             'Largest vehicle speed [m/s]: a faster given velocity is rejected; a pose that jumps'
             ' farther than max_speed * elapsed stamp time + 1 m is a teleport (re-seeded).',
             True, float_range=(0.1, 1000.0)),
    ParamDef('max_yaw_rate', _LIMITS.max_yaw_rate,
             'Largest angular rate |omega| of a given twist [rad/s]; faster is rejected.', True,
             float_range=(0.1, 1000.0)),
    ParamDef('future_tolerance_s', _LIMITS.future_tolerance_s,
             'Poses stamped more than this after the node clock are dropped [s].', True,
             float_range=(0.0, 3600.0)),
    ParamDef('device', 'auto', 'Warp device: auto, cpu, cuda or cuda:N.', True),
    # Viewpoint of the level of detail.
    ParamDef('viewpoint.mode', 'vehicle',
             'Where the level of detail is centred: vehicle, point or topic (a PoseStamped).'),
    ParamDef('viewpoint.vehicle', '', 'Vehicle followed in vehicle mode; empty = the first.'),
    ParamDef('viewpoint.point', [0.0, 0.0, 0.0], 'Fixed viewpoint (x, y, z) in frame_id [m].'),
    ParamDef('viewpoint.yaw', 0.0,
             'Heading of the fixed viewpoint in point mode, frame_id [rad]: the centre of'
             ' lod.fov (vehicle and topic modes use the pose\'s heading).',
             float_range=(-TWO_PI, TWO_PI)),
    ParamDef('viewpoint.topic', 'viewpoint',
             'PoseStamped topic of the viewpoint in topic mode (relative).', True),
    # Level of detail (grass_sim.core.lod): structural, the simulation cannot change it in place.
    ParamDef('lod.enabled', _LOD_ON,
             'Simulate by levels of detail (blades near the viewpoint, billboards, ground);'
             ' with lod.blades_near_vehicles the map is the same as without.' + _LOD_RO, True),
    ParamDef('lod.blade_far', _LOD.blade_far,
             'd1: blades thin out (eq. 3) and fade into billboards from here [m].' + _LOD_RO,
             True, float_range=(0.0, 10_000.0)),
    ParamDef('lod.billboard_far', _LOD.billboard_far,
             'd2 (> d1): only billboards beyond this distance [m].' + _LOD_RO, True,
             float_range=(0.0, 10_000.0)),
    ParamDef('lod.ground_near', _LOD.ground_near,
             "d1' (>= d2): billboards fade into the ground from here [m]." + _LOD_RO, True,
             float_range=(0.0, 10_000.0)),
    ParamDef('lod.ground_far', _LOD.ground_far,
             "d2' (> d1'): only the ground beyond this distance [m]." + _LOD_RO, True,
             float_range=(0.0, 10_000.0)),
    ParamDef('lod.fov', _LOD.fov,
             'Horizontal field of view centred on the viewpoint heading, (0, 2 pi] [rad];'
             ' cells wholly outside it are culled; 2 pi = none.' + _LOD_RO, True,
             float_range=(0.0, TWO_PI)),
    ParamDef('lod.blades_near_vehicles', _LOD.blades_near_vehicles,
             'Keep patches within lod.vehicle_radius of a vehicle at blade level, so the map'
             ' does not depend on the viewpoint; false = the paper\'s pure viewpoint LOD.'
             + _LOD_RO, True),
    ParamDef('lod.vehicle_radius', _LOD.vehicle_radius,
             'Radius around each vehicle kept at blade level [m].' + _LOD_RO, True,
             float_range=(0.0, 10_000.0)),
    # Marker budget.
    ParamDef('markers.max_blades', 25_000,
             'Most blades drawn as lines; when the blade level holds more, the patches nearest'
             ' the viewpoint keep their blades and the others are drawn as billboards.',
             int_range=(0, 5_000_000)),
    # Session recording (issue 4).
    ParamDef('record.path', '',
             'Record the session to this MCAP file (rosbag2 layout); empty = off.', True),
    ParamDef('record.markers', True, 'Also record ~/markers (when recording).'),
    ParamDef('record.marker_rate_hz', 2.0,
             'Most recorded MarkerArrays per second of log time [Hz]; 0 = every published one.',
             float_range=(0.0, 100.0)),
)
"""Every parameter that does not depend on the vehicle list."""

STATIC_NAMES = frozenset(p.name for p in STATIC_PARAMS)


def vehicle_params(name: str) -> tuple[ParamDef, ...]:
    """Return the definitions of the per-vehicle parameters `vehicles.<name>.*` (read-only).

    Args:
        name: Vehicle name, as listed in `vehicles`.
    """
    prefix = f'vehicles.{name}.'
    return (
        ParamDef(prefix + 'topic', f'{name}/pose', 'Pose topic of the vehicle (relative).', True),
        ParamDef(prefix + 'type', 'PoseStamped', 'Pose message type: PoseStamped or Odometry.',
                 True),
        ParamDef(prefix + 'mesh', _VEHICLE.mesh, 'Mesh file (STL, OBJ, PLY, GLB) or builtin:tank.',
                 True),
        ParamDef(prefix + 'scale', _floats(_VEHICLE.scale), 'Mesh scale per axis.', True),
        ParamDef(prefix + 'offset', _floats(_VEHICLE.offset),
                 'Mesh offset after scaling, vehicle frame [m].', True),
        ParamDef(prefix + 'qos', 'sensor_data', 'Subscription QoS: sensor_data or reliable.',
                 True),
    )


@dataclass(frozen=True)
class Rates:
    """Timer rates of the node [Hz]; 0 turns the periodic map or marker output off."""

    sim_hz: float = 50.0
    """Simulation step rate [Hz]."""
    map_hz: float = 2.0
    """Trampling map publish rate [Hz]."""
    marker_hz: float = 10.0
    """MarkerArray publish rate [Hz]."""


@dataclass(frozen=True)
class Viewpoint:
    """Where the markers are detailed."""

    mode: str = 'vehicle'
    """`vehicle`, `point` or `topic`."""
    vehicle: str = ''
    """Followed vehicle in `vehicle` mode (resolved: never empty when vehicles exist)."""
    point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Fixed point in `point` mode (and before anything else is known), frame_id [m]."""
    yaw: float = 0.0
    """Heading of the fixed point, frame_id [rad] (the centre of `lod.fov`)."""
    topic: str = 'viewpoint'
    """PoseStamped topic in `topic` mode."""


@dataclass(frozen=True)
class MarkerLod:
    """Budget of the MarkerArray (where things are drawn follows the levels of detail)."""

    max_blades: int = 25_000
    """Most blades drawn as lines."""


@dataclass(frozen=True)
class Recording:
    """Session recording (issue 4)."""

    path: str = ''
    """MCAP file to record to; empty = no recording (structural)."""
    markers: bool = True
    """Whether ~/markers are recorded too (run time)."""
    marker_rate_hz: float = 2.0
    """Most recorded MarkerArrays per second of log time [Hz]; 0 = every one (run time)."""


@dataclass(frozen=True)
class NodeSettings:
    """Everything the node needs, converted from its parameters."""

    field: FieldConfig
    """Field layout (structural)."""
    solver: SolverConfig
    """Solver tuning (run time)."""
    vehicles: tuple[VehicleSpec, ...]
    """Vehicles; `extra` holds `topic`, `type` and `qos` for the node."""
    map_resolution: float
    """Trampling map cell edge [m] (structural)."""
    frame_id: str
    """Field frame (structural)."""
    device: str
    """Warp device (structural)."""
    rates: Rates
    """Timer rates (run time)."""
    viewpoint: Viewpoint
    """Viewpoint (run time, except the topic)."""
    markers: MarkerLod
    """Marker budget (run time)."""
    lod: LodConfig
    """Bands and field of view of the levels of detail (structural); the markers follow them
    also when `lod_enabled` is false."""
    lod_enabled: bool
    """Whether the simulation itself runs by levels of detail (structural)."""
    record: Recording
    """Session recording."""
    inputs: InputLimits = _LIMITS
    """Bounds on vehicle inputs (structural)."""


def _float(values: Mapping[str, Any], name: str) -> float:
    value = values[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f'{name} must be a number, got {value!r}')
    if not math.isfinite(value):
        raise ParameterError(f'{name} must be finite, got {value!r}')
    return float(value)


def _int(values: Mapping[str, Any], name: str) -> int:
    value = values[name]
    if isinstance(value, bool) or not isinstance(value, int):
        raise ParameterError(f'{name} must be an integer, got {value!r}')
    return int(value)


def _str(values: Mapping[str, Any], name: str) -> str:
    value = values[name]
    if not isinstance(value, str):
        raise ParameterError(f'{name} must be a string, got {value!r}')
    return value


def _vector(values: Mapping[str, Any], name: str, length: int) -> tuple[float, ...]:
    value = values[name]
    try:
        if isinstance(value, (str, bytes)) or any(isinstance(v, bool) for v in value):
            raise TypeError('not a list of numbers')     # '12' is not [1.0, 2.0]
        items = [float(v) for v in value]
    except (TypeError, ValueError, OverflowError):
        raise ParameterError(f'{name} must be a list of {length} numbers, got {value!r}') from None
    if len(items) != length:
        raise ParameterError(f'{name} must have {length} values, got {len(items)}')
    if not all(math.isfinite(v) for v in items):
        raise ParameterError(f'{name} must be finite, got {items!r}')
    return tuple(items)


def _choice(values: Mapping[str, Any], name: str, choices: tuple[str, ...]) -> str:
    value = _str(values, name)
    if value not in choices:
        raise ParameterError(f'{name} must be one of {", ".join(choices)}; got {value!r}')
    return value


def field_from_values(values: Mapping[str, Any]) -> FieldConfig:
    """Return the `FieldConfig` of the `field.*` parameters; raise `ParameterError` if bad."""
    return FieldConfig(
        size=_vector(values, 'field.size', 2),
        center=_vector(values, 'field.center', 2),
        cell_size=_float(values, 'field.cell_size'),
        patches_per_cell=_int(values, 'field.patches_per_cell'),
        blades_per_cell=_int(values, 'field.blades_per_cell'),
        segments=_int(values, 'field.segments'),
        height_range=_vector(values, 'field.height_range', 2),
        width_range=_vector(values, 'field.width_range', 2),
        stiffness_range=_vector(values, 'field.stiffness_range', 2),
        lean_max=_float(values, 'field.lean_max'),
        seed=_int(values, 'field.seed'))


def solver_from_values(values: Mapping[str, Any],
                       base: SolverConfig | None = None) -> SolverConfig:
    """Return the `SolverConfig` of the solver parameters; raise `ParameterError` if bad.

    Args:
        values: Parameter values by name.
        base: Config whose unparameterised fields (`eqn_min`, `ground_clearance`) are kept.
    """
    m, a, b, c = _vector(values, 'bending.weights', 4)
    changes = {
        'precision': parse_precision(values['precision']),
        'attenuation': _float(values, 'propagation.attenuation'),
        'life_threshold': _float(values, 'propagation.life_threshold'),
        'max_generations': _int(values, 'propagation.max_generations'),
        'bend_gain': _float(values, 'bending.gain'),
        'weight_m': m, 'weight_a': a, 'weight_b': b, 'weight_c': c,
        'spring_tau': _float(values, 'bending.spring_tau'),
        'plasticity': _float(values, 'bending.plasticity')}
    try:
        return (base or SolverConfig()).replace(**changes)
    except ParameterError as exc:
        text = str(exc)
        for key, name in _SOLVER_FIELD_PARAMS.items():
            if text.startswith(key):
                raise ParameterError(f'{name}: {text}') from None
        raise


def vehicle_names(values: Mapping[str, Any]) -> tuple[str, ...]:
    """Return the validated `vehicles` list: unique names of letters, digits and `_`."""
    names = values['vehicles']
    if (not isinstance(names, (list, tuple))
            or not all(isinstance(n, str) for n in names)):
        raise ParameterError(f'vehicles must be a list of names, got {names!r}')
    names = tuple(names)
    for name in names:
        if not _NAME_RE.match(name):
            raise ParameterError(
                f'vehicles: {name!r} is not a valid name (a letter, then letters, digits, _)')
    if len(set(names)) != len(names):
        raise ParameterError(f'vehicles must be unique, got {list(names)!r}')
    return names


def vehicle_from_values(values: Mapping[str, Any], name: str) -> VehicleSpec:
    """Return the `VehicleSpec` of `vehicles.<name>.*`, with topic, type and qos in `extra`."""
    prefix = f'vehicles.{name}.'
    topic = _str(values, prefix + 'topic').strip()
    if not topic:
        raise ParameterError(f'{prefix}topic must not be empty')
    scale = _vector(values, prefix + 'scale', 3)
    if any(s == 0.0 for s in scale):
        raise ParameterError(f'{prefix}scale must not contain 0, got {scale!r}')
    return VehicleSpec(
        name=name, mesh=_str(values, prefix + 'mesh'), scale=scale,
        offset=_vector(values, prefix + 'offset', 3),
        extra={'topic': topic, 'type': _choice(values, prefix + 'type', MESSAGE_TYPES),
               'qos': _choice(values, prefix + 'qos', QOS_CHOICES)})


def _viewpoint(values: Mapping[str, Any], names: tuple[str, ...]) -> Viewpoint:
    mode = _choice(values, 'viewpoint.mode', VIEWPOINT_MODES)
    vehicle = _str(values, 'viewpoint.vehicle')
    if vehicle and vehicle not in names:
        raise ParameterError(
            f'viewpoint.vehicle must be one of vehicles {list(names)!r}, got {vehicle!r}')
    if mode == 'vehicle' and not names:
        raise ParameterError('viewpoint.mode is "vehicle" but there are no vehicles')
    topic = _str(values, 'viewpoint.topic').strip()
    if not topic:
        raise ParameterError('viewpoint.topic must not be empty')
    return Viewpoint(mode=mode, vehicle=vehicle or (names[0] if names else ''),
                     point=_vector(values, 'viewpoint.point', 3),
                     yaw=_float(values, 'viewpoint.yaw'), topic=topic)


def _rates(values: Mapping[str, Any]) -> Rates:
    rates = Rates(sim_hz=_float(values, 'sim_rate_hz'), map_hz=_float(values, 'map_rate_hz'),
                  marker_hz=_float(values, 'marker_rate_hz'))
    if rates.sim_hz <= 0.0:
        raise ParameterError(f'sim_rate_hz must be > 0, got {rates.sim_hz!r}')
    if rates.map_hz < 0.0 or rates.marker_hz < 0.0:
        raise ParameterError('map_rate_hz and marker_rate_hz must be >= 0')
    return rates


def _markers(values: Mapping[str, Any]) -> MarkerLod:
    lod = MarkerLod(max_blades=_int(values, 'markers.max_blades'))
    if lod.max_blades < 0:
        raise ParameterError(f'markers.max_blades must be >= 0, got {lod.max_blades!r}')
    return lod


def _bool(values: Mapping[str, Any], name: str) -> bool:
    value = values[name]
    if not isinstance(value, bool):
        raise ParameterError(f'{name} must be true or false, got {value!r}')
    return value


def lod_from_values(values: Mapping[str, Any]) -> LodConfig:
    """Return the `LodConfig` of the `lod.*` parameters; raise `ParameterError` if bad.

    The bands must be ordered: blade_far < billboard_far <= ground_near < ground_far.
    """
    return LodConfig(
        blade_far=_float(values, 'lod.blade_far'),
        billboard_far=_float(values, 'lod.billboard_far'),
        ground_near=_float(values, 'lod.ground_near'),
        ground_far=_float(values, 'lod.ground_far'), fov=_float(values, 'lod.fov'),
        blades_near_vehicles=_bool(values, 'lod.blades_near_vehicles'),
        vehicle_radius=_float(values, 'lod.vehicle_radius'))


def _recording(values: Mapping[str, Any]) -> Recording:
    rate = _float(values, 'record.marker_rate_hz')
    if rate < 0.0:
        raise ParameterError(f'record.marker_rate_hz must be >= 0 Hz, got {rate!r}')
    return Recording(path=_str(values, 'record.path').strip(),
                     markers=_bool(values, 'record.markers'), marker_rate_hz=rate)


def settings_from_values(values: Mapping[str, Any],
                         base_solver: SolverConfig | None = None) -> NodeSettings:
    """Convert parameter values to `NodeSettings`, checking every rule; no side effects.

    Args:
        values: Every declared parameter's value by full name.
        base_solver: Solver config whose unparameterised fields are kept.

    Returns:
        The settings.

    Raises:
        ParameterError: A value is invalid; the message names the parameter and says why.
    """
    names = vehicle_names(values)
    resolution = _float(values, 'map.resolution')
    if resolution <= 0.0:
        raise ParameterError(f'map.resolution must be > 0 m, got {resolution!r}')
    frame_id = _str(values, 'frame_id').strip()
    if not frame_id:
        raise ParameterError('frame_id must not be empty')
    device = _str(values, 'device').strip().lower()
    if not _DEVICE_RE.match(device):
        raise ParameterError(f'device must be auto, cpu, cuda or cuda:N, got {device!r}')
    return NodeSettings(
        field=field_from_values(values), solver=solver_from_values(values, base_solver),
        vehicles=tuple(vehicle_from_values(values, n) for n in names),
        map_resolution=resolution, frame_id=frame_id, device=device, rates=_rates(values),
        viewpoint=_viewpoint(values, names), markers=_markers(values),
        lod=lod_from_values(values), lod_enabled=_bool(values, 'lod.enabled'),
        record=_recording(values), inputs=_limits(values))


def _limits(values: Mapping[str, Any]) -> InputLimits:
    try:
        return InputLimits(max_speed=_float(values, 'max_speed'),
                           max_yaw_rate=_float(values, 'max_yaw_rate'),
                           future_tolerance_s=_float(values, 'future_tolerance_s'))
    except ParameterError as exc:
        raise ParameterError(f'input bounds: {exc}') from None


def all_params(names: Iterable[str]) -> tuple[ParamDef, ...]:
    """Return the static definitions followed by those of each named vehicle."""
    defs = list(STATIC_PARAMS)
    for name in names:
        defs.extend(vehicle_params(name))
    return tuple(defs)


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
        node.declare_parameter(param.name, param.default, param.descriptor())
    names = vehicle_names({'vehicles': node.get_parameter('vehicles').value})
    for name in names:
        for param in vehicle_params(name):
            node.declare_parameter(param.name, param.default, param.descriptor())
    return [p.name for p in all_params(names)]


def parameter_values(node: Node, names: Iterable[str]) -> dict[str, Any]:
    """Return the current value of each named parameter of `node`."""
    return {name: node.get_parameter(name).value for name in names}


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
