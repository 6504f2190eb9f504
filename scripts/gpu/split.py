"""Host share against GPU tail of a step, per scene, on a GPU machine: each step is issued with
wait=False (`step_ms` = the host's share: Python, copies, launches), then `Simulation.wait()`
is timed (the GPU's work left when the host is done). Scenes: default (tank, 32 m), pair (the
tank and the rover apart, 32 m), fleet (16 vehicles on 1 km), paper (the paper scene with
levels of detail, precision 3). Then the same drive steps on back to back with wait=False (as
the replay steps), waited for once at the end: its wall time over the steps is the step's
throughput ("back to back", host and GPU overlapping), in blocks of 50 steps (25 for the
fleet) over the same steps as the split, the median block.
Arguments: scene names (default all)."""
import statistics
import sys
import time

import scenes  # scripts/gpu on sys.path: run from there or with PYTHONPATH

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
    # The same drive again, back to back: the same steps timed, in blocks.
    sim.reset()
    for k in range(warmup):
        sim.step(poses_at(k), 0.02, wait=False)
    sim.wait()
    blocks, size = [], min(steps, 25 if steps < 100 else 50)
    for b in range(steps // size):
        t0 = time.perf_counter()
        for j in range(size):
            sim.step(poses_at(warmup + size * b + j), 0.02, wait=False)
        sim.wait()
        blocks.append((time.perf_counter() - t0) * 1e3 / size)
    med = statistics.median
    print(f'{label:8s} host {med(host):.3f} ms  GPU tail {med(tail):.3f} ms  '
          f'wall {med(wall):.3f} ms (medians of {steps} steps); back to back '
          f'{med(blocks):.3f} ms a step (blocks {", ".join(f"{x:.3f}" for x in blocks)})',
          flush=True)


def main(which: list[str]) -> None:
    for name in which:
        sim, poses_at = getattr(scenes, name)('cuda')
        split(name, sim, poses_at, **({'steps': 80} if name == 'fleet' else {}))


if __name__ == '__main__':
    main(sys.argv[1:] or ['default', 'pair', 'fleet', 'paper'])
