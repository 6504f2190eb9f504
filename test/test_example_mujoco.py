"""`grass-sim example mujoco-rover`: a MuJoCo rover beside grass_node (its own process).

The run: 6 s of sim time (the straight and most of the first circle of the figure-eight) on a
12 m x 12 m field at 256 blades per cell. Checked against MuJoCo's own wheel-ground contact
points (not grass_sim's collision): the map cell of nearly every contact is trampled, nothing
far from every contact is; grass_node counted the odometry and rejected none; the recording
opens in rosbags. The MuJoCo-only tests check the rover (mass, mesh against the MJCF's
dimensions) and the scripted drive (distance, closed circle) without ROS.
"""

from __future__ import annotations

import math
import os
import sys

import mujoco  # noqa: F401 - requirements-test.txt installs it: CI must run these, not skip
import numpy as np
import pytest

from grass_sim.apps import cli
from grass_sim.apps.examples.mujoco_rover import format_summary
from grass_sim.apps.examples.rover_drive import DRIVE, drive_duration, segment_at
from grass_sim.apps.examples.rover_model import RoverSpec

DOMAIN_ID = 230 + os.getpid() % 3           # above every other test module's domains
DURATION_S = 6.0
SMALL_FIELD = {'field.size': [12.0, 12.0], 'field.blades_per_cell': 256}
RATE = 0.5
"""Half real time: grass_node on a loaded 2-core machine gets two wall seconds per sim second."""
TRAMPLED = 10
"""A map cell 'trampled': more than this percent flattened."""


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    from grass_sim.apps.examples.mujoco_rover import run_rover

    out = tmp_path_factory.mktemp('rover')
    saved = {k: os.environ.get(k) for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')}
    os.environ['ROS_DOMAIN_ID'] = str(DOMAIN_ID)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    try:
        result = run_rover(duration_s=DURATION_S, record=out / 'rover.mcap',
                           png=out / 'rover.png', node_params=SMALL_FIELD, device='cpu',
                           rate=RATE, startup_timeout_s=300.0)   # Warp may compile first
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return result, out


def _cell_values(grid, xy: np.ndarray) -> np.ndarray:
    rows = np.floor((xy[:, 1] - grid.origin[1]) / grid.resolution).astype(int)
    cols = np.floor((xy[:, 0] - grid.origin[0]) / grid.resolution).astype(int)
    assert (rows >= 0).all() and (rows < grid.height).all()
    assert (cols >= 0).all() and (cols < grid.width).all()
    return grid.data[rows, cols]


@pytest.mark.timeout(600)
def test_every_wheel_contact_lies_in_a_trampled_cell(run) -> None:
    result, _ = run
    contacts = result.contacts
    # MuJoCo's contacts: 4 wheels, 2 points each on the plane z = 0 (within its penetration).
    assert len(contacts) >= 0.5 * 8 * DURATION_S * 50
    assert np.abs(contacts[:, 2]).max() < 0.01
    values = _cell_values(result.grid, contacts[:, :2])
    share = float(np.mean(values > TRAMPLED))
    print(f'contacts in cells > {TRAMPLED} %: {share:.3f}; percentiles 5/10/50 of their '
          f'values: {np.percentile(values, [5, 10, 50])}')
    assert share >= 0.9, np.percentile(values, [5, 10, 50])


@pytest.mark.timeout(600)
def test_nothing_farther_than_1_m_from_every_contact_is_trampled(run) -> None:
    result, _ = run
    grid, contacts = result.grid, result.contacts[:, :2]
    xs, ys = grid.cell_centers()
    trampled = np.column_stack([xs[grid.data > TRAMPLED], ys[grid.data > TRAMPLED]])
    assert len(trampled) >= 20
    # Brute force: each trampled cell centre to its nearest contact.
    d2 = ((trampled[:, None, :] - contacts[None, :, :]) ** 2).sum(axis=2)
    nearest = np.sqrt(d2.min(axis=1))
    half_cell = grid.resolution * math.sqrt(0.5)      # a cell centre vs a point in the cell
    print(f'farthest trampled cell centre from every contact: {nearest.max():.3f} m')
    assert nearest.max() <= 1.0 + half_cell, nearest.max()


@pytest.mark.timeout(600)
def test_grass_node_counts_the_odometry_and_rejects_none(run) -> None:
    result, _ = run
    rover = result.stats['vehicles']['rover']
    sent = result.summary['odometry_published']
    assert sent == round(DURATION_S * 100)
    assert 0.5 * sent <= rover['received'] <= sent
    assert rover['rejected'] == 0 and rover['teleports'] == 0
    assert rover['dropped_stale'] == rover['dropped_future'] == rover['dropped_frame'] == 0
    assert rover['applied'] >= 20
    assert result.summary['odometry_received'] == rover['received']
    assert result.summary['precision'] == result.stats['precision']


@pytest.mark.timeout(600)
def test_summary_and_picture(run) -> None:
    result, out = run
    s = result.summary
    assert s['steps'] == round(DURATION_S * 500) and s['mujoco_rate_hz'] == 500.0
    assert s['contacts_published'] == len(result.contacts)
    assert s['contact_messages'] == round(DURATION_S * 50)
    assert s['mujoco_realtime_factor'] > 0 and s['grass_node_realtime_factor'] > 0
    grid = result.grid
    assert s['trampled_area_m2'] == pytest.approx(
        np.count_nonzero(grid.data >= 50) * grid.resolution ** 2, abs=1e-3)
    assert (out / 'rover.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    text = format_summary(s).splitlines()
    assert text[0].split() == ['MuJoCo', 'steps', str(s['steps'])]
    assert any(line.startswith('grass_node real-time factor') for line in text)


@pytest.mark.timeout(600)
def test_the_recording_opens_in_rosbags(run) -> None:
    rosbags = pytest.importorskip('rosbags.highlevel')
    result, out = run
    with rosbags.AnyReader([out / 'rover.mcap']) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert {'/clock', '/rover/odom', '/grass_sim/trampling_map',
                '/grass_sim/stats'} <= set(conns)
        odoms = [reader.deserialize(raw, c.msgtype)
                 for c, _, raw in reader.messages([conns['/rover/odom']])]
        grids = [reader.deserialize(raw, c.msgtype)
                 for c, _, raw in reader.messages([conns['/grass_sim/trampling_map']])]
        assert reader.message_count == sum(1 for _ in reader.messages())
    sent, received = result.summary['odometry_published'], result.summary['odometry_received']
    assert 0.5 * sent <= len(odoms) <= sent
    # As received; the stats were taken when the map reached the last pose, so a few messages
    # may still have waited in the node's queue (depth 10), and one received before the first
    # /clock is counted but not recorded (nothing is, at node time 0).
    assert abs(len(odoms) - received) <= 10, (len(odoms), received)
    last = odoms[-1]
    assert last.header.frame_id == 'map' and last.child_frame_id == 'rover/base_link'
    end = result.path[-1]
    assert math.hypot(last.pose.pose.position.x - end[0],
                      last.pose.pose.position.y - end[1]) < 0.05
    assert np.asarray(grids[-1].data).max() > TRAMPLED


def _rotate(q: tuple[float, float, float, float], v: np.ndarray) -> np.ndarray:
    """v rotated by the unit quaternion q = (x, y, z, w) (rotation matrix, written out)."""
    x, y, z, w = q
    m = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return m @ v


@pytest.mark.timeout(600)
def test_recorded_odometry_twist_is_in_the_child_frame(run) -> None:
    """REP 105: rotated by the pose, the twist is the map-frame velocity that successive
    positions show (finite differences of the recorded poses, 10 ms apart)."""
    rosbags = pytest.importorskip('rosbags.highlevel')
    _, out = run
    with rosbags.AnyReader([out / 'rover.mcap']) as reader:
        conns = [c for c in reader.connections if c.topic == '/rover/odom']
        odoms = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(conns)]
    errors, turning = [], 0
    for a, b in zip(odoms, odoms[1:]):
        ta = a.header.stamp.sec + a.header.stamp.nanosec * 1e-9
        tb = b.header.stamp.sec + b.header.stamp.nanosec * 1e-9
        if abs(tb - ta - 0.01) > 1e-6:
            continue                                  # a message the node did not receive
        pa, pb = a.pose.pose.position, b.pose.pose.position
        seen = np.array([pb.x - pa.x, pb.y - pa.y]) / (tb - ta)
        o, lin = a.pose.pose.orientation, a.twist.twist.linear
        given = _rotate((o.x, o.y, o.z, o.w), np.array([lin.x, lin.y, lin.z]))[:2]
        errors.append(np.linalg.norm(seen - given))
        yaw = 2.0 * math.atan2(o.z, o.w)
        turning += abs(math.sin(yaw)) > 0.5               # heading far from the map's x
    assert len(errors) >= 100 and turning >= 20
    assert np.median(errors) < 0.05 and np.percentile(errors, 95) < 0.2, np.percentile(
        errors, [50, 95])


# ---- without ROS ----------------------------------------------------------------------------

def test_rover_model_mass_and_mesh_follow_the_spec() -> None:
    from grass_sim.apps.examples.rover_model import rover_mesh
    from grass_sim.apps.examples.rover_sim import RoverSim

    spec = RoverSpec()
    sim = RoverSim(spec)
    assert float(sim.model.body_mass.sum()) == pytest.approx(50.0)
    assert 2 * spec.wheel_radius == pytest.approx(0.33)
    mesh = rover_mesh(sim.model, sim.data)
    lo, hi = mesh.bounds
    r, w = spec.wheel_radius, spec.wheel_width
    x_half = max(0.5 * spec.wheelbase + r, 0.5 * spec.chassis[0])
    y_half = max(0.5 * spec.track + 0.5 * w, 0.5 * spec.chassis[1])
    # The wheels are 16-gons, with vertices at 0 and 90 degrees: the bounds are exact.
    assert lo == pytest.approx([-x_half, -y_half, -r], abs=2e-3)
    assert hi == pytest.approx([x_half, y_half, spec.clearance + spec.chassis[2] - r], abs=2e-3)
    # Closed parts: the volume is the chassis box's plus four 16-gon prisms'.
    polygon = 0.5 * 16 * r * r * math.sin(2.0 * math.pi / 16)
    assert mesh.volume == pytest.approx(
        math.prod(spec.chassis) + 4 * polygon * w, rel=1e-6)


def test_scripted_drive_goes_straight_then_closes_a_circle() -> None:
    from grass_sim.apps.examples.rover_sim import RoverSim

    assert [s.name for s in DRIVE][:3] == ['straight', 'eight_left', 'eight_right']
    assert segment_at(drive_duration() + 0.5).name == 'straight'       # it repeats
    sim = RoverSim()
    straight = DRIVE[0]
    while sim.time_s < straight.duration - 1e-9:
        sim.step()
    x, y, _ = sim.odom().position
    assert x == pytest.approx(straight.v * straight.duration, abs=0.2) and abs(y) < 0.05
    assert len(sim.wheel_contacts()) >= 4
    while sim.time_s < straight.duration + DRIVE[1].duration - 1e-9:
        sim.step()
    x2, y2, _ = sim.odom().position
    assert math.hypot(x2 - x, y2 - y) < 0.5          # back near where the circle began


def test_without_mujoco_the_command_says_how_to_get_it(monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, 'mujoco', None)            # import mujoco -> ImportError
    assert cli.main(['example', 'mujoco-rover', '--duration', '1']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["grass-sim: error: MuJoCo is not installed: pip install 'grass_sim[mujoco]'"]


def test_bad_duration_and_unwritable_outputs_are_one_line_before_the_run(tmp_path, capsys):
    assert cli.main(['example', 'mujoco-rover', '--duration', '-1']) == 2
    blocker = tmp_path / 'file'
    blocker.write_text('')
    assert cli.main(['example', 'mujoco-rover', '--record', str(blocker / 'x.mcap')]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith('grass-sim: error: ') for line in err)
    assert '--duration' in err[0] and '--record' in err[1] and 'grass_node' not in err[1]
