"""Host-step helpers: recorded launches replay like fresh ones; the contact-mask reuse."""

from __future__ import annotations

import numpy as np
import warp as wp

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehicleControl, VehiclePose
from grass_sim.core.culling import ContactCuller
from grass_sim.core.model import build_model
from grass_sim.core.simulation import Simulation
from grass_sim.solver.launching import RecordedLaunches


@wp.kernel
def _scaled_pick(ids: wp.array(dtype=wp.int32), scale: float, src: wp.array(dtype=wp.float32),
                 out: wp.array(dtype=wp.float32)):
    i = wp.tid()
    out[ids[i]] = scale * src[ids[i]]


def test_a_recorded_launch_replays_with_new_leading_arguments_and_dimension():
    src = wp.array(np.arange(10, dtype=np.float32) + 1.0, device='cpu')
    out = wp.zeros(10, dtype=wp.float32, device='cpu')
    launches = RecordedLaunches('cpu')
    lists = [wp.array(np.array(ids, dtype=np.int32), device='cpu')
             for ids in ([1, 2, 3], [7, 0], [4, 5, 6, 8, 9])]
    expect = np.zeros(10, np.float32)
    for k, ids in enumerate(lists):
        scale = 2.0 if k < 2 else 3.0            # leading arguments: replayed with new values
        launches.launch(_scaled_pick, 'slot', ids.shape[0], [ids, scale], [src, out])
        picked = ids.numpy()
        expect[picked] = scale * (picked + 1.0)
        assert np.array_equal(out.numpy(), expect)
    assert len(launches._recorded) == 1
    other = wp.zeros(10, dtype=wp.float32, device='cpu')   # another input: another record
    launches.launch(_scaled_pick, 'slot', 2, [lists[0], 5.0], [src, other])
    assert len(launches._recorded) == 2
    assert np.array_equal(other.numpy()[:4], [0.0, 10.0, 15.0, 0.0])   # dim 2: ids 1, 2 only
    assert np.array_equal(out.numpy(), expect)



def test_a_cpu_record_calls_its_kernel_with_the_kept_argument_struct(monkeypatch):
    """The record keeps the argument struct (`launching._direct`) and updates it with the
    leading arguments; dimensions changing back and forth and a list swapped in replay as fresh
    launches (`wp.launch`) do, and as records without the kept struct do."""
    import grass_sim.solver.launching as launching

    src = wp.array(np.arange(10, dtype=np.float32) * 0.5 + 1.0, device='cpu')
    runs = [([1, 2, 3, 4, 5], 3, 2.0), ([6, 7, 8], 2, 2.0), ([9, 0, 1, 2], 4, 4.0),
            ([9, 0, 1, 2], 2, 4.0), ([3, 4], 2, 0.5)]

    def replay(kept: bool) -> list[np.ndarray]:
        if not kept:
            monkeypatch.setattr(launching, '_build_cpu_args_structs', None)
        out = wp.zeros(10, dtype=wp.float32, device='cpu')
        launches = RecordedLaunches('cpu')
        lists = [wp.array(np.array(ids, dtype=np.int32), device='cpu') for ids, _, _ in runs]
        seen = []
        for ids, (_, dim, scale) in zip(lists, runs):
            launches.launch(_scaled_pick, 'slot', dim, [ids, scale], [src, out])
            seen.append(out.numpy().copy())
        (entry,) = launches._recorded.values()
        assert (entry[4] is not None) == kept
        return seen

    fresh_out = wp.zeros(10, dtype=wp.float32, device='cpu')
    fresh = []
    for ids, dim, scale in runs:
        wp.launch(_scaled_pick, dim=dim, inputs=[wp.array(np.array(ids, dtype=np.int32),
                                                          device='cpu'), scale, src, fresh_out],
                  device='cpu')
        fresh.append(fresh_out.numpy().copy())
    kept = replay(True)
    plain = replay(False)
    for a, b, c in zip(fresh, kept, plain):
        assert np.array_equal(a, b) and np.array_equal(a, c)
    assert not np.array_equal(fresh[-1], fresh[-2])       # each run changed something


def _control(x: float, yaw: float) -> VehicleControl:
    pose = VehiclePose.from_xy_yaw(x, 0.5, yaw, speed=2.0)
    return VehicleControl(0, pose.rotation(), np.asarray(pose.position, float),
                          np.asarray(pose.velocity, float))


def test_the_contact_mask_is_reused_only_for_the_same_pose_and_precision():
    model = build_model(FieldConfig(size=(8.0, 6.0), blades_per_cell=64), [VehicleSpec()], 'cpu')
    culler = ContactCuller(model)
    a, cells = culler.contact_mask(_control(-1.0, 0.3), 3)
    again, _ = culler.contact_mask(_control(-1.0, 0.3), 3)
    assert again is a and not a.flags.writeable and cells > 0
    moved, _ = culler.contact_mask(_control(1.5, 0.3), 3)
    fresh, _ = ContactCuller(model)._contact_mask(_control(1.5, 0.3), 3)
    assert moved is not a and np.array_equal(moved, fresh) and not np.array_equal(moved, a)
    coarse, _ = culler.contact_mask(_control(1.5, 0.3), 0)
    assert np.array_equal(coarse, ContactCuller(model)._contact_mask(_control(1.5, 0.3), 0)[0])
    assert coarse.sum() >= moved.sum()          # the root box's shadow holds every node's


def test_the_host_step_replays_its_recorded_launches_without_recording_new_ones():
    """The kernels' struct arguments (a vehicle's tree, a state's contact buffers) are built
    once, so a recorded launch keyed by them is replayed step after step, not recorded anew."""
    sim = Simulation(FieldConfig(size=(12.0, 12.0)), [VehicleSpec()], SolverConfig(precision=3),
                     device='cpu')
    recorded = sim.solver._sched.launches._recorded

    def drive(steps: range) -> None:
        for k in steps:
            sim.step({'tank': VehiclePose.from_xy_yaw(-4.0 + 0.1 * k, 0.0, 0.0, speed=5.0)},
                     0.02)

    drive(range(40))            # every share slot of the track's patch lists has been used
    contacts = sim.solver.cache(sim.state).contacts
    before = dict(recorded)
    drive(range(40, 60))
    assert sim.solver.cache(sim.state).contacts is contacts
    assert recorded.keys() == before.keys()
    assert all(recorded[k] is before[k] for k in before)
