"""Vehicles far apart collide side by side in the resident step (`ContactCuller.apart`,
`ResidentStep._side_by_side`: on CUDA one stream per vehicle's chain of launches).

That is sound only if no patch can be listed by two vehicles, so `apart` is checked against the
lists the device builds (`gate_vehicle`, read back after each step) and against the host's own
reach windows (`ContactCuller.reach_window`, an independent box computation). The chains must
give the sequential launches' state bit for bit, and the host-culled step's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from grass_sim import FieldConfig, Simulation, SolverConfig, VehiclePose, VehicleSpec
from grass_sim.core.control import VehicleControl
from grass_sim.solver import resident_step
from grass_sim.solver.solver import SolverTrample

FIELD = FieldConfig(size=(16.0, 16.0), blades_per_cell=64, patches_per_cell=2)
SPECS = [VehicleSpec(scale=(0.4, 0.4, 0.4)), VehicleSpec('rover', scale=(0.3, 0.3, 0.3)),
         VehicleSpec('tractor', scale=(0.4, 0.4, 0.4))]
STATE_ARRAYS = ('nodes', 'lodge', 'lodged', 'damage', 'contact_time', 'passes')


def resident(sim: Simulation) -> Simulation:
    sim.solver = SolverTrample(sim.model, sim.solver_config, threads=1, resident=True)
    return sim


def make(specs=SPECS, resident_step_on: bool = True) -> Simulation:
    sim = Simulation(FIELD, specs, SolverConfig(), device='cpu', threads=1)
    return resident(sim) if resident_step_on else sim


def poses_apart(k: int) -> dict[str, VehiclePose]:
    """Three vehicles in three lanes, turning a little, never within reach of each other."""
    return {'tank': VehiclePose.from_xy_yaw(-6.0 + 0.1 * k, -5.6, 0.02 * k, speed=5.0),
            'rover': VehiclePose.from_xy_yaw(4.0 - 0.12 * k, 0.0, math.pi, speed=6.0),
            'tractor': VehiclePose.from_xy_yaw(-1.0 + 0.08 * k, 5.6, -0.03 * k, speed=4.0)}


def listed(sim: Simulation) -> list[set[int]]:
    """The resident patches each vehicle's `gate_vehicle` listed in the last step."""
    solver = sim.solver
    counts = solver._counts.numpy()
    lists = solver._lists_dev.numpy()
    return [set(lists[i, :counts[i]].tolist()) for i in range(len(sim.model.vehicles))]


def controls(sim: Simulation, poses: dict[str, VehiclePose]) -> list[VehicleControl]:
    return [VehicleControl(i, p.rotation(), np.asarray(p.position, float), np.zeros(3))
            for i, p in enumerate(poses[n] for n in sim.vehicle_names)]


def windows_overlap(a: tuple, b: tuple) -> bool:
    return a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]


def test_apart_vehicles_list_disjoint_patches_and_windows():
    sim = make()
    culler = sim.solver._culler
    margin = resident_step.APART_SLACK + math.sqrt(2.0) * FIELD.patch_size
    for k in range(0, 30, 3):
        poses = poses_apart(k)
        cs = controls(sim, poses)
        assert culler.apart(cs, margin)
        sim.step(poses, 0.02)
        sets = listed(sim)
        assert all(sets), 'every vehicle lists some patches'
        for i in range(3):
            for j in range(i + 1, 3):
                assert not sets[i] & sets[j]
                wi, wj = culler.reach_window(cs[i], 0), culler.reach_window(cs[j], 0)
                assert not windows_overlap(wi, wj)


@pytest.mark.parametrize('gap', [0.0, 0.5, 1.0, 2.0, 3.0])
def test_vehicles_that_share_a_patch_are_never_apart(gap):
    """Two vehicles side by side, `gap` [m] between their origins' lanes: whenever their lists
    share a patch, `apart` says no (the converse need not hold: it is conservative)."""
    sim = make(SPECS[:2])
    culler = sim.solver._culler
    margin = resident_step.APART_SLACK + math.sqrt(2.0) * FIELD.patch_size
    poses = {'tank': VehiclePose.from_xy_yaw(0.0, 0.0, 0.3, speed=5.0),
             'rover': VehiclePose.from_xy_yaw(0.5, gap, 1.2, speed=5.0)}
    sim.step(poses, 0.02)
    a, b = listed(sim)
    if gap <= 1.0:
        assert a & b, 'side by side, the vehicles share patches'
    if a & b:
        assert not culler.apart(controls(sim, poses), margin)


def test_one_vehicle_is_apart_and_close_vehicles_are_not():
    sim = make(SPECS[:2])
    culler = sim.solver._culler
    near = {'tank': VehiclePose.from_xy_yaw(0.0, 0.0, 0.0), 'rover': VehiclePose.from_xy_yaw(
        1.0, 0.5, 0.0)}
    assert not culler.apart(controls(sim, near), 0.1)
    assert culler.apart(controls(sim, near)[:1], 0.1)


def drive(sim: Simulation, k0: int = 0, steps: int = 24) -> None:
    for k in range(k0, k0 + steps):
        sim.step(poses_apart(k), 0.02 if k % 4 else 0.03)


def observed(sim: Simulation) -> dict[str, np.ndarray]:
    state = sim.state
    return {name: getattr(state, name).numpy().copy() for name in STATE_ARRAYS}


def test_side_by_side_chains_equal_sequential_launches_and_host_step(monkeypatch):
    chained = make()
    seen = []
    real = resident_step.ResidentStep._resident_launches

    def spy(self, state, generations, level=None, apart=False):
        seen.append(apart)
        return real(self, state, generations, level, apart)

    monkeypatch.setattr(resident_step.ResidentStep, '_resident_launches', spy)
    drive(chained)
    assert seen and all(seen), 'the drive keeps the vehicles apart'
    sequential = make()
    monkeypatch.setattr(resident_step.ResidentStep, '_resident_launches',
                        lambda self, state, generations, level=None, apart=False:
                        real(self, state, generations, level, False))
    drive(sequential)
    host = make(resident_step_on=False)
    drive(host)
    a, b, c = observed(chained), observed(sequential), observed(host)
    assert np.count_nonzero(a['passes']) > 100, 'the vehicles trampled grass'
    for name in STATE_ARRAYS:
        assert np.array_equal(a[name], b[name]), name
        assert np.array_equal(a[name], c[name]), name
