"""No blade left inside a vehicle: find blade points inside a vehicle mesh, press the blade down.

After the bending (eqs. 10-13) a blade may still cross into a vehicle: a box of the OBB tree
pushes it the box's way, not out of the mesh, and a propagated or springing blade is not tested
at all. `press_out` walks the blade from its root, segment by segment, in each vehicle's frame,
and finds the first segment with a point (vertex or interior) inside the mesh; the blade from
there on is laid down along the ground at the clearance in its lean direction, with the
length-preserving walk of eq. 13, one vertex earlier each time until no segment is inside.

Inside test: the winding number of a point along a ray. Each vehicle mesh is a set of closed,
outward-wound components that may overlap (the tank's wheels stand in its tracks), so neither
the nearest face's normal nor a crossing parity tells inside from outside; Warp's winding-number
query does, at about 12 us a point on this CPU (measured). Counting the signed crossings of a
ray instead (+1 leaving a component, -1 entering) gives the same winding number for a ray that
leaves the mesh, at a few ray queries through Warp's mesh BVH:
  * a root's winding number comes from a ray straight down in the vehicle frame, cut at the
    bottom of the mesh's box (nothing below is inside); about 0.2 us a point (measured; it agreed
    with the winding-number query on all of 200,000 points around the tank's tracks);
  * along the blade each segment is a ray from its lower vertex, so the winding number carries
    from the root to the tip, one query per segment that crosses nothing.

The ground bounds the vehicle: only points higher than the clearance plus `PRESS_SLACK` (map
frame, z up, ground at z = 0) count as inside. A blade at the clearance under a mesh whose
bottom reaches the ground cannot be pressed lower, so it is not "inside". (The built-in tank's
lowest point is its track ground run at z = 0.01 m, above the default 2 mm clearance: a blade
lying at the clearance is 8 mm clear of it.) Penetration is measured the same way
(`grass_sim.bench.penetration`): depth inside the mesh, at most the height above the clearance.

Most blades walked so find nothing (the default scene: about 700 of 800 a step, each 4 rays
near the tracks' triangles, about 1 us a blade): `blade_clear` first tries to show that no
segment of the blade can meet a triangle, from the planes of the few triangles near it, and
the walk runs only where it cannot (about 230 blades a step there still walk for nothing: a
test of the triangles' edges too cleared most of them but cost more than their walks,
measured).
"""

import warp as wp

from grass_sim.kernels.collide import control_to_vehicle
from grass_sim.kernels.types import COL_ACTIVE, CROSS_STEP, PRESS_SLACK

wp.set_module_options({'enable_backward': False})

@wp.struct
class VehicleFloors:
    """Every vehicle's floor grid (`grass_sim.vehicle.floor_grid`: per cell of its footprint
    the lowest z of the triangles over it, vehicle frame [m]), concatenated."""

    z: wp.array(dtype=wp.float32)
    """The grids one after another, each row-major (y, x) [m]."""
    grid: wp.array(dtype=wp.vec3)
    """Per vehicle: x0, y0 of cell (0, 0)'s lower-left corner [m] and 1 / cell edge [1/m]."""
    dims: wp.array(dtype=wp.vec3i)
    """Per vehicle: nx, ny and the grid's first index in `z`."""
    clear: int
    """1: try `blade_clear` before a blade's walk (the CPU, where it saves most walks' rays);
    0: walk at once (CUDA, where its mesh query lengthened every pressed blade's thread: the
    default step took 0.495 against 0.371 ms on an H200 with it). The same result either way."""


@wp.func
def floor_under(floors: VehicleFloors, i: int, blo: wp.vec3, bhi: wp.vec3) -> float:
    """The lowest triangle z [m] over the cells that the xy box [blo, bhi] (vehicle i's frame)
    meets: no point of the box lower than it can be inside the mesh (module notes)."""
    g = floors.grid[i]
    n = floors.dims[i]
    i0 = wp.clamp(int(wp.floor((blo[0] - g[0]) * g[2])), 0, n[0] - 1)
    i1 = wp.clamp(int(wp.floor((bhi[0] - g[0]) * g[2])), 0, n[0] - 1)
    j0 = wp.clamp(int(wp.floor((blo[1] - g[1]) * g[2])), 0, n[1] - 1)
    j1 = wp.clamp(int(wp.floor((bhi[1] - g[1]) * g[2])), 0, n[1] - 1)
    low = float(1.0e30)
    for j in range(j0, j1 + 1):
        row = n[2] + j * n[0]
        for c in range(i0, i1 + 1):
            low = wp.min(low, floors.z[row + c])
    return low


@wp.func
def near_box(a: wp.vec3, lo: wp.vec3, hi: wp.vec3, margin: float) -> bool:
    """Is point a within `margin` [m] of the box [lo, hi] along every axis (same frame)?"""
    return not (a[0] < lo[0] - margin or a[1] < lo[1] - margin or a[2] < lo[2] - margin
                or a[0] > hi[0] + margin or a[1] > hi[1] + margin or a[2] > hi[2] + margin)


MAX_CROSSINGS = 16
"""Surface crossings followed along one ray; a ray crossing more is taken as inside past the
last one it followed (conservative: the blade is pressed)."""


@wp.func
def winding_below(mesh: wp.uint64, q: wp.vec3, floor_z: float) -> int:
    """Winding number of vehicle-frame point q [m]: signed crossings of the ray straight down
    (vehicle frame) to floor_z, the bottom of the mesh's box; 0 below it."""
    d = wp.vec3(0.0, 0.0, -1.0)
    p = q
    w = int(0)
    for _i in range(MAX_CROSSINGS):
        reach = p[2] - floor_z
        if reach <= 0.0:
            return w
        r = wp.mesh_query_ray(mesh, p, d, reach)
        if not r.result:
            return w
        if wp.dot(r.normal, d) > 0.0:
            w += 1      # the ray leaves a component that holds q
        else:
            w -= 1
        p = p + (r.t + CROSS_STEP) * d
    return w


@wp.func
def segment_inside(mesh: wp.uint64, a: wp.vec3, c: wp.vec3, w_a: int, za: float, zc: float,
                   plane: float) -> wp.vec2i:
    """Walk segment a-c (vehicle frame [m]) from a, whose winding number is w_a.

    Returns (1 if a piece of the segment inside the mesh rises above the map-frame height
    `plane`, else 0; the winding number at c). za, zc: map-frame heights of a and c [m].
    """
    d = c - a
    n = wp.length(d)
    if n < 1.0e-9:
        return wp.vec2i(int(w_a > 0 and wp.max(za, zc) > plane), w_a)
    u = d / n
    w = w_a
    t0 = float(0.0)
    inside = int(0)
    done = int(0)
    for _i in range(MAX_CROSSINGS):
        r = wp.mesh_query_ray(mesh, a + t0 * u, u, n - t0)
        t1 = n
        if r.result:
            t1 = wp.min(t0 + r.t, n)
        if w > 0:
            # A straight piece [t0, t1] with winding w > 0 is inside; its highest point is an end.
            if wp.max(za + (zc - za) * (t0 / n), za + (zc - za) * (t1 / n)) > plane:
                inside = 1
        if not r.result:
            done = 1
            break
        if wp.dot(r.normal, u) > 0.0:
            w -= 1      # leaving a component
        else:
            w += 1      # entering one
        t0 = t1 + CROSS_STEP
        if t0 >= n:
            done = 1
            break
    if done == 0 and w > 0 and wp.max(za, zc) > plane:
        inside = 1
    return wp.vec2i(inside, w)


CLEAR_PAD = 1.0e-3
"""Padding [m] of a blade's box in the query for the triangles near it (`blade_clear`): far
more than the rounding of a ray's hit point (about 1e-6 m in a vehicle a few metres long)."""
CLEAR_MARGIN = 1.0e-4
"""Least distance [m] from a triangle's plane at which a vertex counts as clear of it
(`blade_clear`): far more than the rounding of the distance or of a ray's hit point."""
SLIVER = 0.01
"""A triangle with |e1 x e2| <= SLIVER |e1| |e2| (two edges within about 0.6 degrees of each
other) has a plane too ill-defined to clear a blade by: `blade_clear` then counts it as met."""


@wp.func
def blade_clear(mesh: wp.uint64, xf: wp.transform, nodes: wp.array2d(dtype=wp.vec3), b: int,
                segments: int, a: wp.vec3, blo: wp.vec3, bhi: wp.vec3) -> bool:
    """Can no segment of blade b meet a triangle of `mesh`? True only if so (False: maybe).

    xf: map -> vehicle transform; a: the blade's root and [blo, bhi] the box of its vertices,
    both in the vehicle frame [m], as `first_inside` computes them (the same transform of the
    same vertices, so the same bits as its walk's segment ends). A triangle whose box (the
    mesh's cached, exact vertex bounds) misses the box padded by `CLEAR_PAD` cannot be met; one
    whose box meets it is cleared when every segment has both ends on the same side of the
    triangle's plane, further than `CLEAR_MARGIN` from it (a segment then lies wholly on that
    side: a ray along it cannot hit the triangle). Else, or for a sliver (`SLIVER`), False.
    A ray query hits a triangle only where the segment (within rounding) meets it, so where
    this returns True the walk's rays (`segment_inside`) all miss.
    """
    pad = wp.vec3(CLEAR_PAD, CLEAR_PAD, CLEAR_PAD)
    query = wp.mesh_query_aabb(mesh, blo - pad, bhi + pad)
    tri = int(0)
    while wp.mesh_query_aabb_next(query, tri):
        p0 = wp.mesh_get_point(mesh, tri * 3)
        e1 = wp.mesh_get_point(mesh, tri * 3 + 1) - p0
        e2 = wp.mesh_get_point(mesh, tri * 3 + 2) - p0
        n = wp.cross(e1, e2)
        area = wp.length(n)
        if area <= SLIVER * wp.length(e1) * wp.length(e2):
            return False
        n = n / area
        below = wp.dot(n, a - p0)
        for k in range(1, segments + 1):
            above = wp.dot(n, wp.transform_point(xf, nodes[k, b]) - p0)
            if not ((below > CLEAR_MARGIN and above > CLEAR_MARGIN)
                    or (below < -CLEAR_MARGIN and above < -CLEAR_MARGIN)):
                return False
            below = above
    return True


@wp.func
def first_inside(nodes: wp.array2d(dtype=wp.vec3), b: int, segments: int, clearance: float,
                 vehicle_count: int, mesh_ids: wp.array(dtype=wp.uint64),
                 control: wp.array2d(dtype=wp.float32), lo: wp.array(dtype=wp.vec3),
                 hi: wp.array(dtype=wp.vec3), margin: float, floors: VehicleFloors) -> int:
    """The first segment k (1..segments: from vertex k-1 to k) of blade b with a point inside
    a vehicle mesh above the clearance plane (see the module notes), else 0.

    A vehicle whose mesh box, grown by `margin` [m] (at least the blade's reach), does not hold
    the blade's root is skipped after one transform; one whose floor grid lies above the
    blade's top wherever the blade is (`floor_under`) before any ray query; one whose mesh
    the blade's root is outside of and no segment can meet (`blade_clear`) before the walk.
    """
    plane = clearance + PRESS_SLACK
    first = int(0)
    root = nodes[0, b]
    top = root[2]
    for k in range(1, segments + 1):
        top = wp.max(top, nodes[k, b][2])
    if top <= plane:
        return 0                # a blade flat at the clearance: nothing of it can count
    for i in range(vehicle_count):
        if control[i, COL_ACTIVE] == 0.0:
            continue
        xf = control_to_vehicle(control, i)
        a = wp.transform_point(xf, root)
        bl = lo[i]
        bh = hi[i]
        if not near_box(a, bl, bh, margin):
            continue
        # The blade's box (vehicle frame) against the mesh's.
        blo = a
        bhi = a
        for k in range(1, segments + 1):
            c = wp.transform_point(xf, nodes[k, b])
            blo = wp.min(blo, c)
            bhi = wp.max(bhi, c)
        if blo[0] > bh[0] or blo[1] > bh[1] or blo[2] > bh[2] or bhi[0] < bl[0] \
                or bhi[1] < bl[1] or bhi[2] < bl[2]:
            continue
        if floor_under(floors, i, blo, bhi) >= bhi[2]:
            continue            # the grass between the tracks, beside a wheel: no ray needed
        mesh = mesh_ids[i]
        w = winding_below(mesh, a, bl[2])
        if w == 0 and floors.clear != 0:
            # A root outside the mesh, and no segment that can meet a triangle: every segment
            # of the walk below would cross nothing and stay outside (0, 0), so skip it.
            if blade_clear(mesh, xf, nodes, b, segments, a, blo, bhi):
                continue
        za = root[2]
        last = segments
        if first > 0:
            last = first - 1        # only an earlier segment can lower the answer
        for k in range(1, last + 1):
            p = nodes[k, b]
            c = wp.transform_point(xf, p)
            r = segment_inside(mesh, a, c, w, za, p[2], plane)
            if r[0] != 0:
                first = k
                break
            w = r[1]
            a = c
            za = p[2]
    return first


@wp.func
def lay_down(nodes: wp.array2d(dtype=wp.vec3), b: int, start: int, segments: int, seg: float,
             clearance: float, fall: wp.vec3):
    """Lay blade b down from vertex `start` on: each vertex seg [m] from the one below (eq. 13),
    aimed down and along `fall` (unit, horizontal), so the blade drops to the clearance and runs
    along the ground (the clearance rule of the eq. 13 step)."""
    prev = nodes[start, b]
    for k in range(start + 1, segments + 1):
        target = prev + seg * fall - wp.vec3(0.0, 0.0, 1.0)
        if k == start + 1:
            target = prev + 0.1 * seg * fall - wp.vec3(0.0, 0.0, seg)
        d = target - prev
        v = prev + seg * wp.normalize(d)
        if v[2] < clearance:
            dz = clearance - prev[2]
            if dz * dz < seg * seg:
                v = prev + wp.sqrt(seg * seg - dz * dz) * fall + wp.vec3(0.0, 0.0, dz)
            else:
                v = prev + seg * fall
                v = wp.vec3(v[0], v[1], wp.max(v[2], clearance))
        nodes[k, b] = v
        prev = v


@wp.func
def press_out(nodes: wp.array2d(dtype=wp.vec3), b: int, segments: int, seg: float,
              clearance: float, fallback: wp.vec3, vehicle_count: int,
              mesh_ids: wp.array(dtype=wp.uint64), control: wp.array2d(dtype=wp.float32),
              lo: wp.array(dtype=wp.vec3), hi: wp.array(dtype=wp.vec3), margin: float,
              floors: VehicleFloors) -> int:
    """Press blade b out of every vehicle mesh; 1 if it moved (then it lies on the ground from
    some vertex on), 0 if no point of it was inside (then it is untouched, to the bit).

    The blade is laid down (`lay_down`) from the vertex below the first segment inside, in its
    lean direction (the horizontal root-tip direction, else `fallback`); while a segment is still
    inside, from one vertex earlier, down to the root (a blade flat from its root lies at the
    clearance, which no mesh reaches: see the module notes).
    """
    k = first_inside(nodes, b, segments, clearance, vehicle_count, mesh_ids, control, lo, hi,
                     margin, floors)
    if k == 0:
        return 0
    root = nodes[0, b]
    lean = nodes[segments, b] - root
    fall = wp.vec3(1.0, 0.0, 0.0)
    h = wp.vec3(lean[0], lean[1], 0.0)
    f = wp.vec3(fallback[0], fallback[1], 0.0)
    if wp.length(h) > 1.0e-6:
        fall = wp.normalize(h)
    elif wp.length(f) > 1.0e-6:
        fall = wp.normalize(f)
    start = k - 1
    for _i in range(segments + 1):
        lay_down(nodes, b, start, segments, seg, clearance, fall)
        if start == 0:
            break
        k = first_inside(nodes, b, segments, clearance, vehicle_count, mesh_ids, control, lo,
                         hi, margin, floors)
        if k == 0:
            break
        start = wp.min(start - 1, k - 1)
    return 1
