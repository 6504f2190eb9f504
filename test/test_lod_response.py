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


WIDE = FieldConfig(size=(8.0, 6.0), blades_per_cell=256)
"""A field whose edges are clear of the tracks."""


def pass_sims(field: FieldConfig, **solver) -> tuple[Simulation, Simulation]:
    """The same pass at blade level and at billboard level, settled: the two simulations."""
    out = []
    for viewpoint in (NEAR, FAR):
        sim = make_sim(viewpoint, field, **solver)
        drive(sim)
        settle(sim)
        levels = sim.patch_levels()
        assert levels.simulated.all() if viewpoint == NEAR else not levels.simulated.any()
        out.append(sim)
    return out[0], out[1]


def passes(field: FieldConfig, **solver) -> tuple[np.ndarray, np.ndarray]:
    """The same pass at blade level and at billboard level: per-patch flattened fractions."""
    blades, boards = pass_sims(field, **solver)
    return blades.patch_flattened().copy(), boards.patch_flattened().copy()


@pytest.mark.parametrize('precision', [3, 'auto', 'exact'])
def test_blade_and_billboard_levels_flatten_the_same_patches(precision):
    """Every patch the pass touched within 10 points at the two levels (issue 13). A tuft is
    bent by the contact force as a blade is, laid down when inside the mesh as a blade is
    pressed out, and meets the vehicle along its blades' rest lean (measured on this field:
    worst 5 points at auto, 7 at precision 3)."""
    field = FIELD if precision == 'exact' else WIDE
    solver = {} if precision == 'auto' else \
        {'precision': EXACT_DEPTH if precision == 'exact' else precision}
    blades, boards = passes(field, **solver)
    touched = (blades > 0.02) | (boards > 0.02)
    diff = np.abs(blades - boards)[touched]
    assert touched.sum() > 150
    assert abs(blades[touched].mean() - boards[touched].mean()) < 0.05
    assert diff.max() <= 0.10                      # every patch within 10 points
    y = patch_y(field)
    between = np.abs(y) < 0.8                      # under the hull, above the grass
    assert boards[between].max() < 0.02 and blades[between].max() < 0.02
    tracks = np.abs(np.abs(y) - 1.45) < 0.2
    # Recovery model (`core.recovery`): a directly hit blade or tuft lodges at theta = min(
    # lodge_max (1 - exp(-e / lodge_scale)), 0.9 x its tilt), between the tank's theta_1
    # (severity ~0.9-1: e / lodge_scale ~ 1.8, theta_1 ~ 71 deg, flattened 1 - cos = 0.67) and
    # 0.9 x 90 deg = 81 deg (0.84); the old fixed plasticity (0.89) no longer holds.
    assert boards[tracks].mean() > 0.7 and blades[tracks].mean() > 0.7


def test_a_pass_switched_to_the_other_level_matches_that_levels_own_pass():
    """Both ways (issue 13): a pass made at blade level and then drawn as billboards (eqs.
    15-18), and one made at billboard level and then simulated as blades (eq. 19), each within
    10 points of the other level's own pass, every touched patch (default precision)."""
    blades, boards = pass_sims(WIDE)
    own_blades = blades.patch_flattened().copy()
    own_boards = boards.patch_flattened().copy()
    touched = (own_blades > 0.02) | (own_boards > 0.02)
    assert touched.sum() > 150
    move_to(blades, FAR)                           # the blade pass, now billboards
    move_to(boards, NEAR)                          # the billboard pass, now blades
    assert np.abs(blades.patch_flattened() - own_boards)[touched].max() <= 0.10
    assert np.abs(boards.patch_flattened() - own_blades)[touched].max() <= 0.10
    settle(boards)                                 # and once its blades have settled
    assert np.abs(boards.patch_flattened() - own_blades)[touched].max() <= 0.10


def press_far(device: str, **solver) -> tuple[Simulation, np.ndarray, np.ndarray]:
    """The tank over billboards (no force propagation: every tuft below is pressed by the
    tank itself); (the simulation, each tuft's lowest dir.z during the pass, (steps, tufts, 3)
    each tuft's direction after every step)."""
    sim = make_sim(FAR, device=device, max_generations=0, **solver)
    bb = sim.lod.billboards
    dirs = []
    for k in range(161):
        sim.step({'tank': VehiclePose.from_xy_yaw(-8.0 + 0.1 * k, 0.0, 0.0, speed=5.0)}, 0.02)
        dirs.append(bb.tuft_dir.numpy().astype(np.float64))
    dirs = np.stack(dirs)
    return sim, np.minimum(dirs[:, :, 2].min(axis=0), 1.0), dirs


def tuft_blades(sim: Simulation) -> np.ndarray:
    """(tufts, blades per tuft) storage indices of each tuft's blades: tuft (tx, ty) of grid
    patch p holds the blades planted in sub-square (tx, ty) of its T x T split (slot lx, ly of
    the patch's side x side planting grid with lx T // side = tx)."""
    layout, bb = sim.model.layout, sim.lod.billboards
    side, t = layout.side, int(round(np.sqrt(bb.tufts)))
    lx, ly = np.meshgrid(np.arange(side), np.arange(side))
    local = (ly * side + lx).ravel()
    tuft = ((ly * t // side) * t + lx * t // side).ravel()
    members = np.stack([local[tuft == j] for j in range(t * t)])       # (T^2, k)
    store = sim.model.pool.resident_of_grid()
    bpp = layout.blades_per_patch
    return (store[:, None, None] * bpp + members[None]).reshape(-1, members.shape[1])


def rotate_toward(r0: np.ndarray, toward: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Unit directions theta [rad] from r0 (rows) in the plane of r0 and `toward`."""
    u = toward - (toward * r0).sum(-1, keepdims=True) * r0
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    return np.cos(theta)[..., None] * r0 + np.sin(theta)[..., None] * u


def test_billboards_spring_back_and_lodge_with_the_solvers_plasticity(device):
    """The recovery model's rule for a directly hit blade (`core.recovery`, first pass), on each
    blade of a pressed tuft: at every step its tuft is pressed past the yield, blade b of rest
    direction r0, laid along d by eq. 19 (straight, its tip height ratio the tuft's, its lean
    pushed by the tuft's), lodges to theta = min(lodge_max (1 - exp(-e / lodge_scale)),
    lodge_max, plasticity x angle(d, r0)) from r0 toward d where that is more than it had and
    lower; the tuft springs back to its blades' lodge: height ratio the mean of lodge.z / r0.z
    (eqs. 15-17). A profile of tiny lodge_scale makes theta_1 = lodge_max for any e > 0 (the
    tank's severity is ~1, e / lodge_scale ~ 1000), so the expectation is the profile's
    constants and the geometry alone (replayed here in NumPy over the recorded tuft
    directions: a tuft is pressed in a step where its height falls, as springing back only
    raises a pressed tuft toward its lodge)."""
    profile = RecoveryProfile(lodge_scale=1e-3)
    for p in (0.9, 0.5):
        sim, z_min, dirs = press_far(device, plasticity=p, recovery=profile)
        bb = sim.lod.billboards
        pressed = z_min < 0.5
        assert pressed.sum() > 1000
        settle(sim)
        assert not bb.unsettled.any()
        z = bb.tuft_dir.numpy()[:, 2]
        blades = tuft_blades(sim)[pressed]
        r0 = sim.model.rest_dir.numpy().astype(np.float64)[blades]
        floor = GROUND_CLEARANCE / sim.model.length.numpy()[blades]
        theta = np.zeros(r0.shape[:2])
        lodge = r0.copy()
        before = np.tile([0.0, 0.0, 1.0], (r0.shape[0], 1))
        for d in dirs[:, pressed]:
            down = d[:, 2] < before[:, 2]
            before = d
            # eq. 19's blade of its tuft: straight at rest, tip height ratio scaled by the
            # tuft's, lean pushed by the tuft's change from upright
            d = np.broadcast_to(d[:, None, :], r0.shape)
            lean = r0 + d - [0.0, 0.0, 1.0]
            lean[..., 2] = 0.0
            lean /= np.linalg.norm(lean, axis=-1, keepdims=True)
            h = np.clip(d[..., 2] * r0[..., 2], floor, 1.0)
            d = np.sqrt(1.0 - h * h)[..., None] * lean + h[..., None] * [0.0, 0.0, 1.0]
            tilt = np.arccos(np.clip((d * r0).sum(-1), -1.0, 1.0))
            target = np.minimum(np.radians(profile.lodge_max_deg), p * tilt)
            cand = rotate_toward(r0, d, target)
            take = down[:, None] & (target > theta) & (cand[..., 2] < lodge[..., 2])
            theta = np.where(take, target, theta)
            lodge = np.where(take[..., None], cand, lodge)
        expect = np.clip(lodge[..., 2] / r0[..., 2], 0.0, 1.0).mean(axis=1)
        np.testing.assert_allclose(z[pressed], expect, atol=0.01)
        assert (z[pressed] > z_min[pressed] + 0.05).all()      # it sprang back up from the press
        np.testing.assert_array_equal(bb.tuft_dir.numpy(), bb.tuft_lodge.numpy())


def test_billboards_below_the_yield_are_elastic(device):
    """A touch below the yield severity lodges nothing (`core.recovery`): every pressed tuft
    springs back upright."""
    sim, z_min, _ = press_far(device, recovery=RecoveryProfile(yield_severity=1e3))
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
