"""Penetration of blades into a vehicle, measured on the host, independently of the kernels.

Depth of a point inside the mesh: the mesh is split into its closed components (connected by
shared vertices; the built-in tank's parts overlap, so the whole mesh is no single solid); a
point is inside a component where its generalised winding number (van Oosterom's solid-angle
sum, NumPy) exceeds 1/2, and its depth there is its distance to the component's nearest
triangle (trimesh's closest point on each triangle). The depth inside the mesh is the largest
over the components. As in the simulator (`grass_sim.kernels.penetration`), the ground bounds
the vehicle: a point's penetration is at most its height above the ground clearance (a blade
lying at the clearance cannot be pressed lower). Vehicle frame unless stated.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh

SAMPLES_PER_SEGMENT = 8
"""Points measured along each segment, its ends included."""


def mesh_components(triangles: np.ndarray) -> list[np.ndarray]:
    """The connected components of a triangle soup (T, 3, 3) [m], joined where triangles share
    a vertex position; each as (t, 3, 3) float64."""
    tri = np.asarray(triangles, dtype=np.float64)
    flat = tri.reshape(-1, 3)
    _, vid = np.unique(flat, axis=0, return_inverse=True)
    faces = vid.reshape(-1, 3)
    label = np.arange(int(vid.max()) + 1)
    while True:
        low = label[faces].min(axis=1)
        new = label.copy()
        for k in range(3):
            np.minimum.at(new, faces[:, k], low)
        new = new[new]                  # pointer jumping: converges in a few rounds
        if np.array_equal(new, label):
            break
        label = new
    comp = label[faces[:, 0]]
    return [tri[comp == c] for c in np.unique(comp)]


def winding_number(points: np.ndarray, tris: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Generalised winding number of points (P, 3) w.r.t. triangles (T, 3, 3) (van Oosterom)."""
    out = np.zeros(len(points))
    for s in range(0, len(points), chunk):
        v = tris[None] - points[s:s + chunk, None, None, :]
        a, b, c = v[:, :, 0], v[:, :, 1], v[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = (a * np.cross(b, c)).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (a * c).sum(-1) * lb + (b * c).sum(-1) * la
        out[s:s + chunk] = (2.0 * np.arctan2(det, den)).sum(-1) / (4.0 * math.pi)
    return out


def surface_distance(points: np.ndarray, tris: np.ndarray, chunk: int = 64) -> np.ndarray:
    """Distance [m] of each point (P, 3) to the nearest of the triangles (T, 3, 3)."""
    best = np.full(len(points), np.inf)
    t = len(tris)
    for s in range(0, len(points), chunk):
        p = points[s:s + chunk]
        q = trimesh.triangles.closest_point(np.tile(tris, (len(p), 1, 1)),
                                            np.repeat(p, t, axis=0))
        d = np.linalg.norm(q - np.repeat(p, t, axis=0), axis=1).reshape(len(p), t)
        best[s:s + chunk] = d.min(axis=1)
    return best


def depth_inside(points: np.ndarray, components: list[np.ndarray]) -> np.ndarray:
    """Depth [m] of each vehicle-frame point (P, 3) inside the mesh (0 outside)."""
    depth = np.zeros(len(points))
    for tris in components:
        lo, hi = tris.reshape(-1, 3).min(axis=0), tris.reshape(-1, 3).max(axis=0)
        sel = np.flatnonzero(np.all((points > lo) & (points < hi), axis=1))
        if sel.size == 0:
            continue
        sel = sel[winding_number(points[sel], tris) > 0.5]
        if sel.size:
            depth[sel] = np.maximum(depth[sel], surface_distance(points[sel], tris))
    return depth


def segment_points(nodes: np.ndarray, samples: int = SAMPLES_PER_SEGMENT) -> np.ndarray:
    """Points along every segment of blades (B, n + 1, 3): (B * n * samples, 3), ends included."""
    t = np.linspace(0.0, 1.0, samples)[None, None, :, None]
    a, b = nodes[:, :-1, None, :], nodes[:, 1:, None, :]
    return (a + t * (b - a)).reshape(-1, 3)


def to_vehicle(points: np.ndarray, rotation: np.ndarray, position: np.ndarray) -> np.ndarray:
    """Map-frame points (P, 3) into the vehicle frame (rotation vehicle -> map, position) [m]."""
    return (np.asarray(points, np.float64) - position) @ np.asarray(rotation, np.float64)


def max_penetration(sim, clearance: float, samples: int = SAMPLES_PER_SEGMENT) -> float:
    """Worst penetration [m] of any blade point (vertices and `samples` points per segment) into
    any vehicle at its last pose, over the blades whose roots lie within the vehicle's reach."""
    worst = 0.0
    verts = sim.blade_vertices()
    roots = verts[:, 0, :2].astype(np.float64)
    for name in sim.vehicle_names:
        pose = sim.vehicle_pose(name)
        if pose is None:
            continue
        tris = np.asarray(sim.vehicle_triangles(name), np.float64)
        pts = tris.reshape(-1, 3)
        rot = np.asarray(pose.rotation(), np.float64)
        pos = np.asarray(pose.position, np.float64)
        corner = pts @ rot.T + pos
        reach = sim.model.max_length
        lo, hi = corner[:, :2].min(axis=0) - reach, corner[:, :2].max(axis=0) + reach
        near = np.flatnonzero(np.all((roots > lo) & (roots < hi), axis=1))
        if near.size == 0:
            continue
        p_map = segment_points(verts[near].astype(np.float64), samples)
        depth = depth_inside(to_vehicle(p_map, rot, pos), mesh_components(tris))
        pen = np.minimum(depth, np.maximum(p_map[:, 2] - clearance, 0.0))
        worst = max(worst, float(pen.max(initial=0.0)))
    return worst
