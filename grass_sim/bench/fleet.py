"""Benchmark scenario `fleet`: 16 vehicles spread over a large field, at the default precision.

The GPU target of "fields the size of a site": a 1 km x 1 km field, the built-in tank and test
meshes of at least 50,000 triangles (the built-in tank, rover and tractor subdivided), each
driving its own lane at 5 m/s, 50 Hz. The field must be one the simulator can hold: a field
refused for memory (`FieldTooLargeError`) gives a row with `error`, not a failed run.

The subdivided meshes are written once per process to a temporary directory as PLY files and
loaded like a user's mesh file (`VehicleSpec.mesh`), so the step sees real file meshes; their
OBB trees are built once per file.
"""

from __future__ import annotations

import math
import os
import tempfile

from grass_sim.bench.registry import scenario, summarize
from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.errors import FieldTooLargeError

FLEET_FIELD_M = 1000.0
"""Edge of the full run's square field [m]."""
FLEET_VEHICLES = 16
"""Vehicles of the full run."""
MIN_TRIANGLES = 50_000
"""Fewest triangles of a test mesh (the built-ins are subdivided until they have as many)."""
MESHES = ('builtin:tank', 'tank', 'rover', 'tractor')
"""Meshes dealt round the vehicles in turn: the built-in tank as built, then the subdivided
tank, rover and tractor."""

_FILES: dict[str, str] = {}
"""Subdivided mesh files written in this process, by built-in name."""


def dense_mesh_file(name: str, min_triangles: int = MIN_TRIANGLES) -> str:
    """A PLY file of built-in mesh `name` subdivided (each triangle into 4) until it has at
    least `min_triangles` triangles; written once per process."""
    from grass_sim.vehicle import load_vehicle_mesh

    key = f'{name}:{min_triangles}'
    if key not in _FILES:
        mesh = load_vehicle_mesh(f'builtin:{name}')
        while len(mesh.faces) < min_triangles:
            mesh = mesh.subdivide()
        path = os.path.join(tempfile.mkdtemp(prefix='grass_sim_fleet_'),
                            f'{name}_{len(mesh.faces)}.ply')
        mesh.export(path)
        _FILES[key] = path
    return _FILES[key]


def fleet_specs(count: int, min_triangles: int = MIN_TRIANGLES) -> list[VehicleSpec]:
    """`count` vehicles `v00`, `v01`, ... dealing out `MESHES` in turn."""
    specs = []
    for k in range(count):
        source = MESHES[k % len(MESHES)]
        mesh = source if source.startswith('builtin:') else dense_mesh_file(source,
                                                                            min_triangles)
        gear = 'tracked' if 'tank' in source else 'wheeled'
        specs.append(VehicleSpec(name=f'v{k:02d}', mesh=mesh, running_gear=gear))
    return specs


def lanes(field: FieldConfig, count: int) -> list[tuple[float, float]]:
    """Start points (x, y) [m, map frame] of `count` lanes on a square grid over the field,
    each lane in the middle of its grid cell, with room to drive 40 m along +x."""
    side = math.ceil(math.sqrt(count))
    ox, oy = field.origin
    wx, wy = field.size[0] / side, field.size[1] / side
    return [(ox + (k % side + 0.5) * wx - min(20.0, wx / 4), oy + (k // side + 0.5) * wy)
            for k in range(count)]


@scenario('fleet')
def bench_fleet(device: str, quick: bool) -> list[dict]:
    """16 vehicles on the 1 km field (quick: 4 on a 64 m field, meshes of >= 5,000
    triangles), default precision, 5 m/s, 50 Hz; step times after a warm-up."""
    from grass_sim.core.simulation import Simulation

    size, count = (64.0, 4) if quick else (FLEET_FIELD_M, FLEET_VEHICLES)
    field = FieldConfig(size=(size, size))
    specs = fleet_specs(count, 5_000 if quick else MIN_TRIANGLES)
    name = f'fleet_{count}_vehicles_{size:g}m'
    try:
        sim = Simulation(field, specs, SolverConfig(), device=device)
    except FieldTooLargeError as exc:
        return [{'name': name, 'blades': field.blade_count, 'device': device,
                 'ms_per_step_median': float('nan'), 'ms_per_step_p99': float('nan'),
                 'steps': 0, 'error': str(exc)}]
    starts = lanes(field, count)
    dt, speed, warmup, steps = 0.02, 5.0, 10, 40 if quick else 200
    times = []
    for k in range(warmup + steps):
        poses = {s.name: VehiclePose.from_xy_yaw(x + speed * k * dt, y, 0.0, speed=speed)
                 for s, (x, y) in zip(specs, starts)}
        report = sim.step(poses, dt)
        if k >= warmup:
            times.append(report.step_ms)
    triangles = [len(v.triangles) for v in sim.model.vehicles]
    return [summarize(name, field.blade_count, sim.device, times, vehicles=count,
                      min_triangles=min(triangles), max_triangles=max(triangles),
                      field_m=size, precision='auto',
                      active_blades=sim.solver.last_stats.active_blades)]
