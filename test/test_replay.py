# SPDX-License-Identifier: Apache-2.0
"""grass_sim.apps.replay and `grass-sim replay`: determinism, third-party bags, outputs, bad bags.

Small fields only (12 m x 12 m, 256 blades per cell) so the whole file runs in well under a
minute on two cores; speed is measured by `grass-sim bench`, not here.
"""

import json
from pathlib import Path
import struct

from bag_support import load_make_bags, read_mcap
from mcap.reader import make_reader
from mcap.writer import Writer
import numpy as np
import pytest

from grass_sim.apps import cli
from grass_sim.apps.replay import load_params, replay_bag, vehicle_name
from grass_sim.errors import BagError, ParameterError
from grass_sim.io import qos
from grass_sim.io.bag_reader import open_bag
from grass_sim.io.mcap_writer import SessionWriter
from grass_sim.io.ros_types import message_definition

REPO = Path(__file__).resolve().parents[1]
BAGS = REPO / 'bags'
STRAIGHT = BAGS / 'straight_tank.mcap'
T0 = 1_700_000_000 * 10**9
POSE = 'geometry_msgs/msg/PoseStamped'
ODOM = 'nav_msgs/msg/Odometry'
SMALL = """\
grass_sim:
  ros__parameters:
    field.size: [12.0, 12.0]
    field.blades_per_cell: 256
"""
SUMMARY_KEYS = {'bag', 'device', 'blades', 'steps', 'dt_s', 'bag_duration_s', 'wall_time_s',
                'step_wall_s', 'ms_per_step_median', 'ms_per_step_p99', 'realtime_factor',
                'trampled_area_m2', 'topics', 'vehicles', 'maps_written', 'local_maps_written',
                'markers_written', 'local_png',
                'mcap', 'png', 'warnings', 'inputs'}


make_bags = load_make_bags()
encode_pose = make_bags.encoder(POSE)


@pytest.fixture
def small(tmp_path) -> Path:
    """A parameter file for a 12 m x 12 m field with 256 blades per cell."""
    path = tmp_path / 'small.yaml'
    path.write_text(SMALL)
    return path


def _pose_bag(path: Path, n: int = 150, chunk_size: int = 2048) -> Path:
    """A tank along +x at y = 0, 5 m/s, 50 Hz, many small chunks (x = -4 + 0.1 k)."""
    with SessionWriter(path, chunk_interval_s=None, chunk_size=chunk_size) as writer:
        writer.add_topic('/tank/pose', POSE, [qos.SENSOR_DATA])
        for k in range(n):
            stamp = T0 + k * 20_000_000
            writer.write('/tank/pose', encode_pose(make_bags.pose_stamped(
                stamp, 'map', (-4.0 + 0.1 * k, 0.0, 0.0), 0.0)), stamp, stamp - 500)
    return path


def _run_cli(capsys, *args) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _replay_cli(capsys, bag: Path, small: Path, tmp_path: Path, *extra):
    return _run_cli(capsys, 'replay', bag, '--params', small, '--out', tmp_path / 'out.mcap',
                    '--png', tmp_path / 'map.png', '--json', *extra)


def _read_out(path: Path):
    return read_mcap(path)[3]


# -- core behaviour ----------------------------------------------------------------------------


def test_replay_is_deterministic(small):
    first = replay_bag(STRAIGHT, params=small, progress=False)
    second = replay_bag(STRAIGHT, params=small, progress=False)
    assert first.steps == second.steps == 251  # 5 s at 50 Hz, both ends included
    assert first.map.data.dtype == np.int8
    assert np.array_equal(first.map.data, second.map.data)
    assert first.map.data.tobytes() == second.map.data.tobytes()
    # Both tracks (0.6 m wide each) cross the whole 12 m field: at least 80 % of that area.
    assert first.trampled_area_m2 == second.trampled_area_m2 > 0.8 * 2 * 0.6 * 12.0


def test_vehicle_names_and_params(tmp_path):
    assert vehicle_name('/tank/pose') == 'tank'
    assert vehicle_name('/rover/odom') == 'rover'
    assert vehicle_name('/robots/a/odometry') == 'robots_a'
    assert vehicle_name('/pose') == 'pose'
    assert vehicle_name('/1x/pose') == 'v_1x'
    path = tmp_path / 'p.yaml'
    path.write_text('/**:\n  ros__parameters:\n    sim_rate_hz: 25.0\n    precision: exact\n'
                    'grass_sim:\n  ros__parameters:\n    sim_rate_hz: 20.0\n'
                    '    field: {size: [8.0, 6.0]}\n    vehicles: [t]\n'
                    '    vehicles.t.topic: tank/pose\n    bogus: 1\n')
    warnings = []
    params = load_params(path, warnings)
    assert params.sim_rate_hz == 20.0 and params.field.size == (8.0, 6.0)
    assert params.solver.precision > 8  # exact
    assert params.vehicles[0].extra == {'topic': '/tank/pose', 'type': POSE}
    assert warnings and 'bogus' in warnings[0]
    path.write_text('grass_sim:\n  ros__parameters:\n    field.blades_per_cell: 100\n')
    with pytest.raises(ParameterError, match='field.blades_per_cell'):
        load_params(path)
    path.write_text('other_node:\n  ros__parameters: {a: 1}\n')
    with pytest.raises(ParameterError, match='no "grass_sim:"'):
        load_params(path)


def test_params_vehicle_list_selects_topics(tmp_path):
    path = tmp_path / 'p.yaml'
    path.write_text(SMALL + '    vehicles: [rover]\n    vehicles.rover.topic: /rover/odom\n'
                    '    vehicles.rover.type: Odometry\n')
    summary = replay_bag(BAGS / 'demo.mcap', params=path, progress=False, duration_s=0.5)
    assert summary.topics == {'/rover/odom': 'rover'}
    assert any('/tank/pose: not in the vehicles list' in w for w in summary.warnings)


def test_third_party_rosbags_odometry_bag(small, tmp_path):
    """A bag written by rosbags (not our writer), Odometry only: it tramples along the path."""
    rosbags = pytest.importorskip('rosbags.rosbag2')
    from rosbags.typesys import get_typestore, Stores

    store = get_typestore(Stores.ROS2_JAZZY)
    Odometry = store.types[ODOM]
    Header, Time = store.types['std_msgs/msg/Header'], store.types['builtin_interfaces/msg/Time']
    geo = {n: store.types[f'geometry_msgs/msg/{n}'] for n in (
        'Pose', 'Point', 'Quaternion', 'PoseWithCovariance', 'Twist', 'TwistWithCovariance',
        'Vector3')}
    bag_dir = tmp_path / 'husky_bag'
    cov = np.zeros(36, np.float64)
    with rosbags.Writer(bag_dir, version=9, storage_plugin=rosbags.StoragePlugin.MCAP) as w:
        conn = w.add_connection('/husky/odom', ODOM, typestore=store)
        for k in range(151):  # x = 2 m, y from -6 to 6 at 4 m/s, heading +y
            t = T0 + k * 20_000_000
            sec, nsec = divmod(t, 10**9)
            pose = geo['Pose'](position=geo['Point'](x=2.0, y=-6.0 + 0.08 * k, z=0.0),
                               orientation=geo['Quaternion'](x=0.0, y=0.0, z=0.7071067811865476,
                                                             w=0.7071067811865476))
            zero = geo['Vector3'](x=0.0, y=0.0, z=0.0)
            twist = geo['Twist'](linear=geo['Vector3'](x=4.0, y=0.0, z=0.0), angular=zero)
            msg = Odometry(header=Header(stamp=Time(sec=sec, nanosec=nsec), frame_id='map'),
                           child_frame_id='base_link',
                           pose=geo['PoseWithCovariance'](pose=pose, covariance=cov),
                           twist=geo['TwistWithCovariance'](twist=twist, covariance=cov))
            w.write(conn, t, store.serialize_cdr(msg, ODOM))
    summary = replay_bag(bag_dir, params=small, progress=False)
    assert summary.topics == {'/husky/odom': 'husky'}
    grid = summary.map
    # The built-in tank's tracks run 1.45 m either side of its path (x = 2 m).
    on_path = [grid.data[grid.cell_of(x, y)] for x in (2.0 - 1.45, 2.0 + 1.45)
               for y in np.arange(-4.0, 4.1, 1.0)]
    assert min(on_path) >= 50, on_path
    assert grid.data[grid.cell_of(-4.0, 0.0)] == 0  # far from the path: upright
    assert summary.trampled_area_m2 > 0.8 * 2 * 0.6 * 12.0   # both tracks, the whole field


# -- outputs -----------------------------------------------------------------------------------


def test_out_mcap_holds_inputs_and_maps(small, tmp_path):
    out = tmp_path / 'session.mcap'
    summary = replay_bag(STRAIGHT, out=out, params=small, progress=False)
    decoded = _read_out(out)
    original = [m for m in open_bag(STRAIGHT).messages if m.topic == '/tank/pose']
    inputs = [(m.data, m.log_time, m.publish_time) for _, c, m, _ in decoded
              if c.topic == '/tank/pose']
    assert inputs == [(m.data, m.log_time_ns, m.publish_time_ns) for m in original]
    grids = [(m, msg) for _, c, m, msg in decoded if c.topic == '/grass_sim/trampling_map']
    assert len(grids) == summary.maps_written == 11  # every 0.5 s of the 5 s bag
    stamps = [m.log_time for m, _ in grids]
    assert np.all(np.diff(stamps) == 500_000_000)
    _, last = grids[-1]
    grid = summary.map
    # The global map covers the trampled tiles (8 m squares from the field's corner at
    # (-6, -6)): the tank drives along y = 0 across the field, its footprint (|y| < 2 m) in
    # the lower row of tiles (y in [-6, 2)) and in both columns (x up to the field's edge).
    assert (last.info.width, last.info.height) == (grid.width, grid.height) == (48, 32)
    assert last.info.resolution == pytest.approx(0.25)
    assert (last.info.origin.position.x, last.info.origin.position.y) == (-6.0, -6.0)
    assert last.header.frame_id == 'map'
    data = np.asarray(last.data, np.int8).reshape(grid.height, grid.width)
    assert np.array_equal(data, grid.data)
    local = [(m, msg) for _, c, m, msg in decoded
             if c.topic == '/grass_sim/local_trampling_map']
    assert len(local) == summary.local_maps_written == len(grids)
    assert [m.log_time for m, _ in local] == stamps
    _, lm = local[-1]
    assert (lm.info.width, lm.info.height) == (160, 160)          # 40 m at 0.25 m
    assert lm.info.resolution == pytest.approx(0.25) and lm.header.frame_id == 'map'
    ldata = np.asarray(lm.data, np.int8).reshape(160, 160)
    assert ldata.min() == -1 and ldata.max() >= 50    # beyond the 12 m field, and the tracks
    params = [msg.data for _, c, _, msg in decoded if c.topic == '/grass_sim/parameters']
    replayed = tmp_path / 'again.yaml'
    replayed.write_text(params[0])
    assert load_params(replayed).field == load_params(small).field


def test_png_and_json_summary(small, tmp_path, capsys):
    code, out, err = _replay_cli(capsys, STRAIGHT, small, tmp_path, '--markers')
    assert code == 0, err
    summary = json.loads(out)
    assert SUMMARY_KEYS <= set(summary)
    assert summary['vehicles'] == ['tank'] and summary['steps'] == 251
    assert summary['trampled_area_m2'] > 0.8 * 2 * 0.6 * 12.0 and summary['realtime_factor'] > 0
    assert summary['markers_written'] == 6  # 1 Hz over 5 s, both ends
    png = (tmp_path / 'map.png').read_bytes()
    assert png[:8] == b'\x89PNG\r\n\x1a\n'
    width, height = struct.unpack('>II', png[16:24])
    assert 400 <= width <= 2000 and 400 <= height <= 2000
    local_png = tmp_path / 'map_local.png'
    assert summary['local_png'] == str(local_png)
    assert local_png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    markers = [msg for _, c, _, msg in _read_out(tmp_path / 'out.mcap')
               if c.topic == '/grass_sim/markers']
    assert len(markers) == 6 and markers[-1].markers[1].ns == 'ground'


def test_text_summary_and_mesh_argument(small, tmp_path, capsys):
    code, out, _ = _run_cli(capsys, 'replay', STRAIGHT, '--params', small, '--out',
                            tmp_path / 'o.mcap', '--png', tmp_path / 'o.png',
                            '--mesh', '/tank/pose=builtin:tank', '--mesh', '/x=builtin:tank')
    assert code == 0
    assert 'area trampled [m^2]' in out and 'real-time factor' in out
    code, _, err = _run_cli(capsys, 'replay', STRAIGHT, '--params', small, '--mesh', 'nope')
    assert code == 2 and err.strip() == "grass-sim: error: --mesh needs TOPIC=PATH, got 'nope'"


def test_demo_command_wiring(small, tmp_path, capsys, monkeypatch):
    """`grass-sim demo` finds the demo bag and writes both files (patched to 0.5 s, small)."""
    import grass_sim.apps.replay as replay_module

    assert cli.find_demo_bag() == BAGS / 'demo.mcap'
    real = replay_module.replay_bag
    monkeypatch.setattr(replay_module, 'replay_bag', lambda bag, **kw: real(
        bag, **kw, params=small, duration_s=0.5))
    code, out, err = _run_cli(capsys, 'demo', '--out-dir', tmp_path / 'demo')
    assert code == 0, err
    assert (tmp_path / 'demo' / 'demo_session.mcap').is_file()
    assert (tmp_path / 'demo' / 'demo_map.png').is_file()
    assert str((tmp_path / 'demo' / 'demo_map.png').resolve()) in out
    assert 'rover, tank' in out


# -- bad bags ----------------------------------------------------------------------------------


def _error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.startswith('grass-sim: error:')]
    assert len(lines) == 1, err
    return lines[0]


def _inputs_written(path: Path) -> int:
    return sum(1 for _, c, _, _ in _read_out(path) if c.topic == '/tank/pose')


def test_truncated_bag_uses_complete_chunks(small, tmp_path, capsys):
    bag = _pose_bag(tmp_path / 'cut.mcap')
    data = bag.read_bytes()
    bag.write_bytes(data[:int(len(data) * 0.6)])
    readable = len(open_bag(bag).messages)
    assert 0 < readable < 150
    code, out, err = _replay_cli(capsys, bag, small, tmp_path)
    assert code == 0 and 'truncated' in err
    assert _inputs_written(tmp_path / 'out.mcap') == readable
    assert json.loads(out)['warnings']
    bag.write_bytes(data[:40])  # nothing usable left
    code, _, err = _replay_cli(capsys, bag, small, tmp_path)
    assert code == 2 and 'nothing to replay' in _error_line(err)


def test_bit_flipped_chunk_is_skipped(small, tmp_path, capsys):
    bag = _pose_bag(tmp_path / 'flip.mcap')
    with open(bag, 'rb') as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    data = bytearray(bag.read_bytes())
    middle = chunks[len(chunks) // 2]
    data[middle.chunk_start_offset + middle.chunk_length - 20] ^= 0x40
    bag.write_bytes(bytes(data))
    readable = len(open_bag(bag).messages)
    assert 0 < readable < 150
    code, _, err = _replay_cli(capsys, bag, small, tmp_path)
    assert code == 0 and 'corrupt' in err
    assert _inputs_written(tmp_path / 'out.mcap') == readable


def test_empty_and_non_mcap_files_fail_clearly(small, tmp_path, capsys):
    empty = tmp_path / 'empty.mcap'
    empty.write_bytes(b'')
    code, _, err = _replay_cli(capsys, empty, small, tmp_path)
    assert code == 2 and 'empty file' in _error_line(err)
    junk = tmp_path / 'junk.mcap'
    junk.write_bytes(b'not a bag at all' * 10)
    code, _, err = _replay_cli(capsys, junk, small, tmp_path)
    assert code == 2 and 'not an MCAP file' in _error_line(err)
    code, _, err = _replay_cli(capsys, tmp_path / 'missing.mcap', small, tmp_path)
    assert code == 2 and 'no such file' in _error_line(err)


def _raw_bag(path: Path, topics: list[tuple[str, str, str | None]], poses: int = 50) -> Path:
    """An MCAP written with the plain mcap writer: (topic, type, schema text or None)."""
    with open(path, 'wb') as stream:
        writer = Writer(stream)
        writer.start(profile='ros2', library='test')
        for topic, type_name, text in topics:
            schema = 0 if text is None else writer.register_schema(
                type_name, 'ros2msg', text.encode())
            channel = writer.register_channel(topic, 'cdr', schema)
            for k in range(poses):
                t = T0 + k * 20_000_000
                payload = (encode_pose(make_bags.pose_stamped(t, 'map', (0.1 * k, 0, 0), 0.0))
                           if type_name == POSE else b'\x00\x01\x00\x00' + struct.pack('<i', k))
                writer.add_message(channel, t, payload, t)
        writer.finish()
    return path


def test_no_pose_topics_fails_clearly(small, tmp_path, capsys):
    bag = _raw_bag(tmp_path / 'chatter.mcap', [('/count', 'std_msgs/msg/Int32', 'int32 data')])
    code, _, err = _replay_cli(capsys, bag, small, tmp_path)
    line = _error_line(err)
    assert code == 2 and 'nothing to replay' in line and '/count (std_msgs/msg/Int32)' in line
    with pytest.raises(BagError, match='nothing to replay'):
        replay_bag(bag, params=small, progress=False)


def test_unknown_message_types_are_skipped(small, tmp_path, capsys):
    bag = _raw_bag(tmp_path / 'mixed.mcap', [
        ('/tank/pose', POSE, message_definition(POSE)),
        ('/custom', 'foo_msgs/msg/Bar', 'int32 x'),
        ('/mystery', 'who_knows/msg/What', None)])
    code, out, err = _replay_cli(capsys, bag, small, tmp_path)
    assert code == 0, err
    assert 'foo_msgs/msg/Bar' in err and '/mystery' in err
    assert json.loads(out)['vehicles'] == ['tank']
    assert _inputs_written(tmp_path / 'out.mcap') == 50
    only_unknown = _raw_bag(tmp_path / 'unknown.mcap', [('/custom', 'foo_msgs/msg/Bar',
                                                          'int32 x')])
    code, _, err = _replay_cli(capsys, only_unknown, small, tmp_path)
    assert code == 2 and 'foo_msgs/msg/Bar' in _error_line(err)


# -- one input path: the node's rules offline --------------------------------------------------

def test_replay_applies_the_node_input_rules_and_reports_them_under_inputs(small, tmp_path):
    """A bag with poses the node refuses: zero quaternions and NaN (rejected), a foreign frame
    (dropped_frame), stamps 1 h ahead (dropped_future), a 1 km jump (a teleport). The counts
    are known from how the bag was made; the keys are the node's stats keys."""
    from grass_sim.core.inputs import COUNTERS

    path = tmp_path / 'mixed.mcap'
    kinds = (['ok'] * 40 + ['zero_q'] * 3 + ['nan'] + ['odom_frame'] * 4 + ['future'] * 2
             + ['ok'] * 10 + ['jump'] + ['ok'] * 5)
    with SessionWriter(path, chunk_interval_s=None, chunk_size=4096) as writer:
        writer.add_topic('/tank/pose', POSE, [qos.SENSOR_DATA])
        for k, kind in enumerate(kinds):
            stamp = T0 + k * 20_000_000
            x = -4.0 + 0.1 * k if kind != 'jump' else 1000.0
            msg = make_bags.pose_stamped(stamp + (3600 * 10**9 if kind == 'future' else 0),
                                         'odom' if kind == 'odom_frame' else 'map',
                                         (float('nan') if kind == 'nan' else x, 0.0, 0.0), 0.0)
            if kind == 'zero_q':
                msg['pose']['orientation'] = {'x': 0.0, 'y': 0.0, 'z': 0.0, 'w': 0.0}
            writer.write('/tank/pose', encode_pose(msg), stamp)
    pinned = tmp_path / 'pinned.yaml'       # the 1 km jump would move a field centred on
    pinned.write_text(SMALL + '    field.center: [0.0, 0.0]\n')    # the path's bounding box
    summary = replay_bag(path, params=pinned, progress=False)
    counts = summary.inputs['tank']
    assert set(counts) == set(COUNTERS) | {'dropped'}
    assert counts['received'] == len(kinds)
    assert counts['rejected'] == 4
    assert counts['dropped_frame'] == 4 and counts['dropped_future'] == 2
    assert counts['dropped_stale'] == 0 and counts['dropped'] == 6
    assert counts['teleports'] == 2                     # out to x = 1 km, and back
    accepted = kinds.count('ok') + kinds.count('jump')
    assert counts['applied'] + counts['superseded'] == accepted
    assert summary.map.data.max() > 0                   # the good poses still trampled
    assert np.all(np.isfinite(summary.map.data))
