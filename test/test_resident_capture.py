"""The device-resident step's launches are captured into a CUDA graph on the first step and
replayed after (`ResidentStep.step_resident`). A capture records a host-to-device copy as a node
that reads its host buffer again at every replay, and an allocation as a node of the graph: so
the launches (`_resident_launches`) must make no array and copy nothing up from the host, from
the very first step, whatever the configuration (the one copy they make is the state guard's
count down to pinned host memory). The first GPU run broke this (the descent's
terminal flags were made on first use, inside the capture: every replay read a freed NumPy
buffer and the grass over-flattened 2-3x); the CPU runs the same launches without a capture, so
this is checked here by counting Warp's array constructors and copies while they run.
"""

from __future__ import annotations

import math

import pytest
import warp as wp

from grass_sim import FieldConfig, LodConfig, Simulation, SolverConfig, VehiclePose, VehicleSpec
from grass_sim.config import EXACT_DEPTH
from grass_sim.solver import resident_step
from grass_sim.solver.solver import SolverTrample

FIELD = FieldConfig(size=(8.0, 6.0), blades_per_cell=64, patches_per_cell=2)
LOD = LodConfig(blade_far=2.0, billboard_far=3.0, ground_near=5.0, ground_far=6.0,
                vehicle_radius=2.0)


def made_during_launches(monkeypatch, sim: Simulation, steps: int) -> list[str]:
    """Arrays made (allocated or from host data) and copies launched while the resident
    launches of `steps` steps ran; views (slices) are not counted: they allocate nothing."""
    made: list[str] = []
    inside = [False]
    real_launches = resident_step.ResidentStep._resident_launches
    real_data = wp.array._init_from_data
    real_new = wp.array._init_new
    real_copy = wp.copy

    def launches(self, *args, **kwargs):
        inside[0] = True
        try:
            return real_launches(self, *args, **kwargs)
        finally:
            inside[0] = False

    def from_data(self, *args, **kwargs):
        if inside[0]:
            made.append('array from host data')
        return real_data(self, *args, **kwargs)

    def new(self, *args, **kwargs):
        if inside[0]:
            made.append('new array')
        return real_new(self, *args, **kwargs)

    def copy(dest, src, *args, **kwargs):
        # The one copy allowed: the state guard's count down to its pinned host buffer (a
        # graph may copy into pinned memory; it reads no host buffer).
        if inside[0] and dest is not sim.solver._bad_host:
            made.append('copy')
        return real_copy(dest, src, *args, **kwargs)

    monkeypatch.setattr(resident_step.ResidentStep, '_resident_launches', launches)
    monkeypatch.setattr(wp.array, '_init_from_data', from_data)
    monkeypatch.setattr(wp.array, '_init_new', new)
    monkeypatch.setattr(wp, 'copy', copy)
    for k in range(steps):
        poses = {name: VehiclePose.from_xy_yaw(-3.5 + 0.1 * k, y, 0.02 * k, speed=5.0)
                 for name, y in zip(sim.vehicle_names, (0.0, 1.5))}
        sim.step(poses, 0.02)
    return made


@pytest.mark.parametrize('precision', ['auto', 3, EXACT_DEPTH], ids=['auto', '3', 'exact'])
@pytest.mark.parametrize('vehicles', [1, 2], ids=['tank', 'tank+rover'])
def test_resident_launches_make_nothing_from_the_first_step(monkeypatch, precision, vehicles):
    specs = [VehicleSpec(scale=(0.5, 0.5, 0.5)), VehicleSpec('rover', scale=(0.5, 0.5, 0.5))]
    cfg = SolverConfig() if precision == 'auto' else SolverConfig(precision=precision)
    sim = Simulation(FIELD, specs[:vehicles], cfg, device='cpu', threads=1)
    sim.solver = SolverTrample(sim.model, sim.solver_config, threads=1, resident=True)
    assert sim.solver.takes_resident
    assert made_during_launches(monkeypatch, sim, 4) == []


def test_resident_launches_with_levels_of_detail_make_nothing(monkeypatch):
    sim = Simulation(FIELD, [VehicleSpec(scale=(0.5, 0.5, 0.5))], SolverConfig(precision=3),
                     device='cpu', threads=1, lod=LOD)
    sim.solver = SolverTrample(sim.model, sim.solver_config, threads=1, resident=True)
    sim.set_viewpoint(-3.0, 0.0, 0.5 * math.pi)
    assert made_during_launches(monkeypatch, sim, 4) == []
    assert sim.lod._device._bits is not None        # the levels ran on the device


def test_the_check_sees_an_array_made_inside(monkeypatch):
    """The counting itself: a tree entry dropped is made again inside the launches (as the
    first step did before `_before_launches`), and that is seen."""
    sim = Simulation(FIELD, [VehicleSpec(scale=(0.5, 0.5, 0.5))], SolverConfig(precision=3),
                     device='cpu', threads=1)
    sim.solver = SolverTrample(sim.model, sim.solver_config, threads=1, resident=True)
    monkeypatch.setattr(resident_step.ResidentStep, '_before_launches', lambda self, state: None)
    assert 'array from host data' in made_during_launches(monkeypatch, sim, 1)
