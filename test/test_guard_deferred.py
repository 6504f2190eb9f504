"""The state guard of steps not waited for (`Simulation.step(..., wait=False)`, the replay's
way): its check is a kernel whose count would make the host wait for the whole step, so it is
read by the next step or before the state or an output is read (`SolverTrample.repair` with
`defer`, `flush_guard`). On the CPU the resident step checks with the same kernel, so the
deferral runs here as on a GPU. Expectations: a non-finite blade injected into the state is
restored no later than the next step, or before `snapshot`/`state`/`wait` return; a drive
with no bad blade gives the same state bit for bit, waited for or not.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from grass_sim import FieldConfig, Simulation, SolverConfig, VehiclePose, VehicleSpec
from grass_sim.solver.solver import SolverTrample

FIELD = FieldConfig(size=(8.0, 6.0), blades_per_cell=64, patches_per_cell=2)


def make() -> Simulation:
    sim = Simulation(FIELD, [VehicleSpec(scale=(0.5, 0.5, 0.5))], SolverConfig(precision=3),
                     device='cpu', threads=1)
    sim.solver = SolverTrample(sim.model, sim.solver_config, threads=1, resident=True)
    return sim


def pose(k: int) -> dict[str, VehiclePose]:
    return {'tank': VehiclePose.from_xy_yaw(-3.0 + 0.08 * k, 0.0, 0.0, speed=4.0)}


def drive(sim: Simulation, k0: int, steps: int, wait: bool) -> None:
    for k in range(k0, k0 + steps):
        sim.step(pose(k), 0.02, wait=wait)


def inject_nan(sim: Simulation) -> int:
    """NaN into a vertex of a blade under the tank (its patch is active next step); written
    into the state's array directly, past `Simulation.state` (which would flush)."""
    state = sim._state
    hit = np.flatnonzero(state.num.numpy() > 0)
    assert hit.size
    b = int(hit[hit.size // 2])
    state.nodes.numpy()[2, b] = np.nan
    return b


def finite_now(sim: Simulation) -> bool:
    return bool(np.isfinite(sim._state.nodes.numpy()).all())


def test_the_next_step_restores_what_a_deferred_check_found(caplog):
    sim = make()
    drive(sim, 0, 20, wait=True)            # no check left pending
    inject_nan(sim)
    first = sim.step(pose(20), 0.02, wait=False)
    assert first.repaired_patches == 0 and not finite_now(sim)     # found, not yet read
    with caplog.at_level(logging.WARNING, logger='grass_sim'):
        second = sim.step(pose(21), 0.02, wait=False)
    assert second.repaired_patches >= 1 and sim.repaired_patches == second.repaired_patches
    assert sum('state guard' in r.getMessage() for r in caplog.records) == 1
    assert finite_now(sim)
    assert sim.step(pose(22), 0.02, wait=False).repaired_patches == 0


def test_steps_not_waited_for_restore_within_two_steps():
    """Steps queued back to back: the find is read by the step after the one that made it,
    or already by that step's own call when its check ran first (the count is kept until
    restored, so a read never misses it)."""
    sim = make()
    drive(sim, 0, 20, wait=False)
    inject_nan(sim)
    reports = [sim.step(pose(20 + k), 0.02, wait=False) for k in range(2)]
    assert sum(r.repaired_patches for r in reports) >= 1
    assert finite_now(sim)
    assert sim.step(pose(22), 0.02, wait=False).repaired_patches == 0


@pytest.mark.parametrize('reader', ['snapshot', 'state', 'wait'])
def test_reading_the_state_or_an_output_restores_first(reader):
    sim = make()
    drive(sim, 0, 20, wait=True)
    inject_nan(sim)
    sim.step(pose(20), 0.02, wait=False)
    assert not finite_now(sim)
    if reader == 'snapshot':
        sim.snapshot()
    elif reader == 'state':
        assert np.isfinite(sim.state.nodes.numpy()).all()
    else:
        sim.wait()
    assert finite_now(sim) and sim.repaired_patches >= 1
    assert sim.step(pose(21), 0.02, wait=False).repaired_patches == 0


def test_a_step_waited_for_restores_at_once():
    sim = make()
    drive(sim, 0, 20, wait=True)
    inject_nan(sim)
    assert sim.step(pose(20), 0.02, wait=True).repaired_patches >= 1
    assert finite_now(sim)


def test_waiting_or_not_gives_the_same_state():
    waited, queued = make(), make()
    drive(waited, 0, 40, wait=True)
    drive(queued, 0, 40, wait=False)
    queued.wait()
    for name in ('nodes', 'lodge', 'force', 'num'):
        np.testing.assert_array_equal(getattr(queued.state, name).numpy(),
                                      getattr(waited.state, name).numpy(), err_msg=name)
    assert waited.repaired_patches == queued.repaired_patches == 0


@pytest.mark.parametrize('then', ['reset', 'replace'])
def test_a_pending_find_stays_with_its_own_state(then):
    """A find left pending, then a reset or a replaced state: it is restored on the grass it was
    found in (reported then), and the steps after report nothing for the new grass."""
    sim = make()
    drive(sim, 0, 20, wait=True)
    other = make()                      # a state of the same field, from another simulation
    drive(other, 0, 5, wait=True)
    inject_nan(sim)
    sim.step(pose(20), 0.02, wait=False)
    assert not finite_now(sim) and sim.repaired_patches == 0
    if then == 'reset':
        sim.reset()
    else:
        sim.state = other.state
    assert sim.repaired_patches >= 1                 # restored before it went
    assert finite_now(sim)
    found = sim.repaired_patches
    for k in range(3):
        assert sim.step(pose(k), 0.02, wait=False).repaired_patches == 0
    sim.wait()
    assert sim.repaired_patches == found
