# SPDX-License-Identifier: Apache-2.0
"""Benchmark scenario `replay_demo`: the 60 s demo bag replayed offline at the node's 50 Hz.

Registered with `grass_sim.bench.registry` on import (listed in its SCENARIO_MODULES); the
targets and the figures are in BENCHMARKS.md.
"""

from __future__ import annotations

from grass_sim.bench.registry import scenario, summarize

QUICK_DURATION_S = 5.0
"""Bag time replayed in quick mode [s]."""
WARMUP_DURATION_S = 2.0
"""Bag time replayed once, untimed, before the timed replay [s]."""


@scenario('replay_demo')
def bench_replay_demo(device: str, quick: bool) -> list[dict]:
    """Replay `bags/demo.mcap` on the default field (quick: its first 5 s), no files written.

    A replay of the bag's first 2 s runs first, untimed: what happens once per process (the
    kernels' modules loaded onto the device, CUDA's memory pool grown, the first graph
    launches) is not replay speed (on the GPU it had made the timed loop 0.2-0.3 s, a quarter,
    longer).

    Returns:
        One row: ms/step median and p99 of the core's steps, the whole replay's wall time
        [s] and `realtime_factor` (bag time stepped per second of stepping-loop wall time).
    """
    from grass_sim.apps.cli import find_demo_bag
    from grass_sim.apps.replay import replay_bag

    replay_bag(find_demo_bag(), device=device, progress=False, duration_s=WARMUP_DURATION_S)
    summary = replay_bag(find_demo_bag(), device=device, progress=False,
                         duration_s=QUICK_DURATION_S if quick else None)
    return [summarize('replay_demo_50hz', summary.blades, summary.device, summary.step_ms,
                      wall_time_s=summary.wall_time_s, step_wall_s=summary.step_wall_s,
                      bag_duration_s=summary.bag_duration_s,
                      realtime_factor=summary.realtime_factor,
                      trampled_area_m2=summary.trampled_area_m2)]
