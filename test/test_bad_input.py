"""Bad input: one clear error (or a skipped vehicle with a warning), never a crash or NaNs."""

from __future__ import annotations

import logging
import math
import re
import struct

import numpy as np
import pytest

from grass_sim.config import EXACT_DEPTH, FieldConfig, parse_precision, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
import grass_sim.core.model
from grass_sim.core.model import build_model, check_field_fits
from grass_sim.core.simulation import Simulation
from grass_sim.core.state import new_state
from grass_sim.errors import FieldTooLargeError, GrassSimError, MeshError, ParameterError
from grass_sim.vehicle import load_vehicle_mesh

SMALL = FieldConfig(size=(1.0, 1.0), blades_per_cell=16)

# -- meshes ---------------------------------------------------------------------------------------


def _binary_stl(path, triangles, claimed=None):
    data = bytearray(b'\0' * 80)
    data += struct.pack('<I', len(triangles) if claimed is None else claimed)
    for tri in triangles:
        data += struct.pack('<12fH', 0.0, 0.0, 1.0, *np.ravel(tri), 0)
    path.write_bytes(bytes(data))


def _bad_meshes(d):
    """name -> path of every kind of unusable mesh file."""
    rng = np.random.default_rng(5)
    files = {}
    files['missing'] = d / 'missing.stl'
    p = d / 'empty.stl'
    p.write_bytes(b'')
    files['empty stl'] = p
    p = d / 'empty.obj'
    p.write_text('')
    files['empty obj'] = p
    p = d / 'garbage.stl'
    p.write_bytes(rng.integers(0, 256, 300, dtype=np.uint8).tobytes())
    files['garbage stl'] = p
    p = d / 'truncated.stl'
    _binary_stl(p, [[(0, 0, 0), (1, 0, 0), (0, 1, 0)]], claimed=100)
    files['truncated binary stl'] = p
    p = d / 'notply.ply'
    p.write_text('this is not a mesh\n')
    files['text as ply'] = p
    p = d / 'dir.stl'
    p.mkdir()
    files['directory'] = p
    p = d / 'points.obj'
    p.write_text('v 0 0 0\nv 1 0 0\nv 0 1 0\n')
    files['no faces'] = p
    p = d / 'collinear.stl'
    _binary_stl(p, [[(0, 0, 0), (1, 1, 1), (2, 2, 2)], [(0, 0, 0), (0, 0, 0), (1, 0, 0)]])
    files['zero area stl'] = p
    p = d / 'flat.obj'
    p.write_text('v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 3 2\n')
    files['zero area obj'] = p
    p = d / 'nan.obj'
    p.write_text('v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n')
    files['nan vertex'] = p
    p = d / 'inf.obj'
    p.write_text('v 0 0 0\nv 1 0 0\nv 0 inf 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n')
    files['inf vertex'] = p
    p = d / 'badindex.obj'
    p.write_text('v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n')
    files['face index out of range'] = p
    return files


@pytest.fixture(scope='module')
def bad_meshes(tmp_path_factory):
    return _bad_meshes(tmp_path_factory.mktemp('meshes'))


BAD_KINDS = ['missing', 'empty stl', 'empty obj', 'garbage stl', 'truncated binary stl',
             'text as ply', 'directory', 'no faces', 'zero area stl', 'zero area obj',
             'nan vertex', 'inf vertex', 'face index out of range']


def _one_line_naming(exc, path):
    msg = str(exc)
    assert '\n' not in msg and '\r' not in msg, msg
    assert str(path) in msg, msg
    assert len(msg) < 400


@pytest.mark.parametrize('kind', BAD_KINDS)
def test_bad_mesh_file_gives_one_line_mesh_error_naming_it(bad_meshes, kind):
    path = bad_meshes[kind]
    with pytest.raises(MeshError) as info:
        load_vehicle_mesh(str(path))
    _one_line_naming(info.value, path)
    assert isinstance(info.value, GrassSimError)
    # The same error comes out of the simulation's constructor.
    with pytest.raises(MeshError) as info:
        Simulation(SMALL, [VehicleSpec(name='v', mesh=str(path))], device='cpu')
    _one_line_naming(info.value, path)


def test_bad_mesh_specific_reasons(bad_meshes):
    def reason(kind):
        with pytest.raises(MeshError) as info:
            load_vehicle_mesh(str(bad_meshes[kind]))
        return str(info.value).lower()
    assert 'not found' in reason('missing')
    assert 'no triangles' in reason('empty stl')
    assert 'area' in reason('zero area stl') and 'area' in reason('zero area obj')
    assert 'non-finite' in reason('nan vertex') and 'non-finite' in reason('inf vertex')


def test_zero_scale_is_a_mesh_error():
    with pytest.raises(MeshError) as info:
        Simulation(SMALL, [VehicleSpec(name='v', scale=(1.0, 0.0, 1.0))], device='cpu')
    assert 'builtin:tank' in str(info.value) and 'scale' in str(info.value)


# -- poses ----------------------------------------------------------------------------------------

WIDE = FieldConfig(size=(6.0, 8.0), blades_per_cell=256)
GOOD_Y, BAD_Y = -2.3, 2.3          # two tanks side by side on the 8 m wide field
NAN, INF = float('nan'), float('inf')
BAD_POSES = {
    'nan position': VehiclePose((0.0, NAN, 0.0), velocity=(5.0, 0.0, 0.0)),
    'inf position': VehiclePose((INF, BAD_Y, 0.0), velocity=(5.0, 0.0, 0.0)),
    'nan orientation': VehiclePose((0.0, BAD_Y, 0.0), (0.0, 0.0, NAN, 1.0), (5.0, 0.0, 0.0)),
    'zero quaternion': VehiclePose((0.0, BAD_Y, 0.0), (0.0, 0.0, 0.0, 0.0), (5.0, 0.0, 0.0)),
    'nan velocity': VehiclePose((0.0, BAD_Y, 0.0), velocity=(NAN, 0.0, 0.0)),
    'inf velocity': VehiclePose((0.0, BAD_Y, 0.0), velocity=(5.0, -INF, 0.0)),
}


@pytest.fixture(scope='module')
def two_tanks():
    return Simulation(WIDE, [VehicleSpec(name='good'), VehicleSpec(name='bad')],
                      SolverConfig(precision=3), device='cpu', threads=1)


def _arrays(sim):
    s = sim.state
    return {k: getattr(s, k).numpy().copy() for k in
            ('nodes', 'lodge', 'force', 'gen', 'num', 'normal', 'hit_vehicle', 'travel_dir',
             'patch_flat')}


@pytest.mark.parametrize('kind', list(BAD_POSES))
def test_bad_pose_skips_that_vehicle_with_a_warning(two_tanks, kind, caplog):
    sim = two_tanks
    sim.reset()
    before = _arrays(sim)
    # Alone, the bad vehicle changes nothing at all.
    with caplog.at_level(logging.WARNING, logger='grass_sim'):
        report = sim.step({'bad': BAD_POSES[kind]}, 0.05)
    assert [name for name, _ in report.skipped] == ['bad']
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and 'bad' in warnings[0].getMessage()
    after = _arrays(sim)
    for key in before:
        assert np.array_equal(before[key], after[key], equal_nan=True), key
    # With the good one: it still steps; the bad one's side of the field is untouched.
    caplog.clear()
    good = VehiclePose.from_xy_yaw(-1.0, GOOD_Y, 0.0, speed=5.0)
    with caplog.at_level(logging.WARNING, logger='grass_sim'):
        report = sim.step({'good': good, 'bad': BAD_POSES[kind]}, 0.05)
    assert [name for name, _ in report.skipped] == ['bad']
    assert sum('bad' in r.getMessage() for r in caplog.records) == 1
    after = _arrays(sim)
    y = sim.model.host_root[:, 1]
    far_side = y > 0.6                 # beyond the good tank's reach (its box ends at -0.51)
    near_good = y < -0.6
    patch_y = sim.model.layout.patch_centers()[:, 1]
    for key, value in after.items():
        if key == 'patch_flat':
            assert np.array_equal(before[key][patch_y > 0.6], value[patch_y > 0.6])
        elif key == 'nodes':
            assert np.array_equal(before[key][:, far_side], value[:, far_side]), key
        else:
            assert np.array_equal(before[key][far_side], value[far_side]), key
    assert (after['num'][near_good] > 0).sum() > 200
    assert np.abs(after['nodes'][:, near_good] - before['nodes'][:, near_good]).max() > 1e-3
    assert np.all(np.isfinite(after['nodes']))


def test_bad_pose_does_not_poison_the_velocity_estimate(two_tanks):
    sim = two_tanks
    sim.reset()
    poses = [VehiclePose((-4.0 + 0.25 * i, BAD_Y, 0.0)) for i in range(12)]   # no velocity
    for i, pose in enumerate(poses):
        if i == 5:
            sim.step({'bad': VehiclePose((NAN, BAD_Y, 0.0))}, 0.05)
        sim.step({'bad': pose}, 0.05)
    arrays = _arrays(sim)
    for key, value in arrays.items():
        assert np.all(np.isfinite(value)), key
    assert (arrays['num'] > 0).sum() > 100, 'the vehicle still tramples with derived velocity'


@pytest.fixture(scope='module')
def box_sim(tmp_path_factory):
    """A 4 m x 3 m x 1 m box 10 cm above the ground: at depth 0 every blade under it gets
    the bottom face's normal (0, 0, -1), so its eq. 7 force is (0, 0, -|V|)."""
    import trimesh
    box = trimesh.creation.box(extents=(4.0, 3.0, 1.0))
    box.apply_translation((0.0, 0.0, 0.6))
    path = tmp_path_factory.mktemp('box') / 'box.stl'
    box.export(path)
    sim = Simulation(FieldConfig(size=(6.0, 4.0), blades_per_cell=64),
                     [VehicleSpec(name='box', mesh=str(path))], SolverConfig(precision=0),
                     device='cpu', threads=1)
    # The blades under the box stand inside it: with the penetration pass on, the first
    # pushing step lays them under the box, out of its reach (test_penetration.py tests that);
    # here they must stay under its bottom face, step after step.
    sim.solver.press_out = False
    # One solver step per call, as the tests' 50 ms steps are written (derived velocities
    # per call); the fixed steps of `Simulation.time_step` are tested in test_dt_independence.
    sim.time_step = 0.05
    return sim


def _speed_under_box(sim):
    root = sim.model.host_root
    inner = (np.abs(root[:, 0] - sim.vehicle_pose('box').position[0]) < 1.0) \
        & (np.abs(root[:, 1]) < 0.8) & (sim.model.rest_tip_z.numpy() > 0.12)
    f = sim.state.force.numpy()[inner]
    assert inner.sum() > 50 and np.allclose(f[:, :2], 0.0, atol=1e-6)
    return -f[:, 2]


def test_velocity_derived_from_poses_sets_the_force(box_sim):
    sim = box_sim
    sim.reset()
    for i in range(3):                       # 5 cm per 50 ms step: 1 m/s
        sim.step({'box': VehiclePose((0.05 * i, 0.0, 0.0))}, 0.05)
    assert np.allclose(_speed_under_box(sim), 1.0, rtol=1e-4)


def test_skipped_step_still_counts_for_the_derived_velocity(box_sim, caplog):
    sim = box_sim
    sim.reset()
    for i in range(3):
        sim.step({'box': VehiclePose((0.05 * i, 0.0, 0.0))}, 0.05)
    sim.step({'box': VehiclePose((NAN, 0.0, 0.0))}, 0.05)          # skipped, 50 ms pass
    sim.step({'box': VehiclePose((0.15, 0.0, 0.0))}, 0.05)         # 5 cm in 100 ms
    assert np.allclose(_speed_under_box(sim), 0.5, rtol=1e-4)


def test_unknown_vehicle_name_is_skipped(two_tanks):
    sim = two_tanks
    sim.reset()
    before = _arrays(sim)
    report = sim.step({'nobody': VehiclePose((0.0, 0.0, 0.0), velocity=(1.0, 0.0, 0.0))}, 0.05)
    assert [name for name, _ in report.skipped] == ['nobody']
    for key, value in _arrays(sim).items():
        assert np.array_equal(before[key], value), key


# -- field size -----------------------------------------------------------------------------------

HUGE = FieldConfig(size=(100_000.0, 100_000.0))           # 1e13 blades


@pytest.fixture
def no_planting(monkeypatch):
    """Make planting (and so any allocation of blade arrays) fail loudly: a refusal for size
    must come before it."""
    def plant(*_args, **_kwargs):
        raise AssertionError('must refuse before allocating or planting')

    monkeypatch.setattr(grass_sim.core.model, 'plant_tile', plant)


def _check_too_large(exc_info):
    msg = str(exc_info.value)
    assert '\n' not in msg and isinstance(exc_info.value, MemoryError)
    m = re.search(r'([\d,]+) bytes', msg)
    assert m, msg
    need = int(m.group(1).replace(',', ''))
    # At the very least every blade's vertices: (segments + 1) float32 xyz each.
    assert need >= HUGE.blade_count * (HUGE.segments + 1) * 12


def test_field_too_large_is_refused_by_the_model_with_the_bytes(no_planting):
    with pytest.raises(FieldTooLargeError) as info:
        build_model(HUGE, [VehicleSpec()], 'cpu')
    _check_too_large(info)
    with pytest.raises(FieldTooLargeError):
        check_field_fits(HUGE, 'cpu')
    assert check_field_fits(SMALL, 'cpu') > 0


def test_field_too_large_is_refused_by_the_simulation_with_the_bytes(no_planting):
    with pytest.raises(FieldTooLargeError) as info:
        Simulation(HUGE, [VehicleSpec()], device='cpu')
    _check_too_large(info)


def test_the_planting_guard_would_catch_a_late_refusal(no_planting):
    """The fixture above is not blind: a field that fits reaches planting and trips it."""
    with pytest.raises(AssertionError, match='before allocating'):
        build_model(SMALL, [VehicleSpec()], 'cpu')


# -- parameters -----------------------------------------------------------------------------------

@pytest.mark.parametrize('kwargs, name', [
    ({'size': (0.0, 4.0)}, 'size'), ({'size': (6.0, -1.0)}, 'size'),
    ({'size': (NAN, 4.0)}, 'size'), ({'size': (INF, 4.0)}, 'size'),
    ({'cell_size': 0.0}, 'cell_size'), ({'cell_size': -1.0}, 'cell_size'),
    ({'patches_per_cell': 0}, 'patches_per_cell'),
    ({'blades_per_cell': 1000}, 'blades_per_cell'), ({'blades_per_cell': 36}, 'blades_per_cell'),
    ({'blades_per_cell': 0}, 'blades_per_cell'),
    ({'segments': 0}, 'segments'), ({'segments': -3}, 'segments'),
    ({'seed': -1}, 'seed'),
    ({'height_range': (0.0, 0.3)}, 'height_range'), ({'height_range': (0.3, 0.1)}, 'height_range'),
    ({'lean_max': 2.0}, 'lean_max'), ({'center': (NAN, 0.0)}, 'center'),
])
def test_bad_field_parameter_names_it(kwargs, name):
    with pytest.raises(ParameterError) as info:
        FieldConfig(**kwargs)
    assert name in str(info.value) and '\n' not in str(info.value)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize('kwargs, name', [
    ({'attenuation': -0.1}, 'att'), ({'attenuation': 1.5}, 'att'), ({'attenuation': NAN}, 'att'),
    ({'precision': 9}, 'precision'), ({'precision': -1}, 'precision'),
    ({'precision': 'fine'}, 'precision'), ({'precision': 3.5}, 'precision'),
    ({'life_threshold': -1.0}, 'life_threshold'), ({'max_generations': -1}, 'max_generations'),
    ({'spring_tau': 0.0}, 'spring_tau'), ({'plasticity': 1.5}, 'plasticity'),
    ({'bend_gain': 0.0}, 'bend_gain'), ({'ground_clearance': -0.01}, 'ground_clearance'),
])
def test_bad_solver_parameter_names_it(kwargs, name):
    with pytest.raises(ParameterError) as info:
        SolverConfig(**kwargs)
    assert name in str(info.value) and '\n' not in str(info.value)


@pytest.mark.parametrize('value', ['fine', 9, -1, '', 'EXACTLY', 3.5, None])
def test_unknown_precision_names_it(value):
    with pytest.raises(ParameterError) as info:
        parse_precision(value)
    assert 'precision' in str(info.value)


def test_known_precisions_parse():
    assert parse_precision('exact') == EXACT_DEPTH == parse_precision(' Exact ')
    assert [parse_precision(d) for d in range(9)] == list(range(9))
    assert parse_precision('3') == 3


def test_bad_state_assignment_names_it_and_keeps_the_state(two_tanks):
    sim = two_tanks
    sim.reset()
    sim.step({'good': VehiclePose.from_xy_yaw(-1.0, GOOD_Y, 0.0, speed=5.0)}, 0.05)
    before = _arrays(sim)
    other = Simulation(FieldConfig(size=(2.0, 2.0), blades_per_cell=64), device='cpu')
    for bad in (None, 'state', other.state):
        with pytest.raises(ParameterError) as info:
            sim.state = bad
        assert 'GrassState' in str(info.value) and '\n' not in str(info.value)
    for key, value in _arrays(sim).items():
        assert np.array_equal(before[key], value), key
    copy = new_state(sim.model)
    copy.nodes.assign(sim.state.nodes.numpy())
    sim.state = copy                                      # a state of this field is taken
    assert sim.state is copy


@pytest.mark.parametrize('dt', [0.0, -0.05, NAN, INF, -INF])
def test_bad_dt_names_it_and_changes_nothing(two_tanks, dt):
    sim = two_tanks
    sim.reset()
    before = _arrays(sim)
    with pytest.raises(ParameterError) as info:
        sim.step({'good': VehiclePose.from_xy_yaw(-1.0, GOOD_Y, 0.0, speed=5.0)}, dt)
    assert 'dt' in str(info.value)
    assert sim.time == 0.0
    for key, value in _arrays(sim).items():
        assert np.array_equal(before[key], value), key


@pytest.mark.parametrize('kwargs, name', [
    ({'map_resolution': 0.0}, 'resolution'), ({'map_resolution': -0.25}, 'resolution'),
    ({'map_resolution': NAN}, 'resolution'), ({'device': 'tpu'}, 'device'),
])
def test_bad_simulation_arguments_name_them(kwargs, name):
    kwargs = {'device': 'cpu', **kwargs}
    with pytest.raises(ParameterError) as info:
        Simulation(SMALL, [VehicleSpec()], **kwargs)
    assert name in str(info.value)


def test_duplicate_vehicle_names_are_refused():
    with pytest.raises(ParameterError) as info:
        Simulation(SMALL, [VehicleSpec(name='t'), VehicleSpec(name='t')], device='cpu')
    assert 't' in str(info.value)


def test_set_solver_config_rejects_other_types(two_tanks):
    with pytest.raises(ParameterError):
        two_tanks.set_solver_config({'precision': 3})
    assert math.isfinite(two_tanks.solver_config.attenuation)
