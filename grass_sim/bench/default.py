"""Scenarios of the core: the default scene, the dense baseline it is compared with, and the
OBB tree's build."""

from __future__ import annotations

import time

from grass_sim.bench.registry import scenario, summarize
from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose


def drive_straight(sim, *, speed: float = 5.0, dt: float = 0.02, steps: int,
                   start_x: float | None = None, y: float = 0.0, warmup: int = 5) -> list[float]:
    """Drive every vehicle of `sim` along +x at `speed` [m/s]; per-step wall times [ms]."""
    x0 = sim.field.origin[0] + 4.0 if start_x is None else start_x
    times = []
    for k in range(warmup + steps):
        pose = VehiclePose.from_xy_yaw(x0 + speed * k * dt, y, 0.0, speed=speed)
        report = sim.step({n: pose for n in sim.vehicle_names}, dt)
        if k >= warmup:
            times.append(report.step_ms)
    return times


@scenario('default')
def bench_default(device: str, quick: bool) -> list[dict]:
    """The default scene: 1,048,576 blades, built-in tank at 5 m/s, precision 3, 50 Hz."""
    from grass_sim.core.simulation import Simulation

    field = FieldConfig(size=(12.0, 12.0)) if quick else FieldConfig()
    sim = Simulation(field, [VehicleSpec()], SolverConfig(precision=3), device=device)
    times = drive_straight(sim, steps=30 if quick else 250)
    return [summarize('default_tank_5mps_precision3', field.blade_count, sim.device, times,
                      precision=3, active_blades=sim.solver.last_stats.active_blades)]


@scenario('dense')
def bench_dense(device: str, quick: bool) -> list[dict]:
    """Brute-force baseline: the default scene with every blade's segments tested against the
    OBB tree every step (no cell, patch or kept-box culling); `tested_blades` counts them."""
    from grass_sim.core.simulation import Simulation

    field = FieldConfig(size=(12.0, 12.0)) if quick else FieldConfig()
    sim = Simulation(field, [VehicleSpec()], SolverConfig(precision=3), device=device,
                     cull=False)
    times = drive_straight(sim, steps=5 if quick else 20, warmup=2)
    return [summarize('dense_baseline_precision3', field.blade_count, sim.device, times,
                      precision=3, tested_blades=sim.solver.last_stats.contact_blades)]


@scenario('obb_tree')
def bench_obb_tree(device: str, quick: bool) -> list[dict]:
    """Building the built-in tank's OBB tree (leaf size 4) from its mesh, on the host.

    `ms_per_step_*` are per build; `triangles` and `nodes` give the tree's size.
    """
    from grass_sim.vehicle import load_vehicle_mesh, ObbTree

    mesh = load_vehicle_mesh('builtin:tank')
    times, tree = [], None
    for _ in range(3 if quick else 10):
        start = time.perf_counter()
        tree = ObbTree.build(mesh.vertices, mesh.faces, leaf_size=4)
        times.append((time.perf_counter() - start) * 1e3)
    return [summarize('obb_tree_build_tank', 0, 'cpu', times,
                      triangles=tree.triangle_count, nodes=tree.node_count)]
