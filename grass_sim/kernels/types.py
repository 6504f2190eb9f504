"""Layouts and constants shared by the kernels and the host code: the control array's
columns, the kernels' geometric tolerances (re-exported by `grass_sim.tolerances`).

Each vehicle's row of the control array (`core.control.control_row`) holds, from column 0: rotation
vehicle -> map (9, row-major), position of the vehicle origin (3) [m], the map -> vehicle transform
(7: p [m], q xyzw), speed (1) [m/s], unit horizontal travel direction (3), active flag (1), linear
velocity of the origin (3) [m/s], angular velocity (3) [rad/s], all in the map frame. The last row
holds the step scalars. Kernels read a step's inputs from this array, so a captured CUDA graph
replays with new poses after one small copy. The kernels take a vehicle's tree (`ObbTreeArrays`)
and a state's contact buffers (`BladeContacts`) as structs, built once per vehicle and per state.
Warp only: imported by the kernels and the host alike.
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
"""Speed |v| of the vehicle origin [m/s]."""
COL_TRAVEL = wp.constant(20)
"""First of 3 columns: unit horizontal direction of the origin's travel, map frame (0 when
standing)."""
COL_ACTIVE = wp.constant(23)
"""1 for a vehicle taking part in the step, 0 for one whose row the kernels skip."""
COL_VELOCITY = wp.constant(24)
"""First of 3 columns: linear velocity v of the vehicle origin, map frame [m/s]."""
COL_ANGULAR = wp.constant(27)
"""First of 3 columns: angular velocity w of the vehicle, map frame [rad/s]; a point at r from
the origin moves at v + w x r. All 0 for a vehicle that does not turn (the collision then
takes COL_SPEED and COL_TRAVEL as they are)."""
CONTROL_WIDTH = 30
"""Floats per row of the control array."""

SCALAR_SPRING = wp.constant(0)
"""Column of the step-scalars row (the control array's last row): the spring-back factor
1 - exp(-dt / spring_tau), dimensionless."""
SCALAR_TIME = wp.constant(1)
"""Column of the step-scalars row: the simulation time at the end of the step since the
state's clock origin [s] (`GrassState.clock_origin`; float32: the slow model's clock, kept
small by the solver's rebase, `kernels.recovery.rebase_contacts`)."""

SCALAR_BEND = wp.constant(2)
"""Column of the step-scalars row: the bend's catch-up CATCH_UP * (min(dt, MAX_STEP) - MAX_STEP)
[s], added to `bend_gain` in eq. 10's offset scale (`kernels.deform`): 0 at and above MAX_STEP,
so a step of the default dt bends as before, to the bit."""
CATCH_UP = 0.5
"""Share of a step's contact advance by which a hit blade is bent on top of a fixed bend:
eq. 10's offset scale is bend_gain + CATCH_UP (dt - MAX_STEP) [s] for dt <= MAX_STEP (times
the contact speed |F|), bend_gain itself from MAX_STEP up.

A blade is bent a fixed amount per contact step: that pushes it just ahead of the surface that
met it, and it is met again once the vehicle has caught up, so as dt -> 0 the bend follows the
vehicle's geometry, not the step count. (A bend per unit time, bend_gain |F| dt / dt_ref, does
not converge: on the arc of `scripts/dt_independence.py` its maps drifted by about 0.4 points a
halving of dt, measured.) The blade met in a step was crossed at a uniformly random moment of
it, so on average the surface has moved half the step's advance, |F| dt / 2, into it: that
part of the bend grows with dt, and bend_gain, calibrated at the default dt, is read as the
bend of a MAX_STEP step, of which CATCH_UP MAX_STEP is catch-up. Measured on that script's arc
(the tank at 4 m/s, 8 m field): the dt-0.02 map within 1 point of the dt-0.01 one on 88 % of
the trampled cells (82 % with a fixed bend), at most 5 points apart.

Not done here, though it converges better: the catch-up on top of bend_gain at every dt
(bend_gain + CATCH_UP dt; 94 %, at most 3 points) changes the default step's results, and
existing tests calibrated at dt 0.02-0.05 then fail (see the helper's report of issue 13)."""
MAX_STEP = 0.02
"""Step [s] the bending is calibrated at: the bend's catch-up (`CATCH_UP`) is 0 from it up.
The default of the solver's fixed step (`grass_sim.core.time_steps.TIME_STEP`): shorter steps
come only with `Simulation.time_step` set shorter (or None: one step per caller's dt)."""

BOX_PAD = wp.constant(1.0e-5)
"""Padding of each placed tree box's map-frame AABB [m] (`place_boxes`): float32 rounding of
the moved box never lets a segment that meets the box miss its AABB."""
SLAB_EPS = wp.constant(1.0e-9)
"""Below this |component| a segment direction counts as parallel to a slab [m]
(`geometry.slab_hits`); also the floor of the triangle test's scale."""
PRESS_SLACK = wp.constant(1.0e-4)
"""Height above the ground clearance [m] below which no point counts as inside a vehicle
(`kernels.penetration`): the ground bounds the vehicle, and a blade lying at the clearance is
pressed as far as it can go, even under a mesh whose bottom reaches the ground. The slack
absorbs the float32 rounding of a vertex placed at the clearance."""
CROSS_STEP = wp.constant(1.0e-5)
"""Step past a surface crossing [m] before the next ray query (`kernels.penetration`): the
same surface is not counted twice, and a crossing on an edge shared by two triangles counts
once."""
TRIANGLE_TOL = wp.constant(1.0e-7)
"""Barycentric and segment-parameter slack of the segment-triangle test, dimensionless: hits
on an edge or an end point count."""


@wp.struct
class ObbTreeArrays:
    """One vehicle's OBB tree on the device, nodes in breadth-first order (node 0 the root).

    The vehicle-frame boxes are the tree as built; `place_boxes` moves them into the map frame
    each step (`center`, `axes`, `eqn`, `lo`, `hi`), which is what the collision and the
    culling read. Box axes are rows (u v w), so `axes * (p - center)` gives box coordinates.
    """

    vehicle_center: wp.array(dtype=wp.vec3)
    """Box centres, vehicle frame [m]."""
    vehicle_axes: wp.array(dtype=wp.mat33)
    """Box axes as rows, vehicle frame."""
    vehicle_eqn: wp.array(dtype=wp.vec3)
    """Equivalent normals (paper eq. 8), vehicle frame, dimensionless (|EqN| <= 1)."""
    half: wp.array(dtype=wp.vec3)
    """Box half extents along the box's own axes [m] (either frame)."""
    left: wp.array(dtype=wp.int32)
    """Left child of each node, -1 for a leaf."""
    right: wp.array(dtype=wp.int32)
    """Right child of each node, -1 for a leaf."""
    depth: wp.array(dtype=wp.int32)
    """Depth of each node (the root's is 0)."""
    children_inside: wp.array(dtype=wp.int32)
    """1 where the node's box holds both children's boxes (the descent passes it untested)."""
    terminal: wp.array(dtype=wp.int32)
    """1 where a descent stops at the current precision (`ObbTree.terminal`: a leaf, the
    precision depth, or at `auto` a box no larger than `precision_size`); set per precision by
    the solver (`SolverTrample.tree_arrays`), the model's own instance marks the leaves."""
    center: wp.array(dtype=wp.vec3)
    """Box centres this step, map frame [m]."""
    axes: wp.array(dtype=wp.mat33)
    """Box axes as rows this step, map frame."""
    eqn: wp.array(dtype=wp.vec3)
    """Equivalent normals this step, map frame."""
    lo: wp.array(dtype=wp.vec3)
    """Lower corner of each box's map-frame AABB this step, padded by BOX_PAD [m]."""
    hi: wp.array(dtype=wp.vec3)
    """Upper corner of each box's map-frame AABB this step, padded by BOX_PAD [m]."""
    mesh: wp.uint64
    """Id of the vehicle's `wp.Mesh` (vehicle frame [m]) for exact precision."""


@wp.struct
class BladeContacts:
    """A state's per-blade contact buffers, indexed by blade (storage order).

    Written by the collision and the propagation, read by the deformation; `gen` is -1 for a
    blade no force reached this step, 0 for a directly hit one, g for propagation generation g.
    """

    force: wp.array(dtype=wp.vec3)
    """Force of this step (eq. 7, or propagated), map frame [m/s]."""
    gen: wp.array(dtype=wp.int32)
    """Generation of the force (-1: none this step)."""
    num: wp.array(dtype=wp.int32)
    """Collided segments of a directly hit blade (0 for a propagated force)."""
    normal: wp.array(dtype=wp.vec3)
    """Mean equivalent normal of the contact, map frame (valid where num > 0)."""
    hit_vehicle: wp.array(dtype=wp.int32)
    """Index of the last vehicle that hit the blade, -1 for none."""
    travel_dir: wp.array(dtype=wp.vec3)
    """Unit horizontal direction of travel of the contact point on that vehicle (v + w x r),
    map frame (0 for none)."""
