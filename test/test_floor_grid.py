"""The floor grid under a vehicle mesh (`vehicle.floor_grid`), the penetration pass's
pre-filter: no point inside the mesh may lie lower than its cell's floor, checked against a
NumPy winding-number inside test (van Oosterom's solid angle, `bench.penetration`) on points
sampled in the mesh's box."""

import numpy as np
import pytest

from grass_sim.bench.penetration import mesh_components, winding_number
from grass_sim.vehicle import load_vehicle_mesh
from grass_sim.vehicle.floor_grid import floor_grid, NO_MESH


@pytest.mark.parametrize('name', ['builtin:tank', 'builtin:rover', 'builtin:tractor'])
def test_no_point_inside_the_mesh_lies_below_its_cells_floor(name):
    mesh = load_vehicle_mesh(name)
    z, (x0, y0, cell) = floor_grid(mesh.triangles)
    rng = np.random.default_rng(7)
    lo, hi = mesh.bounds
    pts = rng.uniform(lo, hi, size=(3_000, 3))
    pts[:, 2] = rng.uniform(lo[2], min(hi[2], lo[2] + 0.5), size=len(pts))  # grass heights
    inside = np.zeros(len(pts), dtype=bool)
    for comp in mesh_components(np.asarray(mesh.triangles)):
        inside |= winding_number(pts, comp) > 0.5
    assert inside.sum() > 30
    i = np.floor((pts[inside, 0] - x0) / cell).astype(int)
    j = np.floor((pts[inside, 1] - y0) / cell).astype(int)
    assert np.all(z[j, i] <= pts[inside, 2])


def test_cells_away_from_every_triangle_have_no_floor():
    # One triangle high up in a corner of a 1 m square: the far corner's cells see no mesh.
    tri = np.array([[[0.0, 0.0, 0.5], [0.1, 0.0, 0.5], [0.0, 0.1, 0.6]],
                    [[0.95, 0.95, 0.0], [1.0, 0.95, 0.0], [1.0, 1.0, 0.0]]])
    z, (x0, y0, cell) = floor_grid(tri)
    assert z[0, 0] == pytest.approx(0.5)
    assert z[-1, -1] == pytest.approx(0.0)
    assert z[0, -1] == NO_MESH and z[-1, 0] == NO_MESH
