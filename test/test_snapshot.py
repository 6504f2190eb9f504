"""One forward data flow: the level-of-detail plan is a pure function, the outputs read one
snapshot taken at most once per step, and the viewpoint is an input only.

Fields are 6 m x 6 m at 256 blades per cell (16 blades per patch of 0.25 m), CPU; the built-in
tank at half scale drives along +x at y = 0.
"""

from __future__ import annotations

import numpy as np
import pytest

from grass_sim.apps.replay import marker_array_bytes
from grass_sim.config import FieldConfig, VehicleSpec
from grass_sim.core.control import VehicleControl, VehiclePose
from grass_sim.core.lod import compute_levels, LodConfig, plan_levels
from grass_sim.core.simulation import Simulation
from grass_sim.core.snapshot import StaleSnapshot
from grass_sim.core.trampling_map import MapSampler
from grass_sim.ros import markers

FIELD = FieldConfig(size=(6.0, 6.0), blades_per_cell=256)
LOD = LodConfig(blade_far=1.0, billboard_far=2.0, ground_near=3.0, ground_far=4.0)


def make(lod: LodConfig | None = None, device: str = 'cpu') -> Simulation:
    return Simulation(FIELD, [VehicleSpec('tank', scale=(0.5, 0.5, 0.5))], device=device,
                      threads=1, lod=lod)


def drive(sim: Simulation, steps: int = 20) -> None:
    for k in range(steps):
        sim.step({'tank': VehiclePose.from_xy_yaw(-2.0 + 0.1 * k, 0.0, 0.0, speed=5.0)}, 0.02)


def control(x: float, y: float) -> VehicleControl:
    return VehicleControl(0, np.eye(3), np.array([x, y, 0.0]), np.array([5.0, 0.0, 0.0]))


# ---- the plan ------------------------------------------------------------------------------

def test_the_plan_is_a_pure_function_of_its_inputs():
    view = (2.5, 2.5, 0.0)
    shape = FIELD.cells[1] * FIELD.patches_per_cell, FIELD.cells[0] * FIELD.patches_per_cell
    unsettled = np.zeros(shape[0] * shape[1], dtype=bool)
    unsettled[5] = True
    previous = np.ones(shape, dtype=bool)
    inputs = (unsettled.copy(), previous.copy())
    a = plan_levels(FIELD, LOD, view, [control(-2.0, 0.0)], unsettled, previous)
    b = plan_levels(FIELD, LOD, view, [control(-2.0, 0.0)], unsettled, previous)
    for name in ('blade_level', 'leave', 'enter'):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.levels.level, b.levels.level)
    np.testing.assert_array_equal(unsettled, inputs[0])           # nothing written
    np.testing.assert_array_equal(previous, inputs[1])
    # blade level: drawn level 0, near the vehicle, and the unsettled patch
    levels = compute_levels(FIELD, LOD, *view)
    assert (a.blade_level[levels.level == 0]).all()
    assert a.blade_level.ravel()[5] and not (levels.level == 0).ravel()[5]
    assert a.blade_level[shape[0] // 2, 0]                        # under the vehicle
    # switches relative to the previous step's blade level
    np.testing.assert_array_equal(a.leave, np.flatnonzero(~a.blade_level.ravel()))
    assert a.enter.size == 0
    back = plan_levels(FIELD, LOD, view, [], unsettled, a.blade_level)
    assert back.enter.size == 0 and set(back.leave) <= set(np.flatnonzero(a.blade_level))
    pure = plan_levels(FIELD, LOD.replace(blades_near_vehicles=False), view,
                       [control(-2.0, 0.0)], unsettled, previous)
    np.testing.assert_array_equal(pure.blade_level, levels.level == 0)


def test_the_simulation_steps_by_the_plan(device):
    sim = make(LOD, device=device)
    sim.set_viewpoint(2.5, 2.5, 0.0)
    pose = VehiclePose.from_xy_yaw(-2.0, 0.0, 0.0, speed=5.0)
    first = np.ones(sim.patch_levels().level.shape, dtype=bool)   # all blades at the start
    plan = plan_levels(FIELD, LOD, sim.lod.viewpoint, [control(-2.0, 0.0)],
                       sim.state.unsettled, first)
    sim.step({'tank': pose}, 0.02)
    np.testing.assert_array_equal(sim.model.pool.to_grid(sim.solver.blade_level),
                                  plan.blade_level.ravel())
    np.testing.assert_array_equal(sim.patch_levels().simulated, plan.blade_level)


# ---- the snapshot --------------------------------------------------------------------------

@pytest.mark.parametrize('lod', [None, LOD], ids=['lod_off', 'lod_on'])
def test_snapshot_is_taken_once_per_step(lod, monkeypatch, device):
    sim = make(lod, device=device)
    drive(sim, 10)
    launches = []
    refresh = sim.solver.refresh
    monkeypatch.setattr(sim.solver, 'refresh', lambda state: (launches.append(1),
                                                              refresh(state)))
    _ = sim.state                                          # a plain read
    assert not launches, 'reading the state launched a kernel'
    first = sim.snapshot()
    summed = len(launches)      # the step's first snapshot sums the moved patches, once
    assert summed <= 1
    assert sim.snapshot() is first and len(launches) == summed
    assert sim.trampling_map('field') is first.trampling_map
    assert sim.trampling_map() is sim.trampling_map()        # the global map: built once
    assert (sim.patch_levels() is first.levels) and first.step == 10
    with pytest.raises(ValueError):
        first.patch_flat[0] = 1.0                          # read-only
    drive(sim, 1)
    second = sim.snapshot()
    assert second is not first and second.version > first.version and second.step == 11
    assert second.time == pytest.approx(first.time + 0.02)
    with pytest.raises(StaleSnapshot):
        first.blade_nodes([0])
    sim.reset()
    assert sim.snapshot().step == 0 and sim.snapshot() is not second


def test_the_levels_are_gathered_when_first_read_while_current(monkeypatch):
    sim = make(LOD)
    drive(sim, 3)
    gathered = []
    patch_levels = sim.lod.patch_levels
    monkeypatch.setattr(sim.lod, 'patch_levels', lambda: (gathered.append(1),
                                                          patch_levels())[1])
    first = sim.snapshot()
    _ = first.trampling_map
    assert not gathered, 'the snapshot gathered levels nobody read'
    levels = first.levels
    assert first.levels is levels and len(gathered) == 1
    # the same arrays as gathered directly at that moment
    np.testing.assert_array_equal(levels.slope, patch_levels().slope)
    np.testing.assert_array_equal(levels.simulated, patch_levels().simulated)
    with pytest.raises(ValueError):
        levels.slope[0, 0, 0] = 0.0                        # read-only
    drive(sim, 1)
    assert first.levels is levels                          # read while current: kept
    second = sim.snapshot()
    assert second is not first
    drive(sim, 1)
    with pytest.raises(StaleSnapshot):
        _ = second.levels                                  # never read while current


def test_outputs_equal_what_the_state_gives_directly(device):
    sim = make(device=device)
    drive(sim, 30)
    snap = sim.snapshot()
    flat = sim.state.patch_flat.numpy()
    np.testing.assert_array_equal(snap.patch_flat, flat)
    np.testing.assert_array_equal(snap.trampling_map.data, MapSampler(FIELD).sample(flat))
    assert snap.trampling_map.data.max() > 10
    # the step left the flattened fractions up to date: the blades' own means
    bpp = sim.model.layout.blades_per_patch
    tips = sim.state.nodes.numpy()[-1, :, 2]
    rest = sim.model.rest_tip_z.numpy()
    mean = np.clip(1.0 - tips / np.maximum(rest, 1e-6), 0.0, 1.0).reshape(-1, bpp).mean(axis=1)
    np.testing.assert_allclose(flat, mean, atol=1e-6)
    np.testing.assert_array_equal(snap.blade_nodes(), sim.state.nodes.numpy())
    assert snap.poses['tank'] == sim.vehicle_pose('tank')
    # the replay's markers are a function of the snapshot
    points = {'tank': sim.vehicle_triangles('tank').reshape(-1, 3)}
    data = marker_array_bytes(snap, points, 7, 'map')
    assert data == marker_array_bytes(sim.snapshot(), points, 7, 'map')


def test_the_viewpoint_is_an_input_only(device):
    sim = make(LOD, device=device)
    drive(sim, 5)
    sim.set_viewpoint(1.0, -1.0, 0.5)
    snap = sim.snapshot()
    assert snap.viewpoint == (1.0, -1.0, 0.5) and snap.lod == LOD
    builder = markers.GrassMarkers(sim, 0.006)
    scene = builder.capture(sim, LOD, (-2.0, 2.0, 3.0), 10_000)   # a viewpoint it ignores
    assert sim.lod.viewpoint == (1.0, -1.0, 0.5) and sim.snapshot() is snap
    assert scene.viewpoint == snap.viewpoint and scene.levels is snap.levels
    sim.set_viewpoint(1.0, -1.0, 0.5)                              # unchanged: same snapshot
    assert sim.snapshot() is snap
    sim.set_viewpoint(0.0, 0.0, 0.0)
    moved = sim.snapshot()
    assert moved is not snap and moved.viewpoint == (0.0, 0.0, 0.0)
    np.testing.assert_array_equal(moved.levels.level, compute_levels(FIELD, LOD, 0, 0).level)
