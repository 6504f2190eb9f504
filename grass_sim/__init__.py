"""grass_sim: grass trampled by vehicles, simulated with Warp (after Qiu et al., "Simulation of
Treading on Grassland"), with a ROS 2 node, trampling maps and MCAP sessions.

The core (this package minus `grass_sim.ros`) imports no rclpy. The public names below are
imported on first use (`grass_sim.Simulation`), so `import grass_sim` (and `grass-sim --help`)
does not load Warp.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = '0.1.0'

_PUBLIC = {
    'FieldConfig': 'grass_sim.config', 'SolverConfig': 'grass_sim.config',
    'VehicleSpec': 'grass_sim.config', 'parse_precision': 'grass_sim.config',
    'VehiclePose': 'grass_sim.core.control',
    'GrassSimError': 'grass_sim.errors', 'ParameterError': 'grass_sim.errors',
    'MeshError': 'grass_sim.errors', 'FieldTooLargeError': 'grass_sim.errors',
    'BagError': 'grass_sim.errors', 'OutputError': 'grass_sim.errors',
    'LodConfig': 'grass_sim.core.lod',
    'Simulation': 'grass_sim.core.simulation',
    'TramplingMap': 'grass_sim.core.trampling_map',
    'ObbTree': 'grass_sim.vehicle', 'load_vehicle_mesh': 'grass_sim.vehicle',
    'replay_bag': 'grass_sim.apps.replay',
}
"""Public name -> the module that defines it."""

__all__ = ['__version__', *_PUBLIC]


def __getattr__(name: str) -> Any:
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f'module grass_sim has no attribute {name!r}')
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
