# SPDX-License-Identifier: Apache-2.0
"""A huge lazily resident field and a small field resident whole that share their lower-left
corner (so the same tiles, planted from the same seed and tile index, `field.plant_tile`),
driven alike: the windowed outputs of the one are checked against the whole-field code path of
the other (test_residency_outputs, test_markers_window)."""

from __future__ import annotations

from grass_sim import FieldConfig, Simulation, SolverConfig, VehiclePose, VehicleSpec

TANK = [VehicleSpec('tank', scale=(0.5, 0.5, 0.5))]
SMALL = FieldConfig(size=(48.0, 32.0), blades_per_cell=256)          # origin (-24, -16)
BIG = SMALL.replace(size=(2000.0, 2000.0), center=(976.0, 984.0))    # the same origin


def drive(sim: Simulation, idle_steps: int = 0) -> Simulation:
    """The half-scale tank along +x over the small field's middle, then `idle_steps` steps
    without vehicles."""
    for k in range(40):
        sim.step({'tank': VehiclePose.from_xy_yaw(-8.0 + 0.1 * k, 0.3, 0.05, speed=5.0)},
                 0.02)
    for _ in range(idle_steps):
        sim.step({}, 0.02)
    return sim


def driven_pair(idle_steps: int = 0) -> tuple[Simulation, Simulation]:
    """(small field resident whole, 2 km field resident lazily), both driven by `drive`."""
    small = Simulation(SMALL, TANK, SolverConfig(precision=3), device='cpu', threads=1,
                       residency='all')
    big = Simulation(BIG, TANK, SolverConfig(precision=3), device='cpu', threads=1,
                     residency='lazy')
    big.release_every = 0
    assert big.field.origin == small.field.origin
    return drive(small, idle_steps), drive(big, idle_steps)
