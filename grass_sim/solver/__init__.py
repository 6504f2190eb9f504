"""The solver: one step of collision, propagation and bending over the model's state, and the
CPU launch scheduling it uses."""

from grass_sim.solver.solver import SolverTrample, StepStats

__all__ = ['SolverTrample', 'StepStats']
