"""Per-kernel GPU time per step, Warp's CUDA activity timing, with the resident step's graph
off (its launches run directly, so each is timed): the default scene, the 16-vehicle fleet,
the paper scene with levels of detail on the device. Arguments: any of default, fleet, paper.
"""
import collections
import sys
import types

import scenes  # scripts/gpu on sys.path: run from there or with PYTHONPATH
import warp as wp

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
    for name, k0, steps in (('default', 0, 100), ('fleet', 0, 40), ('paper', 40, 60)):
        if name in which:
            sim, poses_at = getattr(scenes, name)('cuda')
            profile(name, sim, poses_at, k0, steps)


if __name__ == '__main__':
    main(sys.argv[1:] or ['default', 'fleet', 'paper'])
