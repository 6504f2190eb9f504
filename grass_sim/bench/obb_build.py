"""Building the OBB tree of a vehicle mesh (`ObbTree.build`, default split): the built-in
tank and the built-in rover subdivided into a CAD-sized mesh. Builds bypass the tree cache."""

from __future__ import annotations

import time

from grass_sim.bench.registry import scenario, summarize


@scenario('obb_build')
def bench_obb_build(device: str, quick: bool) -> list[dict]:
    """One row per mesh: `triangles`, `nodes`, `build_s` (wall time of one build [s]; also as
    `ms_per_step_*`). The rover is subdivided 4 times (149,504 triangles), twice with
    `quick` (9,344). The build runs on the CPU whatever `device` is."""
    from grass_sim.vehicle.mesh import load_vehicle_mesh
    from grass_sim.vehicle.obb_tree import ObbTree

    rover = load_vehicle_mesh('builtin:rover')
    for _ in range(2 if quick else 4):
        rover = rover.subdivide()
    meshes = [('obb_build_tank', load_vehicle_mesh('builtin:tank')),
              (f'obb_build_rover_{len(rover.faces)}', rover)]
    rows = []
    for name, mesh in meshes:
        t0 = time.perf_counter()
        tree = ObbTree.build(mesh.vertices, mesh.faces)
        seconds = time.perf_counter() - t0
        rows.append(summarize(name, 0, 'cpu', [seconds * 1e3], triangles=len(mesh.faces),
                              nodes=tree.node_count, build_s=round(seconds, 3)))
    return rows
