# SPDX-License-Identifier: Apache-2.0
"""Offline, deterministic replay of a recorded drive: a rosbag2 MCAP in, a session MCAP and a
PNG of the trampling map out. No rclpy.

    summary = replay_bag('bags/demo.mcap', out='out/demo.mcap', png='out/demo.png')

* Vehicles: every `geometry_msgs/msg/PoseStamped` or `nav_msgs/msg/Odometry` topic becomes a
  vehicle named after its topic (`/tank/pose` -> `tank`, `/rover/odom` -> `rover`) with the
  mesh `builtin:tank`, unless the parameter file lists `vehicles` (then exactly those, each on
  its `vehicles.<name>.topic`); `meshes` ({topic: mesh}) gives a topic its own mesh.
* Time: fixed steps of dt = 1 / sim_rate_hz (default 50 Hz) in bag time (log times), from the
  first pose message to the last. Step k at t0 + k dt uses, per vehicle, the latest message
  logged at or before that time; a vehicle with none yet sits out. The velocity is the
  Odometry twist (rotated into the pose frame) or, for PoseStamped, derived by the core from
  successive poses; a vehicle whose latest pose is older than 0.5 s is held still (velocity
  0), as the node does.
* Output MCAP (via `SessionRecorder`): the vehicle input topics as raw bytes with their
  original log and publish times, `/grass_sim/trampling_map` (OccupancyGrid) every 1 /
  map_rate_hz (default 2 Hz) of bag time plus the final map, `/grass_sim/parameters` (the
  effective parameters as a node parameter file) and, with `markers=True`, a small
  `/grass_sim/markers` MarkerArray (ground coloured by the map, vehicle meshes) every
  1 / marker_rate_hz of bag time (default 1 Hz; the node's 10 Hz would make the file large).
* Parameters: a node parameter file (`grass_sim:` or `/**:` then `ros__parameters:`), read with
  PyYAML; the keys used are `field.*`, `precision`, `propagation.*`, `bending.*`,
  `map.resolution`, `sim_rate_hz`, `map_rate_hz`, `marker_rate_hz`, `frame_id`, `vehicles` and
  `vehicles.<name>.{topic,type,mesh,scale,offset}`; the node's other keys are accepted and
  ignored, anything else gives a warning.

The same bag, parameters and device give a bit-identical map. Damaged bags: whatever
`grass_sim.io.bag_reader` can read is used, with its warnings; `BagError` only when no usable
pose is left.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, replace
import os
from pathlib import Path
import re
import time
from typing import Any, Mapping

import numpy as np
import yaml

from grass_sim.config import (
    FieldConfig,
    precision_name,
    SolverConfig,
    VehicleSpec,
)
from grass_sim.core.control import VehiclePose
from grass_sim.core.inputs import (
    held_still,
    InputLimits,
    pose_from_fields,
    POSE_TIMEOUT_S,
    PoseGate,
)
from grass_sim.core.parameters import all_params
from grass_sim.core.settings import settings_from_values, vehicle_names
from grass_sim.core.snapshot import Snapshot
from grass_sim.core.trampling_map import TramplingMap
from grass_sim.errors import BagError
from grass_sim.io.bag_reader import (
    BagContents,
    open_bag,
    pose_messages,
    pose_tracks,
    PoseMessage,
    PoseTrack,
)
from grass_sim.io.params_file import read_param_file
from grass_sim.paths import check_writable

DEFAULT_SIM_RATE_HZ = 50.0
DEFAULT_MAP_RATE_HZ = 2.0
DEFAULT_MARKER_RATE_HZ = 1.0
DEFAULT_MAP_RESOLUTION = 0.25
MESSAGE_TYPES = {'PoseStamped': 'geometry_msgs/msg/PoseStamped',
                 'Odometry': 'nav_msgs/msg/Odometry'}
_TOPIC_SUFFIXES = ('pose', 'odom', 'odometry', 'pose_stamped', 'poses')
_SOLVER_KEYS = {'propagation.attenuation': 'attenuation',
                'propagation.life_threshold': 'life_threshold',
                'propagation.max_generations': 'max_generations', 'bending.gain': 'bend_gain',
                'bending.spring_tau': 'spring_tau', 'bending.plasticity': 'plasticity'}
_FIELD_VECTORS = ('size', 'center', 'height_range', 'width_range', 'stiffness_range')
_FIELD_SCALARS = ('cell_size', 'patches_per_cell', 'blades_per_cell', 'segments', 'lean_max',
                  'seed')


# ---- parameters ------------------------------------------------------------------------------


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


def _absolute_topic(topic: str, node: str = 'grass_sim') -> str:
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
    if 'vehicles' not in values:     # from the bag; the node's viewpoint rules need none
        defaults.update({'vehicles': [], 'viewpoint.mode': 'point', 'viewpoint.vehicle': ''})
    settings = settings_from_values({**defaults, **given})
    vehicles = None
    if 'vehicles' in values:
        vehicles = tuple(replace(v, extra={'topic': _absolute_topic(v.extra['topic']),
                                           'type': MESSAGE_TYPES[v.extra['type']]})
                         for v in settings.vehicles)
    return ReplayParams(
        field=settings.field, solver=settings.solver, map_resolution=settings.map_resolution,
        sim_rate_hz=settings.rates.sim_hz, map_rate_hz=settings.rates.map_hz,
        marker_rate_hz=(settings.rates.marker_hz if 'marker_rate_hz' in values
                        else DEFAULT_MARKER_RATE_HZ),
        frame_id=settings.frame_id, vehicles=vehicles, source=source, limits=settings.inputs)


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
    values.update({'sim_rate_hz': params.sim_rate_hz, 'map_rate_hz': params.map_rate_hz,
                   'marker_rate_hz': params.marker_rate_hz,
                   'map.resolution': params.map_resolution, 'frame_id': params.frame_id,
                   'vehicles': [v.name for v in vehicles]})
    kinds = {t: k for k, t in MESSAGE_TYPES.items()}
    for v in vehicles:
        p = f'vehicles.{v.name}.'
        values.update({p + 'topic': v.extra['topic'], p + 'type': kinds[v.extra['type']],
                       p + 'mesh': v.mesh, p + 'scale': list(v.scale),
                       p + 'offset': list(v.offset)})
    return yaml.safe_dump({'grass_sim': {'ros__parameters': values}}, sort_keys=False)


# ---- vehicles --------------------------------------------------------------------------------


def vehicle_name(topic: str) -> str:
    """Vehicle name of a pose topic: `/tank/pose` -> `tank`, `/rover/odom` -> `rover`."""
    parts = [p for p in topic.strip('/').split('/') if p]
    if len(parts) > 1 and parts[-1].lower() in _TOPIC_SUFFIXES:
        parts = parts[:-1]
    name = re.sub(r'[^A-Za-z0-9_]', '_', '_'.join(parts)) or 'vehicle'
    return name if name[0].isalpha() else 'v_' + name


def _auto_vehicles(tracks: Mapping[str, PoseTrack]) -> list[VehicleSpec]:
    """One vehicle per pose topic, named after it (made unique when two topics clash)."""
    names = {t: vehicle_name(t) for t in sorted(tracks)}
    clashes = {n for n in names.values() if list(names.values()).count(n) > 1}
    specs, used = [], set()
    for topic, name in names.items():
        if name in clashes:
            name = re.sub(r'[^A-Za-z0-9_]', '_', topic.strip('/')) or 'vehicle'
        base, k = name, 2
        while name in used:
            name, k = f'{base}_{k}', k + 1
        used.add(name)
        specs.append(VehicleSpec(name=name, extra={'topic': topic,
                                                   'type': tracks[topic].type_name}))
    return specs


def bind_vehicles(tracks: Mapping[str, PoseTrack], params: ReplayParams,
                  meshes: Mapping[str, str], warnings: list[str]
                  ) -> list[tuple[VehicleSpec, PoseTrack]]:
    """Pair each vehicle with its pose track; problems are appended to `warnings`."""
    specs = list(params.vehicles) if params.vehicles is not None else _auto_vehicles(tracks)
    meshes = {_absolute_topic(t): m for t, m in meshes.items()}
    pairs = []
    for spec in specs:
        topic = spec.extra['topic']
        track = tracks.get(topic)
        if track is None:
            warnings.append(f'vehicle {spec.name}: no usable poses on {topic} in the bag')
            continue
        if track.type_name != spec.extra['type']:
            warnings.append(f'vehicle {spec.name}: {topic} is {track.type_name}, not '
                            f'{spec.extra["type"]}; read as {track.type_name}')
        if track.frame_id != params.frame_id:
            warnings.append(f'vehicle {spec.name}: poses on {topic} are in frame '
                            f'"{track.frame_id}", not "{params.frame_id}"; dropped, as the '
                            'node drops them (there is no tf2 here)')
        extra = {**spec.extra, 'type': track.type_name}
        pairs.append((replace(spec, mesh=meshes.get(topic, spec.mesh), extra=extra), track))
    bound = {s.extra['topic'] for s, _ in pairs}
    for topic in sorted(set(tracks) - bound):
        warnings.append(f'{topic}: not in the vehicles list of the parameters; ignored')
    for topic in sorted(set(meshes) - bound):
        warnings.append(f'--mesh {topic}: no vehicle on that topic; ignored')
    return pairs


# ---- stepping --------------------------------------------------------------------------------


class _Driver:
    """One vehicle's recorded poses fed to it as the node receives them: each message through
    the node's input rules (`grass_sim.core.inputs.PoseGate`, the clock's now = its log time) when
    bag time reaches its log time; a step takes the latest accepted pose."""

    def __init__(self, name: str, track: PoseTrack, messages: list[PoseMessage],
                 frame_id: str, limits: InputLimits) -> None:
        self.name, self.track, self._messages = name, track, messages
        self.gate = PoseGate(frame_id, limits)
        self._next = 0
        self._accepted_at: int | None = None

    def pose(self, t_ns: int) -> VehiclePose | None:
        """The pose for a step at bag time `t_ns` [ns] (held still after POSE_TIMEOUT_S)."""
        messages, gate = self._messages, self.gate
        while self._next < len(messages) and messages[self._next].log_time_ns <= t_ns:
            m = messages[self._next]
            self._next += 1
            if m.error is not None:          # undecodable: the node counts it so too
                gate.counts['received'] += 1
                gate.counts['rejected'] += 1
                continue
            pose, angular = pose_from_fields(m.position, m.orientation, m.body_velocity,
                                             m.body_angular)
            if gate.offer(pose, m.stamp_ns, m.frame_id, m.log_time_ns,
                          angular_velocity=angular).accepted:
                self._accepted_at = m.log_time_ns
        pose = gate.take()
        if pose is not None and t_ns - self._accepted_at > POSE_TIMEOUT_S * 1e9:
            pose = held_still(pose)
        return pose


def step_times(tracks: list[PoseTrack], dt_ns: int, duration_s: float | None
               ) -> np.ndarray:
    """Step times [ns]: t0 + k dt from the first pose log time to the last (or t0 + duration)."""
    t0 = min(int(t.log_time_ns[0]) for t in tracks)
    t1 = max(int(t.log_time_ns[-1]) for t in tracks)
    if duration_s is not None:
        t1 = min(t1, t0 + int(round(duration_s * 1e9)))
    return t0 + np.arange((t1 - t0) // dt_ns + 1, dtype=np.int64) * dt_ns


@dataclass
class ReplaySummary:
    """What a replay did; `to_dict()` is what `grass-sim replay --json` prints."""

    bag: str
    device: str
    blades: int
    steps: int
    dt_s: float
    bag_duration_s: float
    """Bag time covered by the steps [s]."""
    wall_time_s: float
    """Whole replay: reading, building, stepping, writing, PNG [s]."""
    step_wall_s: float
    """The stepping loop alone, outputs included [s]."""
    ms_per_step_median: float
    ms_per_step_p99: float
    realtime_factor: float
    """Bag time stepped per second of stepping-loop wall time."""
    trampled_area_m2: float
    """Area at least 50 % flattened [m^2]."""
    topics: dict[str, str]
    """Pose topic -> vehicle name."""
    maps_written: int = 0
    markers_written: int = 0
    mcap: str | None = None
    png: str | None = None
    warnings: list[str] = dataclasses.field(default_factory=list)
    inputs: dict[str, dict[str, int]] = dataclasses.field(default_factory=dict)
    """Per vehicle, what its input counted: the keys of the node's `/grass_sim/stats`
    `vehicles` entry (`received`, `applied`, `rejected`, `dropped_frame`, ...)."""
    map: TramplingMap | None = dataclasses.field(default=None, repr=False)
    """The final trampling map (not in `to_dict`)."""
    step_ms: list[float] = dataclasses.field(default_factory=list, repr=False)
    """Wall time of each core step [ms] (not in `to_dict`)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        out = {k: v for k, v in self.__dict__.items() if k not in ('map', 'step_ms')}
        out['vehicles'] = sorted(self.topics.values())
        return out


def _round(value: float, digits: int = 3) -> float:
    return float(round(float(value), digits))


# ---- outputs ---------------------------------------------------------------------------------


def marker_array_bytes(snapshot: Snapshot, vehicle_points: Mapping[str, np.ndarray],
                       stamp_ns: int, frame_id: str) -> bytes:
    """CDR MarkerArray: DELETEALL, the ground coloured by the map, each placed vehicle.

    Reads only `snapshot` (`Simulation.snapshot()`). The geometry is the node's
    (`grass_sim.ros.markers`, rclpy-free): the ground opaque everywhere (no viewpoint offline),
    the vehicles' meshes (`vehicle_points`: (T * 3, 3) vertices per name, vehicle frame [m]) at
    their last poses.
    """
    from grass_sim.io import cdr
    from grass_sim.ros import markers

    grid = snapshot.trampling_map
    header = cdr.HeaderSpec.from_nanoseconds(stamp_ns, frame_id)
    points, colors = markers.ground(grid.data, grid.origin, grid.resolution)
    specs = [cdr.MarkerSpec(header=header, action=cdr.DELETEALL),
             cdr.MarkerSpec(header=header, ns='ground', type=cdr.TRIANGLE_LIST,
                            points=points, colors=colors)]
    specs.extend(markers.vehicle_markers(header, dict(snapshot.poses), vehicle_points))
    return cdr.encode_marker_array(specs)


class _Outputs:
    """The session MCAP of a replay: inputs in log-time order, maps, markers."""

    def __init__(self, path: Path | None, contents: BagContents, topics: list[str],
                 params: ReplayParams, markers: bool) -> None:
        from grass_sim.io.recorder import SessionRecorder

        self.maps = self.markers = 0
        self._inputs = [m for m in contents.messages if m.topic in set(topics)]
        self._next = 0
        self._frame = params.frame_id
        self._vehicle_points: dict[str, np.ndarray] | None = None
        self.recorder = None
        if path is None:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        period = 1.0 / params.marker_rate_hz if markers and params.marker_rate_hz > 0 else None
        self.recorder = SessionRecorder(path, marker_period_s=period, chunk_interval_s=None)
        for topic in topics:
            info = contents.topics[topic]
            self.recorder.add_input(topic, info.type_name, info.qos_profiles)

    def inputs_until(self, t_ns: int) -> None:
        """Write the input messages logged at or before `t_ns` (all with `t_ns=None`)."""
        if self.recorder is None:
            return
        while self._next < len(self._inputs) and (
                t_ns is None or self._inputs[self._next].log_time_ns <= t_ns):
            m = self._inputs[self._next]
            self.recorder.record_input(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
            self._next += 1

    def map(self, grid: TramplingMap, t_ns: int, load_ns: int) -> None:
        self.maps += 1
        if self.recorder is not None:
            self.recorder.record_map(grid, t_ns, frame_id=self._frame, map_load_time_ns=load_ns)

    def markers_due(self, t_ns: int) -> bool:
        return self.recorder is not None and self.recorder.markers_due(t_ns)

    def marker(self, sim: Any, t_ns: int) -> None:
        if self._vehicle_points is None:
            self._vehicle_points = {name: sim.vehicle_triangles(name).reshape(-1, 3)
                                    for name in sim.vehicle_names}
        data = marker_array_bytes(sim.snapshot(), self._vehicle_points, t_ns, self._frame)
        if self.recorder.record_markers(data, t_ns):
            self.markers += 1

    def finish(self) -> None:
        if self.recorder is not None:
            self.inputs_until(None)
            self.recorder.finish()


# ---- the replay ------------------------------------------------------------------------------


def _load(bag: str | os.PathLike, params: ReplayParams | str | os.PathLike | None,
          meshes: Mapping[str, str] | None, warnings: list[str]):
    """Open the bag and the parameters; pair vehicles with tracks, or raise `BagError`."""
    if params is None:
        params = ReplayParams()
    elif not isinstance(params, ReplayParams):
        params = load_params(params, warnings)
    contents = open_bag(bag)
    tracks = pose_tracks(contents)
    warnings.extend(contents.warnings)
    if not tracks:
        found = ', '.join(f'{t} ({i.type_name or "unknown type"})'
                          for t, i in sorted(contents.topics.items()))
        raise BagError(f'{bag}: nothing to replay: no usable geometry_msgs/msg/PoseStamped or '
                       f'nav_msgs/msg/Odometry messages (topics: {found or "none"})'
                       + (f'; {len(warnings)} warnings' if warnings else ''))
    pairs = bind_vehicles(tracks, params, meshes or {}, warnings)
    if not pairs:
        raise BagError(f'{bag}: nothing to replay: none of the vehicles in {params.source} '
                       f'has poses in the bag (pose topics: {", ".join(sorted(tracks))})')
    return params, contents, pairs


def _run_steps(sim: Any, drivers: list[_Driver], times: np.ndarray, params: ReplayParams,
               outputs: _Outputs, markers: bool, show_progress: bool) -> list[float]:
    """Step through `times`, writing inputs, maps and markers as they come due."""
    from grass_sim.apps.scenarios import progress

    dt = (int(times[1] - times[0]) if len(times) > 1 else
          int(round(1e9 / params.sim_rate_hz))) / 1e9
    map_period = int(round(1e9 / params.map_rate_hz)) if params.map_rate_hz > 0 else None
    next_map, last_map = int(times[0]), None
    step_ms: list[float] = []
    by_name = {d.name: d for d in drivers}
    with progress(len(times), 'replaying', show_progress) as bar:
        for t in times.tolist():
            outputs.inputs_until(t)
            poses = {d.name: p for d in drivers if (p := d.pose(t)) is not None}
            # On a GPU the steps queue up; the maps read back (and the final one) wait for them.
            report = sim.step(poses, dt, wait=False)
            step_ms.append(report.step_ms)
            for name, _ in report.skipped:        # as the node counts them
                by_name[name].gate.counts['skipped_by_core'] += 1
            if map_period is not None and t >= next_map:
                outputs.map(sim.trampling_map(), t, int(times[0]))
                next_map, last_map = next_map + map_period, t
            if markers and outputs.markers_due(t):
                outputs.marker(sim, t)
            bar.update(1)
    if last_map != int(times[-1]):
        outputs.map(sim.trampling_map(), int(times[-1]), int(times[0]))
    sim.wait()
    return step_ms


def _png(path: Path, grid: TramplingMap, field_config: FieldConfig,
         drivers: list[_Driver], t_end: int, bag: str) -> None:
    from grass_sim.apps.plotting import save_map_png

    x0, y0 = field_config.origin
    cx, cy = field_config.cells
    rect = (x0, y0, x0 + cx * field_config.cell_size, y0 + cy * field_config.cell_size)
    tracks = {d.name: d.track.position[d.track.log_time_ns <= t_end, :2] for d in drivers}
    save_map_png(grid, path, tracks=tracks, field_rect=rect,
                 title=f'Trampling map, replay of {Path(bag).name}')


def replay_bag(bag: str | os.PathLike, *, out: str | os.PathLike | None = None,
               png: str | os.PathLike | None = None,
               params: ReplayParams | str | os.PathLike | None = None,
               meshes: Mapping[str, str] | None = None, device: str = 'cpu',
               progress: bool = True, markers: bool = False,
               duration_s: float | None = None) -> ReplaySummary:
    """Replay a bag's vehicle poses through the simulator (see the module docstring).

    Args:
        bag: rosbag2 MCAP file or bag directory.
        out: Session MCAP to write (inputs, maps, parameters, markers); None writes none.
        png: PNG of the final map to write; None writes none.
        params: `ReplayParams`, or a node parameter file; None: the node's defaults.
        meshes: Topic -> mesh path (or `builtin:tank`), overriding the parameters.
        device: Warp device: 'cpu', 'cuda' or 'auto'.
        progress: Show a progress bar when stderr is a terminal.
        markers: Also write `/grass_sim/markers` at `marker_rate_hz` of bag time.
        duration_s: Replay only the first `duration_s` of bag time (None: all) [s].

    Returns:
        The summary, with the final map in `summary.map`.

    Raises:
        BagError: The bag cannot be read, or no usable pose is left in it.
        OutputError: `out` or `png` cannot be written (checked before anything runs).
        ParameterError, MeshError, FieldTooLargeError: Bad parameters or mesh.
    """
    from grass_sim.core.simulation import Simulation

    t_start = time.perf_counter()
    for path, what in ((out, 'output MCAP'), (png, 'map PNG')):
        if path is not None:                 # before the replay, not after it
            check_writable(path, what)
    warnings: list[str] = []
    params, contents, pairs = _load(bag, params, meshes, warnings)
    dt_ns = max(1, int(round(1e9 / params.sim_rate_hz)))
    times = step_times([t for _, t in pairs], dt_ns, duration_s)
    specs = [s for s, _ in pairs]
    sim = Simulation(params.field, specs, params.solver, device=device,
                     map_resolution=params.map_resolution)
    drivers = [_Driver(s.name, t, pose_messages(contents, s.extra['topic']), params.frame_id,
                       params.limits) for s, t in pairs]
    outputs = _Outputs(Path(out) if out is not None else None, contents,
                       [s.extra['topic'] for s in specs], params, markers)
    try:
        if outputs.recorder is not None:
            outputs.recorder.record_parameters(params_yaml(params, specs), int(times[0]))
        t_loop = time.perf_counter()
        step_ms = _run_steps(sim, drivers, times, params, outputs, markers, progress)
        loop_s = time.perf_counter() - t_loop
    finally:
        outputs.finish()
    grid = sim.trampling_map()
    if png is not None:
        _png(Path(png), grid, params.field, drivers, int(times[-1]), str(bag))
    stepped_s = len(times) * dt_ns / 1e9
    return ReplaySummary(
        bag=str(bag), device=sim.device, blades=params.field.blade_count, steps=len(times),
        dt_s=dt_ns / 1e9, bag_duration_s=_round(int(times[-1] - times[0]) / 1e9),
        wall_time_s=_round(time.perf_counter() - t_start), step_wall_s=_round(loop_s),
        ms_per_step_median=_round(np.median(step_ms)),
        ms_per_step_p99=_round(np.percentile(step_ms, 99)),
        realtime_factor=_round(stepped_s / max(loop_s, 1e-9)),
        trampled_area_m2=_round(grid.trampled_area()),
        topics={s.extra['topic']: s.name for s in specs}, maps_written=outputs.maps,
        markers_written=outputs.markers, mcap=None if out is None else str(out),
        png=None if png is None else str(png), warnings=warnings, map=grid,
        step_ms=step_ms, inputs={d.name: d.gate.report() for d in drivers})
