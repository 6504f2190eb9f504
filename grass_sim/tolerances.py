"""Tolerances in one place: the distances and slacks the solver, the culling and the kernels
use, with their units and why they have the values they have.

The kernels' own constants live in `grass_sim.kernels.types` (kernels import only Warp) and are
re-exported here; `TOL` gathers them all.
"""

from __future__ import annotations

from dataclasses import dataclass

from grass_sim.kernels.types import BOX_PAD, SLAB_EPS, TRIANGLE_TOL

__all__ = ['BOX_PAD', 'CELL_ROUNDING', 'CULL_SLACK', 'DIRECTION_MIN', 'GROUND_CLEARANCE',
           'SETTLE_EPS', 'SLAB_EPS', 'TOL', 'Tolerances', 'TRIANGLE_TOL']

SETTLE_EPS = 1.0e-3
"""A blade whose tip is this close to its lodged rest pose [m] snaps onto it (and is settled
from the next step on): below a millimetre the spring-back is invisible, and settled patches
cost nothing."""
CULL_SLACK = 1.0e-4
"""Added to the kernel contact mask's margin [m]: float32 rounding never drops a patch that
the float64 reference (`ContactCuller.contact_mask`) keeps."""
GROUND_CLEARANCE = 0.002
"""Default height [m] a blade vertex keeps above the ground (`SolverConfig.ground_clearance`):
a flattened blade lies just above the terrain, never in it."""
CELL_ROUNDING = 1.0e-9
"""Subtracted from size / cell_size before rounding up to whole cells, dimensionless: a field
a whole number of cells wide gets no extra cell from float rounding."""
DIRECTION_MIN = 1.0e-12
"""Floor of a horizontal direction's length before it is normalised (host culling's box
footprints), dimensionless: a vertical axis gives a finite, if arbitrary, direction."""


@dataclass(frozen=True)
class Tolerances:
    """Every tolerance above, as one read-only record (see the module constants)."""

    settle_eps: float = SETTLE_EPS
    """[m]"""
    cull_slack: float = CULL_SLACK
    """[m]"""
    ground_clearance: float = GROUND_CLEARANCE
    """[m], the default"""
    cell_rounding: float = CELL_ROUNDING
    """dimensionless"""
    direction_min: float = DIRECTION_MIN
    """dimensionless"""
    box_pad: float = BOX_PAD
    """[m]"""
    slab_eps: float = SLAB_EPS
    """[m]"""
    triangle_tol: float = TRIANGLE_TOL
    """dimensionless"""


TOL = Tolerances()
"""The tolerances in use."""
