"""Scenario `huge_field`: the default drive on the 32 m scene (`default.SCENE_FIELD`) and on a
1 km x 1 km field (10^9 blades nominal, lazily resident: `grass_sim.core.residency`), their
steps interleaved so that both see the same machine load.

The 1 km field shares the 32 m field's lower-left corner (origin), so its first tiles hold the
very same blades (a tile is planted from the seed and its index, `field.plant_tile`) and the
drive, which stays inside the 32 m field's grass, tramples the same cells on both
(`same_trampled_cells`). Each row gives the step time, the build time [s], the resident tiles
and bytes, and the trampled map cells.
"""

from __future__ import annotations

import time

import numpy as np

from grass_sim.bench.default import SCENE_FIELD
from grass_sim.bench.registry import scenario, summarize
from grass_sim.config import FieldConfig, VehicleSpec
from grass_sim.core.control import VehiclePose


def _fields(quick: bool) -> dict[str, FieldConfig]:
    small = FieldConfig(size=(16.0, 16.0)) if quick else SCENE_FIELD
    edge = 1000.0
    ox, oy = small.origin
    big = small.replace(size=(edge, edge), center=(ox + 0.5 * edge, oy + 0.5 * edge))
    return {'32m' if not quick else '16m': small, '1km': big}


@scenario('huge_field')
def bench_huge_field(device: str, quick: bool) -> list[dict]:
    """The default drive (the built-in tank along +x at 5 m/s, 50 Hz, default precision)
    on a 32 m and on a 1 km field (see the module docstring)."""
    from grass_sim.core.simulation import Simulation

    fields = _fields(quick)
    sims, build = {}, {}
    for name, field in fields.items():
        t0 = time.perf_counter()
        sims[name] = Simulation(field, [VehicleSpec()], device=device)
        sims[name].wait()
        build[name] = time.perf_counter() - t0
    small = next(iter(fields.values()))
    x0 = small.origin[0] + 4.0
    steps, warmup, speed, dt = (30 if quick else 200), 5, 5.0, 0.02
    times: dict[str, list[float]] = {name: [] for name in sims}
    for k in range(warmup + steps):
        pose = VehiclePose.from_xy_yaw(x0 + speed * k * dt, small.center[1], 0.0, speed=speed)
        for name, sim in sims.items():
            report = sim.step({'tank': pose}, dt)
            if k >= warmup:
                times[name].append(report.step_ms)
    maps = {name: sim.trampling_map() for name, sim in sims.items()}
    first = next(iter(maps.values()))
    rows = []
    for name, sim in sims.items():
        grid = maps[name]
        rows.append(summarize(
            f'huge_field_{name}', sim.field.blade_count, sim.device, times[name],
            build_s=round(build[name], 3), residency=sim.residency,
            resident_tiles=sim.resident_tiles, resident_bytes=sim.resident_bytes,
            trampled_cells=int(np.count_nonzero(grid.data > 0)),
            trampled_area_m2=grid.trampled_area(),
            same_trampled_cells=bool(grid.origin == first.origin
                                     and np.array_equal(grid.data, first.data))))
    return rows
