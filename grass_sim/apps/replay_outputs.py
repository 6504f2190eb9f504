# SPDX-License-Identifier: Apache-2.0
"""What a replay writes: the session MCAP (the vehicle inputs as recorded, trampling, local,
damage and track age maps, markers), the PNG of the final map and the PNG panels (trampling |
damage | track age).

Maps are written every 1 / map_rate_hz of bag time from the first step, plus the final map
(and, with `--recover-for`, at each snapshot time after the end of the bag);
markers at `marker_rate_hz` of bag time when they are on. Times are integer nanoseconds of
bag time, positions metres in the field frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from grass_sim.apps.replay_params import ReplayParams
from grass_sim.config import FieldConfig
from grass_sim.core.snapshot import Snapshot
from grass_sim.core.trampling_map import TramplingMap
from grass_sim.io.bag_contents import BagContents
from grass_sim.io.pose_topics import PoseTrack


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


class ReplayOutputs:
    """The session MCAP of a replay: inputs in log-time order, maps and markers as they come
    due; without a path only the maps are counted."""

    def __init__(self, path: Path | None, contents: BagContents, topics: list[str],
                 params: ReplayParams, markers: bool, t0_ns: int,
                 local_vehicle: str = '') -> None:
        """Open the recorder (if `path`) and register the input `topics`.

        Args:
            path: The session MCAP, or None for none.
            contents: The bag (its messages on `topics` are copied as they are).
            topics: The vehicles' input topics.
            params: Frame, map and marker rates.
            markers: Also write `/grass_sim/markers` at `params.marker_rate_hz`.
            t0_ns: Bag time of the first step [ns] (the maps' load time).
            local_vehicle: The vehicle `/grass_sim/local_trampling_map` is centred on (a
                `params.maps.local_size` square, written with each global map once the
                vehicle has a pose); empty: none.
        """
        from grass_sim.io.recorder import SessionRecorder

        self.maps = self.markers = self.local_maps = self.slow_maps = 0
        self._local_vehicle, self._local_size = local_vehicle, params.maps.local_size
        self._inputs = [m for m in contents.messages if m.topic in set(topics)]
        self._next = 0
        self._frame = params.frame_id
        self._vehicle_points: dict[str, np.ndarray] | None = None
        self._markers_on = markers
        self._t0 = t0_ns
        self._map_period = (int(round(1e9 / params.map_rate_hz)) if params.map_rate_hz > 0
                            else None)
        self._next_map, self._last_map = t0_ns, None
        self.recorder = None
        if path is None:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        period = 1.0 / params.marker_rate_hz if markers and params.marker_rate_hz > 0 else None
        self.recorder = SessionRecorder(path, marker_period_s=period, chunk_interval_s=None)
        for topic in topics:
            info = contents.topics[topic]
            self.recorder.add_input(topic, info.type_name, info.qos_profiles)

    def after_step(self, sim: Any, t_ns: int) -> None:
        """Write what is due once the step at bag time `t_ns` [ns] is queued: the inputs
        logged until then, the maps, the markers."""
        self.inputs_until(t_ns)
        if self._map_period is not None and t_ns >= self._next_map:
            self.maps_now(sim, t_ns)
            self._next_map, self._last_map = self._next_map + self._map_period, t_ns
        if self._markers_on and self.markers_due(t_ns):
            self.marker(sim, t_ns)

    def final_map(self, sim: Any, t_end_ns: int) -> None:
        """The maps after the last step at `t_end_ns` [ns], unless they were just written."""
        if self._last_map != t_end_ns:
            self.maps_now(sim, t_end_ns)

    def maps_now(self, sim: Any, t_ns: int) -> tuple[TramplingMap, TramplingMap, TramplingMap]:
        """Count (and write) every map of `sim` now, stamped `t_ns` [ns]: the trampling map,
        the local one, the damage and the track age maps on the trampling map's grid; returns
        (trampling, damage, quantised track age) maps."""
        grid = sim.trampling_map()
        self.map(grid, t_ns)
        self.local_map(sim, t_ns)
        damage, age = sim.slow_maps(grid)
        self.slow_maps += 1
        if self.recorder is not None:
            self.recorder.record_damage_map(damage, t_ns, frame_id=self._frame,
                                            map_load_time_ns=self._t0)
            self.recorder.record_track_age_map(age, t_ns, frame_id=self._frame,
                                               map_load_time_ns=self._t0)
        return grid, damage, age

    def local_trampling_map(self, sim: Any) -> TramplingMap | None:
        """The local map around the followed vehicle now; None while it has no pose."""
        pose = sim.vehicle_pose(self._local_vehicle) if self._local_vehicle else None
        if pose is None:
            return None
        return sim.local_trampling_map(pose.position[:2], self._local_size)

    def local_map(self, sim: Any, t_ns: int) -> None:
        """Count (and write) the local trampling map of bag time `t_ns` [ns], if there is
        one."""
        grid = self.local_trampling_map(sim)
        if grid is None:
            return
        self.local_maps += 1
        if self.recorder is not None:
            self.recorder.record_local_map(grid, t_ns, frame_id=self._frame,
                                           map_load_time_ns=self._t0)

    def inputs_until(self, t_ns: int | None) -> None:
        """Write the input messages logged at or before `t_ns` [ns] (all with `t_ns=None`)."""
        if self.recorder is None:
            return
        while self._next < len(self._inputs) and (
                t_ns is None or self._inputs[self._next].log_time_ns <= t_ns):
            m = self._inputs[self._next]
            self.recorder.record_input(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
            self._next += 1

    def map(self, grid: TramplingMap, t_ns: int) -> None:
        """Count (and write) the trampling map of bag time `t_ns` [ns]."""
        self.maps += 1
        if self.recorder is not None:
            self.recorder.record_map(grid, t_ns, frame_id=self._frame,
                                     map_load_time_ns=self._t0)

    def markers_due(self, t_ns: int) -> bool:
        """Whether a MarkerArray is due at bag time `t_ns` [ns]."""
        return self.recorder is not None and self.recorder.markers_due(t_ns)

    def marker(self, sim: Any, t_ns: int) -> None:
        """Write the MarkerArray of `sim` now, stamped `t_ns` [ns]."""
        if self._vehicle_points is None:
            self._vehicle_points = {name: sim.vehicle_triangles(name).reshape(-1, 3)
                                    for name in sim.vehicle_names}
        data = marker_array_bytes(sim.snapshot(), self._vehicle_points, t_ns, self._frame)
        if self.recorder.record_markers(data, t_ns):
            self.markers += 1

    def finish(self) -> None:
        """Write the inputs not written yet and finish the file."""
        if self.recorder is not None:
            self.inputs_until(None)
            self.recorder.finish()


def save_png(path: Path, grid: TramplingMap, field_config: FieldConfig,
             tracks: Mapping[str, PoseTrack], t_end_ns: int, bag: str,
             local: bool = False) -> None:
    """The map PNG: `grid` over the field, each vehicle's track (name -> its poses) up to
    bag time `t_end_ns` [ns]; `local` marks the local map's picture (drawn within its window:
    the field's outline and the tracks are clipped to it)."""
    from grass_sim.apps.plotting import save_map_png

    x0, y0 = field_config.origin
    cx, cy = field_config.cells
    rect = (x0, y0, x0 + cx * field_config.cell_size, y0 + cy * field_config.cell_size)
    xy = {name: t.position[t.log_time_ns <= t_end_ns, :2] for name, t in tracks.items()}
    title = 'Local trampling map' if local else 'Trampling map'
    crop = None
    if local:
        x0, y0 = grid.origin
        crop = (x0, y0, x0 + grid.width * grid.resolution, y0 + grid.height * grid.resolution)
    save_map_png(grid, path, tracks=xy, field_rect=rect, crop=crop,
                 title=f'{title}, replay of {Path(bag).name}')


def save_panels(path: Path, grids: tuple[TramplingMap, TramplingMap, TramplingMap],
                field_config: FieldConfig, tracks: Mapping[str, PoseTrack], t_end_ns: int,
                bag: str, when: str) -> None:
    """The PNG panels trampling | damage | track age of one moment (`when`, for the title),
    each vehicle's track up to bag time `t_end_ns` [ns] drawn on them."""
    from grass_sim.apps.plotting import save_panels_png

    x0, y0 = field_config.origin
    cx, cy = field_config.cells
    rect = (x0, y0, x0 + cx * field_config.cell_size, y0 + cy * field_config.cell_size)
    xy = {name: t.position[t.log_time_ns <= t_end_ns, :2] for name, t in tracks.items()}
    save_panels_png(grids, path, tracks=xy, field_rect=rect,
                    title=f'Replay of {Path(bag).name}, {when}')
