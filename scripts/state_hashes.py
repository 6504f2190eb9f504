"""State hashes of a scripted drive, of the 60 s demo replay's map and of the paper scene (LOD,
precision 3, named explicitly in all three, so that a change of the default precision changes no
hash): a refactoring prints the same three lines before and after. Uses only the public names of
`grass_sim`, so it runs on older commits too. Run it from the repository root:

    .venv/bin/python scripts/state_hashes.py [scripted] [demo] [paper]
"""
import hashlib
import math
import os
import sys
import tempfile

import numpy as np

import grass_sim
from grass_sim import FieldConfig, LodConfig, Simulation, SolverConfig, VehiclePose, VehicleSpec


def state_hash(sim) -> str:
    if hasattr(sim, 'snapshot'):      # the flattened fractions are summed by the snapshot
        sim.snapshot()
    st = sim.state
    h = hashlib.sha256()
    for name in ('nodes', 'lodge', 'force', 'gen', 'num', 'normal', 'hit_vehicle',
                 'travel_dir', 'patch_flat'):
        h.update(np.ascontiguousarray(getattr(st, name).numpy()).tobytes())
    h.update(sim.trampling_map().data.tobytes())
    return h.hexdigest()[:16]


def scripted() -> str:
    sim = Simulation(FieldConfig(size=(8.0, 8.0), blades_per_cell=256),
                     [VehicleSpec('tank', scale=(0.5, 0.5, 0.5)),
                      VehicleSpec('rover', scale=(0.3, 0.3, 0.3))],
                     SolverConfig(precision=3), device='cpu')
    for k in range(150):
        t = 0.02 * k
        sim.step({'tank': VehiclePose.from_xy_yaw(-4.0 + 4.0 * t, 0.5 * math.sin(t), 0.3 * t,
                                                  speed=4.0),
                  'rover': VehiclePose.from_xy_yaw(1.0, -4.0 + 3.0 * t, math.pi / 2)}, 0.02)
    for _ in range(50):
        sim.step({}, 0.02)
    return state_hash(sim)


def demo() -> str:
    # A parameter file without `vehicles` keeps the bag's vehicles and the node's defaults
    # for all but the precision and the field's size (32 m x 32 m, named so that a change of
    # the default field changes no hash; the field is centred on the bag's path either way).
    with tempfile.TemporaryDirectory() as tmp:
        params = os.path.join(tmp, 'precision3.yaml')
        with open(params, 'w') as f:
            f.write('/**:\n  ros__parameters:\n    precision: 3\n'
                    '    field.size: [32.0, 32.0]\n')
        summary = grass_sim.replay_bag('bags/demo.mcap', params=params, progress=False)
    return hashlib.sha256(summary.map.data.tobytes()).hexdigest()[:16] + \
        f' area {summary.trampled_area_m2}'


def paper() -> str:
    field = FieldConfig(size=(16.0, 16.0), blades_per_cell=1024)
    sim = Simulation(field, [VehicleSpec()], SolverConfig(precision=3), device='cpu',
                     lod=LodConfig(fov=0.5 * math.pi))
    sim.set_viewpoint(field.center[0], field.origin[1] - 2.0, 0.5 * math.pi)
    half = 0.5 * field.size[0] + 3.5
    for k in range(int(math.ceil(2.0 * half / (5.0 * 0.02))) + 1):
        sim.step({'tank': VehiclePose.from_xy_yaw(-half + 0.1 * k, 0.0, 0.0, speed=5.0)}, 0.02)
    return state_hash(sim)


if __name__ == '__main__':
    which = sys.argv[1:] or ['scripted', 'demo', 'paper']
    for name in which:
        print(f'{name}: {globals()[name]()}', flush=True)
