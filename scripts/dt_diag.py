"""Per-blade diagnostics of the dt dependence (`dt_independence`): contact time, lodged angle,
final flattening, per dt. Usage: PYTHONPATH=$PWD python scripts/dt_diag.py [kind] [dts]."""

from __future__ import annotations

import sys

import numpy as np

sys.path.insert(0, __file__.rsplit('/', 1)[0])
from dt_independence import drive_time, make_sim, SETTLE, trajectory  # noqa: E402

from grass_sim.core.state import contact_times  # noqa: E402


def run(sim, dt, kind, size=8.0):
    sim.reset()
    n = int(round(drive_time(size) / dt))
    nb = sim.model.blade_count
    hit_steps = np.zeros(nb)
    seg = sim.model.segments
    rest_tip = sim.model.rest_tip_z.numpy()
    max_flat = np.zeros(nb)
    for k in range(1, n + 1):
        sim.step({'tank': trajectory(kind, k * dt, size)}, dt)
        st = sim.state
        ct = contact_times(st)
        hit_steps += np.isclose(ct, st.time, atol=1e-4)
        nodes = st.nodes.numpy()
        max_flat = np.maximum(max_flat, 1 - nodes[seg, :, 2] / rest_tip)
    for _ in range(int(round(SETTLE / dt))):
        sim.step({}, dt)
    st = sim.state
    nodes = st.nodes.numpy()
    flat = np.clip(1 - nodes[seg, :, 2] / rest_tip, 0, 1)
    return dict(contact=hit_steps * dt, lodged=st.lodged.numpy().copy(), flat=flat,
                max_flat=max_flat, peak=st.pass_peak.numpy().copy())


def main():
    kind = sys.argv[1] if len(sys.argv) > 1 else 'straight'
    dts = [float(s) for s in (sys.argv[2] if len(sys.argv) > 2 else '0.01,0.04').split(',')]
    sim = make_sim()
    runs = {dt: run(sim, dt, kind) for dt in dts}
    ref = runs[dts[0]]
    touched = ref['contact'] > 0
    for dt in dts:
        r = runs[dt]
        t = r['contact'] > 0
        print(f'dt {dt}: hit blades {t.sum()}, mean contact {r["contact"][t].mean():.3f} s, '
              f'mean lodged {np.degrees(r["lodged"][t]).mean():.2f} deg, '
              f'mean final flat {r["flat"].mean() * 100:.3f} %, '
              f'mean max flat(hit) {r["max_flat"][t].mean() * 100:.2f} %, '
              f'mean peak {r["peak"][t].mean():.3f}')
    for dt in dts[1:]:
        r = runs[dt]
        both = touched | (r['contact'] > 0)
        d = (r['flat'] - ref['flat'])[both]
        only_ref = touched & (r['contact'] == 0)
        only_new = ~touched & (r['contact'] > 0)
        print(f'dt {dt} vs {dts[0]}: hit only in ref {only_ref.sum()}, only here '
              f'{only_new.sum()}; per-blade flat diff mean {d.mean() * 100:.2f} '
              f'rms {np.sqrt((d ** 2).mean()) * 100:.2f} pts; lodged diff mean '
              f'{np.degrees(r["lodged"] - ref["lodged"])[both].mean():.2f} deg')
        # by contact duration bins
        c = ref['contact']
        for lo, hi in [(0.0, 0.05), (0.05, 0.2), (0.2, 1.0), (1.0, 100.0)]:
            m = both & (c > lo) & (c <= hi)
            if m.sum():
                print(f'   ref contact ({lo},{hi}] s: {m.sum()} blades, flat diff mean '
                      f'{(r["flat"] - ref["flat"])[m].mean() * 100:.2f}, lodged ref '
                      f'{np.degrees(ref["lodged"][m]).mean():.1f} new '
                      f'{np.degrees(r["lodged"][m]).mean():.1f} deg, maxflat ref '
                      f'{ref["max_flat"][m].mean() * 100:.1f} new '
                      f'{r["max_flat"][m].mean() * 100:.1f}')
        m = ~both
        print(f'   never hit: flat diff mean {(r["flat"] - ref["flat"])[m].mean() * 100:.3f}, '
              f'max {np.abs(r["flat"] - ref["flat"])[m].max() * 100:.2f}')


if __name__ == '__main__':
    main()
