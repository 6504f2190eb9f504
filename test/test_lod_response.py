"""One response at every level of detail (issue 13): blades and billboards (tufts) flatten the
same patches as much, billboards spring back and lodge with the solver's spring_tau and
plasticity, and eq. 19 keeps every vertex at or above the ground clearance.

Field 8 m x 4 m at 256 blades per cell (16 blades per patch, 4 x 4 tufts); the built-in tank
drives along +x at y = 0 from fully outside the field to fully beyond it, so its tracks run
along y = +-1.45 and the strip between them (|y| < 0.9) lies under the hull, above the grass.
"""

from __future__ import annotations

import numpy as np
import pytest

from grass_sim.config import EXACT_DEPTH, FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.lod import LodConfig
from grass_sim.core.recovery import RecoveryProfile
from grass_sim.core.simulation import Simulation
from grass_sim.tolerances import GROUND_CLEARANCE

FIELD = FieldConfig(size=(8.0, 4.0), blades_per_cell=256)
LOD = LodConfig(blade_far=10.0, billboard_far=11.0, ground_near=30.0, ground_far=40.0,
                blades_near_vehicles=False)
"""The paper's pure viewpoint LOD: blades within 11 m of the viewpoint, billboards further."""
NEAR = (0.0, 0.0)
"""A viewpoint within 6 m of every patch: all at blade level."""
FAR = (1000.0, 0.0)
"""A viewpoint far from every patch: all at billboard level."""


def make_sim(viewpoint: tuple[float, float], field: FieldConfig = FIELD, device: str = 'cpu',
             **solver) -> Simulation:
    sim = Simulation(field, [VehicleSpec()], SolverConfig(**solver), device=device, lod=LOD,
                     threads=2)
    sim.set_viewpoint(*viewpoint)
    return sim


def move_to(sim: Simulation, viewpoint: tuple[float, float]) -> None:
    """Move the viewpoint and take one step without vehicles (the levels switch)."""
    sim.set_viewpoint(*viewpoint)
    sim.step({}, 0.02)
    assert sim.patch_levels().simulated.all() == (viewpoint == NEAR)


def drive(sim: Simulation, x0: float = -8.0, x1: float = 8.0, speed: float = 5.0,
          dt: float = 0.02) -> None:
    steps = int(round((x1 - x0) / (speed * dt)))
    for k in range(steps + 1):
        sim.step({'tank': VehiclePose.from_xy_yaw(x0 + speed * dt * k, 0.0, 0.0, speed=speed)},
                 dt)


def settle(sim: Simulation, steps: int = 300) -> None:
    for _ in range(steps):
        sim.step({}, 0.02)
        if not sim.state.unsettled.any() and not sim.lod.billboards.unsettled.any():
            return


def patch_y(field: FieldConfig = FIELD) -> np.ndarray:
    """Map-frame y of each patch row's centre [m]."""
    ps = field.patch_size
    return field.origin[1] + (np.arange(int(round(field.size[1] / ps))) + 0.5) * ps


def passes(field: FieldConfig, **solver) -> tuple[np.ndarray, np.ndarray]:
    """The same pass at blade level and at billboard level: per-patch flattened fractions."""
    out = []
    for viewpoint in (NEAR, FAR):
        sim = make_sim(viewpoint, field, **solver)
        drive(sim)
        settle(sim)
        levels = sim.patch_levels()
        assert levels.simulated.all() if viewpoint == NEAR else not levels.simulated.any()
        out.append(sim.patch_flattened().copy())
    return out[0], out[1]


@pytest.mark.parametrize('precision', [3, 'exact'])
def test_blade_and_billboard_levels_flatten_the_same_patches(precision):
    wide = FieldConfig(size=(8.0, 6.0), blades_per_cell=256)   # field edges clear of the tracks
    depth = EXACT_DEPTH if precision == 'exact' else precision
    blades, boards = passes(wide if precision == 3 else FIELD, precision=depth)
    touched = (blades > 0.02) | (boards > 0.02)
    diff = np.abs(blades - boards)[touched]
    assert touched.sum() > 150
    assert abs(blades[touched].mean() - boards[touched].mean()) < 0.05
    if precision == 'exact':
        assert diff.max() <= 0.10                  # every patch within 10 points
    else:
        # the loose boxes of depth 3 leave a few track-edge patches just outside (measured:
        # 93 % within 10 points, the worst 23 points)
        assert np.mean(diff <= 0.10) >= 0.9 and diff.max() <= 0.3
    y = patch_y(wide if precision == 3 else FIELD)
    between = np.abs(y) < 0.8                      # under the hull, above the grass
    assert boards[between].max() < 0.02 and blades[between].max() < 0.02
    tracks = np.abs(np.abs(y) - 1.45) < 0.2
    # Recovery model (`core.recovery`): a directly hit blade or tuft lodges at theta = min(
    # lodge_max (1 - exp(-e / lodge_scale)), 0.9 x its tilt), between the tank's theta_1
    # (severity ~0.9-1: e / lodge_scale ~ 1.8, theta_1 ~ 71 deg, flattened 1 - cos = 0.67) and
    # 0.9 x 90 deg = 81 deg (0.84); the old fixed plasticity (0.89) no longer holds.
    assert boards[tracks].mean() > 0.7 and blades[tracks].mean() > 0.7


def press_far(device: str, **solver) -> tuple[Simulation, np.ndarray]:
    """The tank over billboards (no force propagation: every tuft below is pressed by the
    tank itself); (the simulation, each tuft's lowest dir.z during the pass)."""
    sim = make_sim(FAR, device=device, max_generations=0, **solver)
    bb = sim.lod.billboards
    z_min = np.ones(bb.tuft_dir.shape[0])
    for k in range(161):
        sim.step({'tank': VehiclePose.from_xy_yaw(-8.0 + 0.1 * k, 0.0, 0.0, speed=5.0)}, 0.02)
        z_min = np.minimum(z_min, bb.tuft_dir.numpy()[:, 2])
    return sim, z_min


def test_billboards_spring_back_and_lodge_with_the_solvers_plasticity(device):
    """The recovery model's rule for a directly hit blade (`core.recovery`, first pass): a tuft
    pressed to tilt a = acos(z_min) from upright past the yield lodges at theta = min(lodge_max
    (1 - exp(-e / lodge_scale)), lodge_max, plasticity a) and springs back to it once the vehicle
    has gone. A profile of tiny lodge_scale makes theta_1 = lodge_max for any e > 0 (the tank's
    severity is ~1, e / lodge_scale ~ 1000), so the expectation is the profile's constants and
    the geometry alone: z = cos(min(lodge_max, plasticity a))."""
    profile = RecoveryProfile(lodge_scale=1e-3)
    for p in (0.9, 0.5):
        sim, z_min = press_far(device, plasticity=p, recovery=profile)
        bb = sim.lod.billboards
        pressed = z_min < 0.5
        assert pressed.sum() > 1000
        settle(sim)
        assert not bb.unsettled.any()
        z = bb.tuft_dir.numpy()[:, 2]
        zm = z_min[pressed]
        theta = np.minimum(np.radians(profile.lodge_max_deg), p * np.arccos(np.clip(zm, -1, 1)))
        np.testing.assert_allclose(z[pressed], np.cos(theta), atol=0.01)
        assert (z[pressed] > zm + 0.05).all()          # it sprang back up from the press
        np.testing.assert_array_equal(bb.tuft_dir.numpy(), bb.tuft_lodge.numpy())


def test_billboards_below_the_yield_are_elastic(device):
    """A touch below the yield severity lodges nothing (`core.recovery`): every pressed tuft
    springs back upright."""
    sim, z_min = press_far(device, recovery=RecoveryProfile(yield_severity=1e3))
    assert (z_min < 0.5).sum() > 1000
    settle(sim)
    np.testing.assert_array_equal(sim.lod.billboards.tuft_lodge.numpy()[:, 2], 1.0)
    np.testing.assert_array_equal(sim.lod.billboards.tuft_dir.numpy()[:, 2], 1.0)


def test_a_trampled_patch_keeps_its_flattening_through_the_levels(device):
    sim = make_sim(NEAR, device=device)
    drive(sim)
    settle(sim)
    flat0 = sim.patch_flattened().copy()
    assert flat0.max() > 0.8
    move_to(sim, FAR)                                  # blades -> billboards (eqs. 15-18)
    np.testing.assert_allclose(sim.patch_flattened(), flat0, atol=0.10)
    move_to(sim, NEAR)                                 # and back (eq. 19)
    np.testing.assert_allclose(sim.patch_flattened(), flat0, atol=0.10)


@pytest.mark.parametrize('precision', [3, 'exact'])
def test_eq_19_keeps_every_vertex_above_the_clearance(precision, device):
    sim = make_sim(FAR, device=device,
                   precision=EXACT_DEPTH if precision == 'exact' else precision)
    drive(sim, -8.0, 0.0)                              # tracks pressed at billboard level
    levels = sim.patch_levels()
    bb = sim.lod.billboards
    heights = bb.height.numpy().reshape(levels.slope.shape[:2])
    assert (heights * levels.slope[..., 2] >= GROUND_CLEARANCE - 1e-6).all()
    tips = bb.tuft_dir.numpy()[:, 2] * bb.tuft_len.numpy()
    assert tips.min() >= GROUND_CLEARANCE - 1e-6 and tips.min() < 0.01
    flat_bb = sim.patch_flattened().copy()
    move_to(sim, NEAR)                                 # eq. 19 back to blades
    z = sim.blade_vertices()[:, 1:, 2]                 # every vertex above the root
    assert z.min() >= GROUND_CLEARANCE - 1e-6
    assert sim.blade_vertices()[:, -1, 2].min() < 0.02      # pressed ones came back low
    np.testing.assert_allclose(sim.patch_flattened(), flat_bb, atol=0.10)
