# SPDX-License-Identifier: Apache-2.0
"""Grass that remembers, outputs (issue 14): `/grass_sim/damage_map` and
`/grass_sim/track_age_map`, `recovery.time_scale`, `grass-sim replay --recover-for
--snapshots`, and recovery continuing identically through a recording and its replay.

Expectations are independent of the code under test: the quantised age is floor(hours)
clipped to 0..100 (worked by hand), regridding is checked against a per-cell loop over cell
centres, a track's age after a warp of T is T (whole hours) since nothing touched it since,
and a replay of a recording must give bit-identical maps in the same process. Small fields
(12 m x 12 m, 256 blades per cell, CPU).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from bag_support import read_mcap
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import OccupancyGrid
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from ros_support import ros_context, spin_for, spin_until
from rosgraph_msgs.msg import Clock

from grass_sim.apps import cli
from grass_sim.apps.replay import replay_bag
from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.parameters import all_params
from grass_sim.core.settings import settings_from_values
from grass_sim.core.simulation import Simulation
from grass_sim.core.slow_time import parse_duration, scaled_step, snapshot_times
from grass_sim.core.trampling_map import (
    quantise_track_age,
    regrid,
    slow_maps_on,
    TrackAgeMap,
    TramplingMap,
)
from grass_sim.errors import ParameterError
from grass_sim.ros.node import GrassSimNode, MAP_QOS

REPO = Path(__file__).resolve().parents[1]
STRAIGHT = REPO / 'bags' / 'straight_tank.mcap'
HOUR = 3600.0
DOMAIN_ID = 151 + os.getpid() % 49
SMALL = """\
grass_sim:
  ros__parameters:
    field.size: [12.0, 12.0]
    field.blades_per_cell: 256
"""


@pytest.fixture
def small(tmp_path) -> Path:
    path = tmp_path / 'small.yaml'
    path.write_text(SMALL)
    return path


# ---- quantisation, grids, durations (no simulation) ---------------------------------------


def test_track_age_quantisation_is_whole_hours_clipped_to_100():
    hours = np.array([-1.0, 0.0, 0.2, 0.99, 1.0, 47.9, 99.99, 100.0, 250.0, np.nan, np.inf])
    assert quantise_track_age(hours).tolist() == [-1, 0, 0, 0, 1, 47, 99, 100, 100, -1, -1]
    assert quantise_track_age(hours).dtype == np.int8


def _by_centres(values: np.ndarray, origin, res: float, like: TramplingMap, how) -> np.ndarray:
    """Brute force: each cell of `like` takes how() of the finite source cells whose centre
    lies inside it (NaN where none)."""
    ys, xs = np.mgrid[0:values.shape[0], 0:values.shape[1]]
    cx, cy = origin[0] + (xs + 0.5) * res, origin[1] + (ys + 0.5) * res
    out = np.full((like.height, like.width), np.nan)
    for r in range(like.height):
        for c in range(like.width):
            x0 = like.origin[0] + c * like.resolution
            y0 = like.origin[1] + r * like.resolution
            inside = ((cx > x0) & (cx < x0 + like.resolution) & (cy > y0)
                      & (cy < y0 + like.resolution) & np.isfinite(values))
            if inside.any():
                out[r, c] = how(values[inside])
    return out


@pytest.mark.parametrize('factor,col0,row0,w,h', [(1, 2, 3, 5, 4), (2, 1, 0, 4, 3),
                                                  (4, -1, -2, 3, 3), (1, -3, 5, 12, 6)])
def test_regrid_matches_a_per_cell_loop(factor, col0, row0, w, h):
    rng = np.random.default_rng(factor * 100 + col0)
    values = rng.uniform(0.0, 90.0, (8, 10))
    values[rng.random(values.shape) < 0.2] = np.nan
    origin, res = (-1.25, 2.0), 0.25
    like = TramplingMap(np.zeros((h, w), np.int8), (origin[0] + col0 * res,
                                                    origin[1] + row0 * res), res * factor)
    for how, name in ((np.max, 'max'), (np.min, 'min')):
        want = _by_centres(values, origin, res, like, how)
        got = regrid(values, origin, res, like, name)
        assert np.array_equal(np.isnan(got), np.isnan(want))
        assert np.array_equal(got[~np.isnan(got)], want[~np.isnan(want)])


def test_slow_maps_on_a_coarse_grid_take_max_damage_and_the_freshest_age():
    damage = TramplingMap(np.array([[0, 10, -1, -1], [30, 5, -1, -1]], np.int8), (0.0, 0.0), 1.0)
    age = TrackAgeMap(np.array([[-1.0, 7.5, -1.0, -1.0], [3.2, 120.0, -1.0, -1.0]], np.float32),
                      (0.0, 0.0), 1.0)
    like = TramplingMap(np.zeros((1, 2), np.int8), (0.0, 0.0), 2.0, version=7)
    d, a = slow_maps_on(like, damage, age)
    assert d.data.tolist() == [[30, -1]] and a.data.tolist() == [[3, -1]]
    assert (d.origin, d.resolution, d.version) == ((0.0, 0.0), 2.0, 7)


def test_durations_and_snapshots():
    assert [parse_duration(t) for t in ('30min', '1h', '48h', '2d', '90s', '3600', 7.5,
                                        '1.5h')] == [1800, 3600, 172800, 172800, 90, 3600,
                                                     7.5, 5400]
    assert snapshot_times('48h', '1h,12h,48h') == [(HOUR, '1h'), (12 * HOUR, '12h'),
                                                   (48 * HOUR, '48h')]
    assert snapshot_times(None, '12h,1h') == [(HOUR, '1h'), (12 * HOUR, '12h')]
    assert snapshot_times('2d') == [(48 * HOUR, '2d')]
    assert snapshot_times() == []
    for recover, snaps, needle in (('48h', '1h,72h', 'beyond --recover-for'),
                                   ('a week', None, '--recover-for'), ('1y', None, 'units'),
                                   (None, '1h,,2h', 'empty'), ('0', None, '> 0'),
                                   (None, '0s', '> 0'), ('-1h', None, '--recover-for')):
        with pytest.raises(ParameterError, match=needle) as err:
            snapshot_times(recover, snaps)
        assert '\n' not in str(err.value)


def test_time_scale_parameter_is_shared_and_validated():
    values = {p.name: p.default for p in all_params(['tank'])}
    assert settings_from_values(values).time_scale == 1.0
    assert settings_from_values({**values, 'recovery.time_scale': 600.0}).time_scale == 600.0
    for bad in (0.0, -1.0, float('nan'), float('inf'), 'fast', True):
        with pytest.raises(ParameterError, match=r'recovery\.time_scale must be a finite '
                                                 r'number > 0') as err:
            settings_from_values({**values, 'recovery.time_scale': bad})
        assert '\n' not in str(err.value)


def test_scaled_step_lets_dt_times_the_scale_pass_only_while_idle():
    sim = Simulation(FieldConfig(size=(2.0, 2.0), blades_per_cell=64), [VehicleSpec()],
                     SolverConfig(), device='cpu')
    far = {'tank': VehiclePose.from_xy_yaw(-40.0, 0.0, 0.0)}
    for scale, idle, want in ((3600.0, True, 72.0), (3600.0, False, 0.02), (0.5, True, 0.01),
                              (1.0, True, 0.02)):
        t0 = sim.time
        scaled_step(sim, far, 0.02, scale, idle)
        assert sim.time - t0 == pytest.approx(want, rel=1e-9), (scale, idle)


# ---- grass-sim replay: the maps, the panels, the snapshots ---------------------------------


def _grids(decoded, topic: str) -> list[tuple[int, np.ndarray, object]]:
    return [(m.log_time, np.asarray(msg.data, np.int8).reshape(msg.info.height,
                                                               msg.info.width), msg)
            for _, c, m, msg in decoded if c.topic == topic]


def test_replay_writes_the_slow_maps_and_the_snapshots(small, tmp_path, capsys):
    out, png = tmp_path / 'out.mcap', tmp_path / 'map.png'
    code = cli.main(['replay', str(STRAIGHT), '--params', str(small), '--out', str(out),
                     '--png', str(png), '--json', '--recover-for', '48h',
                     '--snapshots', '1h,12h'])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads(captured.out)
    assert [s['label'] for s in summary['snapshots']] == ['1h', '12h', '48h']
    assert summary['recovered_for_s'] == 48 * HOUR
    for snap in summary['snapshots']:
        assert Path(snap['png']).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert Path(summary['panels_png']) == tmp_path / 'map_panels.png'
    assert (tmp_path / 'map_12h.png').is_file() and (tmp_path / 'map_48h.png').is_file()
    decoded = read_mcap(out)[3]
    maps = _grids(decoded, '/grass_sim/trampling_map')
    damage = _grids(decoded, '/grass_sim/damage_map')
    age = _grids(decoded, '/grass_sim/track_age_map')
    assert len(maps) == len(damage) == len(age) == summary['maps_written'] == 11 + 3
    assert summary['slow_maps_written'] == 14
    end = int(STRAIGHT_END_NS(decoded))
    assert [t for t, _, _ in age[-3:]] == [end + int(h * HOUR * 1e9) for h in (1, 12, 48)]
    for (t1, m, mm), (t2, d, dm), (t3, a, am) in zip(maps, damage, age):
        assert t1 == t2 == t3
        for msg in (dm, am):       # same grid and frame as the trampling map
            assert (msg.info.width, msg.info.height, msg.info.resolution) == (
                mm.info.width, mm.info.height, mm.info.resolution)
            assert msg.info.origin.position.x == mm.info.origin.position.x
            assert msg.info.origin.position.y == mm.info.origin.position.y
            assert msg.header.frame_id == mm.header.frame_id == 'map'
            assert len(msg.data) == msg.info.width * msg.info.height
        assert ((d >= 0) == (m >= 0)).all() and d.max() <= 100 and a.max() <= 100
    # Nothing touches the grass after the bag: the track's age is the warp (+ <= 5 s), in
    # whole hours; never-touched grass stays -1.
    for (_, a, _), hours in zip(age[-3:], (1, 12, 48)):
        touched = a >= 0
        assert touched.sum() > 100 and np.all(a[touched] == hours)
    _, last_flat, _ = maps[-1]
    assert last_flat.max() < maps[-4][1].max(), 'the track re-erects over 48 h'


def STRAIGHT_END_NS(decoded) -> int:
    """Log time of the last pose of the straight bag [ns] (its replay's last step)."""
    return max(m.log_time for _, c, m, _ in decoded if c.topic == '/tank/pose')


def test_replay_refuses_bad_durations_in_one_line(small, tmp_path, capsys):
    for extra in (['--recover-for', '48h', '--snapshots', '1h,72h'],
                  ['--recover-for', 'soon']):
        code = cli.main(['replay', str(STRAIGHT), '--params', str(small), '--out',
                         str(tmp_path / 'x.mcap'), '--png', str(tmp_path / 'x.png'), *extra])
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.startswith('grass-sim: error:')]
        assert code == 2 and len(lines) == 1 and '--' in lines[0], err
        assert not (tmp_path / 'x.mcap').exists()


def test_recovery_continues_identically_through_a_recording_and_its_replay(small, tmp_path):
    """The replay of a bag writes a recording (inputs as they came, every map, the parameters
    it ran with); replaying that recording and letting both recover for the same times gives
    bit-identical trampling, damage and track age maps, equal to the ones recorded."""
    rec = tmp_path / 'session.mcap'
    first = replay_bag(STRAIGHT, out=rec, params=small, progress=False, recover_for='48h',
                       snapshots='1h,12h')
    decoded = read_mcap(rec)[3]
    params = tmp_path / 'recorded.yaml'
    params.write_text([msg.data for _, c, _, msg in decoded
                       if c.topic == '/grass_sim/parameters'][0])
    again = replay_bag(rec, params=params, progress=False, recover_for='48h',
                       snapshots='1h,12h')
    assert again.steps == first.steps
    assert np.array_equal(again.map.data, first.map.data)
    for a, b in zip((first.map, *first.slow), (again.map, *again.slow)):
        assert np.array_equal(a.data, b.data)
    assert len(again.snapshot_maps) == len(first.snapshot_maps) == 3
    recorded = [_grids(decoded, t)[-3:] for t in ('/grass_sim/trampling_map',
                                                  '/grass_sim/damage_map',
                                                  '/grass_sim/track_age_map')]
    for k, (mine, theirs) in enumerate(zip(first.snapshot_maps, again.snapshot_maps)):
        for kind, (a, b) in enumerate(zip(mine, theirs)):
            assert a.origin == b.origin and a.resolution == b.resolution
            assert np.array_equal(a.data, b.data), (k, kind)
            assert np.array_equal(recorded[kind][k][1], b.data), (k, kind)
    # ... and the recovery did something to compare: the flattened track rose, the age grew.
    assert first.snapshot_maps[2][0].data.max() < first.map.data.max()
    assert first.snapshot_maps[2][2].data.max() == 48


# ---- the node: topics, QoS, values, slow time under use_sim_time ---------------------------


@pytest.fixture(scope='module')
def context():
    yield from ros_context(DOMAIN_ID)


def _pose(x: float, stamp: Time) -> PoseStamped:
    msg = PoseStamped()
    msg.header.frame_id, msg.header.stamp = 'map', stamp
    msg.pose.position.x = x
    msg.pose.orientation.w = 1.0
    return msg


def _expected_on(msg: OccupancyGrid, field_map, quantise) -> np.ndarray:
    """The whole-field map `field_map` (the Simulation's) looked up at the centre of each
    cell of `msg` (same resolution here), -1 outside the field."""
    res, o = msg.info.resolution, msg.info.origin.position
    out = np.full((msg.info.height, msg.info.width), -1, np.int64)
    for r in range(msg.info.height):
        for c in range(msg.info.width):
            x, y = o.x + (c + 0.5) * res, o.y + (r + 0.5) * res
            col = math.floor((x - field_map.origin[0]) / field_map.resolution)
            row = math.floor((y - field_map.origin[1]) / field_map.resolution)
            if 0 <= row < field_map.data.shape[0] and 0 <= col < field_map.data.shape[1]:
                v = float(field_map.data[row, col])
                out[r, c] = (-1 if v < 0 else min(100, math.floor(v))) if quantise else v
    return out


def test_node_publishes_damage_and_track_age_maps_in_slow_time(context):
    """Under use_sim_time with recovery.time_scale 3600: the tank drives 2.2 s of /clock, then
    the clock runs ~1.5 s with no pose (idle: each step lets dt x 3600 pass), so the track is
    about an hour old; the two maps come on latched reliable topics on the trampling map's
    grid, with the Simulation's values."""
    node = GrassSimNode('grass_sim', namespace='/slow', context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in {
            'field.size': [12.0, 12.0], 'field.blades_per_cell': 256, 'device': 'cpu',
            'map_rate_hz': 5.0, 'marker_rate_hz': 0.0, 'use_sim_time': True,
            'recovery.time_scale': 3600.0}.items()])
    probe = rclpy.create_node('slow_probe', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(probe)
    try:
        clock = probe.create_publisher(Clock, '/clock', 10)
        tank = probe.create_publisher(PoseStamped, '/slow/tank/pose', 10)
        assert spin_until(executor, lambda: tank.get_subscription_count() > 0, 5.0)
        t = 100.0

        def tick(pose_x: float | None) -> None:
            nonlocal t
            stamp = Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
            clock.publish(Clock(clock=stamp))
            if pose_x is not None:
                tank.publish(_pose(pose_x, stamp))
            spin_for(executor, 0.01)
            t += 0.02

        for k in range(111):                                  # -4.4 m to 4.4 m at 4 m/s
            tick(-4.4 + 0.08 * k)
        driven_s = node.simulation.time
        assert node.simulation.trampling_map().data.max() >= 50
        for _ in range(60):                                   # ~1.2 s of /clock, no pose
            tick(None)
        sim_s = node.simulation.time
        # ~0.5 s until the poses time out, then ~0.7 s of clock at 3600 x (steps run behind
        # the /clock messages a little, hence the wide band).
        assert 0.3 * HOUR < sim_s - driven_s < 1.3 * HOUR
        spin_for(executor, 0.5)                  # the clock stopped: the periodic maps come
        got = {}
        for name in ('trampling_map', 'damage_map', 'track_age_map'):
            topic = f'/slow/grass_sim/{name}'
            qos = [(i.qos_profile.reliability, i.qos_profile.durability)
                   for i in probe.get_publishers_info_by_topic(topic)]
            assert qos == [(ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)]
            msgs: list[OccupancyGrid] = []
            sub = probe.create_subscription(OccupancyGrid, topic, msgs.append, MAP_QOS)
            assert spin_until(executor, lambda m=msgs: bool(m), 3.0), topic   # latched
            probe.destroy_subscription(sub)
            got[name] = msgs[-1]
        flat = got['trampling_map']
        sim = node.simulation
        for name, field_map, quantise in (('damage_map', sim.damage_map(), False),
                                          ('track_age_map', sim.track_age_map(), True)):
            msg = got[name]
            assert msg.header.frame_id == flat.header.frame_id == 'map'
            assert msg.header.stamp == flat.header.stamp      # the stopped /clock
            assert (msg.info.width, msg.info.height) == (flat.info.width, flat.info.height)
            assert msg.info.resolution == flat.info.resolution
            assert (msg.info.origin.position.x, msg.info.origin.position.y) == (
                flat.info.origin.position.x, flat.info.origin.position.y)
            assert len(msg.data) == msg.info.width * msg.info.height
            data = np.asarray(msg.data, np.int64).reshape(msg.info.height, msg.info.width)
            assert np.array_equal(data, _expected_on(msg, field_map, quantise)), name
        age = np.asarray(got['track_age_map'].data, np.int64)
        # The last contacts came within the 2.2 s drive and the 0.5 s before the poses timed
        # out; since then only the warp ran: the track is that old, in whole hours.
        since = sim.time - driven_s
        lo, hi = math.floor((since - 1.0) / HOUR), math.floor((since + 3.0) / HOUR)
        assert (age >= 0).sum() > 100 and np.all((age[age >= 0] >= lo) & (age[age >= 0] <= hi))
        assert node.stats()['slow_maps_published'] >= 2
        # recovery.time_scale is a run-time parameter, refused unless > 0.
        result = node.set_parameters([Parameter('recovery.time_scale', value=0.0)])[0]
        assert not result.successful
        assert node.set_parameters([Parameter('recovery.time_scale', value=60.0)])[0].successful
        assert node.settings.time_scale == 60.0
    finally:
        executor.shutdown()
        node.destroy_node()
        probe.destroy_node()
