"""Parameter values to the core configs: `settings_from_values`, a pure function from parameter
names to values that checks every rule (the node calls it on proposed values in its on-set
callback, the replay on a parameter file's values merged with the defaults)."""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Any, Mapping

from grass_sim.config import FieldConfig, parse_precision, SolverConfig, VehicleSpec
from grass_sim.core.inputs import InputLimits
from grass_sim.core.lod import LodConfig
from grass_sim.core.parameters import (
    _DEVICE_RE,
    _LIMITS,
    _NAME_RE,
    _SOLVER_FIELD_PARAMS,
    DEFAULT_TIME_SCALE,
    MESSAGE_TYPES,
    QOS_CHOICES,
    VIEWPOINT_MODES,
)
from grass_sim.core.recovery import (
    PROFILE_FIELDS,
    profile_named,
    RecoveryProfile,
    RUNNING_GEARS,
)
from grass_sim.core.trampling_map import DEFAULT_LOCAL_SIZE, DEFAULT_MAX_CELLS
from grass_sim.errors import ParameterError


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
    refresh_s: float = 2.0
    """Full refresh period of the marker tiles [s]; 0 = every MarkerArray is full."""


@dataclass(frozen=True)
class MapOutputs:
    """The two trampling maps' extents (structural)."""

    max_cells: int = DEFAULT_MAX_CELLS
    """Most cells of the global map (`map.max_cells`); beyond, it coarsens by powers of 2."""
    local_size: float = DEFAULT_LOCAL_SIZE
    """Edge of the local map [m] (`map.local_size`)."""
    local_vehicle: str = ''
    """Vehicle the local map is centred on (resolved: the first when `map.local_vehicle` is
    empty; empty only without vehicles)."""


@dataclass(frozen=True)
class Recording:
    """Session recording."""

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
    maps: MapOutputs = MapOutputs()
    """Extents of the global and local trampling maps (structural)."""
    time_scale: float = DEFAULT_TIME_SCALE
    """`recovery.time_scale`: simulated seconds per clock second while no vehicle drives
    (run time; `grass_sim.core.slow_time`)."""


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
        'precision_size': _float(values, 'precision_size'),
        'attenuation': _float(values, 'propagation.attenuation'),
        'life_threshold': _float(values, 'propagation.life_threshold'),
        'max_generations': _int(values, 'propagation.max_generations'),
        'bend_gain': _float(values, 'bending.gain'),
        'weight_m': m, 'weight_a': a, 'weight_b': b, 'weight_c': c,
        'spring_tau': _float(values, 'bending.spring_tau'),
        'plasticity': _float(values, 'bending.plasticity'),
        'recovery': recovery_from_values(values)}
    try:
        return (base or SolverConfig()).replace(**changes)
    except ParameterError as exc:
        text = str(exc)
        for key, name in _SOLVER_FIELD_PARAMS.items():
            if text.startswith(key):
                raise ParameterError(f'{name}: {text}') from None
        raise


def recovery_from_values(values: Mapping[str, Any]) -> RecoveryProfile:
    """Return the slow model's profile: `grass.profile` with each `grass.<constant>` that is
    not -1 put in its place; raise `ParameterError` naming the parameter if bad. Absent names
    take their defaults (the profile's values)."""
    name = values.get('grass.profile', 'temperate_meadow')
    if not isinstance(name, str):
        raise ParameterError(f'grass.profile must be a string, got {name!r}')
    profile = profile_named(name.strip())
    changes: dict[str, Any] = {}
    for key in PROFILE_FIELDS:
        full = f'grass.{key}'
        if full not in values:
            continue
        value = _int(values, full) if key == 'joints' else _float(values, full)
        if value == -1:
            continue
        changes[key] = value
    return profile.replace(**changes) if changes else profile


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
    mass = _float(values, prefix + 'mass_kg') if prefix + 'mass_kg' in values else -1.0
    if mass != -1.0 and mass <= 0.0:
        raise ParameterError(f'{prefix}mass_kg must be > 0 kg or -1 (default), got {mass!r}')
    gear = _str(values, prefix + 'running_gear').strip() \
        if prefix + 'running_gear' in values else ''
    if gear and gear not in RUNNING_GEARS:
        raise ParameterError(f'{prefix}running_gear must be tracked, wheeled or empty; '
                             f'got {gear!r}')
    return VehicleSpec(
        name=name, mesh=_str(values, prefix + 'mesh'), scale=scale,
        offset=_vector(values, prefix + 'offset', 3),
        mass_kg=None if mass == -1.0 else mass, running_gear=gear or None,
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
    lod = MarkerLod(max_blades=_int(values, 'markers.max_blades'),
                    refresh_s=_float(values, 'markers.refresh_s'))
    if lod.max_blades < 0:
        raise ParameterError(f'markers.max_blades must be >= 0, got {lod.max_blades!r}')
    if not math.isfinite(lod.refresh_s) or lod.refresh_s < 0.0:
        raise ParameterError(
            f'markers.refresh_s must be a finite number of seconds >= 0, got {lod.refresh_s!r}')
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
        record=_recording(values), inputs=_limits(values),
        maps=_map_outputs(values, names, resolution), time_scale=time_scale_from_values(values))


def time_scale_from_values(values: Mapping[str, Any]) -> float:
    """`recovery.time_scale` (absent: the default 1); raise `ParameterError` unless it is a
    finite number > 0."""
    if 'recovery.time_scale' not in values:
        return DEFAULT_TIME_SCALE
    value = values['recovery.time_scale']
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value) or value <= 0.0:
        raise ParameterError(f'recovery.time_scale must be a finite number > 0 (simulated '
                             f'seconds per clock second), got {value!r}')
    return float(value)


def _map_outputs(values: Mapping[str, Any], names: tuple[str, ...],
                 resolution: float) -> MapOutputs:
    max_cells = _int(values, 'map.max_cells')
    if max_cells < 1:
        raise ParameterError(f'map.max_cells must be >= 1, got {max_cells!r}')
    size = _float(values, 'map.local_size')
    if size <= 0.0:
        raise ParameterError(f'map.local_size must be > 0 m, got {size!r}')
    ratio = size / resolution                    # finite: both are finite and > 0 ...
    side = max(1, round(min(ratio, 1e9)))        # ... but their ratio may overflow
    if side * side > max_cells:
        raise ParameterError(
            f'map.local_size {size:g} m at map.resolution {resolution:g} m is {side} x {side}'
            f' cells, more than map.max_cells = {max_cells:,}')
    vehicle = _str(values, 'map.local_vehicle').strip()
    if vehicle and vehicle not in names:
        raise ParameterError(
            f'map.local_vehicle must be one of vehicles {list(names)!r}, got {vehicle!r}')
    return MapOutputs(max_cells=max_cells, local_size=size,
                      local_vehicle=vehicle or (names[0] if names else ''))


def _limits(values: Mapping[str, Any]) -> InputLimits:
    try:
        return InputLimits(max_speed=_float(values, 'max_speed'),
                           max_yaw_rate=_float(values, 'max_yaw_rate'),
                           future_tolerance_s=_float(values, 'future_tolerance_s'))
    except ParameterError as exc:
        raise ParameterError(f'input bounds: {exc}') from None
