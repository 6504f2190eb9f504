"""How much the trampling map depends on the time step dt (issue 13: "results stay independent
of dt").

The built-in tank drives one continuous trajectory (a straight pass, or an arc) over a small
field; the same trajectory is stepped at several dt (the pose of step k is the trajectory's at
t = k dt, with its analytic velocity and angular velocity, map frame), for the same total time,
then every run settles for the same simulated time with no vehicle. The maps are compared per
cell against the first dt's (the reference):

    max |diff|           largest per-cell difference [flattened percent points, 0..100]
    within 1             share of the cells flattened >= 5 in any run whose diff is <= 1
    trampled             cells flattened >= 5 [count] and their area [m^2] (map cells of the
                         default 0.25 m, the patch edge)

Usage:
    PYTHONPATH=$PWD python scripts/dt_independence.py [--path straight|curve|both]
        [--dts 0.01,0.02,0.04] [--size 8] [--per-call]

`--per-call`: one solver step per call of dt (`Simulation.time_step = None`), as before the
fixed steps: the map then depends on dt.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.simulation import Simulation
from grass_sim.core.time_steps import TIME_STEP

SPEED = 4.0
"""Tank speed along the trajectory [m/s]."""
RADIUS = 9.0
"""Radius of the curved path (about the map-frame point (0, RADIUS)) [m]."""
SETTLE = 1.5
"""Simulated time with no vehicle after the drive [s] (6 spring time constants)."""


def trajectory(kind: str, t: float, size: float) -> VehiclePose:
    """The tank's pose at time t [s] of the `kind` path over a field of `size` m (map frame)."""
    start = -0.5 * size - 4.0          # the tank's front (3.6 m ahead of its origin) off the field
    if kind == 'straight':
        return VehiclePose((start + SPEED * t, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0),
                           (SPEED, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0))
    w = SPEED / RADIUS                  # yaw rate [rad/s], turning left about (0, RADIUS)
    phi0 = start / RADIUS               # start on the arc below the centre, heading +x
    phi = phi0 + w * t
    x, y = RADIUS * math.sin(phi), RADIUS - RADIUS * math.cos(phi)
    q = (0.0, 0.0, math.sin(0.5 * phi), math.cos(0.5 * phi))
    return VehiclePose((x, y, 0.0), q, (SPEED * math.cos(phi), SPEED * math.sin(phi), 0.0),
                       angular_velocity=(0.0, 0.0, w))


def drive_time(size: float) -> float:
    """Time [s] for the tank to cross the field from fully off to fully off."""
    return (size + 8.0) / SPEED


def run(dt: float, kind: str = 'straight', size: float = 8.0, sim: Simulation | None = None,
        settle: float = SETTLE) -> np.ndarray:
    """The trampling map (int array, 0..100, -1 no grass) after the drive stepped at dt [s]."""
    if sim is None:
        sim = make_sim(size)
    sim.reset()
    n = int(round(drive_time(size) / dt))
    for k in range(1, n + 1):
        sim.step({'tank': trajectory(kind, k * dt, size)}, dt)
    for _ in range(int(round(settle / dt))):
        sim.step({}, dt)
    return np.asarray(sim.trampling_map().data, dtype=np.int32)


def make_sim(size: float = 8.0, time_step: float | None = TIME_STEP) -> Simulation:
    """A square field of `size` m at the default density, one built-in tank, on the CPU,
    stepping on the fixed grid of `time_step` [s] (None: one step per call)."""
    sim = Simulation(FieldConfig(size=(size, size)), [VehicleSpec(name='tank')],
                     SolverConfig(), device='cpu')
    sim.time_step = time_step
    return sim


def compare(ref: np.ndarray, other: np.ndarray, res: float = 0.25) -> dict:
    """Per-cell statistics of `other` against `ref` (see the module docstring)."""
    grass = (ref >= 0) & (other >= 0)
    trampled = grass & ((ref >= 5) | (other >= 5))
    diff = np.abs(ref - other)[trampled]
    return {
        'max_diff': int(diff.max()) if diff.size else 0,
        'within1': float(np.mean(diff <= 1)) if diff.size else 1.0,
        'cells': int(trampled.sum()),
        'area_ref': float((ref >= 5).sum()) * res * res,
        'area': float((other >= 5).sum()) * res * res,
        'mean_ref': float(ref[trampled].mean()) if diff.size else 0.0,
        'mean': float(other[trampled].mean()) if diff.size else 0.0,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--path', default='both', choices=['straight', 'curve', 'both'])
    parser.add_argument('--dts', default='0.01,0.02,0.04')
    parser.add_argument('--size', type=float, default=8.0)
    parser.add_argument('--per-call', action='store_true',
                        help='Simulation.time_step = None: one solver step per call of dt')
    args = parser.parse_args(argv)
    dts = [float(s) for s in args.dts.split(',')]
    sim = make_sim(args.size, None if args.per_call else TIME_STEP)
    kinds = ['straight', 'curve'] if args.path == 'both' else [args.path]
    for kind in kinds:
        maps = {}
        for dt in dts:
            t0 = time.perf_counter()
            maps[dt] = run(dt, kind, args.size, sim)
            print(f'{kind} dt={dt}: ran in {time.perf_counter() - t0:.1f} s '
                  f'(wall, not a timing)', file=sys.stderr)
        ref = maps[dts[0]]
        for dt in dts[1:]:
            s = compare(ref, maps[dt])
            print(f'{kind}: dt {dt} vs {dts[0]}: max |diff| {s["max_diff"]}, '
                  f'within 1: {100 * s["within1"]:.0f} % of {s["cells"]} cells, '
                  f'area {s["area"]:.2f} vs {s["area_ref"]:.2f} m^2, '
                  f'mean {s["mean"]:.1f} vs {s["mean_ref"]:.1f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
