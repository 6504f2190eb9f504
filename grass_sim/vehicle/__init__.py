"""Vehicle geometry: mesh loading, the built-in tank and the OBB binary hierarchy."""

from grass_sim.vehicle.mesh import load_vehicle_mesh, mesh_summary
from grass_sim.vehicle.obb_tree import ObbTree
from grass_sim.vehicle.tank import build_tank_mesh

__all__ = ['ObbTree', 'build_tank_mesh', 'load_vehicle_mesh', 'mesh_summary']
