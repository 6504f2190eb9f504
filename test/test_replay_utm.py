# SPDX-License-Identifier: Apache-2.0
"""`grass-sim replay` centres the field on the bag's path when `field.center` is not set, and
UTM-sized coordinates work (issue 15): the simulation keeps its device arrays in a local origin
(the field's centre, subtracted in float64 on the host) and adds it back in float64 for the
map's `info.origin` and the markers.

The expectation is a translation: the same straight drive written near (0, 0) and at
(500,000 m, 5,400,000 m) (a multiple of the 8 m tile, so cells align) gives the same cell values
with the map's origin shifted by exactly that offset. The poses are binary fractions
(x = -6 + 0.125 k) so that the offset adds and subtracts exactly in float64.
"""

from __future__ import annotations

from pathlib import Path

from bag_support import load_make_bags, read_mcap
import numpy as np
import pytest

from grass_sim import FieldConfig, Simulation, VehiclePose, VehicleSpec
from grass_sim.apps.replay import path_center, replay_bag
from grass_sim.apps.replay_params import params_from_values
from grass_sim.core.simulation import local_origin_of
from grass_sim.io import qos
from grass_sim.io.mcap_writer import SessionWriter

T0 = 1_700_000_000 * 10**9
POSE = 'geometry_msgs/msg/PoseStamped'
UTM = (500_000.0, 5_400_000.0)
SMALL = """\
grass_sim:
  ros__parameters:
    field.size: [12.0, 12.0]
    field.blades_per_cell: 256
"""

make_bags = load_make_bags()
encode_pose = make_bags.encoder(POSE)


def straight_bag(path: Path, offset: tuple[float, float], n: int = 80) -> Path:
    """A tank along +x at y = 0.5 m, x = -6 + 0.125 k (6.25 m/s at 50 Hz), shifted by
    `offset` [m]."""
    with SessionWriter(path, chunk_interval_s=None) as writer:
        writer.add_topic('/tank/pose', POSE, [qos.SENSOR_DATA])
        for k in range(n):
            stamp = T0 + k * 20_000_000
            xyz = (offset[0] - 6.0 + 0.125 * k, offset[1] + 0.5, 0.0)
            writer.write('/tank/pose', encode_pose(make_bags.pose_stamped(
                stamp, 'map', xyz, 0.0)), stamp, stamp)
    return path


def last_grid(path: Path):
    grids = [msg for _, c, _, msg in read_mcap(path)[3] if c.topic == '/grass_sim/trampling_map']
    return grids[-1]


@pytest.fixture(scope='module')
def replays(tmp_path_factory) -> dict[str, tuple]:
    tmp = tmp_path_factory.mktemp('utm')
    params = tmp / 'small.yaml'
    params.write_text(SMALL)
    out = {}
    for name, offset in (('near', (0.0, 0.0)), ('utm', UTM)):
        bag = straight_bag(tmp / f'{name}.mcap', offset)
        session = tmp / f'{name}_out.mcap'
        summary = replay_bag(bag, out=session, params=params, progress=False, markers=True)
        out[name] = (summary, session)
    return out


def test_the_field_is_centred_on_the_bags_path_in_whole_tiles(replays):
    near, utm = replays['near'][0], replays['utm'][0]
    # The path spans x in [-6, 3.875], y = 0.5: its middle (-1.06, 0.5) rounds to the tile
    # corner (0, 0); shifted by UTM, to UTM (a multiple of 8 m).
    assert near.field_center == (0.0, 0.0)
    assert utm.field_center == UTM
    assert not [w for w in utm.warnings if 'does not fit' in w]


def test_a_utm_drive_tramples_the_same_cells_with_the_origin_shifted_exactly(replays):
    near, utm = replays['near'][0], replays['utm'][0]
    a, b = near.map, utm.map
    assert a.data.max() >= 50, 'the drive should trample'
    assert a.data.shape == b.data.shape and np.array_equal(a.data, b.data)
    assert b.origin == (a.origin[0] + UTM[0], a.origin[1] + UTM[1])
    assert b.resolution == a.resolution
    for x, y in zip(near.slow, utm.slow):
        assert np.array_equal(x.data, y.data) and y.origin == b.origin


def test_the_recorded_maps_carry_the_utm_origin_in_float64(replays):
    near = last_grid(replays['near'][1])
    utm = last_grid(replays['utm'][1])
    # The 12 m field centred on UTM: its lower-left corner at UTM - 6 m; the global map is
    # the trampled tiles from there.
    assert (near.info.origin.position.x, near.info.origin.position.y) == (-6.0, -6.0)
    assert (utm.info.origin.position.x, utm.info.origin.position.y) == (UTM[0] - 6.0,
                                                                        UTM[1] - 6.0)
    assert list(near.data) == list(utm.data)
    # The markers are in the map frame: the ground's points, and the vehicle's pose (its
    # points in the vehicle frame), near the UTM position.
    markers = [msg for _, c, _, msg in read_mcap(replays['utm'][1])[3]
               if c.topic == '/grass_sim/markers']
    ground = [m for m in markers[-1].markers if m.ns == 'ground']
    pts = np.array([(p.x, p.y) for m in ground for p in m.points])
    assert len(pts) and np.all(np.abs(pts - np.asarray(UTM)) <= 6.0)
    posed = [m for m in markers[-1].markers if m.ns not in ('ground', '')]
    assert posed
    for m in posed:
        xy = np.array([m.pose.position.x, m.pose.position.y])
        assert np.all(np.abs(xy - np.asarray(UTM)) < 10.0), m.ns


def test_a_set_field_center_is_kept():
    params = params_from_values({'field.size': [12.0, 12.0], 'field.center': [3.0, 4.0]})
    assert not params.auto_center and params.field.center == (3.0, 4.0)
    assert params_from_values({'field.size': [12.0, 12.0]}).auto_center


def test_path_center_rounds_the_bounding_box_middle_to_tiles():
    class Track:
        def __init__(self, xy):
            self.position = np.c_[np.asarray(xy, np.float64), np.zeros(len(xy))]

    tracks = [Track([(500_001.0, 5_400_003.0), (500_030.0, 5_400_010.0)]),
              Track([(499_990.0, 5_399_990.0)])]
    # Bounding box x [499,990, 500,030], y [5,399,990, 5,400,010]: middle (500,010, 5,400,000).
    assert path_center(tracks, 8.0) == (500_008.0, 5_400_000.0)


def test_one_glitch_pose_does_not_move_the_field_off_the_path():
    class Track:
        def __init__(self, xy):
            self.position = np.c_[np.asarray(xy, np.float64), np.zeros(len(xy))]

    # A straight drive of 1,000 poses from x = 500,000 to 500,040 at y = 5,400,000, and a GPS
    # dropout that reported (0, 0) once (and a NaN, never counted).
    drive = np.c_[np.linspace(500_000.0, 500_040.0, 1000), np.full(1000, 5_400_000.0)]
    glitched = np.vstack([drive[:500], [(0.0, 0.0), (np.nan, 1.0)], drive[500:]])
    assert path_center([Track(glitched)], 8.0) == path_center([Track(drive)], 8.0) \
        == (500_016.0, 5_400_000.0)             # middle 500,020: 62,502.5 tiles, half to even


def test_the_device_arrays_hold_local_coordinates():
    """A field centred at UTM: blade roots and the vehicle's control position are within the
    field's extent of 0 on the device, and the maps and poses come back in the map frame."""
    field = FieldConfig(size=(12.0, 12.0), blades_per_cell=256, center=UTM)
    assert local_origin_of(field) == UTM
    assert local_origin_of(FieldConfig(center=(2000.0, -30.0))) == (0.0, 0.0)
    sim = Simulation(field, [VehicleSpec('tank', scale=(0.5, 0.5, 0.5))], device='cpu',
                     threads=1, residency='lazy')
    pose = VehiclePose.from_xy_yaw(UTM[0] + 0.5, UTM[1] - 0.25, 0.0, speed=5.0)
    seen = []
    step = sim.solver.step
    sim.solver.step = lambda state, controls, dt: seen.extend(controls) or step(state,
                                                                                controls, dt)
    sim.step({'tank': pose}, 0.02)
    assert [tuple(c.position) for c in seen] == [(0.5, -0.25, 0.0)]    # exact in float64
    roots = sim.model.host_root
    assert len(roots) and np.abs(roots[:, :2]).max() <= 6.0 + 1e-4
    grid = sim.trampling_map()
    assert abs(grid.origin[0] - (UTM[0] - 6.0)) < 8.0 + 1e-9
    assert sim.vehicle_pose('tank') is pose
    assert sim.field.center == UTM and sim.model.config.center == (0.0, 0.0)


def test_a_path_larger_than_the_field_gives_a_warning(tmp_path):
    params = tmp_path / 'small.yaml'
    params.write_text(SMALL)
    bag = straight_bag(tmp_path / 'long.mcap', UTM, n=200)      # 25 m along x, 12 m field
    summary = replay_bag(bag, params=params, progress=False, duration_s=0.1)
    assert summary.field_center == (UTM[0] + 8.0, UTM[1])    # middle 500,006.44 -> tile
    assert [w for w in summary.warnings if 'does not fit the field' in w]
