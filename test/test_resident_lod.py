"""Levels of detail on the device-resident step (`grass_sim.core.lod_device`): the blade level,
the switches and the billboards' spring-back planned and run on the device.

The independent expectation is the host-culled step with levels of detail (the host plans the
levels with NumPy, `LodStage.plan`): over drives whose viewpoint moves, so that patches leave and
enter blade level both ways, the resident step must give its state bit for bit. On the CPU the
resident step runs the same kernels a GPU runs; a step with no level change reads nothing back
to the host for the levels (counted on `wp.array.numpy`).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp

from grass_sim import FieldConfig, LodConfig, Simulation, SolverConfig, VehiclePose, VehicleSpec
from grass_sim.core import lod_device
from grass_sim.solver.solver import SolverTrample

FIELD = FieldConfig(size=(16.0, 8.0), blades_per_cell=64, patches_per_cell=2)
LOD = LodConfig(blade_far=2.0, billboard_far=3.0, ground_near=6.0, ground_far=8.0,
                vehicle_radius=5.0)
SMALL_RADIUS = LOD.replace(vehicle_radius=1.0)
"""Patches near the tank stay blades only within 1 m: its reach meets billboards (pressed
tufts, the propagation between them)."""
VIEWER = LOD.replace(blades_near_vehicles=False, fov=0.5 * math.pi)
"""The paper's pure viewpoint levels with a field of view: moving patches leave blade level."""


def make(lod: LodConfig, resident: bool, residency: str = 'all',
         rover: bool = False) -> Simulation:
    vehicles = [VehicleSpec(scale=(0.5, 0.5, 0.5))]
    if rover:
        vehicles.append(VehicleSpec('rover', scale=(0.3, 0.3, 0.3)))
    sim = Simulation(FIELD, vehicles, SolverConfig(precision=3),
                     device='cpu', threads=1, lod=lod, residency=residency)
    if resident:
        sim.solver = SolverTrample(sim.model, sim.solver_config, threads=1, resident=True)
    assert sim.solver.takes_resident == resident
    return sim


def drive(sim: Simulation, rover: bool = False, dt_of=lambda k: 0.02) -> None:
    """The tank drives +x through the field turning a little while the viewpoint moves ahead
    of it, jumps back behind it, and the grass settles with the viewpoint elsewhere: patches
    leave and enter blade level on both sides; then half an hour of re-erection. Step k
    lasts dt_of(k) [s]."""
    sim.set_viewpoint(-6.0, 0.0, 0.0)
    for k in range(40):
        if k == 20:
            sim.set_viewpoint(1.0, 1.0, math.pi)
        poses = {'tank': VehiclePose.from_xy_yaw(-7.0 + 0.2 * k, 0.3, 0.01 * k, speed=10.0)}
        if rover:           # crossing the tank's track: their forces add up where both reach
            poses['rover'] = VehiclePose.from_xy_yaw(-1.0, -3.0 + 0.15 * k, 0.5 * math.pi,
                                                     speed=7.5)
        sim.step(poses, dt_of(k))
    sim.set_viewpoint(-5.0, -2.0, 0.5)
    for k in range(15):
        sim.step({}, dt_of(40 + k))
    sim.advance(1800.0)         # re-erection, taken by the tufts of billboard patches too
    for _ in range(3):
        sim.step({}, 0.02)


def observed(sim: Simulation) -> dict[str, np.ndarray]:
    """The state and the levels' arrays the two paths must agree on."""
    sim.snapshot()
    st, bb = sim.state, sim.lod.billboards
    out = {name: getattr(st, name).numpy().copy()
           for name in ('nodes', 'lodge', 'num', 'patch_flat', 'recovering')}
    out['damage'] = st.solver_cache.slow.damage.numpy().copy()
    for name in ('slope', 'tuft_dir', 'tuft_lodge', 'dir_switch', 'lodge_switch'):
        out[name] = getattr(bb, name).numpy().copy()
    levels = sim.patch_levels()
    out['simulated'] = levels.simulated.copy()
    out['springing'] = sim.lod.billboards.unsettled.copy()
    unsettled = st.unsettled_dev.numpy() != 0 if sim.solver.takes_resident else st.unsettled
    out['unsettled'] = np.asarray(unsettled).copy()
    out['map'] = sim.trampling_map().data.copy()
    return out


@pytest.mark.parametrize('lod,rover', [(LOD, False), (SMALL_RADIUS, False), (VIEWER, False),
                                       (LOD, True)],
                         ids=['near_vehicles', 'tufts_pressed', 'viewpoint_only', 'two_vehicles'])
def test_resident_lod_gives_the_host_steps_state_bit_for_bit(lod, rover):
    host, resident = make(lod, False, rover=rover), make(lod, True, rover=rover)
    for sim in (host, resident):
        drive(sim, rover)
    a, b = observed(host), observed(resident)
    assert a['num'].max() > 0 and a['patch_flat'].max() > 0.3        # the tank trampled
    assert (~a['simulated']).any() and a['simulated'].any()           # both levels in use
    for name in a:
        np.testing.assert_array_equal(b[name], a[name], err_msg=name)


def test_resident_lod_switches_levels_both_ways():
    """The drive of the comparison makes patches leave and enter blade level (else it tests
    no transfer): counted from the device's plans."""
    sim = make(LOD, True)
    left = entered = 0
    sim.set_viewpoint(-6.0, 0.0, 0.0)
    for k in range(40):
        if k == 20:
            sim.set_viewpoint(1.0, 1.0, math.pi)
        sim.step({'tank': VehiclePose.from_xy_yaw(-7.0 + 0.2 * k, 0.3, 0.0, speed=10.0)}, 0.02)
        counts = sim.lod._device.counts.numpy()
        left += int(counts[0])
        entered += int(counts[1])
    assert left > 0 and entered > 0


def test_resident_lod_on_a_lazy_field_matches_the_host_step():
    host, resident = make(LOD, False, 'lazy'), make(LOD, True, 'lazy')
    for sim in (host, resident):
        drive(sim)
    assert resident.residency == 'lazy'
    a, b = observed(host), observed(resident)
    for name in ('nodes', 'lodge', 'patch_flat', 'slope', 'simulated', 'map'):
        np.testing.assert_array_equal(b[name], a[name], err_msg=name)


@pytest.mark.parametrize('speed', [0.0, 2.0], ids=['standing', 'driving'])
def test_the_common_step_reads_nothing_back_for_the_levels(monkeypatch, speed):
    """Host reads (`wp.array.numpy`, a device sync on a GPU) of resident steps with levels of
    detail, the viewpoint fixed, the tank standing or driving (patches entering and leaving
    blade level around it, planned on the device): those of the same steps without levels of
    detail (the state guard's count of bad patches, `SolverTrample.repair`), no more."""
    def reads(sim: Simulation, steps: int) -> list[int]:
        calls = []
        real = wp.array.numpy

        def counted(self):
            calls.append(1)
            return real(self)

        def pose(k: int) -> VehiclePose:
            return VehiclePose.from_xy_yaw(-2.0 + speed * 0.02 * k, 0.3, 0.0, speed=speed)
        sim.step({'tank': pose(0)}, 0.02)       # the first step: recovery, first transfers
        if sim.lod is not None:
            firsts.append(sim.patch_levels().simulated)
        out = []
        monkeypatch.setattr(wp.array, 'numpy', counted)
        for k in range(1, steps + 1):
            calls.clear()
            sim.step({'tank': pose(k)}, 0.02)
            out.append(len(calls))
        monkeypatch.setattr(wp.array, 'numpy', real)
        return out

    firsts = []
    lod = make(LOD, True)
    with_lod = reads(lod, 12)
    first = firsts[0]
    plain = Simulation(FIELD, [VehicleSpec(scale=(0.5, 0.5, 0.5))], SolverConfig(precision=3),
                       device='cpu', threads=1)
    plain.solver = SolverTrample(plain.model, plain.solver_config, threads=1, resident=True)
    without = reads(plain, 12)
    assert max(without) <= 1                     # the state guard's count of bad patches
    assert with_lod == without
    assert lod.lod._device._bits is not None     # the levels ran on the device
    if speed:                                    # and changed there: the tank moved 0.48 m
        assert not np.array_equal(lod.patch_levels().simulated, first)


def test_relaunch_replays_with_the_changed_arguments_only():
    """`Relaunch` (the stage's recorded launches) against the sums computed here: a second
    call with a new list, a new scalar, a new output array and a new dimension uses them all;
    a -1 list slot is idle (`billboard.tuft_slopes`: slope[p] = sum of weight * direction over
    the patch's tufts)."""
    from grass_sim.core.lod_device import Relaunch
    from grass_sim.kernels.billboard import tuft_slopes

    rng = np.random.default_rng(3)
    dirs = rng.normal(size=(4, 3)).astype(np.float32)
    weight = np.float32([0.5, 0.25, 0.125, 2.0])
    w = wp.array(weight, dtype=wp.float32, device='cpu')
    d = wp.array(dirs, dtype=wp.vec3, device='cpu')
    first = wp.zeros(4, dtype=wp.vec3, device='cpu')
    launch = Relaunch('cpu')
    launch(tuft_slopes, 'slopes', 2,
           [wp.array([0, 1], dtype=wp.int32, device='cpu'), 2, w, d, first])
    want = (weight[:, None] * dirs).reshape(2, 2, 3).sum(axis=1)
    np.testing.assert_allclose(first.numpy()[:2], want, rtol=1e-6)
    second = wp.zeros(4, dtype=wp.vec3, device='cpu')
    launch(tuft_slopes, 'slopes', 3,
           [wp.array([3, -1, 1], dtype=wp.int32, device='cpu'), 1, w, d, second])
    got = second.numpy()
    np.testing.assert_allclose(got[[1, 3]], weight[[1, 3], None] * dirs[[1, 3]], rtol=1e-6)
    assert not got[[0, 2]].any()
    np.testing.assert_allclose(first.numpy()[:2], want, rtol=1e-6)    # left alone


def test_reset_on_the_resident_path_starts_the_levels_over():
    """After `reset` the device's levels start from the flags the host sets, every patch at
    blade level as in a fresh simulation: the first step then makes every patch it does not
    plan at blade level leave it, and none enter; the same drive gives the same state
    again."""
    sim = make(VIEWER, True)
    drive(sim)
    first = observed(sim)
    sim.reset()
    sim.set_viewpoint(-6.0, 0.0, 0.0)
    sim.step({}, 0.02)
    left, entered = sim.lod._device.counts.numpy()[:2]
    assert (left, entered) == ((~sim.patch_levels().simulated).sum(), 0)
    assert 0 < left < sim.model.patch_count
    sim.reset()
    drive(sim)
    again = observed(sim)
    for name in first:
        np.testing.assert_array_equal(again[name], first[name], err_msg=name)


@pytest.mark.parametrize('lod', [LOD, VIEWER], ids=['near_vehicles', 'viewpoint_only'])
def test_the_stages_launch_graphs_replay_the_direct_launches(monkeypatch, lod):
    """`LaunchBatch` captures the stage's launches into a graph per list of launches and
    replays it (CUDA's path, run here with Warp's CPU capture): the state and levels must be
    the direct launches' bit for bit, over a drive whose switches, viewpoint, clock and
    recovery and step length change from step to step (so a graph that froze a changing input
    fails)."""
    def dt_of(k: int) -> float:          # the billboards' spring factor changes with dt
        return 0.02 if k % 3 else 0.035

    direct = make(lod, True)
    drive(direct, dt_of=dt_of)
    captures = []
    real_init = lod_device.DeviceLevels.__init__

    def with_graphs(self, device):
        real_init(self, device)
        self._graphs = {}
        captures.append(self._graphs)

    monkeypatch.setattr(lod_device.DeviceLevels, '__init__', with_graphs)
    replayed = make(lod, True)
    replays = [0]
    real_launch = wp.capture_launch

    def counted(graph, *args, **kwargs):
        replays[0] += 1
        return real_launch(graph, *args, **kwargs)

    made = [0]
    real_capture = wp.ScopedCapture

    class CountedCapture(real_capture):
        def __enter__(self):
            made[0] += 1
            return super().__enter__()

    monkeypatch.setattr(wp, 'capture_launch', counted)
    monkeypatch.setattr(wp, 'ScopedCapture', CountedCapture)
    drive(replayed, dt_of=dt_of)
    # a few graphs (a list per plan's shape), replayed step after step: not one per step
    assert len(captures) == 1 and 0 < made[0] <= 8 < replays[0], (made[0], replays[0])
    a, b = observed(direct), observed(replayed)
    for name in a:
        np.testing.assert_array_equal(b[name], a[name], err_msg=name)
