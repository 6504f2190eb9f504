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
  map_rate_hz (default 2 Hz) of bag time plus the final map, with each of them
  `/grass_sim/local_trampling_map`, `/grass_sim/damage_map` and `/grass_sim/track_age_map`
  (the node's, on the trampling map's grid), `/grass_sim/parameters` (the
  effective parameters as a node parameter file) and, with `markers=True`, a small
  `/grass_sim/markers` MarkerArray (ground coloured by the map, vehicle meshes) every
  1 / marker_rate_hz of bag time (default 1 Hz; the node's 10 Hz would make the file large).
* Recovery after the bag (`recover_for`, `snapshots`; `--recover-for 48h --snapshots
  1h,12h,48h`): the grass is left alone for that long (`Simulation.advance`, from snapshot
  to snapshot), and every map is written at each snapshot, stamped bag end + t, with its
  PNG panels (trampling | damage | track age) `<png stem>_<t>.png`.
* Slow time: a parameter file's `recovery.time_scale` is applied as the node applies it
  (while no vehicle drives, `grass_sim.core.slow_time.scaled_step`).
* Field: centred on the bag's path (the middle of the bounding box of its poses, a glitch
  left out, rounded to whole tiles: `path_center`) unless the parameters set
  `field.center`; UTM-sized coordinates work, the simulation keeping its device arrays in
  a local origin (`Simulation.local_origin`, float64 on the host).
* Parameters: a node parameter file (`replay_params`); outputs: `replay_outputs`.
* Stepping: `iter_steps` is a generator of (bag time, step report), one per step;
  `replay_bag` loads the bag, drives it, records, draws the PNG and shows progress.

The same bag, parameters and device give a bit-identical map. Damaged bags: whatever
`grass_sim.io.bag_reader` can read is used, with its warnings; `BagError` only when no usable
pose is left.
"""

from __future__ import annotations

from collections.abc import Iterator
import dataclasses
from dataclasses import dataclass, replace
import os
from pathlib import Path
import re
import time
from typing import Any, Mapping

import numpy as np

from grass_sim.apps.replay_outputs import (
    marker_array_bytes,
    ReplayOutputs,
    save_panels,
    save_png,
)
from grass_sim.apps.replay_params import (
    absolute_topic,
    DEFAULT_MAP_RATE_HZ,
    DEFAULT_MAP_RESOLUTION,
    DEFAULT_MARKER_RATE_HZ,
    DEFAULT_SIM_RATE_HZ,
    load_params,
    local_vehicle_of,
    MESSAGE_TYPES,
    params_from_values,
    params_yaml,
    ReplayParams,
)
from grass_sim.config import VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.inputs import (
    held_still,
    InputLimits,
    pose_from_fields,
    POSE_TIMEOUT_S,
    PoseGate,
)
from grass_sim.core.slow_time import is_idle, scaled_step, snapshot_times
from grass_sim.core.trampling_map import TramplingMap
from grass_sim.errors import BagError
from grass_sim.io.bag_reader import open_bag
from grass_sim.io.pose_topics import pose_messages, pose_tracks, PoseMessage, PoseTrack
from grass_sim.paths import check_writable

__all__ = [
    'bind_vehicles', 'DEFAULT_MAP_RATE_HZ', 'DEFAULT_MAP_RESOLUTION', 'DEFAULT_MARKER_RATE_HZ',
    'DEFAULT_SIM_RATE_HZ', 'iter_steps', 'load_params', 'marker_array_bytes', 'MESSAGE_TYPES',
    'params_from_values', 'params_yaml', 'replay_bag', 'ReplayParams', 'ReplaySummary',
    'step_times', 'vehicle_name',
]

_TOPIC_SUFFIXES = ('pose', 'odom', 'odometry', 'pose_stamped', 'poses')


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
    meshes = {absolute_topic(t): m for t, m in meshes.items()}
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

    def idle(self, t_ns: int) -> bool:
        """Whether this vehicle does not drive at bag time `t_ns` [ns] (`slow_time.is_idle`:
        no pose accepted within POSE_TIMEOUT_S), once `pose(t_ns)` was asked."""
        return is_idle(self._accepted_at, t_ns, POSE_TIMEOUT_S)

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
            pose = pose_from_fields(m.position, m.orientation, m.body_velocity,
                                    m.body_angular)
            if gate.offer(pose, m.stamp_ns, m.frame_id, m.log_time_ns).accepted:
                self._accepted_at = m.log_time_ns
        pose = gate.take()
        if pose is not None and t_ns - self._accepted_at > POSE_TIMEOUT_S * 1e9:
            pose = held_still(pose)
        return pose


PATH_TRIM_PERCENT = 0.5
"""Share of the poses [%] at each end of x and of y that `path_center` leaves out of the box:
a GPS bag's single glitch (a pose at 0, 0 among UTM ones) must not move the field off the
path. Below 200 poses nothing is left out."""


def path_points(tracks: list[PoseTrack]) -> np.ndarray:
    """The finite (x, y) of every pose of `tracks`, (N, 2) float64, map frame [m]."""
    xy = np.concatenate([np.asarray(t.position, np.float64)[:, :2] for t in tracks])
    return xy[np.isfinite(xy).all(axis=1)]


def path_center(tracks: list[PoseTrack], tile_size: float) -> tuple[float, float]:
    """The middle of the bounding box of the poses of `tracks` (map frame, float64 [m]), with
    `PATH_TRIM_PERCENT` of them at each end of each axis left out (poses themselves, not
    interpolated), rounded to whole tiles of `tile_size` [m] (`grass_sim.core.tiles`), so a
    field centred there has its cells and tiles where a field centred on the map origin has
    them."""
    xy = path_points(tracks)
    if len(xy) == 0:
        return 0.0, 0.0
    lo = np.percentile(xy, PATH_TRIM_PERCENT, axis=0, method='lower')
    hi = np.percentile(xy, 100.0 - PATH_TRIM_PERCENT, axis=0, method='higher')
    mid = 0.5 * (lo + hi)
    return tuple(float(round(m / tile_size) * tile_size) for m in mid)


def _centred(params: ReplayParams, tracks: list[PoseTrack], warnings: list[str]
             ) -> ReplayParams:
    """`params` with the field centred on the path of `tracks` when it does not set
    `field.center` (`path_center`); a warning when the path does not fit the field."""
    from grass_sim.core.tiles import TileGrid

    if not params.auto_center:
        return params
    center = path_center(tracks, TileGrid(params.field).tile_size)
    field = params.field.replace(center=center)
    xy = path_points(tracks)
    x0, y0 = field.origin
    cx, cy = field.cells
    x1, y1 = x0 + cx * field.cell_size, y0 + cy * field.cell_size
    if len(xy) and (xy[:, 0].min() < x0 or xy[:, 0].max() > x1 or xy[:, 1].min() < y0
                    or xy[:, 1].max() > y1):
        warnings.append(f'the bag\'s path ({np.ptp(xy[:, 0]):.1f} m x {np.ptp(xy[:, 1]):.1f} m) '
                        f'does not fit the field ({field.size[0]:g} m x {field.size[1]:g} m) '
                        f'centred on it at ({center[0]:.3f}, {center[1]:.3f}); set field.size')
    return replace(params, field=field)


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
    field_center: tuple[float, float] = (0.0, 0.0)
    """The field's centre, map frame [m]: `field.center`, or the middle of the bag's path
    (`path_center`) when the parameters do not set it."""
    maps_written: int = 0
    local_maps_written: int = 0
    """`/grass_sim/local_trampling_map` messages (with each global map once the followed
    vehicle has a pose)."""
    markers_written: int = 0
    slow_maps_written: int = 0
    """Pairs of `/grass_sim/damage_map` and `/grass_sim/track_age_map` messages (with each
    global map)."""
    mcap: str | None = None
    png: str | None = None
    local_png: str | None = None
    """PNG of the final local map beside `png` (`<png stem>_local.png`), None without `png` or
    while the followed vehicle had no pose."""
    panels_png: str | None = None
    """PNG panels trampling | damage | track age at the end of the bag beside `png`
    (`<png stem>_panels.png`), None without `png`."""
    recovered_for_s: float = 0.0
    """Simulated time the grass recovered after the end of the bag (`--recover-for`) [s]."""
    snapshots: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    """One per `--snapshots` time after the end of the bag: `after_s` [s], `label` ('12h'),
    `stamp_ns` (bag end + after_s), `trampled_area_m2`, `damaged_area_m2` (>= 50 %),
    `png` (its panels, `<png stem>_<label>.png`, or None)."""
    warnings: list[str] = dataclasses.field(default_factory=list)
    inputs: dict[str, dict[str, int]] = dataclasses.field(default_factory=dict)
    """Per vehicle, what its input counted: the keys of the node's `/grass_sim/stats`
    `vehicles` entry (`received`, `applied`, `rejected`, `dropped_frame`, ...)."""
    map: TramplingMap | None = dataclasses.field(default=None, repr=False)
    """The trampling map at the end of the bag (not in `to_dict`)."""
    slow: tuple[TramplingMap, TramplingMap] | None = dataclasses.field(default=None,
                                                                      repr=False)
    """(damage, quantised track age) maps at the end of the bag, on the grid of `map` (not in
    `to_dict`)."""
    snapshot_maps: list[tuple[TramplingMap, TramplingMap, TramplingMap]] = dataclasses.field(
        default_factory=list, repr=False)
    """(trampling, damage, track age) maps at each of `snapshots` (not in `to_dict`)."""
    step_ms: list[float] = dataclasses.field(default_factory=list, repr=False)
    """Wall time of each core step [ms] (not in `to_dict`)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        out = {k: v for k, v in self.__dict__.items()
               if k not in ('map', 'step_ms', 'slow', 'snapshot_maps')}
        out['vehicles'] = sorted(self.topics.values())
        return out


def _round(value: float, digits: int = 3) -> float:
    return float(round(float(value), digits))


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


def iter_steps(sim: Any, drivers: list[_Driver], times: np.ndarray,
               dt_s: float, time_scale: float = 1.0) -> Iterator[tuple[int, Any]]:
    """Step `sim` at each of `times` [ns] with the drivers' poses.

    Each step is queued (on a GPU the steps queue up; reading a map back waits for them).
    Vehicles the core skipped are counted in their driver's input counts, as the node counts
    them. While no vehicle drives, a step lets dt x `time_scale` of simulated time pass, as
    the node does (`grass_sim.core.slow_time.scaled_step`; 1: plain steps).

    Yields:
        (bag time [ns], the core's `StepReport`), one per step, right after it is queued.
    """
    by_name = {d.name: d for d in drivers}
    for t in times.tolist():
        poses = {d.name: p for d in drivers if (p := d.pose(t)) is not None}
        idle = all(d.idle(t) for d in drivers)
        report = scaled_step(sim, poses, dt_s, time_scale, idle, wait=False)
        for name, _ in report.skipped:
            by_name[name].gate.counts['skipped_by_core'] += 1
        yield t, report


def _step_dt_s(times: np.ndarray, sim_rate_hz: float) -> float:
    """The step of `times` [s] (of the rate for a single step)."""
    return (int(times[1] - times[0]) if len(times) > 1 else
            int(round(1e9 / sim_rate_hz))) / 1e9


def _drive(sim: Any, drivers: list[_Driver], times: np.ndarray, params: ReplayParams,
           outputs: ReplayOutputs, show_progress: bool) -> list[float]:
    """Run `iter_steps` to the end, writing what comes due after each step, with a progress
    bar; returns each step's wall time [ms]."""
    from grass_sim.apps.scenarios import progress

    step_ms: list[float] = []
    with progress(len(times), 'replaying', show_progress) as bar:
        for t, report in iter_steps(sim, drivers, times, _step_dt_s(times, params.sim_rate_hz),
                                    params.time_scale):
            step_ms.append(report.step_ms)
            outputs.after_step(sim, t)
            bar.update(1)
    outputs.final_map(sim, int(times[-1]))
    sim.wait()
    return step_ms


def _recover(sim: Any, after_s: list[tuple[float, str]], outputs: ReplayOutputs,
             t_end_ns: int, show_progress: bool) -> list[tuple[float, str, tuple]]:
    """After the bag: advance `sim` snapshot by snapshot (one `Simulation.advance` from each
    to the next), writing every map at bag end + each time (`outputs.maps_now`); returns
    (time after the bag [s], its name, (trampling, damage, track age) maps) per snapshot."""
    from grass_sim.apps.scenarios import progress

    done, last = [], 0.0
    with progress(len(after_s), 'recovering', show_progress) as bar:
        for t, label in after_s:
            sim.advance(t - last)
            last = t
            done.append((t, label, outputs.maps_now(sim, t_end_ns + int(round(t * 1e9)))))
            bar.update(1)
    return done


def _suffixed(png: Path, suffix: str) -> Path:
    """`png` with `_<suffix>` added to its stem."""
    return png.with_name(f'{png.stem}_{suffix}{png.suffix}')


def replay_bag(bag: str | os.PathLike, *, out: str | os.PathLike | None = None,
               png: str | os.PathLike | None = None,
               params: ReplayParams | str | os.PathLike | None = None,
               meshes: Mapping[str, str] | None = None, device: str = 'cpu',
               progress: bool = True, markers: bool = False,
               duration_s: float | None = None, recover_for: Any = None,
               snapshots: Any = None) -> ReplaySummary:
    """Replay a bag's vehicle poses through the simulator (see the module docstring).

    Args:
        bag: rosbag2 MCAP file or bag directory.
        out: Session MCAP to write (inputs, maps, parameters, markers); None writes none.
        png: PNG of the final map to write (and, beside it, `<stem>_panels.png`: trampling
            | damage | track age); None writes none.
        params: `ReplayParams`, or a node parameter file; None: the node's defaults.
        meshes: Topic -> mesh path (or `builtin:tank`), overriding the parameters.
        device: Warp device: 'cpu', 'cuda' or 'auto'.
        progress: Show a progress bar when stderr is a terminal.
        markers: Also write `/grass_sim/markers` at `marker_rate_hz` of bag time.
        duration_s: Replay only the first `duration_s` of bag time (None: all) [s].
        recover_for: After the bag, let the grass recover this long with no vehicle ('48h',
            '2d', '30min', seconds; `slow_time.parse_duration`); None: not at all, or until
            the last of `snapshots`.
        snapshots: Times after the end of the bag ('1h,12h,48h' or a list) at which every
            map is written to `out` (stamped bag end + t) and, with `png`, the panels to
            `<png stem>_<t>.png`; None: one at `recover_for`.

    Returns:
        The summary, with the final map in `summary.map`.

    Raises:
        BagError: The bag cannot be read, or no usable pose is left in it.
        OutputError: `out` or `png` cannot be written (checked before anything runs).
        ParameterError, MeshError, FieldTooLargeError: Bad parameters, mesh, durations or
            snapshots (checked before anything runs).
    """
    from grass_sim.core.simulation import Simulation

    t_start = time.perf_counter()
    after_s = snapshot_times(recover_for, snapshots)    # bad durations: before the replay
    for path, what in ((out, 'output MCAP'), (png, 'map PNG')):
        if path is not None:                 # before the replay, not after it
            check_writable(path, what)
    warnings: list[str] = []
    params, contents, pairs = _load(bag, params, meshes, warnings)
    params = _centred(params, [t for _, t in pairs], warnings)
    dt_ns = max(1, int(round(1e9 / params.sim_rate_hz)))
    times = step_times([t for _, t in pairs], dt_ns, duration_s)
    specs = [s for s, _ in pairs]
    sim = Simulation(params.field, specs, params.solver, device=device,
                     map_resolution=params.map_resolution, map_max_cells=params.maps.max_cells)
    drivers = [_Driver(s.name, t, pose_messages(contents, s.extra['topic']), params.frame_id,
                       params.limits) for s, t in pairs]
    outputs = ReplayOutputs(Path(out) if out is not None else None, contents,
                            [s.extra['topic'] for s in specs], params, markers, int(times[0]),
                            local_vehicle_of(params, [s.name for s in specs]))
    t_end = int(times[-1])
    try:
        if outputs.recorder is not None:
            outputs.recorder.record_parameters(params_yaml(params, specs), int(times[0]))
        t_loop = time.perf_counter()
        step_ms = _drive(sim, drivers, times, params, outputs, progress)
        loop_s = time.perf_counter() - t_loop
        grid = sim.trampling_map()
        slow = sim.slow_maps(grid)
        local = outputs.local_trampling_map(sim)
        outputs.inputs_until(None)           # every input before the maps after the bag
        recovered = _recover(sim, after_s, outputs, t_end, progress)
    finally:
        outputs.finish()
    local_png = panels_png = None
    tracks = {d.name: d.track for d in drivers}
    snaps = []
    for t, label, maps in recovered:
        snap_png = None
        if png is not None:
            snap_png = _suffixed(Path(png), label)
            save_panels(snap_png, maps, params.field, tracks, t_end, str(bag),
                        f'{label} after its end')
        snaps.append({'after_s': _round(t), 'label': label,
                      'stamp_ns': t_end + int(round(t * 1e9)),
                      'trampled_area_m2': _round(maps[0].trampled_area()),
                      'damaged_area_m2': _round(maps[1].trampled_area()),
                      'png': None if snap_png is None else str(snap_png)})
    if png is not None:
        save_png(Path(png), grid, params.field, tracks, t_end, str(bag))
        panels_png = _suffixed(Path(png), 'panels')
        save_panels(panels_png, (grid, *slow), params.field, tracks, t_end, str(bag),
                    'at its end')
        if local is not None:
            local_png = _suffixed(Path(png), 'local')
            save_png(local_png, local, params.field, tracks, t_end, str(bag), local=True)
    stepped_s = len(times) * dt_ns / 1e9
    return ReplaySummary(
        bag=str(bag), device=sim.device, blades=params.field.blade_count, steps=len(times),
        dt_s=dt_ns / 1e9, bag_duration_s=_round(int(times[-1] - times[0]) / 1e9),
        wall_time_s=_round(time.perf_counter() - t_start), step_wall_s=_round(loop_s),
        ms_per_step_median=_round(np.median(step_ms)),
        ms_per_step_p99=_round(np.percentile(step_ms, 99)),
        realtime_factor=_round(stepped_s / max(loop_s, 1e-9)),
        trampled_area_m2=_round(grid.trampled_area()),
        topics={s.extra['topic']: s.name for s in specs},
        field_center=tuple(params.field.center), maps_written=outputs.maps,
        local_maps_written=outputs.local_maps, slow_maps_written=outputs.slow_maps,
        local_png=None if local_png is None else str(local_png),
        panels_png=None if panels_png is None else str(panels_png),
        recovered_for_s=_round(after_s[-1][0] if after_s else 0.0), snapshots=snaps,
        markers_written=outputs.markers, mcap=None if out is None else str(out),
        png=None if png is None else str(png), warnings=warnings, map=grid, slow=slow,
        snapshot_maps=[maps for _, _, maps in recovered],
        step_ms=step_ms, inputs={d.name: d.gate.report() for d in drivers})
