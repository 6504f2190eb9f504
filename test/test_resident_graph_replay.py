"""What a CUDA graph does to the resident step, done on the CPU: the launches of the first step
of each graph key are recorded (kernels with their arguments as they were, memsets, copies) and
later steps replay the records instead of running `_resident_launches` again, as
`wp.capture_launch` replays a captured graph. Anything a step passes to its launches other than
through the arrays they read (the control array, lists and flags written on the device) is
frozen in a graph: a dt, a time, a count or an array made per step would be stale on every
replay, and a GPU would silently compute something else than the CPU.

The independent expectation is the resident step run directly (its launches made anew every
step, as the CPU runs it): over drives that change speed, turning rate, vehicles, levels of
detail, resident tiles and the slow model's clock, the replayed step must give its state bit for
bit. (`test_resident_capture` checks the other half: nothing made inside the launches.)
"""

from __future__ import annotations

import contextlib
import functools
import math

import numpy as np
import pytest
import warp as wp

from grass_sim import FieldConfig, LodConfig, Simulation, SolverConfig, VehiclePose, VehicleSpec
from grass_sim.solver import launching, resident_step
from grass_sim.solver.solver import SolverTrample

FIELD = FieldConfig(size=(8.0, 6.0), blades_per_cell=64, patches_per_cell=2)
LOD = LodConfig(blade_far=2.0, billboard_far=3.0, ground_near=5.0, ground_far=6.0,
                vehicle_radius=2.0)


@contextlib.contextmanager
def recording(ops: list):
    """Record every launch, memset and copy made in the block as a call that repeats it with
    the same arguments (kernel launches as `wp.Launch` commands, replayed unchanged)."""
    real_launch, real_cmd = wp.launch, wp.Launch.launch
    real_zero, real_fill, real_copy = wp.array.zero_, wp.array.fill_, wp.copy

    def launch(kernel, dim, inputs=(), *args, record_cmd=False, **kwargs):
        if record_cmd:          # a recorded launch: recorded when it is launched
            return real_launch(kernel, dim, inputs, *args, record_cmd=True, **kwargs)
        cmd = real_launch(kernel, dim, inputs, *args, record_cmd=True, **kwargs)
        ops.append(functools.partial(real_cmd, cmd))
        real_cmd(cmd)

    def cmd_launch(self, *args, **kwargs):
        ops.append(functools.partial(real_cmd, self))
        return real_cmd(self, *args, **kwargs)

    def zero(self):
        ops.append(functools.partial(real_zero, self))
        return real_zero(self)

    def fill(self, value):
        ops.append(functools.partial(real_fill, self, value))
        return real_fill(self, value)

    def copy(dest, src, *args, **kwargs):
        ops.append(functools.partial(real_copy, dest, src, *args, **kwargs))
        return real_copy(dest, src, *args, **kwargs)

    patches = [(wp, 'launch', launch), (wp.Launch, 'launch', cmd_launch),
               (wp.array, 'zero_', zero), (wp.array, 'fill_', fill), (wp, 'copy', copy)]
    with pytest.MonkeyPatch.context() as mp:
        for owner, name, value in patches:
            mp.setattr(owner, name, value)
        yield


def replayed_like_a_graph(monkeypatch) -> list[int]:
    """Make the resident step record its launches once per graph key (the key of
    `step_resident`, kept in the state's cache as graphs are) and replay them after; returns a
    list that counts the replays."""
    real = resident_step.ResidentStep._resident_launches
    replays = [0]

    def launches(self, state, generations, level=None, apart=False):
        cache = self.cache(state)
        key = ('replayed', self.config, generations, None if level is None else level.ptr,
               apart)
        ops = cache.graphs.get(key)
        if ops is None:
            ops = []
            with recording(ops):
                real(self, state, generations, level, apart)
            cache.graphs[key] = ops
            return
        replays[0] += 1
        for op in ops:
            op()

    monkeypatch.setattr(resident_step.ResidentStep, '_resident_launches', launches)
    # A CPU record of `RecordedLaunches` calls its kernel past `wp.Launch.launch` (its kept
    # argument struct), out of the recording's sight; a CUDA step never does, so here every
    # record launches through `wp.Launch.launch` as on CUDA.
    monkeypatch.setattr(launching, '_build_cpu_args_structs', None)
    return replays


def resident(sim: Simulation) -> Simulation:
    sim.solver = SolverTrample(sim.model, sim.solver_config, threads=1, resident=True)
    return sim


def observed(sim: Simulation) -> dict[str, np.ndarray]:
    state = sim.state
    out = {name: getattr(state, name).numpy().copy()
           for name in ('nodes', 'lodge', 'lodged', 'damage', 'contact_time', 'passes')}
    out['map'] = np.asarray(sim.trampling_map('field').data).copy()
    return out


def drive(sim: Simulation, rover: bool = False) -> None:
    """Speed and turning rate change (so do the generations, hence the graph keys), a second
    vehicle comes and goes, the grass settles, hours pass between two passes."""
    for k in range(36):
        speed = 2.0 + 0.25 * k
        poses = {'tank': VehiclePose.from_xy_yaw(-3.5 + 0.09 * k, 0.2 * math.sin(0.2 * k),
                                                 0.03 * k, speed=speed)}
        if rover and 10 <= k < 28:
            poses['rover'] = VehiclePose.from_xy_yaw(0.0, -2.5 + 0.12 * (k - 10),
                                                     0.5 * math.pi, speed=6.0)
        sim.step(poses, 0.02 if k % 3 else 0.035)
    for _ in range(6):
        sim.step({}, 0.02)
    sim.advance(3 * 3600.0)
    for k in range(12):
        sim.step({'tank': VehiclePose.from_xy_yaw(0.5 - 0.1 * k, 0.0, math.pi, speed=5.0)}, 0.02)


def make(lod: LodConfig | None = None, residency: str = 'all',
         rover: bool = False) -> Simulation:
    vehicles = [VehicleSpec(scale=(0.5, 0.5, 0.5))]
    if rover:
        vehicles.append(VehicleSpec('rover', scale=(0.5, 0.5, 0.5)))
    sim = Simulation(FIELD, vehicles, SolverConfig(), device='cpu', threads=1, lod=lod,
                     residency=residency)
    if lod is not None:
        sim.set_viewpoint(-3.0, 0.0, 0.0)
    return resident(sim)


@pytest.mark.parametrize('case', ['tank', 'tank+rover', 'lod', 'lazy'])
def test_graph_replays_give_the_direct_steps_state(monkeypatch, case):
    kwargs = {'tank': {}, 'tank+rover': {'rover': True}, 'lod': {'lod': LOD},
              'lazy': {'residency': 'lazy'}}[case]
    direct = make(**kwargs)
    drive(direct, rover=kwargs.get('rover', False))
    expected = observed(direct)
    replays = replayed_like_a_graph(monkeypatch)
    replayed = make(**kwargs)
    drive(replayed, rover=kwargs.get('rover', False))
    assert replays[0] > 30                  # most steps were replays, not recordings
    got = observed(replayed)
    for name, value in expected.items():
        np.testing.assert_array_equal(got[name], value, err_msg=name)


def test_a_frozen_argument_is_caught(monkeypatch):
    """The check itself: a step scalar passed as a launch argument instead of through the
    control array (here the propagation's attenuation scaled by the step's dt) is frozen by
    the replays, and the states part."""
    real_propagate = SolverTrample.propagate

    def propagate(self, state, patches, count, generations, gate=None, domain=None):
        dt = self._control_rows[-1, 0]              # the spring factor: changes with dt
        config = self.config
        self.config = config.replace(attenuation=config.attenuation * (1.0 + float(dt)))
        try:
            real_propagate(self, state, patches, count, generations, gate, domain)
        finally:
            self.config = config

    monkeypatch.setattr(SolverTrample, 'propagate', propagate)
    direct = make()
    drive(direct)
    replayed_like_a_graph(monkeypatch)
    replayed = make()
    drive(replayed)
    assert not np.array_equal(observed(replayed)['nodes'], observed(direct)['nodes'])
