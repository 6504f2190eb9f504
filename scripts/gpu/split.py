"""Host share against GPU tail of a step, per scene, on a GPU machine: each step is issued with
wait=False (`step_ms` = the host's share: Python, copies, launches), then `Simulation.wait()`
is timed (the GPU's work left when the host is done). Scenes: default (tank, 32 m), pair (the
tank and the rover apart, 32 m), fleet (16 vehicles on 1 km), paper (the paper scene with
levels of detail, precision 3). Arguments: scene names (default all)."""
import math
import statistics
import sys
import time

from grass_sim.bench.fleet import FLEET_FIELD_M, fleet_specs, FLEET_VEHICLES, lanes, MIN_TRIANGLES
import grass_sim.bench.lod as paper
from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.lod import LodConfig
from grass_sim.core.simulation import Simulation


def split(label: str, sim: Simulation, poses_at, steps: int = 150, warmup: int = 20) -> None:
    host, tail, wall = [], [], []
    for k in range(warmup + steps):
        t0 = time.perf_counter()
        report = sim.step(poses_at(k), 0.02, wait=False)
        t1 = time.perf_counter()
        sim.wait()
        t2 = time.perf_counter()
        if k >= warmup:
            host.append(report.step_ms)
            tail.append((t2 - t1) * 1e3)
            wall.append((t2 - t0) * 1e3)
    med = statistics.median
    print(f'{label:8s} host {med(host):.3f} ms  GPU tail {med(tail):.3f} ms  '
          f'wall {med(wall):.3f} ms (medians of {steps} steps)', flush=True)


def main(which: list[str]) -> None:
    def tank_at(k: int, y: float = 0.0) -> VehiclePose:
        return VehiclePose.from_xy_yaw(-12.0 + 0.1 * k, y, 0.0, speed=5.0)
    if 'default' in which:
        split('default', Simulation(device='cuda'), lambda k: {'tank': tank_at(k)})
    if 'pair' in which:
        sim = Simulation(FieldConfig(size=(32.0, 32.0)), [VehicleSpec(), VehicleSpec('rover')],
                         SolverConfig(), device='cuda')
        split('pair', sim, lambda k: {'tank': tank_at(k, -6.0), 'rover': VehiclePose.from_xy_yaw(
            10.0 - 0.1 * k, 6.0, math.pi, speed=5.0)})
    if 'fleet' in which:
        field = FieldConfig(size=(FLEET_FIELD_M, FLEET_FIELD_M))
        specs = fleet_specs(FLEET_VEHICLES, MIN_TRIANGLES)
        sim = Simulation(field, specs, SolverConfig(), device='cuda')
        starts = lanes(field, FLEET_VEHICLES)
        split('fleet', sim, lambda k: {s.name: VehiclePose.from_xy_yaw(
            x + 0.1 * k, y, 0.0, speed=5.0) for s, (x, y) in zip(specs, starts)}, steps=80)
    if 'paper' in which:
        field = paper.table1_field(False)
        sim = Simulation(field, [VehicleSpec()], SolverConfig(precision=3), device='cuda',
                         lod=LodConfig(fov=0.5 * math.pi))
        sim.set_viewpoint(field.center[0], field.origin[1] - 2.0, 0.5 * math.pi)
        split('paper', sim, lambda k: {'tank': VehiclePose.from_xy_yaw(
            -11.0 + 0.1 * k, 0.0, 0.0, speed=5.0)})


if __name__ == '__main__':
    main(sys.argv[1:] or ['default', 'pair', 'fleet', 'paper'])
