"""Precision by size (`auto`, issue 13) and the built-in test vehicles (rover, tractor).

The terminal rule is checked against box sizes measured from the triangles with NumPy; the maps
at the default precision against the maps at `exact` on the same path (per cell within 10
points on >= 95 % of the cells that exact flattens, trampled area within 10 %).
"""

import math

import numpy as np
import pytest
import trimesh

from grass_sim import FieldConfig, Simulation, SolverConfig, VehiclePose, VehicleSpec
from grass_sim.config import AUTO_DEPTH, EXACT_DEPTH, parse_precision, precision_name
from grass_sim.core.culling import cull_cut, CULL_DEPTH, descent_terminal
from grass_sim.core.parameters import STATIC_PARAMS
from grass_sim.core.settings import solver_from_values
from grass_sim.errors import ParameterError
from grass_sim.kernels.collide import MAX_DESCENT_DEPTH
from grass_sim.vehicle import load_vehicle_mesh, ObbTree

BUILTINS = ('tank', 'rover', 'tractor')


@pytest.fixture(scope='module')
def trees():
    out = {}
    for name in BUILTINS:
        mesh = load_vehicle_mesh(f'builtin:{name}')
        out[name] = (mesh, ObbTree.build(mesh.vertices, mesh.faces, leaf_size=4))
    return out


def _largest_edges(tree: ObbTree, pad: float = 1e-4) -> np.ndarray:
    """Each node's largest box edge [m], measured from its own triangles along its axes."""
    out = np.zeros(tree.node_count)
    for n in range(tree.node_count):
        s, c = tree.tri_start[n], tree.tri_count[n]
        pts = tree.triangles[s:s + c].reshape(-1, 3).astype(np.float64)
        proj = pts @ tree.axes[n].astype(np.float64).T
        out[n] = (proj.max(0) - proj.min(0)).max() + 2.0 * pad
    return out


# -- the test vehicles ----------------------------------------------------------------------------

@pytest.mark.parametrize('name', BUILTINS)
def test_builtin_vehicles_are_watertight_and_only_wheels_reach_the_grass(trees, name):
    mesh, _ = trees[name]
    assert mesh.is_watertight
    assert mesh.bounds[0, 2] == pytest.approx(0.01, abs=1e-9)
    if name == 'tank':
        return
    (x0, y0, _), (x1, y1, _) = mesh.bounds
    if name == 'rover':
        assert (x1 - x0, y1 - y0) == pytest.approx((0.93, 0.6), abs=0.05)
    # Below the tallest blade (0.3 m) there are only wheels: every vertex there lies within a
    # wheel's circle (axle along y, bottom at z = 0.01 m); the rover's forks stay inside it.
    wheels = ([(0.3, 0.165)] if name == 'rover' else [(-1.2, 0.75), (1.2, 0.4)])
    v = np.asarray(mesh.vertices)
    low = v[v[:, 2] < 0.3]
    inside = np.zeros(len(low), dtype=bool)
    for ax, r in wheels:
        for sx in ((1.0, -1.0) if name == 'rover' else (1.0,)):
            inside |= np.hypot(low[:, 0] - sx * ax, low[:, 2] - (0.01 + r)) <= r + 1e-9
    assert inside.all()


# -- the terminal rule ----------------------------------------------------------------------------

@pytest.mark.parametrize('name', BUILTINS)
@pytest.mark.parametrize('size', [0.13, 0.3, 0.77])
def test_auto_terminal_nodes_are_leaves_or_boxes_no_larger_than_precision_size(trees, name, size):
    _, tree = trees[name]
    edges = _largest_edges(tree)
    near = np.abs(edges - size) < 1e-4           # float32 boxes: leave the boundary out
    expected = (tree.left < 0) | (edges <= size) | (tree.depth >= MAX_DESCENT_DEPTH)
    got = descent_terminal(tree, AUTO_DEPTH, size)
    assert np.array_equal(got[~near], expected[~near])
    # The nodes a descent stops at hold every triangle exactly once.
    stops = tree.frontier(got)
    counts = np.zeros(tree.triangle_count, dtype=int)
    for n in stops:
        counts[tree.tri_start[n]:tree.tri_start[n] + tree.tri_count[n]] += 1
    assert np.all(counts == 1)
    # The culling cut lies on or above them: each stop is inside a cut node's range.
    cut = cull_cut(tree, AUTO_DEPTH, size)
    assert np.all(tree.depth[cut] <= CULL_DEPTH)
    for n in stops:
        s = tree.tri_start[n]
        owner = cut[(tree.tri_start[cut] <= s) & (s < tree.tri_start[cut] + tree.tri_count[cut])]
        assert owner.size == 1 and tree.depth[owner[0]] <= tree.depth[n]


def test_numeric_precisions_keep_their_depth_rule(trees):
    _, tree = trees['tank']
    for depth in range(9):
        terminal = descent_terminal(tree, depth)
        assert np.array_equal(terminal, (tree.left < 0) | (tree.depth >= depth))
        assert np.array_equal(tree.frontier(terminal), tree.cut(depth))
    assert np.array_equal(tree.frontier(descent_terminal(tree, EXACT_DEPTH)), [0])


# -- parameters -----------------------------------------------------------------------------------

def test_auto_is_the_default_and_parses_everywhere():
    assert SolverConfig().precision == AUTO_DEPTH
    assert parse_precision('auto') == parse_precision(' AUTO ') == AUTO_DEPTH
    assert precision_name(AUTO_DEPTH) == 'auto'
    assert [precision_name(parse_precision(p)) for p in ('auto', '3', 3, 'exact')] == \
        ['auto', '3', '3', 'exact']
    values = {p.name: p.default for p in STATIC_PARAMS}
    assert values['precision'] == 'auto'
    assert solver_from_values(values).precision == AUTO_DEPTH
    values.update({'precision': 'auto', 'precision_size': 0.12})
    assert solver_from_values(values).precision_size == 0.12


@pytest.mark.parametrize('bad', [0.0, -0.1, math.nan, math.inf, 'big', True, 1000.0])
def test_a_bad_precision_size_is_a_one_line_parameter_error(bad):
    values = {p.name: p.default for p in STATIC_PARAMS}
    values['precision_size'] = bad
    with pytest.raises(ParameterError) as err:
        solver_from_values(values)
    assert 'precision_size' in str(err.value) and '\n' not in str(err.value)
    with pytest.raises(ParameterError):
        SolverConfig(precision_size=bad)


@pytest.mark.parametrize('bad', ['autoo', 9, -1, '3.5', None])
def test_a_bad_precision_is_refused(bad):
    with pytest.raises(ParameterError, match='precision must be "auto", 0..8 or "exact"'):
        parse_precision(bad)


# -- maps at the default precision against exact --------------------------------------------------

def _curve(radius: float, arc: float, speed: float, dt: float, x0: float, y0: float):
    """Poses (x, y, yaw) along a left-hand circular arc starting at (x0, y0) heading +x."""
    steps = int(arc / (speed * dt))
    out = []
    for k in range(steps + 1):
        a = k * speed * dt / radius
        out.append((x0 + radius * math.sin(a), y0 + radius * (1.0 - math.cos(a)), a))
    return out


def _drive(mesh: str, precision: int, field: FieldConfig, path, speed: float) -> tuple:
    sim = Simulation(field, [VehicleSpec('v', mesh)], SolverConfig(precision=precision),
                     device='cpu')
    for x, y, yaw in path:
        sim.step({'v': VehiclePose.from_xy_yaw(x, y, yaw, speed=speed)}, 0.02)
    grid = sim.trampling_map()
    return grid.data.astype(int), grid.trampled_area()


def _agreement(mesh: str, field: FieldConfig, path, speed: float) -> tuple[float, float, float]:
    """(share of exact's flattened cells within 10 points, area at auto, area at exact)."""
    auto, auto_area = _drive(mesh, SolverConfig().precision, field, path, speed)
    exact, exact_area = _drive(mesh, EXACT_DEPTH, field, path, speed)
    flattened = exact >= 10
    assert flattened.sum() >= 8                  # the path does flatten something
    return float((np.abs(auto - exact) <= 10)[flattened].mean()), auto_area, exact_area


def _rover_stl(tmp_path) -> str:
    path = tmp_path / 'rover.stl'
    load_vehicle_mesh('builtin:rover').export(str(path))
    assert trimesh.load(str(path)).is_watertight
    return str(path)


@pytest.mark.parametrize('vehicle', ['tank', 'rover', 'tractor', 'file'])
def test_the_default_precision_gives_the_exact_map(vehicle, tmp_path):
    if vehicle == 'tank':
        case = ('builtin:tank', FieldConfig(size=(6.0, 4.0), blades_per_cell=256),
                [(-4.5 + 0.1 * k, 0.0, 0.0) for k in range(30)], 5.0)
    elif vehicle == 'tractor':
        case = ('builtin:tractor', FieldConfig(size=(6.0, 4.0), blades_per_cell=256),
                [(-3.0 + 0.06 * k, 0.0, 0.0) for k in range(60)], 3.0)
    else:
        mesh = 'builtin:rover' if vehicle == 'rover' else _rover_stl(tmp_path)
        case = (mesh, FieldConfig(size=(3.0, 3.0), blades_per_cell=1024),
                _curve(1.5, 2.2, 1.5, 0.02, -1.0, -1.0), 1.5)
    share, auto_area, exact_area = _agreement(*case)
    assert share >= 0.95
    assert auto_area == pytest.approx(exact_area, rel=0.10)
