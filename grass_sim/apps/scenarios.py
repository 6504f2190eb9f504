"""Built-in headless scenarios: drive the tank over the field, write a picture of the map."""

from __future__ import annotations

import math
from pathlib import Path
import sys

import numpy as np

from grass_sim.config import (
    FieldConfig,
    parse_precision,
    PRECISION_SIZE,
    SolverConfig,
    VehicleSpec,
)
from grass_sim.core.control import VehiclePose
from grass_sim.errors import ParameterError

CROSS_MAX = 32.0
"""Widest field [m] `drive_across` crosses from edge to edge; on a wider one (a site-sized
field) the tank drives this far through the centre."""


def progress(total: int, desc: str, enabled: bool = True):
    """A tqdm progress bar on a terminal (stderr), a silent stand-in elsewhere."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit='step', leave=False,
                disable=not (enabled and sys.stderr.isatty()))


def drive_across(*, out_dir: Path, device: str = 'cpu', speed: float = 5.0,
                 precision: str = 'auto', precision_size: float = PRECISION_SIZE,
                 field: FieldConfig | None = None, dt: float = 0.02,
                 progress_bar: bool = True) -> dict:
    """The built-in tank crosses the field along +x through its centre at `speed` [m/s]:
    from 5 m before its edge to 5 m past the other one, or, on a field wider than
    `CROSS_MAX` (a 2 km one), `CROSS_MAX` through its centre.

    Writes `out_dir/drive_map.png` (the global map: the trampled tiles) and returns a summary
    dict (blades of the field, steps, ms/step, trampled area [m^2], resident tiles, the PNG's
    path).
    """
    from grass_sim.apps.plotting import save_map_png
    from grass_sim.core.simulation import Simulation

    if not (math.isfinite(speed) and speed > 0):
        raise ParameterError(f'speed must be a finite number > 0 m/s, got {speed}')
    field = field or FieldConfig()
    solver = SolverConfig(precision=parse_precision(precision), precision_size=precision_size)
    sim = Simulation(field, [VehicleSpec()], solver, device=device)
    x0, y0 = field.origin
    cx, cy = field.cells
    x1 = x0 + cx * field.cell_size
    if x1 - x0 <= CROSS_MAX + 1e-9:
        start, end = x0 - 5.0, x1 + 5.0
    else:
        start = field.center[0] - 0.5 * CROSS_MAX
        end = start + CROSS_MAX
    steps = int(math.ceil((end - start) / (speed * dt)))
    y = field.center[1]
    times, path = [], []
    with progress(steps, 'simulating', progress_bar) as bar:
        for k in range(steps):
            x = start + speed * k * dt
            report = sim.step({'tank': VehiclePose.from_xy_yaw(x, y, 0.0, speed=speed)}, dt)
            times.append(report.step_ms)
            path.append((x, y))
            bar.update(1)
    grid = sim.trampling_map()
    png = save_map_png(grid, Path(out_dir) / 'drive_map.png',
                       tracks={'tank': np.asarray(path)},
                       field_rect=(x0, y0, x1, y0 + cy * field.cell_size),
                       title=f'Tank at {speed:g} m/s, precision {precision}')
    return {'blades': field.blade_count, 'steps': steps, 'device': sim.device,
            'ms_per_step_median': round(float(np.median(times)), 3),
            'trampled_area_m2': round(grid.trampled_area(), 3),
            'resident_tiles': sim.resident_tiles, 'png': str(png)}
