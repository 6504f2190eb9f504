"""The `fleet` benchmark's set-up: its lanes and its dense test meshes."""

import trimesh

from grass_sim.bench.fleet import dense_mesh_file, fleet_specs, lanes
from grass_sim.config import FieldConfig


def test_lanes_are_spread_over_the_field_with_room_to_drive():
    field = FieldConfig(size=(1000.0, 1000.0))
    starts = lanes(field, 16)
    assert len(set(starts)) == 16
    xs, ys = zip(*starts)
    ox, oy = field.origin
    assert min(xs) >= ox and max(xs) + 40.0 <= ox + 1000.0
    assert min(ys) > oy and max(ys) < oy + 1000.0
    # 4 x 4 grid: neighbouring lanes 250 m apart along y.
    assert sorted(set(round(y - oy) for y in ys)) == [125, 375, 625, 875]


def test_dense_meshes_have_the_triangles_asked_for_and_keep_their_shape(tmp_path):
    path = dense_mesh_file('rover', 2_000)
    mesh = trimesh.load(path, force='mesh')          # an independent reader of the file
    assert len(mesh.faces) >= 2_000
    from grass_sim.vehicle import load_vehicle_mesh
    coarse = load_vehicle_mesh('builtin:rover')
    # Subdivision splits triangles in place: the same bounds, the same area (the PLY file
    # holds float32 vertices).
    assert abs(mesh.area - coarse.area) < 1e-5 * coarse.area
    assert (abs(mesh.bounds - coarse.bounds) < 1e-6).all()


def test_fleet_deals_the_meshes_in_turn():
    specs = fleet_specs(5, 2_000)
    assert [s.name for s in specs] == ['v00', 'v01', 'v02', 'v03', 'v04']
    assert specs[0].mesh == 'builtin:tank' and specs[4].mesh == 'builtin:tank'
    assert specs[0].tracked and specs[1].tracked and not specs[2].tracked
