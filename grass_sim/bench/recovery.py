"""The slow model's costs: a 72 h time warp of the default field after a tank pass, one
re-erection update over the track, and vehicle steps beside a recovering track."""

from __future__ import annotations

import time

from grass_sim.bench.default import drive_straight
from grass_sim.bench.registry import scenario, summarize
from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec


@scenario('recovery')
def bench_recovery(device: str, quick: bool) -> list[dict]:
    """Default field (1,048,576 blades), the tank's pass along y = 0, then: `advance(72 h)`
    (`ms_per_step_*` per advance), one forced re-erection update of the track 2 h later, and
    the tank driving along y = 8 m beside that recovering track (update every step)."""
    from grass_sim.core.simulation import Simulation

    field = FieldConfig(size=(12.0, 12.0)) if quick else FieldConfig()
    sim = Simulation(field, [VehicleSpec()], SolverConfig(precision=3), device=device)
    drive_straight(sim, steps=60 if quick else 250)
    sim.advance(10.0)
    recovering = int(sim.state.recovering.numpy().sum())
    sim.advance(2 * 3600.0)                         # past the onset: re-erection under way
    t0 = time.perf_counter()
    sim.solver.recover(sim.state, sim.time, force=True)
    sim.wait()
    recover_ms = (time.perf_counter() - t0) * 1e3
    profile = sim.solver_config.recovery
    sim.set_solver_config(SolverConfig(precision=3,
                                       recovery=profile.replace(update_interval_s=1.0e-3)))
    beside = drive_straight(sim, steps=30 if quick else 100, y=min(8.0, field.size[1] / 3))
    sim.set_solver_config(SolverConfig(precision=3))
    warps = []
    for _ in range(3):
        t0 = time.perf_counter()
        sim.advance(72 * 3600.0)
        sim.wait()
        warps.append((time.perf_counter() - t0) * 1e3)
    return [summarize('recovery_advance_72h', field.blade_count, sim.device, warps,
                      recovering_patches=recovering),
            summarize('recovery_update_track', field.blade_count, sim.device, [recover_ms],
                      recovering_patches=recovering),
            summarize('recovery_steps_beside_track_update_every_step', field.blade_count,
                      sim.device, beside, precision=3)]
