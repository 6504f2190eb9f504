"""Per-kernel GPU time per step, Warp's CUDA activity timing, with the resident step's graph
off (its launches run directly, so each is timed): the default scene, the 16-vehicle fleet,
the paper scene with levels of detail on the device. Arguments: any of default, fleet, paper.
"""
import collections
import math
import sys
import types

import warp as wp

from grass_sim.bench.fleet import (
    FLEET_FIELD_M,
    fleet_specs,
    FLEET_VEHICLES,
    lanes,
    MIN_TRIANGLES,
)
import grass_sim.bench.lod as paper
from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.lod import LodConfig
from grass_sim.core.simulation import Simulation
import grass_sim.solver.resident_step as resident_step


class NoCapture:
    """Stands in for `wp.ScopedCapture`: the launches run as they are made."""

    def __init__(self, device=None):
        self.graph = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def graphs_off() -> None:
    shim = types.ModuleType('wp_no_graphs')
    shim.__dict__.update(wp.__dict__)
    shim.ScopedCapture = NoCapture
    shim.capture_launch = lambda graph: None
    resident_step.wp = shim


def profile(label: str, sim: Simulation, poses_at, k0: int, steps: int) -> None:
    for k in range(k0, k0 + 20):
        sim.step(poses_at(k), 0.02)
    sim.wait()
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_MEMCPY | wp.TIMING_MEMSET)
    for k in range(k0 + 20, k0 + 20 + steps):
        sim.step(poses_at(k), 0.02)
    results = wp.timing_end()
    total, count = collections.defaultdict(float), collections.Counter()
    for r in results:
        total[r.name] += r.elapsed
        count[r.name] += 1
    print(f'== {label}: GPU total {sum(total.values()) / steps:.3f} ms/step')
    for name, t in sorted(total.items(), key=lambda kv: -kv[1])[:14]:
        print(f'  {t / steps:8.4f} ms/step  {count[name] / steps:5.1f}/step  {name[:90]}')


def main(which: list[str]) -> None:
    graphs_off()
    if 'default' in which:
        sim = Simulation(device='cuda')
        profile('default', sim, lambda k: {'tank': VehiclePose.from_xy_yaw(
            -12.0 + 0.1 * k, 0.0, 0.0, speed=5.0)}, 0, 100)
    if 'fleet' in which:
        field = FieldConfig(size=(FLEET_FIELD_M, FLEET_FIELD_M))
        specs = fleet_specs(FLEET_VEHICLES, MIN_TRIANGLES)
        sim = Simulation(field, specs, SolverConfig(), device='cuda')
        starts = lanes(field, FLEET_VEHICLES)
        profile('fleet', sim, lambda k: {s.name: VehiclePose.from_xy_yaw(
            x + 0.1 * k, y, 0.0, speed=5.0) for s, (x, y) in zip(specs, starts)}, 0, 40)
    if 'paper' in which:
        field = paper.table1_field(False)
        sim = Simulation(field, [VehicleSpec()], SolverConfig(precision=3), device='cuda',
                         lod=LodConfig(fov=0.5 * math.pi))
        sim.set_viewpoint(field.center[0], field.origin[1] - 2.0, 0.5 * math.pi)
        profile('paper_lod_resident', sim, lambda k: {'tank': VehiclePose.from_xy_yaw(
            -11.6 + 0.1 * k, 0.0, 0.0, speed=5.0)}, 40, 60)


if __name__ == '__main__':
    main(sys.argv[1:] or ['default', 'fleet', 'paper'])
