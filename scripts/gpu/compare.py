"""CPU against CUDA on the GPU machine, same code, same process: the demo replay's map, the
recovery scene's maps after a pass and after 72 h (damage, track age too), the billboard level,
the state guard with a NaN injected under the tank, waited for and not, and a small fleet.

Run by `scripts/gpu/gpu.sh` (COMPARE=1); prints one JSON object and writes $OUT/compare.json.
Environment: DEVS (default 'cpu,cuda'), DUR (demo seconds, default 10), PARTS (comma-separated
part names, default all: demo, recovery, billboards, guard, fleet).
"""
import json
import os
import sys
import time

import numpy as np

from grass_sim.apps.cli import find_demo_bag
from grass_sim.apps.replay import replay_bag
from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.simulation import Simulation

DEVS = os.environ.get('DEVS', 'cpu,cuda').split(',')
DURATION_S = float(os.environ.get('DUR', '10'))


def map_difference(a: np.ndarray, b: np.ndarray) -> dict:
    """Largest per-cell difference [points], shares within 1 and 5 of the cells either
    device flattened, and both means over them."""
    d = np.abs(a - b)
    m = (a > 0) | (b > 0)

    def share(k: int) -> float:
        return float(np.mean(d[m] <= k)) if m.any() else 1.0
    return dict(max=int(d.max()), share_le1=share(1), share_le5=share(5), cells=int(m.sum()),
                mean_a=float(a[m].mean()) if m.any() else 0.0,
                mean_b=float(b[m].mean()) if m.any() else 0.0)


def demo(out: dict) -> None:
    maps = {}
    for dev in DEVS:
        t = time.perf_counter()
        s = replay_bag(find_demo_bag(), device=dev, progress=False, duration_s=DURATION_S)
        maps[dev] = np.asarray(s.map.data, dtype=int)
        out[f'demo_{dev}'] = dict(area=s.trampled_area_m2, rtf=s.realtime_factor,
                                  wall=time.perf_counter() - t)
    out['demo_map_diff'] = map_difference(maps[DEVS[0]], maps[DEVS[1]])


def recovery(out: dict) -> None:
    rec = {}
    for dev in DEVS:
        sim = Simulation(FieldConfig(size=(12.0, 8.0)), [VehicleSpec()], SolverConfig(),
                         device=dev)
        for k in range(150):
            sim.step({'tank': VehiclePose.from_xy_yaw(-8.0 + 0.1 * k, 0.0, 0.0, speed=5.0)}, 0.02)
        for _ in range(100):
            sim.step({}, 0.02)
        after = np.asarray(sim.trampling_map('field').data, int)
        t = time.perf_counter()
        sim.advance(72 * 3600)
        took = time.perf_counter() - t
        rec[dev] = (after, np.asarray(sim.trampling_map('field').data, int),
                    np.asarray(sim.damage_map().data, int),
                    np.asarray(sim.track_age_map().data, int), took)
    for i, name in enumerate(('after_pass', 'after_72h', 'damage', 'track_age')):
        out[f'recovery_{name}'] = map_difference(rec[DEVS[0]][i], rec[DEVS[1]][i])
    out['advance_72h_s'] = {dev: rec[dev][4] for dev in rec}


def billboards(out: dict) -> None:
    """test_lod_response's scene at the billboard level (slow state on billboards)."""
    sys.path.insert(0, 'test')
    from test_lod_response import drive, FAR, make_sim, settle

    lod = {}
    for dev in DEVS:
        sim = make_sim(FAR, device=dev)
        drive(sim)
        settle(sim)
        damage = np.asarray(sim.damage_map().data, float)
        sim.advance(48 * 3600)
        lod[dev] = (damage, np.asarray(sim.trampling_map('field').data, int))
    out['lod_billboard_damage_maxdiff'] = float(np.abs(lod[DEVS[0]][0] - lod[DEVS[1]][0]).max())
    out['lod_billboard_48h_map_maxdiff'] = int(np.abs(lod[DEVS[0]][1] - lod[DEVS[1]][1]).max())


def guard(out: dict) -> None:
    """NaN injected into a blade under the tank: restored, and when (steps waited for or not)."""
    def pose(k: int) -> dict:
        return {'tank': VehiclePose.from_xy_yaw(-6.0 + 0.1 * k, 0.0, 0.0, speed=5.0)}
    for dev in DEVS:
        for wait in (True, False):
            sim = Simulation(FieldConfig(size=(8.0, 6.0)), [VehicleSpec()], SolverConfig(),
                             device=dev)
            for k in range(25):
                sim.step(pose(k), 0.02)
            hit = np.flatnonzero(sim.state.num.numpy() > 0)
            nodes = sim.state.nodes.numpy()
            nodes[2, hit[hit.size // 2]] = np.nan
            sim.state.nodes.assign(nodes)
            reports = [sim.step(pose(25 + k), 0.02, wait=wait).repaired_patches
                       for k in range(3)]
            sim.wait()
            out[f'guard_{dev}_wait{int(wait)}'] = dict(
                repaired=reports, total=sim.repaired_patches,
                finite=bool(np.isfinite(sim.state.nodes.numpy()).all()))


def fleet(out: dict) -> None:
    """The quick fleet (4 vehicles of >= 5,000 triangles on a 64 m field, apart: on CUDA their
    collisions run side by side): the trampling map and the blades' nodes."""
    from grass_sim.bench.fleet import fleet_specs, lanes
    from grass_sim.core.culling import ContactCuller

    field = FieldConfig(size=(64.0, 64.0))
    specs = fleet_specs(4, 5_000)
    got = {}
    real_apart = ContactCuller.apart
    for dev in [*DEVS, 'cuda-sequential']:
        # cuda-sequential: the same device with the vehicles' chains one after the other
        ContactCuller.apart = real_apart if dev in DEVS else (lambda *a, **k: False)
        sim = Simulation(field, specs, SolverConfig(), device=dev.split('-')[0])
        starts = lanes(field, 4)
        for k in range(60):
            sim.step({s.name: VehiclePose.from_xy_yaw(x + 0.1 * k, y, 0.0, speed=5.0)
                      for s, (x, y) in zip(specs, starts)}, 0.02)
        got[dev] = (np.asarray(sim.trampling_map('field').data, int),
                    sim.state.nodes.numpy().copy(), sim.model.pool.grid_index().copy())
    ContactCuller.apart = real_apart
    (_, nc, _) = got['cuda-sequential']
    out['fleet_cuda_side_by_side_equals_sequential'] = bool(np.array_equal(got[DEVS[1]][1], nc))
    (ma, na, ga), (mb, nb, gb) = got[DEVS[0]], got[DEVS[1]]
    out['fleet_map_diff'] = map_difference(ma, mb)
    out['fleet_same_tiles'] = bool(np.array_equal(ga, gb))
    if np.array_equal(ga, gb):
        d = np.abs(na - nb).max(axis=0)
        out['fleet_nodes_maxdiff_m'] = float(d.max())
        out['fleet_blades_off_1mm'] = int((d > 1e-3).sum())


PARTS = {f.__name__: f for f in (demo, recovery, billboards, guard, fleet)}


def main() -> None:
    out: dict = {}
    names = os.environ.get('PARTS', ','.join(PARTS)).split(',')
    for part in (PARTS[n] for n in names):
        try:
            part(out)
        except Exception as exc:        # report, do not lose the other parts
            out[f'{part.__name__}_error'] = repr(exc)
    print(json.dumps(out, indent=1))
    with open(os.path.join(os.environ.get('OUT', '.'), 'compare.json'), 'w') as f:
        json.dump(out, f, indent=1)


if __name__ == '__main__':
    main()
