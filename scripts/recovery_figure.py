"""Draw docs/recovery_passes.png: the flattened fraction under the tank's track against time
after 1, 2, 4 and 8 passes (temperate_meadow profile), beside the anchors of the recovery model
(/work/shared/docs/recovery-model.md): re-erection onset 30-60 min and 50-60 degrees per joint
over ~60 h with 2-3 joints (oat pulvini), Kane et al. 2013's multipass coefficients 0.98-4.44
over 8 passes. A 2 m x 2 m field under the tank's left track (1,024 blades), so it runs in well
under 2 min on one core. Run: .venv/bin/python scripts/recovery_figure.py"""

from __future__ import annotations

import numpy as np

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.recovery import RecoveryProfile
from grass_sim.core.simulation import Simulation
from grass_sim.core.state import contact_times

FIELD = FieldConfig(size=(2.0, 2.0), center=(0.0, 1.45), blades_per_cell=256)
"""Under the tank's left track when it drives along y = 0 (as in test/test_recovery.py)."""
SPEED, DT = 5.0, 0.05
HOURS = np.concatenate([np.linspace(0.0, 2.0, 17)[1:], np.linspace(2.5, 96.0, 60)])
PASSES = (1, 2, 4, 8)
OUT = 'docs/recovery_passes.png'


def one_pass(sim: Simulation) -> None:
    """The tank along y = 0 from x = -4.8 to 4.8 at SPEED, then 60 s for the spring-back and
    the pass gap (the next pass is a new one)."""
    step = SPEED * DT
    for i in range(int(round(9.6 / step)) + 1):
        sim.step({'tank': VehiclePose.from_xy_yaw(-4.8 + step * i, 0.0, 0.0, speed=SPEED)}, DT)
    sim.advance(60.0)


def under_track(sim: Simulation, touched: np.ndarray, rest_h: np.ndarray
                ) -> tuple[float, float]:
    """(mean flattened fraction, mean damage) of the touched blades: flattened = 1 - tip
    height / rest tip height (`rest_h` [m]), as the trampling map counts it."""
    v = sim.blade_vertices().astype(np.float64)
    flat = np.clip(1.0 - (v[:, -1, 2] - v[:, 0, 2]) / rest_h, 0.0, 1.0)
    return float(flat[touched].mean()), float(sim.state.damage.numpy()[touched].mean())


def rest_heights(sim: Simulation) -> np.ndarray:
    """Rest tip height above the root of every blade [m] (the state right after a reset)."""
    sim.reset()
    v = sim.blade_vertices().astype(np.float64)
    return v[:, -1, 2] - v[:, 0, 2]


def curve(sim: Simulation, passes: int, rest_h: np.ndarray) -> tuple[np.ndarray, float]:
    """Flattened fraction under the track at HOURS after the last of `passes` passes, and
    the mean damage after them."""
    sim.reset()
    for _ in range(passes):
        one_pass(sim)
    touched = ~np.isnan(contact_times(sim.state))
    flat0, damage = under_track(sim, touched, rest_h)
    values, last = [], 0.0
    for h in HOURS:
        sim.advance((h - last) * 3600.0)
        last = h
        values.append(under_track(sim, touched, rest_h)[0])
    return np.asarray([flat0, *values]), damage


def anchor_band(theta0_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Flattened fraction 1 - cos(theta) of a blade lodged at theta0 re-erecting by the
    anchors: slowest = onset 60 min, 2 joints x 50 deg / 60 h; fastest = onset 30 min,
    3 joints x 60 deg / 60 h."""
    t = np.concatenate([[0.0], HOURS])
    out = []
    for onset, joints, angle in ((1.0, 2, 50.0), (0.5, 3, 60.0)):
        theta = np.maximum(0.0, theta0_deg - joints * angle / 60.0 * np.maximum(t - onset, 0.0))
        out.append(1.0 - np.cos(np.radians(theta)))
    return out[0], out[1]


def main() -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    sim = Simulation(FIELD, [VehicleSpec()], SolverConfig(), device='cpu', lod=None)
    rest_h = rest_heights(sim)
    t = np.concatenate([[0.0], HOURS])
    curves, damages = {}, {}
    for n in PASSES:
        curves[n], damages[n] = curve(sim, n, rest_h)
        print(f'{n} pass(es): flattened {curves[n][0]:.3f} at 0 h, '
              f'{np.interp(24.0, t, curves[n]):.3f} at 24 h, {curves[n][-1]:.3f} at 96 h; '
              f'damage {damages[n]:.3f}')
    profile = RecoveryProfile()
    fig, (ax, side) = plt.subplots(1, 2, figsize=(12.0, 5.0), dpi=110,
                                   gridspec_kw={'width_ratios': [2.2, 1.0]})
    slow, fast = anchor_band(profile.lodge_max_deg)
    ax.fill_between(t, slow, fast, color='0.85', label='anchors: lodged 85 deg, onset 30-60 min,'
                    '\n2-3 joints x 50-60 deg / 60 h (oat pulvini)')
    ax.axvspan(0.5, 1.0, color='C3', alpha=0.15, label='re-erection onset 30-60 min')
    styles = {1: ('-', 5.0), 2: ('--', 3.2), 4: ('-.', 2.0), 8: (':', 1.6)}
    for i, n in enumerate(PASSES):
        ls, lw = styles[n]
        ax.plot(t, curves[n], color=f'C{i}', lw=lw, ls=ls,
                label=f'{n} pass{"es" if n > 1 else ""} of the tank (D = {damages[n]:.2f})')
    spread = max(np.abs(curves[n] - curves[1]).max() for n in PASSES)
    ax.text(50.0, 0.42, f'the 60 t tank lays the grass down in its first pass:\nthe four '
            f'curves differ by at most {spread:.3f};\nmore passes add damage (right), still '
            f'below\nthe break threshold D = {RecoveryProfile().break_damage:g}, so the '
            'track re-erects', fontsize=8, va='top')
    ax.set_xlim(0.0, 96.0)
    ax.set_ylim(0.0, 1.02)
    ax.set_xticks([0, 12, 24, 36, 48, 60, 72, 84, 96])
    ax.set_xlabel('hours after the last pass')
    ax.set_ylabel('flattened fraction under the track (1 - tip height / rest)')
    ax.set_title('Re-erection after 1, 2, 4, 8 passes (temperate_meadow, 60 t tracked)')
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7.5, loc='upper right')
    # Beside it: the damage after n passes over that after one (Kane's multipass
    # coefficient at n = 8) against the published range.
    ratio = [damages[n] / damages[1] for n in PASSES]
    side.axhspan(0.98, 4.44, color='0.85', label='Kane et al. 2013: MPC 0.98-4.44 (8 passes)')
    side.axhline(2.0, color='C3', lw=1.0, ls='--', label='M1A1 straight runs: MPC 2 (Kane)')
    side.plot(PASSES, ratio, 'o-', color='C0', label='simulated: D(n) / D(1)')
    side.set_xscale('log', base=2)
    side.set_xticks(PASSES, [str(n) for n in PASSES])
    side.set_ylim(0.0, 4.8)
    side.set_xlabel('passes n')
    side.set_ylabel('damage after n passes / after 1')
    side.set_title('Multipass coefficient')
    side.grid(alpha=0.3)
    side.legend(fontsize=7.5, loc='upper left')
    fig.tight_layout()
    fig.savefig(OUT)
    plt.close(fig)
    print(f'wrote {OUT}')


if __name__ == '__main__':
    main()
