"""Layouts and constants shared by the kernels and the host code: the control array's
columns, the kernels' geometric tolerances (re-exported by `grass_sim.tolerances`).

Each vehicle's row of the control array (`core.control.control_row`) holds, from column 0:
rotation vehicle -> map (9, row-major), position of the vehicle origin (3) [m], the map ->
vehicle transform (7: p [m], q xyzw), speed (1) [m/s], unit horizontal travel direction (3),
active flag (1), all in the map frame. The last row holds the step scalars. Kernels read a
step's inputs from this array, so a captured CUDA graph replays with new poses after one small
copy. Warp only: imported by the kernels and the host alike.
"""

import warp as wp

COL_ROTATION = wp.constant(0)
"""First of 9 columns: rotation vehicle -> map frame, row-major."""
COL_POSITION = wp.constant(9)
"""First of 3 columns: vehicle origin in the map frame [m]."""
COL_TO_VEHICLE_P = wp.constant(12)
"""First of 3 columns: translation of the map -> vehicle transform [m]."""
COL_TO_VEHICLE_Q = wp.constant(15)
"""First of 4 columns: rotation of the map -> vehicle transform, quaternion x y z w."""
COL_SPEED = wp.constant(19)
"""Speed |v| of the vehicle [m/s]."""
COL_TRAVEL = wp.constant(20)
"""First of 3 columns: unit horizontal direction of travel, map frame (0 when standing)."""
COL_ACTIVE = wp.constant(23)
"""1 for a vehicle taking part in the step, 0 for one whose row the kernels skip."""
CONTROL_WIDTH = 24
"""Floats per row of the control array."""

SCALAR_SPRING = wp.constant(0)
"""Column of the step-scalars row (the control array's last row): the spring-back factor
1 - exp(-dt / spring_tau), dimensionless."""

BOX_PAD = wp.constant(1.0e-5)
"""Padding of each placed tree box's map-frame AABB [m] (`place_boxes`): float32 rounding of
the moved box never lets a segment that meets the box miss its AABB."""
SLAB_EPS = wp.constant(1.0e-9)
"""Below this |component| a segment direction counts as parallel to a slab [m]
(`geometry.slab_hits`); also the floor of the triangle test's scale."""
TRIANGLE_TOL = wp.constant(1.0e-7)
"""Barycentric and segment-parameter slack of the segment-triangle test, dimensionless: hits
on an edge or an end point count."""
