"""The demo replay on the 32 m field against the default (2 km, lazily resident) in one
process, alternating: realtime factor (bag time over the stepping loop's wall), the whole
replay's wall, and the step p99 (tiles planted in the step). Argument: device (cuda)."""
import statistics
import sys

from grass_sim.apps.cli import find_demo_bag
from grass_sim.apps.replay import replay_bag
from grass_sim.apps.replay_params import ReplayParams
from grass_sim.config import FieldConfig

device = sys.argv[1] if len(sys.argv) > 1 else 'cuda'
fields = {'32m': ReplayParams(field=FieldConfig(size=(32.0, 32.0))), '2km': ReplayParams()}
replay_bag(find_demo_bag(), device=device, progress=False, duration_s=2.0)   # warm up
for _ in range(2):
    for name, params in fields.items():
        s = replay_bag(find_demo_bag(), device=device, progress=False, params=params)
        ms = sorted(s.step_ms)
        print(f'{name}: {s.realtime_factor:.1f}x real time, loop {s.step_wall_s:.3f} s, whole '
              f'{s.wall_time_s:.3f} s, step median {statistics.median(ms):.3f} p99 '
              f'{ms[int(0.99 * len(ms))]:.3f} ms, {s.trampled_area_m2} m^2, {s.blades:,} blades',
              flush=True)
