#!/usr/bin/env python3
"""Generate the demo and fixture bags in `bags/`, deterministically (the source of truth).

    python bags/make_bags.py [--out-dir bags]

* `demo.mcap` (60 s): `/tank/pose` (geometry_msgs/msg/PoseStamped, 50 Hz, frame `map`) drives
  a figure-eight (lemniscate of Gerono, 24 m x 12 m, centred on the origin of a 32 m x 32 m
  field) at up to 4.5 m/s, yaw tangent to the path, during t = 0..45 s, then waits where it
  started; `/rover/odom` (nav_msgs/msg/Odometry, 50 Hz, child frame `rover/base_link`, twist in
  the child frame) waits outside the field until t = 40 s, then crosses it in a straight line
  from (-18, -11.25) to (18, 11.25) (the line through (-16, -10) and (16, 10)) by t = 60 s.
* `straight_tank.mcap` (5 s): `/tank/pose` at 50 Hz, 5 m/s along +x through the origin at
  y = 0, x = -12.5 + 5 t for t = 0..5 s (251 poses).

Header stamps equal the log times and start at 1_700_000_000 s. CDR comes from mcap_ros2's
schema-driven encoder (no rclpy); chunks close by size only, so the bytes depend on the data.
"""

import argparse
import math
from pathlib import Path
import sys

from mcap_ros2._dynamic import serialize_dynamic  # mcap_ros2's schema-driven CDR encoder
import numpy as np

if __package__ in (None, ''):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from grass_sim.io.mcap_writer import SessionWriter  # noqa: E402
from grass_sim.io.qos import RELIABLE_VOLATILE  # noqa: E402
from grass_sim.io.ros_types import message_definition  # noqa: E402

START_NS = 1_700_000_000 * 1_000_000_000
RATE_HZ = 50
PERIOD_NS = 1_000_000_000 // RATE_HZ
POSE_STAMPED = 'geometry_msgs/msg/PoseStamped'
ODOMETRY = 'nav_msgs/msg/Odometry'

FIGURE8_HALF_WIDTH_M = 12.0  # x = a sin(phi), y = (a / 2) sin(2 phi): 24 m x 12 m
FIGURE8_LAPS = 3
FIGURE8_END_S = 45.0
RAMP_S = 1.0  # accelerate / brake over this long at the ends of a drive
ROVER_START = (-18.0, -11.25)
ROVER_END = (18.0, 11.25)
ROVER_DEPART_S = 40.0
DEMO_DURATION_S = 60.0


def encoder(type_name: str):
    """A function dict -> CDR bytes for `type_name`, built from the installed definition."""
    return serialize_dynamic(type_name, message_definition(type_name))[type_name]


def sample_times(duration_s: float, inclusive: bool = False) -> np.ndarray:
    """Sample times in ns from 0, at RATE_HZ, over `duration_s` (the end optionally included)."""
    count = int(round(duration_s * RATE_HZ)) + (1 if inclusive else 0)
    return np.arange(count, dtype=np.int64) * PERIOD_NS


def yaw_quaternion(yaw: float) -> dict[str, float]:
    """geometry_msgs/Quaternion (as a dict) for a rotation of `yaw` rad about +z."""
    return {'x': 0.0, 'y': 0.0, 'z': math.sin(yaw / 2.0), 'w': math.cos(yaw / 2.0)}


def header(stamp_ns: int, frame_id: str) -> dict:
    """std_msgs/Header (as a dict) stamped `stamp_ns`."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return {'stamp': {'sec': sec, 'nanosec': nanosec}, 'frame_id': frame_id}


def pose_stamped(stamp_ns: int, frame_id: str, xyz, yaw: float) -> dict:
    """geometry_msgs/PoseStamped (as a dict)."""
    x, y, z = (float(v) for v in xyz)
    return {'header': header(stamp_ns, frame_id),
            'pose': {'position': {'x': x, 'y': y, 'z': z}, 'orientation': yaw_quaternion(yaw)}}


def odometry(stamp_ns: int, frame_id: str, child_frame_id: str, xyz, yaw: float,
             body_velocity, yaw_rate: float) -> dict:
    """nav_msgs/Odometry (as a dict); `body_velocity` is in the child frame (m/s)."""
    pose = pose_stamped(stamp_ns, frame_id, xyz, yaw)['pose']
    vx, vy, vz = (float(v) for v in body_velocity)
    covariance = np.diag([0.01, 0.01, 0.01, 0.001, 0.001, 0.001]).ravel().tolist()
    return {
        'header': header(stamp_ns, frame_id), 'child_frame_id': child_frame_id,
        'pose': {'pose': pose, 'covariance': covariance},
        'twist': {'twist': {'linear': {'x': vx, 'y': vy, 'z': vz},
                            'angular': {'x': 0.0, 'y': 0.0, 'z': float(yaw_rate)}},
                  'covariance': covariance},
    }


def ramped_distance(t: np.ndarray, duration_s: float, length_m: float) -> np.ndarray:
    """Distance along a path of `length_m` covered by time `t` (s): trapezoidal speed profile.

    Speed ramps linearly from 0 over RAMP_S, holds, and ramps back to 0 at `duration_s`;
    before 0 the distance is 0, after `duration_s` it is `length_m`.
    """
    cruise = length_m / (duration_s - RAMP_S)
    tc = np.clip(t, 0.0, duration_s)
    d = cruise * (tc - RAMP_S / 2.0)
    start = tc < RAMP_S
    d[start] = cruise * tc[start] ** 2 / (2.0 * RAMP_S)
    end = tc > duration_s - RAMP_S
    left = duration_s - tc[end]
    d[end] = length_m - cruise * left ** 2 / (2.0 * RAMP_S)
    return d


def figure_eight_curve(samples: int = 20001) -> tuple[np.ndarray, np.ndarray, float]:
    """One lap of the lemniscate, densely sampled: (phi, cumulative arc length m, a m)."""
    phi = np.linspace(0.0, 2.0 * math.pi, samples)
    a = FIGURE8_HALF_WIDTH_M
    x, y = a * np.sin(phi), 0.5 * a * np.sin(2.0 * phi)
    return phi, np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))]), a


def tank_figure_eight(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tank pose at times `t_s` (s): positions (K, 3), yaw (K,), speed (K,) m/s."""
    phi, arc, a = figure_eight_curve()
    lap = arc[-1]
    distance = ramped_distance(t_s, FIGURE8_END_S, FIGURE8_LAPS * lap)
    laps, along = np.divmod(distance, lap)
    p = np.interp(along, arc, phi) + 2.0 * math.pi * laps
    xyz = np.stack([a * np.sin(p), 0.5 * a * np.sin(2.0 * p), np.zeros_like(p)], axis=1)
    yaw = np.arctan2(a * np.cos(2.0 * p), a * np.cos(p))  # direction of d(x, y)/dphi
    speed = np.gradient(distance, t_s)
    return xyz, yaw, speed


def rover_line(t_s: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Rover positions (K, 3), constant yaw and forward speed (K,) at times `t_s` (s)."""
    start, end = np.asarray(ROVER_START), np.asarray(ROVER_END)
    length = float(np.linalg.norm(end - start))
    duration = DEMO_DURATION_S - ROVER_DEPART_S
    distance = ramped_distance(t_s - ROVER_DEPART_S, duration, length)
    xy = start + np.outer(distance / length, end - start)
    yaw = math.atan2(end[1] - start[1], end[0] - start[0])
    speed = np.gradient(distance, t_s)
    return np.column_stack([xy, np.zeros(len(t_s))]), yaw, speed


def write_demo(path: Path) -> Path:
    """Write `demo.mcap` (tank figure-eight + rover crossing) to `path`."""
    t_ns = sample_times(DEMO_DURATION_S)
    t_s = t_ns / 1e9
    tank_xyz, tank_yaw, _ = tank_figure_eight(t_s)
    rover_xyz, rover_yaw, rover_speed = rover_line(t_s)
    encode_pose, encode_odom = encoder(POSE_STAMPED), encoder(ODOMETRY)
    with SessionWriter(path, chunk_interval_s=None) as writer:
        writer.add_topic('/tank/pose', POSE_STAMPED, [RELIABLE_VOLATILE(10)])
        writer.add_topic('/rover/odom', ODOMETRY, [RELIABLE_VOLATILE(10)])
        for k, offset in enumerate(t_ns):
            stamp = START_NS + int(offset)
            writer.write('/tank/pose', encode_pose(
                pose_stamped(stamp, 'map', tank_xyz[k], tank_yaw[k])), stamp)
            writer.write('/rover/odom', encode_odom(odometry(
                stamp, 'map', 'rover/base_link', rover_xyz[k], rover_yaw,
                (rover_speed[k], 0.0, 0.0), 0.0)), stamp)
    return path


def write_straight_tank(path: Path, speed_mps: float = 5.0, duration_s: float = 5.0) -> Path:
    """Write `straight_tank.mcap`: x = -speed*duration/2 + speed*t, y = 0, yaw 0."""
    t_ns = sample_times(duration_s, inclusive=True)
    x = -speed_mps * duration_s / 2.0 + speed_mps * (t_ns / 1e9)
    encode_pose = encoder(POSE_STAMPED)
    with SessionWriter(path, chunk_interval_s=None) as writer:
        writer.add_topic('/tank/pose', POSE_STAMPED, [RELIABLE_VOLATILE(10)])
        for offset, xk in zip(t_ns, x):
            stamp = START_NS + int(offset)
            writer.write('/tank/pose', encode_pose(
                pose_stamped(stamp, 'map', (xk, 0.0, 0.0), 0.0)), stamp)
    return path


def make_all(out_dir: Path) -> list[Path]:
    """Write every bag into `out_dir` (created if needed); return their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    return [write_demo(out_dir / 'demo.mcap'),
            write_straight_tank(out_dir / 'straight_tank.mcap')]


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out-dir', type=Path, default=Path(__file__).resolve().parent,
                        help='where to write the bags (default: the directory of this script)')
    args = parser.parse_args(argv)
    for path in make_all(args.out_dir):
        print(f'{path}: {path.stat().st_size} bytes')
    return 0


if __name__ == '__main__':
    sys.exit(main())
