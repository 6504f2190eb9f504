"""Scenarios of the core: the default scene, the dense baseline it is compared with, and the
OBB tree's build."""

from __future__ import annotations

import time

from grass_sim.bench.registry import scenario, summarize
from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose

SCENE_FIELD = FieldConfig(size=(32.0, 32.0))
"""The scene the `default` and `dense` rows measure: a 32 m x 32 m field of 1,048,576 blades
(the default field; named here so that the rows keep measuring the same scene whatever
the default)."""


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
    """The default scene (`SCENE_FIELD`): 1,048,576 blades, built-in tank at 5 m/s, 50 Hz,
    at the default precision (`auto`) and at precision 3, their steps interleaved (A, B, A,
    B, ...) so that both see the same machine load."""
    from grass_sim.core.simulation import Simulation

    field = FieldConfig(size=(12.0, 12.0)) if quick else SCENE_FIELD
    configs = {'auto': SolverConfig(), '3': SolverConfig(precision=3)}
    sims = {name: Simulation(field, [VehicleSpec()], cfg, device=device)
            for name, cfg in configs.items()}
    times = drive_interleaved(list(sims.values()), steps=30 if quick else 250)
    rows = []
    for (name, sim), ms in zip(sims.items(), times):
        extra = {'precision': name if name == 'auto' else int(name),
                 'active_blades': sim.solver.last_stats.active_blades}
        if name == 'auto':
            extra['precision_size_m'] = configs[name].precision_size
        label = 'auto' if name == 'auto' else f'precision{name}'
        rows.append(summarize(f'default_tank_5mps_{label}', field.blade_count, sim.device, ms,
                              **extra))
    return rows


def drive_interleaved(sims: list, *, speed: float = 5.0, dt: float = 0.02, steps: int,
                      warmup: int = 5) -> list[list[float]]:
    """`drive_straight` for several simulations, one step of each in turn; per-step wall
    times [ms] of each."""
    times: list[list[float]] = [[] for _ in sims]
    for k in range(warmup + steps):
        for sim, out in zip(sims, times):
            x0 = sim.field.origin[0] + 4.0
            pose = VehiclePose.from_xy_yaw(x0 + speed * k * dt, 0.0, 0.0, speed=speed)
            report = sim.step({n: pose for n in sim.vehicle_names}, dt)
            if k >= warmup:
                out.append(report.step_ms)
    return times


@scenario('dense')
def bench_dense(device: str, quick: bool) -> list[dict]:
    """Brute-force baseline: the default scene with every blade's segments tested against the
    OBB tree every step (no cell, patch or kept-box culling); `tested_blades` counts them.
    One row at the default precision (`auto`), one at precision 3: each compares with the
    `default` scenario's row of the same precision."""
    from grass_sim.core.simulation import Simulation

    field = FieldConfig(size=(12.0, 12.0)) if quick else SCENE_FIELD
    rows = []
    for label, cfg in (('auto', SolverConfig()), ('precision3', SolverConfig(precision=3))):
        sim = Simulation(field, [VehicleSpec()], cfg, device=device, cull=False)
        # 60 steps: at 20 the median swung by 30-50 % between runs of a quiet machine.
        times = drive_straight(sim, steps=5 if quick else 60, warmup=3)
        rows.append(summarize(f'dense_baseline_{label}', field.blade_count, sim.device, times,
                              precision='auto' if label == 'auto' else 3,
                              tested_blades=sim.solver.last_stats.contact_blades))
    return rows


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
