"""Draw docs/turn_on_the_spot.png: the built-in tank turning on the spot (v = 0, w = 1 rad/s)
at the default precision, with the ring its track strips sweep (computed from the mesh) drawn
on top. Run: .venv/bin/python scripts/turn_picture.py"""

from __future__ import annotations

import math

import numpy as np

from grass_sim.apps.plotting import save_map_png
from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.simulation import Simulation
from grass_sim.vehicle import load_vehicle_mesh


def track_ring(height: float = 0.05) -> tuple[float, float]:
    """Nearest and farthest horizontal distance [m] from the tank's origin of its triangles
    within `height` of the mesh's lowest point (the track strips), from their vertices and
    edge samples."""
    mesh = load_vehicle_mesh('builtin:tank')
    tri = mesh.triangles
    low = tri[(tri[:, :, 2] < mesh.bounds[0, 2] + height).all(axis=1)]
    t = np.linspace(0.0, 1.0, 41)[:, None, None]
    pts = np.concatenate([low[:, i] * (1 - t) + low[:, (i + 1) % 3] * t for i in range(3)])
    r = np.hypot(pts[..., 0], pts[..., 1])
    return float(r.min()), float(r.max())


def main() -> None:
    sim = Simulation(FieldConfig(size=(8.0, 8.0)), [VehicleSpec()], SolverConfig(),
                     device='cpu')
    rate, dt = 1.0, 0.02
    for k in range(int(round(math.pi / rate / dt))):          # half a turn
        yaw = rate * k * dt
        q = (0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw))
        sim.step({'tank': VehiclePose((0.0, 0.0, 0.0), q, (0.0, 0.0, 0.0),
                                      angular_velocity=(0.0, 0.0, rate))}, dt)
    a = np.linspace(0.0, 2.0 * math.pi, 181)
    circle = np.stack([np.cos(a), np.sin(a)], axis=1)
    r_in, r_out = track_ring()
    save_map_png(sim.trampling_map(), 'docs/turn_on_the_spot.png',
                 tracks={f'track ring r = {r_in:.2f} m': r_in * circle,
                         f'track ring r = {r_out:.2f} m': r_out * circle},
                 title='Tank turning on the spot, half a turn (v = 0, w = 1 rad/s)')
    print(f'ring {r_in:.2f}-{r_out:.2f} m, trampled {sim.trampling_map().trampled_area():.2f} m^2')


if __name__ == '__main__':
    main()
