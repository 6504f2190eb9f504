"""The node's parameters as plain data: every parameter with its default, description and
range (`ParamDef`), and the conversion of parameter values to the core configs
(`settings_from_values`). No ROS import: the node declares these (`grass_sim.ros.params`), and
`grass-sim replay` reads the same names from a parameter file through the same conversion, so
both accept and refuse exactly the same values.

Per-vehicle parameters are named `vehicles.<name>.<key>`; in a parameter file write them with
dotted keys beside the `vehicles` list, e.g. `vehicles.tank.topic: tank/pose`.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import re
from typing import Any, Iterable

from grass_sim.config import FieldConfig, precision_name, SolverConfig, VehicleSpec
from grass_sim.core.inputs import InputLimits
from grass_sim.core.lod import LodConfig
from grass_sim.core.recovery import PROFILE_FIELDS, PROFILES
from grass_sim.core.trampling_map import DEFAULT_LOCAL_SIZE, DEFAULT_MAX_CELLS

DEFAULT_TIME_SCALE = 1.0
"""Default of `recovery.time_scale`: the slow state keeps to the clock."""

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
    'plasticity': 'bending.plasticity', 'precision_size': 'precision_size'}
"""SolverConfig field (prefix of its error messages) -> parameter name."""

GRASS_PARAM_TEXT = {
    'pressure_ref_pa': 'Ground pressure of severity 1 [Pa].',
    'speed_ref_mps': 'Contact speed of the speed term\'s reference [m/s].',
    'speed_gain_wheeled': 'Severity x (1 + gain) at the reference speed, wheeled.',
    'speed_gain_tracked': 'Severity x (1 + gain) at the reference speed, tracked.',
    'slip_gain': 'Severity x (1 + gain |sin slip angle|) (turning, sliding).',
    'yield_severity': 'Severity below which a touch is elastic only.',
    'lodge_max_deg': 'Largest lodged angle from the rest direction [deg].',
    'lodge_scale': 'Excess severity for 1 - 1/e of the largest lodged angle in one pass.',
    'damage_rate': 'Damage of one pass = 1 - exp(-rate * excess severity).',
    'mpc_tracked': 'Multipass coefficient - 1 of a tracked vehicle of mpc_mass_ref_kg.',
    'mpc_mass_ref_kg': 'Mass of the multipass reference vehicle [kg].',
    'mpc_mass_exp': 'Exponent of the mass in the tracked multipass term.',
    'mpc_turn': 'Multipass coefficient added by a sharp turn at mpc_mass_ref_kg.',
    'mpc_min': 'Smallest multipass coefficient (8 passes / 1 pass).',
    'mpc_max': 'Largest multipass coefficient (8 passes / 1 pass).',
    'pass_gap_s': 'Contacts closer than this belong to one pass [s].',
    'onset_h': 'Delay from the last contact to the start of re-erection [h].',
    'joint_angle_deg': 'Bend one stem joint (pulvinus) can make [deg].',
    'joint_duration_h': 'Time one joint takes for its bend [h].',
    'joints': 'Stem joints bending at once per shoot.',
    'break_damage': 'Damage at and above which a blade is broken (stays down).',
    'regrowth_days': 'Time constant of the regrowth of damage [days].',
    'stiffness_loss': 'A blade of damage D is (1 - stiffness_loss D) as stiff.',
    'update_interval_s': 'Vehicle steps update the re-erection at most this often [s].',
}
"""`grass.<constant>` parameters: one line each (sources: `grass_sim.core.recovery`)."""
assert tuple(GRASS_PARAM_TEXT) == PROFILE_FIELDS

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


def _floats(values: Iterable[float]) -> list[float]:
    return [float(v) for v in values]


STATIC_PARAMS: tuple[ParamDef, ...] = (
    # Field layout: structural, read-only.
    ParamDef('field.size', _floats(_FIELD.size),
             'Field extent along x and y [m], rounded up to whole cells (default 2 km: lazily '
             'resident, only the tiles in use are planted).', True),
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
    ParamDef('precision', precision_name(_SOLVER.precision),
             'Collision precision: "auto" (boxes down to precision_size), OBB-tree depth 0..8'
             ' or "exact" (triangles).', dynamic_typing=True),
    ParamDef('precision_size', _SOLVER.precision_size,
             'At precision auto, a segment stops at the first box it meets whose largest edge'
             ' is at most this [m] (or at a leaf); (0, 100].', float_range=(0.0, 100.0)),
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
             'Largest share of a contact tilt kept as lodging (past the yield; grass.*).',
             float_range=(0.0, 1.0)),
    # -- Slow model (grass_sim.core.recovery): named profile, per-constant overrides. ------
    ParamDef('grass.profile', 'temperate_meadow',
             'Grass profile of the slow model (lodging, re-erection, damage): '
             + ', '.join(PROFILES) + '; grass.<constant> overrides one constant.'),
    *(ParamDef(f'grass.{name}', -1 if name == 'joints' else -1.0,
               f'{text} -1 = the profile\'s value.',
               int_range=(-1, 8) if name == 'joints' else None,
               float_range=None if name == 'joints' else (-1.0, 1.0e9))
      for name, text in GRASS_PARAM_TEXT.items()),
    ParamDef('recovery.time_scale', DEFAULT_TIME_SCALE,
             'Simulated seconds per second of node clock while no vehicle drives (idle): the'
             ' slow state (re-erection, regrowth) advances elapsed clock x this; > 0. 60 shows'
             ' an hour of recovery a minute. Vehicles always run in clock time.',
             float_range=(0.0, 1.0e9)),
    # -- end of the slow model's block. -------------------------------------------------------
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
    ParamDef('map.max_cells', DEFAULT_MAX_CELLS,
             'Most cells of ~/trampling_map (the trampled area in whole tiles); beyond, its'
             ' resolution coarsens by powers of 2 (each cell the max of the finer ones).', True,
             int_range=(1, 1_000_000_000)),
    ParamDef('map.local_size', DEFAULT_LOCAL_SIZE,
             'Edge of the square ~/local_trampling_map around map.local_vehicle, at'
             ' map.resolution [m].', True, float_range=(0.01, 100_000.0)),
    ParamDef('map.local_vehicle', '',
             'Vehicle ~/local_trampling_map is centred on; empty = the first.', True),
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
    ParamDef('markers.refresh_s', 2.0,
             'Full marker refresh period [s] (DELETEALL and every tile, for late joiners);'
             ' between refreshes only changed tiles are sent; 0 = every MarkerArray is full.',
             float_range=(0.0, 3600.0)),
    # Session recording.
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
        # The slow model's load (grass_sim.core.recovery).
        ParamDef(prefix + 'mass_kg', -1.0,
                 'Vehicle mass [kg] (ground pressure); -1 = the built-in vehicle\'s (tank 60 t),'
                 ' else 1 t.', True, float_range=(-1.0, 1.0e7)),
        ParamDef(prefix + 'running_gear', '',
                 'tracked or wheeled; empty = the built-in vehicle\'s, else wheeled.', True),
    )


def all_params(names: Iterable[str]) -> tuple[ParamDef, ...]:
    """Return the static definitions followed by those of each named vehicle."""
    defs = list(STATIC_PARAMS)
    for name in names:
        defs.extend(vehicle_params(name))
    return tuple(defs)
