"""The solver keeps nothing per state: what it keeps lives on the state (`solver_cache`)."""

import numpy as np

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehicleControl, VehiclePose
from grass_sim.core.simulation import Simulation
from grass_sim.core.state import new_state

FIELD = FieldConfig(size=(6.0, 4.0), blades_per_cell=64)


def _sim(device: str = 'cpu') -> Simulation:
    return Simulation(FIELD, [VehicleSpec()], SolverConfig(precision=3), device=device,
                      threads=1)


def _drive(sim: Simulation, steps: int, x0: float) -> None:
    for i in range(steps):
        sim.step({'tank': VehiclePose.from_xy_yaw(x0 + 0.2 * i, -0.3, 0.1, speed=4.0)}, 0.05)


def _same(a, b) -> bool:
    return all(np.array_equal(getattr(a, n).numpy(), getattr(b, n).numpy())
               for n in ('nodes', 'lodge', 'force', 'num', 'gen', 'patch_flat'))


def test_a_replaced_or_reset_state_steps_like_a_fresh_one(device):
    reference = _sim(device=device)
    _drive(reference, 6, -2.0)
    replaced, reset = _sim(device=device), _sim(device=device)
    for sim in (replaced, reset):
        _drive(sim, 5, 0.5)                     # boxes, stale flags and collisions kept
        assert sim.state.solver_cache is not None
    replaced.state = new_state(replaced.model)
    reset.reset()
    assert reset.state.solver_cache is None
    for sim in (replaced, reset):
        _drive(sim, 6, -2.0)
        assert _same(sim.state, reference.state)


def test_two_states_stepped_by_one_solver_keep_their_own_caches(device):
    one, two = _sim(device=device), _sim(device=device)
    other = new_state(one.model)
    solver = one.solver
    for i in range(6):
        pose = VehiclePose.from_xy_yaw(-2.0 + 0.2 * i, -0.3, 0.1, speed=4.0)
        one.step({'tank': pose}, 0.05)
        two.step({'tank': pose}, 0.05)
        controls = [VehicleControl(0, pose.rotation(), np.array(pose.position, float),
                                   np.array(pose.velocity, float))]
        solver.step(other, controls, 0.05)
    assert one.state.solver_cache is not other.solver_cache
    assert _same(one.state, two.state)
