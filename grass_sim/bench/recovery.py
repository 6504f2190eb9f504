"""The slow model's costs: a 72 h time warp of the 32 m scene after a tank pass, one
re-erection update over the track, vehicle steps beside a recovering track, and the step
overhead of recovery (on against off, interleaved: `step_ms_recovery_on`,
`step_ms_recovery_off`, `step_overhead_ratio`)."""

from __future__ import annotations

import time

from grass_sim.bench.default import drive_straight, SCENE_FIELD
from grass_sim.bench.registry import scenario, summarize
from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec


@scenario('recovery')
def bench_recovery(device: str, quick: bool) -> list[dict]:
    """Default field (1,048,576 blades), the tank's pass along y = 0, then: `advance(72 h)`
    (`ms_per_step_*` per advance), one forced re-erection update of the track 2 h later, and
    the tank driving along y = 8 m beside that recovering track (update every step)."""
    from grass_sim.core.simulation import Simulation

    field = FieldConfig(size=(12.0, 12.0)) if quick else SCENE_FIELD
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
    overhead = step_overhead(sim, steps=30 if quick else 100, y=-min(8.0, field.size[1] / 3))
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
                      sim.device, beside, precision=3),
            overhead]


def step_overhead(sim, *, steps: int, y: float, speed: float = 5.0, dt: float = 0.02,
                  warmup: int = 5) -> dict:
    """Vehicle steps with recovery on against off, interleaved on one simulation (A, B, A,
    B, ...: both see the same load, the same recovering track and the same grass): the tank
    drives along `y` [m] beside the recovering track; "on" brings the track's re-erection up
    to date in every step (`update_interval_s` 1 ms, the worst case: the default profile's
    10 s does it every 500th step), "off" never (`update_interval_s` 1e9 s). The per-contact
    lodging and damage update of the deformation kernel runs in both (it has no switch).

    Returns:
        The row `recovery_step_overhead`: `ms_per_step_*` of the "on" steps and
        `step_ms_recovery_on`, `step_ms_recovery_off` (medians [ms]) and
        `step_overhead_ratio` (on / off: an update in every step) and
        `step_overhead_ratio_default_interval` (the mean step at the profile's
        `update_interval_s`, one update's measured cost spread over the steps between two
        updates, over off; the target is <= 1.10).
    """
    import numpy as np

    from grass_sim.core.control import VehiclePose

    profile = sim.solver_config.recovery
    configs = {'on': SolverConfig(precision=3, recovery=profile.replace(update_interval_s=1e-3)),
               'off': SolverConfig(precision=3, recovery=profile.replace(update_interval_s=1e9))}
    times: dict[str, list[float]] = {'on': [], 'off': []}
    x0 = sim.field.origin[0] + 4.0
    for k in range(warmup + steps):
        which = 'on' if k % 2 == 0 else 'off'
        sim.set_solver_config(configs[which])
        pose = VehiclePose.from_xy_yaw(x0 + speed * k * dt, y, 0.0, speed=speed)
        report = sim.step({n: pose for n in sim.vehicle_names}, dt)
        if k >= warmup:
            times[which].append(report.step_ms)
    on, off = float(np.median(times['on'])), float(np.median(times['off']))
    # At the default interval an update comes once every interval / dt steps, so its cost
    # (on - off, measured above) spreads over that many steps.
    interval = SolverConfig().recovery.update_interval_s      # the default profile's
    every = max(1.0, interval / dt)
    default = off + max(on - off, 0.0) / every
    return summarize('recovery_step_overhead', sim.model.blade_count, sim.device, times['on'],
                     precision=3, step_ms_recovery_on=round(on, 3),
                     step_ms_recovery_off=round(off, 3),
                     step_overhead_ratio=round(on / max(off, 1e-9), 3),
                     update_interval_s=interval,
                     step_overhead_ratio_default_interval=round(default / max(off, 1e-9), 4))
