"""The scenes the GPU scripts time (`split.py`, `hostprof.py`, `kprof.py`): each a function of
the device giving (simulation, poses_at), poses_at(k) the poses of step k at 50 Hz, 5 m/s."""
import math

from grass_sim.bench.fleet import (
    FLEET_FIELD_M,
    fleet_specs,
    FLEET_VEHICLES,
    lanes,
    MIN_TRIANGLES,
)
import grass_sim.bench.lod as paper_scene
from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.lod import LodConfig
from grass_sim.core.simulation import Simulation


def tank_at(k: int, y: float = 0.0, x0: float = -12.0) -> VehiclePose:
    """The tank at step k of a drive along +x from (x0, y) [m]."""
    return VehiclePose.from_xy_yaw(x0 + 0.1 * k, y, 0.0, speed=5.0)


def default(device: str):
    """The default scene: the tank on the 32 m field."""
    return Simulation(device=device), lambda k: {'tank': tank_at(k)}


def pair(device: str):
    """The tank and the rover in opposite directions 12 m apart (side by side on CUDA)."""
    sim = Simulation(FieldConfig(size=(32.0, 32.0)), [VehicleSpec(), VehicleSpec('rover')],
                     SolverConfig(), device=device)
    return sim, lambda k: {'tank': tank_at(k, -6.0), 'rover': VehiclePose.from_xy_yaw(
        10.0 - 0.1 * k, 6.0, math.pi, speed=5.0)}


def fleet(device: str):
    """`grass-sim bench --scenario fleet`'s scene: 16 vehicles on the 1 km field."""
    field = FieldConfig(size=(FLEET_FIELD_M, FLEET_FIELD_M))
    specs = fleet_specs(FLEET_VEHICLES, MIN_TRIANGLES)
    sim = Simulation(field, specs, SolverConfig(), device=device)
    starts = lanes(field, FLEET_VEHICLES)
    return sim, lambda k: {s.name: VehiclePose.from_xy_yaw(x + 0.1 * k, y, 0.0, speed=5.0)
                           for s, (x, y) in zip(specs, starts)}


def paper(device: str):
    """The paper scene with levels of detail at precision 3 (`paper_table1`'s path rows)."""
    field = paper_scene.table1_field(False)
    sim = Simulation(field, [VehicleSpec()], SolverConfig(precision=3), device=device,
                     lod=LodConfig(fov=0.5 * math.pi))
    sim.set_viewpoint(field.center[0], field.origin[1] - 2.0, 0.5 * math.pi)
    return sim, lambda k: {'tank': tank_at(k, x0=-11.6)}
