"""`grass-sim bench --scenario paper_table1`: the paper's Table 1 scene, precision by precision.

The paper (§4): 260,000 blades, 1,024 blades per cell, a tank on a fixed path, fixed viewpoint,
frame rate by collision precision on a Pentium 2.6 GHz with an NVIDIA 9800GT, drawing included.
Here: a 16 m x 16 m field at 1,024 blades per cell (256 cells, 262,144 blades), the built-in tank
driving straight along +x at y = 0 at 5 m/s and 50 Hz from fully outside the field (x = -11.6 m)
to fully beyond it (x = +11.6 m), levels of detail on (defaults, `blades_near_vehicles` on) with
the viewpoint fixed 2 m off the field's south edge looking north (90 degree field of view), and
for each precision 0..6, `auto` and `exact` the milliseconds per step (simulation only, no
drawing) and the blades it marks touched (hit, `state.num > 0`, the union over the run) against
`exact`:
`touched_vs_exact` = touched / touched at exact, `exact_recall` = share of exact's touched blades
that this precision touches too, and `max_penetration_m`, the worst depth [m] of a blade point
(vertices and 8 points along each segment) inside the tank, measured on the host
(`grass_sim.bench.penetration`, independent of the kernels) every `PENETRATION_EVERY` steps
while the tank is over the field (not timed). Quick mode: a 6 m x 6 m field at 256 blades per
cell (9,216 blades, 128 steps per precision).

Two more rows time the same drive at precision 3 on each path of the solver, whatever the
device's default: `paper_lod_resident` (the device-resident step with the levels of detail on the
device, `grass_sim.core.lod_device`: the CUDA default, so the precision rows on a GPU take it
too) and `paper_lod_host` (the host-culled step with the levels planned on the host, the CPU
default); `path` names the path, and the resident row's `matches_host` says whether both drives
left the same blades, bit for bit (they must).
"""

from __future__ import annotations

import math

import numpy as np

from grass_sim.bench.penetration import max_penetration
from grass_sim.bench.registry import scenario, summarize
from grass_sim.config import (
    AUTO_DEPTH,
    EXACT_DEPTH,
    FieldConfig,
    precision_name,
    SolverConfig,
    VehicleSpec,
)
from grass_sim.core.control import VehiclePose
from grass_sim.core.lod import LodConfig

PAPER_FPS = {2: 35, 3: 33, 4: 30, 5: 26}
"""The paper's mean frame rates by precision (5,000 frames each, 9800GT, drawing included)."""
DEPTHS = (0, 1, 2, 3, 4, 5, 6, AUTO_DEPTH, EXACT_DEPTH)
SPEED = 5.0
"""Tank speed [m/s]."""
DT = 0.02
"""Step [s]."""
TANK_HALF_LENGTH = 3.6
"""Half the built-in tank's length, muzzle included [m]."""
PENETRATION_EVERY = 16
"""Steps between two penetration measurements (`max_penetration_m`)."""


def table1_field(quick: bool) -> FieldConfig:
    """16 m x 16 m at 1,024 blades per cell (262,144 blades); quick: 6 m x 6 m at 256."""
    if quick:
        return FieldConfig(size=(6.0, 6.0), blades_per_cell=256)
    return FieldConfig(size=(16.0, 16.0), blades_per_cell=1024)


def drive_through(sim, warmup: int = 5) -> tuple[list[float], np.ndarray, float]:
    """The fixed path, edge to edge; (per-step wall times [ms] after warmup, touched blades,
    worst penetration [m] of the steps measured while the tank overlaps the field)."""
    half = 0.5 * sim.field.size[0] + TANK_HALF_LENGTH
    steps = int(math.ceil(2.0 * half / (SPEED * DT)))
    touched = np.zeros(sim.model.blade_count, dtype=bool)
    times = []
    worst = 0.0
    for k in range(steps + 1):
        x = -half + SPEED * DT * k
        pose = VehiclePose.from_xy_yaw(x, 0.0, 0.0, speed=SPEED)
        report = sim.step({name: pose for name in sim.vehicle_names}, DT)
        touched |= sim.state.num.numpy() > 0
        if k >= warmup:
            times.append(report.step_ms)
        if k % PENETRATION_EVERY == 0 and abs(x - sim.field.center[0]) < half:
            worst = max(worst, max_penetration(sim, sim.solver_config.ground_clearance))
    return times, touched, worst


@scenario('paper_table1')
def bench_paper_table1(device: str, quick: bool) -> list[dict]:
    """Table 1 scene: ms per step and touched blades for precisions 0..6, auto and exact."""
    from grass_sim.core.simulation import Simulation

    field = table1_field(quick)
    lod = LodConfig(fov=0.5 * math.pi)
    sim = Simulation(field, [VehicleSpec()], SolverConfig(), device=device, lod=lod)
    sim.set_viewpoint(field.center[0], field.origin[1] - 2.0, 0.5 * math.pi)
    runs = {}
    for depth in DEPTHS:
        sim.set_solver_config(sim.solver_config.replace(precision=depth))
        sim.reset()
        runs[depth] = drive_through(sim)
    exact = runs[EXACT_DEPTH][1]
    rows = []
    for depth in DEPTHS:
        times, touched, worst = runs[depth]
        name = precision_name(depth)
        extra = {'precision': depth if 0 <= depth <= 8 else name,
                 'touched_blades': int(touched.sum()),
                 'touched_vs_exact': round(float(touched.sum()) / max(1, int(exact.sum())), 4),
                 'exact_recall': round(float((touched & exact).sum()) / max(1, int(exact.sum())),
                                       4),
                 'max_penetration_m': round(worst, 5),
                 'lod': True}
        if depth in PAPER_FPS:
            extra['paper_fps'] = PAPER_FPS[depth]
        rows.append(summarize(f'paper_table1_precision_{name}', field.blade_count, sim.device,
                              times, **extra))
    return rows + path_rows(sim)


PATH_PRECISION = 3
"""Precision of the `paper_lod_resident` and `paper_lod_host` rows (the issue's figure)."""


def path_rows(sim) -> list[dict]:
    """The drive at `PATH_PRECISION` with the solver's resident step and with its host step
    (a solver of each kind on the same simulation; its own is put back)."""
    from grass_sim.solver.solver import SolverTrample

    own = sim.solver
    config = sim.solver_config.replace(precision=PATH_PRECISION)
    rows, states = [], []
    for name, resident in (('paper_lod_resident', True), ('paper_lod_host', False)):
        sim.solver = SolverTrample(sim.model, config, resident=resident)
        sim.reset()
        times, touched, worst = drive_through(sim)
        states.append(sim.state.nodes.numpy().copy())
        rows.append(summarize(name, sim.model.blade_count, sim.device, times,
                              precision=PATH_PRECISION, path='resident' if resident else 'host',
                              touched_blades=int(touched.sum()),
                              max_penetration_m=round(worst, 5), lod=True))
    rows[0]['matches_host'] = bool(np.array_equal(states[0], states[1]))
    sim.solver = own
    sim.reset()
    return rows
