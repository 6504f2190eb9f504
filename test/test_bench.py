"""`grass-sim bench` on a machine without ROS, and the dense baseline it compares against.

Only what the benchmark reports is checked here (names, skips, counts), never a time.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from grass_sim.bench import registry as bench
from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.simulation import Simulation
from grass_sim.errors import ParameterError

REPO = Path(__file__).resolve().parents[1]
NO_ROS = "import sys; sys.modules['rclpy'] = None\n"
"""Prelude that makes `import rclpy` fail, as on a machine without ROS (the GPU machine)."""


def test_rclpy_scenarios_are_skipped_with_a_reason_when_rclpy_does_not_import(monkeypatch):
    monkeypatch.setitem(sys.modules, 'rclpy', None)
    notes: list[str] = []
    result = bench.run(['markers', 'obb_tree', 'pose_to_map'], 'cpu', quick=True,
                       note=notes.append)
    assert [row['name'] for row in result['scenarios']] == ['obb_tree_build_tank']
    assert [s['name'] for s in result['skipped']] == ['markers', 'pose_to_map']
    assert all('rclpy' in s['reason'] for s in result['skipped'])
    assert len(notes) == 2 and all('\n' not in n and 'skipping' in n for n in notes)
    row = result['scenarios'][0]
    assert row['steps'] == 3 and row['triangles'] > 1000 and row['nodes'] >= row['triangles'] // 4


def test_node_load_is_registered_and_skipped_with_a_reason_without_rclpy(monkeypatch):
    monkeypatch.setitem(sys.modules, 'rclpy', None)
    result = bench.run(['node_load'], 'cpu', quick=True, note=lambda line: None)
    assert 'node_load' in bench.SCENARIOS and result['scenarios'] == []
    assert [s['name'] for s in result['skipped']] == ['node_load']
    assert 'rclpy' in result['skipped'][0]['reason']


def test_nothing_is_skipped_where_rclpy_imports():
    pytest.importorskip('rclpy')
    assert bench.missing_module('markers') is None and bench.missing_module('default') is None
    assert bench.missing_module('node_load') is None


def test_bench_command_without_rclpy_reports_the_skips_in_its_json():
    code = NO_ROS + ("from grass_sim.apps.cli import main\n"
                     "sys.exit(main(['bench', '--quick', '--json', '--scenario', 'obb_tree',"
                     " '--scenario', 'markers']))\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          env=env, cwd=REPO, timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert [s['name'] for s in result['skipped']] == ['markers']
    assert [r['name'] for r in result['scenarios']] == ['obb_tree_build_tank']
    assert 'grass-sim bench: skipping markers: needs rclpy' in done.stderr
    assert 'Traceback' not in done.stderr
    # Progress on stderr (the JSON on stdout stays one object): the scenario that ran, as it
    # started and as it ended, numbered among the two asked for; none for the skipped one.
    progress = [line for line in done.stderr.splitlines() if line.startswith('grass-sim bench: [')]
    assert progress[0] == 'grass-sim bench: [1/2] obb_tree ...'
    assert progress[1].startswith('grass-sim bench: [1/2] obb_tree done in ')
    assert progress[1].endswith(' s') and len(progress) == 2


def test_unknown_scenario_is_a_clear_error():
    with pytest.raises(ParameterError, match="unknown scenario 'nope'"):
        bench.run(['nope'], 'cpu', quick=True)


def test_dense_baseline_tests_every_blade_and_agrees_with_the_culled_step():
    """The dense baseline (cull off) lists every blade for collision each step and ends in the
    state of the culled step: culling skips only blades that cannot be touched."""
    field = FieldConfig(size=(4.0, 4.0), blades_per_cell=256)
    sims = {cull: Simulation(field, [VehicleSpec(scale=(0.4, 0.4, 0.4))],
                             SolverConfig(precision=3), device='cpu', cull=cull)
            for cull in (True, False)}
    for k in range(40):
        pose = VehiclePose.from_xy_yaw(-3.0 + 0.1 * k, 0.3, 0.2, speed=5.0)
        for sim in sims.values():
            sim.step({sim.vehicle_names[0]: pose}, 0.02)
        dense = sims[False].solver.last_stats
        assert dense.contact_blades == field.blade_count
        assert sims[True].solver.last_stats.contact_blades < field.blade_count
    culled, dense = (sims[c].state for c in (True, False))
    moved = np.abs(culled.nodes.numpy() - new_rest(sims[True])).max()
    assert moved > 0.05                                  # the drive did trample something
    np.testing.assert_array_equal(culled.nodes.numpy(), dense.nodes.numpy())


def new_rest(sim: Simulation) -> np.ndarray:
    """The rest pose of a simulation's blades (a fresh state's nodes)."""
    from grass_sim.core.state import new_state

    return new_state(sim.model).nodes.numpy()
