# SPDX-License-Identifier: Apache-2.0
"""What an offline replay is configured by: `ReplayParams`, read from a node parameter file or
flat values through the node's own conversion, and written back as a parameter file.

A node parameter file (`grass_sim:` or `/**:` then `ros__parameters:`) is read with PyYAML;
the keys used are `field.*`, `precision`, `propagation.*`, `bending.*`, `map.resolution`,
`map.max_cells`, `map.local_size`, `map.local_vehicle`, `grass.*`, `recovery.time_scale`,
`sim_rate_hz`, `map_rate_hz`, `marker_rate_hz`, `frame_id`, `vehicles` and
`vehicles.<name>.{topic,type,mesh,scale,offset}`; the node's other keys are accepted and
ignored, anything else gives a warning. Rates are in Hz of bag time, lengths in metres.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, replace
import os
from typing import Any, Mapping

import yaml

from grass_sim.config import (
    FieldConfig,
    precision_name,
    SolverConfig,
    VehicleSpec,
)
from grass_sim.core.inputs import InputLimits
from grass_sim.core.parameters import all_params, DEFAULT_TIME_SCALE
from grass_sim.core.recovery import PROFILE_FIELDS, PROFILES
from grass_sim.core.settings import MapOutputs, settings_from_values, vehicle_names
from grass_sim.errors import ParameterError
from grass_sim.io.params_file import read_param_file

DEFAULT_SIM_RATE_HZ = 50.0
DEFAULT_MAP_RATE_HZ = 2.0
DEFAULT_MARKER_RATE_HZ = 1.0
DEFAULT_MAP_RESOLUTION = 0.25
MESSAGE_TYPES = {'PoseStamped': 'geometry_msgs/msg/PoseStamped',
                 'Odometry': 'nav_msgs/msg/Odometry'}
_SOLVER_KEYS = {'propagation.attenuation': 'attenuation',
                'propagation.life_threshold': 'life_threshold',
                'propagation.max_generations': 'max_generations', 'bending.gain': 'bend_gain',
                'bending.spring_tau': 'spring_tau', 'bending.plasticity': 'plasticity',
                'precision_size': 'precision_size'}
_FIELD_VECTORS = ('size', 'center', 'height_range', 'width_range', 'stiffness_range')
_FIELD_SCALARS = ('cell_size', 'patches_per_cell', 'blades_per_cell', 'segments', 'lean_max',
                  'seed')


@dataclass(frozen=True)
class ReplayParams:
    """What a replay is configured by (the node's parameters that matter offline)."""

    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    """Field layout."""
    solver: SolverConfig = dataclasses.field(default_factory=SolverConfig)
    """Solver tuning."""
    map_resolution: float = DEFAULT_MAP_RESOLUTION
    """Trampling map cell edge [m]."""
    sim_rate_hz: float = DEFAULT_SIM_RATE_HZ
    """Step rate in bag time [Hz]; dt = 1 / sim_rate_hz."""
    map_rate_hz: float = DEFAULT_MAP_RATE_HZ
    """Maps written per second of bag time [Hz]; 0 writes only the final map."""
    marker_rate_hz: float = DEFAULT_MARKER_RATE_HZ
    """MarkerArrays per second of bag time when markers are on [Hz]."""
    frame_id: str = 'map'
    """Field frame; poses in another frame are used as they are, with a warning."""
    vehicles: tuple[VehicleSpec, ...] | None = None
    """Vehicles with `extra['topic']` (absolute) and `extra['type']`; None: one per topic."""
    source: str = ''
    """Parameter file it came from, if any."""
    limits: InputLimits = dataclasses.field(default_factory=InputLimits)
    """Bounds on the vehicle inputs (`max_speed`, `max_yaw_rate`, `future_tolerance_s`)."""
    maps: MapOutputs = dataclasses.field(default_factory=MapOutputs)
    """`map.max_cells`, `map.local_size`, `map.local_vehicle` (empty: the first vehicle, also
    when the vehicles come from the bag)."""
    time_scale: float = DEFAULT_TIME_SCALE
    """`recovery.time_scale`: simulated seconds per second of bag time while no vehicle drives
    (`grass_sim.core.slow_time`), as the node ran."""
    auto_center: bool = True
    """Centre the field on the bag's path (`replay.path_center`): True unless the parameters
    set `field.center`."""


def absolute_topic(topic: str, node: str = 'grass_sim') -> str:
    """`topic` as an absolute name: `~/x` -> `/<node>/x`, `x` -> `/x`."""
    topic = topic.strip()
    if topic.startswith('~/'):
        return f'/{node}/{topic[2:]}'
    return topic if topic.startswith('/') else '/' + topic


_ROS_ONLY = ('use_sim_time', 'start_type_description_service')
"""Parameters rclpy itself declares; a parameter file may hold them."""


def params_from_values(values: Mapping[str, Any], source: str = '',
                       warnings: list[str] | None = None) -> ReplayParams:
    """ReplayParams from flat parameter values, through the node's own conversion
    (`grass_sim.core.settings.settings_from_values`): missing names take the node's defaults,
    and a value the node would refuse is refused here with the same message. Without a
    `vehicles` list the vehicles come from the bag's pose topics; `marker_rate_hz` defaults to
    DEFAULT_MARKER_RATE_HZ offline.

    Raises:
        ParameterError: A value is invalid (the message names the parameter).
    """
    names = vehicle_names(values) if 'vehicles' in values else ()
    defaults = {p.name: p.default for p in all_params(names)}
    unknown = sorted(k for k in values if k not in defaults and k not in _ROS_ONLY
                     and not k.startswith('qos_overrides.'))
    if unknown and warnings is not None:
        warnings.append(f'{source or "parameters"}: unknown parameters ignored: '
                        f'{", ".join(unknown)}')
    given = {k: v for k, v in values.items() if k in defaults}
    local_vehicle = ''
    if 'vehicles' not in values:     # from the bag; the node's viewpoint rules need none
        defaults.update({'vehicles': [], 'viewpoint.mode': 'point', 'viewpoint.vehicle': ''})
        # The bag's vehicles are known later: `local_vehicle_of` checks the name then.
        local_vehicle = given.pop('map.local_vehicle', '')
        if not isinstance(local_vehicle, str):
            raise ParameterError(f'map.local_vehicle must be a string, got {local_vehicle!r}')
    settings = settings_from_values({**defaults, **given})
    maps = settings.maps if 'vehicles' in values else replace(
        settings.maps, local_vehicle=local_vehicle.strip())
    vehicles = None
    if 'vehicles' in values:
        vehicles = tuple(replace(v, extra={'topic': absolute_topic(v.extra['topic']),
                                           'type': MESSAGE_TYPES[v.extra['type']]})
                         for v in settings.vehicles)
    return ReplayParams(
        field=settings.field, solver=settings.solver, map_resolution=settings.map_resolution,
        sim_rate_hz=settings.rates.sim_hz, map_rate_hz=settings.rates.map_hz,
        marker_rate_hz=(settings.rates.marker_hz if 'marker_rate_hz' in values
                        else DEFAULT_MARKER_RATE_HZ),
        frame_id=settings.frame_id, vehicles=vehicles, source=source, limits=settings.inputs,
        maps=maps, time_scale=settings.time_scale, auto_center='field.center' not in values)


def local_vehicle_of(params: ReplayParams, names: list[str]) -> str:
    """The vehicle the local map follows: `map.local_vehicle`, or the first of `names`.

    Raises:
        ParameterError: `map.local_vehicle` names none of the vehicles.
    """
    name = params.maps.local_vehicle
    if name and name not in names:
        raise ParameterError(f'map.local_vehicle must be one of vehicles {names!r}, got {name!r}')
    return name or (names[0] if names else '')


def load_params(path: str | os.PathLike, warnings: list[str] | None = None) -> ReplayParams:
    """ReplayParams from a node parameter file (see `read_param_file`)."""
    return params_from_values(read_param_file(path), str(path), warnings)


def params_yaml(params: ReplayParams, vehicles: list[VehicleSpec]) -> str:
    """The effective parameters as a node parameter file (replayable with `--params`)."""
    f, s = params.field, params.solver
    values: dict[str, Any] = {f'field.{k}': list(getattr(f, k)) for k in _FIELD_VECTORS}
    values.update({f'field.{k}': getattr(f, k) for k in _FIELD_SCALARS})
    values['precision'] = precision_name(s.precision)
    values.update({name: getattr(s, key) for name, key in _SOLVER_KEYS.items()})
    values['bending.weights'] = [s.weight_m, s.weight_a, s.weight_b, s.weight_c]
    values['grass.profile'] = s.recovery.name
    named = PROFILES.get(s.recovery.name)
    values.update({f'grass.{k}': getattr(s.recovery, k) for k in PROFILE_FIELDS
                   if named is None or getattr(s.recovery, k) != getattr(named, k)})
    values.update({'sim_rate_hz': params.sim_rate_hz, 'map_rate_hz': params.map_rate_hz,
                   'marker_rate_hz': params.marker_rate_hz,
                   'map.resolution': params.map_resolution,
                   'map.max_cells': params.maps.max_cells,
                   'map.local_size': params.maps.local_size,
                   'map.local_vehicle': local_vehicle_of(params, [v.name for v in vehicles]),
                   'frame_id': params.frame_id,
                   'recovery.time_scale': params.time_scale,
                   'vehicles': [v.name for v in vehicles]})
    kinds = {t: k for k, t in MESSAGE_TYPES.items()}
    for v in vehicles:
        p = f'vehicles.{v.name}.'
        values.update({p + 'topic': v.extra['topic'], p + 'type': kinds[v.extra['type']],
                       p + 'mesh': v.mesh, p + 'scale': list(v.scale),
                       p + 'offset': list(v.offset), p + 'mass_kg': v.resolved_mass_kg,
                       p + 'running_gear': 'tracked' if v.tracked else 'wheeled'})
    return yaml.safe_dump({'grass_sim': {'ros__parameters': values}}, sort_keys=False)

