"""Where the host time of the demo replay goes on a GPU machine: the replay (after a 2 s warm-up
replay, as `grass-sim bench --scenario replay_demo` does) under cProfile, the top functions by
own time and by cumulative time. Argument: device (default cuda)."""
import cProfile
import pstats
import sys

from grass_sim.apps.cli import find_demo_bag
from grass_sim.apps.replay import replay_bag

device = sys.argv[1] if len(sys.argv) > 1 else 'cuda'
replay_bag(find_demo_bag(), device=device, progress=False, duration_s=2.0)
profile = cProfile.Profile()
profile.enable()
summary = replay_bag(find_demo_bag(), device=device, progress=False)
profile.disable()
print(f'real-time factor {summary.realtime_factor:.1f}x, area {summary.trampled_area_m2}')
stats = pstats.Stats(profile)
stats.sort_stats('cumtime').print_stats(45)
stats.sort_stats('tottime').print_stats(30)
