"""paper_table1's scene on CUDA, only the precision-3 rows of each solver path
(`grass_sim.bench.lod.path_rows`), penetration sampling off (host work, not the step): the
whole scenario takes minutes, most of it the host's penetration measurements."""
import json
import math

import grass_sim.bench.lod as paper
from grass_sim.config import SolverConfig, VehicleSpec
from grass_sim.core.lod import LodConfig
from grass_sim.core.simulation import Simulation

KEYS = ('name', 'ms_per_step_median', 'ms_per_step_p99', 'path', 'matches_host',
        'touched_blades')

paper.PENETRATION_EVERY = 10 ** 9
field = paper.table1_field(False)
sim = Simulation(field, [VehicleSpec()], SolverConfig(), device='cuda',
                 lod=LodConfig(fov=0.5 * math.pi))
sim.set_viewpoint(field.center[0], field.origin[1] - 2.0, 0.5 * math.pi)
for row in paper.path_rows(sim):
    print(json.dumps({k: v for k, v in row.items() if k in KEYS}))
