# SPDX-License-Identifier: Apache-2.0
"""`grass-sim example mujoco-rover`: a MuJoCo rover drives, grass_node tramples where it goes.

Orchestration of the example (the parts: `rover_model` MJCF and mesh, `rover_drive` the
scripted twist, `rover_sim` MuJoCo, `rover_ros` the ROS graph and grass_node):

1. Build the rover in MuJoCo (500 Hz) and export its geoms as an STL mesh (trimesh).
2. Start `grass_node` as its own process with a parameter file: `use_sim_time: true`, the
   vehicle `rover` (Odometry on `/rover/odom`, that mesh), `record.path` with `--record`.
3. Wait until grass_node subscribes to `/clock` and `/rover/odom` and publishes its map.
4. Step MuJoCo paced to real time (`rate`): `/clock` and Odometry every 10 ms of sim time
   (100 Hz), the wheel-ground contacts every 20 ms (50 Hz).
5. Wait until grass_node's stats and map have caught up with the last pose, stop it with
   SIGINT (it closes the recording), and summarise.

Real-time factors: MuJoCo's is simulated time over the wall time spent in control and
`mj_step`; grass_node's is its step period (1 / sim_rate_hz) over its mean step time (its
stats, the last 500 steps). Both say how much faster than real time each could run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
import tempfile
import time
from typing import Any, Callable

import numpy as np

from grass_sim.apps.examples.rover_drive import drive_duration
from grass_sim.apps.examples.rover_model import export_mesh, rover_mesh, RoverSpec
from grass_sim.apps.examples.rover_sim import import_mujoco, RoverSim
from grass_sim.errors import GrassSimError, ParameterError
from grass_sim.paths import check_writable

ODOM_HZ = 100.0
"""Odometry and /clock rate [Hz of sim time]."""
CONTACTS_HZ = 50.0
"""Wheel contact rate [Hz of sim time]."""
START = (-2.0, -0.5, 0.0)
"""Rover start (x [m], y [m], yaw [rad]) in the map frame."""
STARTUP_TIMEOUT_S = 180.0
"""Longest wait for grass_node to come up (Warp compiles its kernels on a first run) [s]."""
DEFAULT_SIM_HZ = 50.0
"""grass_node's default `sim_rate_hz` [Hz]."""
CATCH_UP_TIMEOUT_S = 60.0
"""Longest wait for grass_node's stats and map to follow the last pose [s]."""


@dataclass
class RoverRun:
    """What a run of the example produced."""

    summary: dict[str, Any]
    """The printed summary (JSON-ready)."""
    contacts: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """Every wheel contact point published, (K, 3) map frame [m]."""
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    """The rover's published (x, y) [m], one per Odometry."""
    grid: Any = None
    """grass_node's last trampling map (`TramplingMap`)."""
    stats: dict | None = None
    """grass_node's last stats."""


def _drive(sim: RoverSim, graph: Any, duration_s: float, rate: float
           ) -> tuple[list[np.ndarray], list[tuple[float, float]], int, int, float, int]:
    """Step MuJoCo for `duration_s` of sim time at `rate` x real time, publishing.

    Returns:
        (contact arrays, path, odometry sent, contact messages sent, wall time [s], time of
        the last /clock and Odometry [ns]).
    """
    per_odom = max(1, round(1.0 / (ODOM_HZ * sim.timestep_s)))
    per_contacts = max(1, round(1.0 / (CONTACTS_HZ * sim.timestep_s)))
    steps = int(round(duration_s / sim.timestep_s))
    contacts, path = [], []
    odom_sent = contact_msgs = last_ns = 0
    t0 = time.monotonic()
    for k in range(1, steps + 1):
        sim.step()
        t_ns = int(round(k * sim.timestep_s * 1e9))
        if k % per_odom == 0:
            ahead = t0 + k * sim.timestep_s / rate - time.monotonic()
            if ahead > 0.0:
                time.sleep(ahead)
            graph.publish_clock(t_ns)
            last_ns = t_ns
            odom = sim.odom()
            graph.publish_odom(t_ns, odom.position, odom.quat_wxyz, odom.linear, odom.angular)
            path.append((float(odom.position[0]), float(odom.position[1])))
            odom_sent += 1
        if k % per_contacts == 0:
            points = sim.wheel_contacts()
            graph.publish_contacts(t_ns, points)
            contacts.append(points)
            contact_msgs += 1
    return contacts, path, odom_sent, contact_msgs, time.monotonic() - t0, last_ns


def _wait_ready(graph: Any, proc: Any, log: Path, timeout_s: float) -> None:
    from grass_sim.apps.examples.rover_ros import log_tail

    def ready() -> bool:
        return (graph.odom_pub.get_subscription_count() > 0
                and graph.clock_pub.get_subscription_count() > 0
                and graph.latest()[0] is not None)
    if not graph.wait_for(ready, timeout_s, alive=lambda: proc.poll() is None):
        why = (f'exited with code {proc.returncode}' if proc.poll() is not None
               else f'not ready after {timeout_s:g} s')
        raise GrassSimError(f'grass_node {why}: {log_tail(log)}')


def _caught_up(graph: Any, end_ns: int) -> Callable[[], bool]:
    """Whether grass_node's stats and map are stamped at (about) the last pose's time."""
    period_ns = int(1e9 / ODOM_HZ)

    def done() -> bool:
        msg, stats = graph.latest()
        if msg is None or stats is None:
            return False
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        return stats.get('stamp_ns', 0) >= end_ns and stamp >= end_ns - 5 * period_ns
    return done


def _progress(graph: Any) -> str:
    """What grass_node last said: its map stamp, stats stamp and rover counters."""
    msg, stats = graph.latest()
    stamp = (msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9) if msg else None
    stats = stats or {}
    return (f'map stamp {stamp} s, stats stamp {stats.get("stamp_ns", 0) * 1e-9:.3f} s, '
            f'rover {stats.get("vehicles", {}).get("rover")}')


def run_rover(*, duration_s: float | None = None, record: str | Path | None = None,
              device: str = 'cpu', png: str | Path | None = None, rate: float = 1.0,
              node_params: dict[str, Any] | None = None,
              startup_timeout_s: float = STARTUP_TIMEOUT_S,
              log: Callable[[str], None] = lambda line: None) -> RoverRun:
    """Run the example (see the module docstring) and return what it produced.

    Args:
        duration_s: Simulated time [s]; default one pass of the scripted drive (~22 s).
        record: MCAP file grass_node records the session to (`record.path`); None: none.
        device: grass_node's Warp device (`cpu`, `cuda`, `auto`).
        png: Write the trampling map with MuJoCo's contacts drawn on top here.
        rate: Pace of the simulation, times real time (> 0).
        node_params: More grass_node parameters (e.g. a smaller field for tests).
        startup_timeout_s: Longest wait for grass_node to be ready [s].
        log: Progress lines go here.

    Raises:
        GrassSimError: MuJoCo missing (how to install it), grass_node failed or fell silent.
        ParameterError: A bad duration or rate.
        OutputError: `record` or `png` cannot be written (checked before the run).
    """
    import_mujoco()                        # first: without it, one line saying how to get it
    from grass_sim.apps.examples import rover_ros

    duration_s = drive_duration() if duration_s is None else float(duration_s)
    if not (0.0 < duration_s < 1e6):
        raise ParameterError(f'--duration must be a number of seconds > 0, got {duration_s}')
    if not (0.0 < rate < 1e3):
        raise ParameterError(f'rate must be > 0, got {rate}')
    for path, what in ((record, '--record'), (png, '--png')):
        if path is not None:
            check_writable(path, what)     # before the run, not after it
    sim = RoverSim(RoverSpec(), x=START[0], y=START[1], yaw=START[2])
    record_path = Path(record).resolve() if record else None
    with tempfile.TemporaryDirectory(prefix='grass_sim_rover_') as tmp:
        tmp_dir = Path(tmp)
        mesh = export_mesh(rover_mesh(sim.model, sim.data), tmp_dir / 'rover.stl')
        params_file = rover_ros.write_node_params(
            tmp_dir / 'rover.yaml', mesh=mesh, device=device, record=record_path,
            extra=node_params)
        node_log = tmp_dir / 'grass_node.log'
        graph = rover_ros.RoverGraph()
        proc = rover_ros.start_grass_node(params_file, node_log)
        try:
            log(f'grass_node started (pid {proc.pid}); waiting for it to subscribe ...')
            _wait_ready(graph, proc, node_log, startup_timeout_s)
            log(f'driving {duration_s:g} s of sim time in MuJoCo at {1 / sim.timestep_s:g} Hz')
            contacts, path, sent, contact_msgs, wall_s, end_ns = _drive(sim, graph,
                                                                        duration_s, rate)
            if not graph.wait_for(_caught_up(graph, end_ns), CATCH_UP_TIMEOUT_S,
                                  alive=lambda: proc.poll() is None):
                raise GrassSimError('grass_node did not follow the last pose within '
                                    f'{CATCH_UP_TIMEOUT_S:g} s ({_progress(graph)}): '
                                    f'{rover_ros.log_tail(node_log)}')
            msg, stats = graph.latest()
        finally:
            code = rover_ros.stop_grass_node(proc)
            graph.close()
        if code != 0:
            raise GrassSimError(f'grass_node exited with code {code}: '
                                f'{rover_ros.log_tail(node_log)}')
    grid = rover_ros.grid_of(msg)
    points = np.concatenate(contacts) if contacts else np.zeros((0, 3))
    run = RoverRun(summary={}, contacts=points, path=np.asarray(path), grid=grid, stats=stats)
    sim_hz = float((node_params or {}).get('sim_rate_hz', DEFAULT_SIM_HZ))
    run.summary = _summary(sim, stats, grid, points, sent, contact_msgs, wall_s, record_path,
                           sim_hz)
    if png is not None:
        run.summary['png'] = str(save_rover_png(run, png))
    return run


def _summary(sim: RoverSim, stats: dict, grid: Any, points: np.ndarray, sent: int,
             contact_msgs: int, wall_s: float, record: Path | None, sim_hz: float
             ) -> dict[str, Any]:
    sim_s = sim.steps * sim.timestep_s
    rover = stats.get('vehicles', {}).get('rover', {})
    step_ms = float(stats.get('step_ms_mean') or 0.0)
    return {
        'steps': sim.steps,
        'mujoco_rate_hz': round(1.0 / sim.timestep_s, 3),
        'sim_time_s': round(sim_s, 3),
        'wall_time_s': round(wall_s, 3),
        'mujoco_realtime_factor': round(sim_s / max(sim.step_wall_s, 1e-9), 2),
        'grass_node_realtime_factor': (round(1.0 / sim_hz / (step_ms * 1e-3), 2)
                                       if step_ms > 0 else None),
        'grass_node_steps': stats.get('steps'),
        'grass_node_step_ms_mean': round(step_ms, 3),
        'grass_node_step_rate_hz': stats.get('step_rate_hz'),
        'odometry_published': sent,
        'odometry_received': rover.get('received'),
        'odometry_rejected': rover.get('rejected'),
        'contact_messages': contact_msgs,
        'contacts_published': int(len(points)),
        'trampled_area_m2': round(grid.trampled_area(), 3),
        'device': stats.get('device'),
        'precision': stats.get('precision'),
        'recording': str(record) if record else None,
    }


def save_rover_png(run: RoverRun, path: str | Path) -> Path:
    """The trampling map with the rover's path and MuJoCo's wheel contacts on top."""
    from grass_sim.apps.plotting import save_map_png

    pts = run.contacts[:, :2] if len(run.contacts) else np.zeros((0, 2))
    both = np.concatenate([pts, run.path.reshape(-1, 2)])
    crop = None
    if len(both):
        (x0, y0), (x1, y1) = both.min(axis=0) - 1.5, both.max(axis=0) + 1.5
        crop = (float(x0), float(y0), float(x1), float(y1))
    return save_map_png(run.grid, path, tracks={'rover': run.path},
                        points={'MuJoCo wheel contacts': pts}, crop=crop,
                        title='MuJoCo rover: trampling map (grass_node) and wheel contacts')


SUMMARY_LABELS = (
    ('steps', 'MuJoCo steps'), ('mujoco_rate_hz', 'MuJoCo rate [Hz]'),
    ('sim_time_s', 'sim time [s]'), ('wall_time_s', 'wall time [s]'),
    ('mujoco_realtime_factor', 'MuJoCo real-time factor'),
    ('grass_node_realtime_factor', 'grass_node real-time factor'),
    ('grass_node_steps', 'grass_node steps'), ('odometry_published', 'odometry published'),
    ('odometry_received', 'odometry received'), ('odometry_rejected', 'odometry rejected'),
    ('contacts_published', 'contacts published'), ('trampled_area_m2', 'area trampled [m^2]'),
    ('device', 'device'), ('precision', 'precision'), ('recording', 'session MCAP'),
    ('png', 'map picture'))


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as aligned `label value` lines (None values left out)."""
    return '\n'.join(f'{label:<28} {summary[key]}' for key, label in SUMMARY_LABELS
                     if summary.get(key) is not None)
