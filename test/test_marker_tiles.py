# SPDX-License-Identifier: Apache-2.0
"""Marker tiles: the scene a viewer rebuilds from the delta stream (ADD / DELETE / DELETEALL
per (ns, id), as RViz applies them) equals a full redraw (within the movement threshold
between full refreshes, exactly at them; blades with 2 segments and one colour per marker;
billboards per patch where a tile is not drawn coarse);
unchanged tiles are not resent, tiles leaving the drawn area are deleted, full refreshes come
every markers.refresh_s, a marker is resent only past the movement threshold, the vehicles'
mesh file loads in trimesh, and bad markers.refresh_s values are refused."""

from __future__ import annotations

import math
from urllib.parse import unquote, urlparse

import numpy as np
import pytest
import trimesh

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.lod import LodConfig
from grass_sim.core.parameters import all_params
from grass_sim.core.settings import settings_from_values
from grass_sim.core.simulation import Simulation
from grass_sim.errors import ParameterError
from grass_sim.io import cdr
from grass_sim.ros import markers
from grass_sim.ros.marker_tiles import (
    MOVE_THRESHOLD,
    TileContents,
    TileGrid,
    TileMarker,
    TileStream,
)
from grass_sim.vehicle import load_vehicle_mesh

LOD = LodConfig(blade_far=2.0, billboard_far=3.0, ground_near=5.0, ground_far=7.0)
MAX_BLADES = 3000
HEADER = cdr.HeaderSpec.from_nanoseconds(1, 'map')


@pytest.fixture(scope='module')
def sim() -> Simulation:
    return Simulation(FieldConfig(size=(10.0, 10.0), blades_per_cell=256), [VehicleSpec()],
                      SolverConfig(precision=3), device='cpu')


def apply(scene: dict, specs: list[cdr.MarkerSpec]) -> None:
    """Apply one MarkerArray to a viewer's scene as RViz does."""
    for s in specs:
        if s.action == cdr.DELETEALL:
            scene.clear()
        elif s.action == cdr.DELETE:
            scene.pop((s.ns, s.id), None)
        else:
            scene[(s.ns, s.id)] = s


def segments(points: np.ndarray) -> np.ndarray:
    """LINE_LIST points as sorted rows of (start, end) segments."""
    rows = np.asarray(points, np.float64).reshape(-1, 6)
    return rows[np.lexsort(rows.T[::-1])]


def drive(sim: Simulation, builder, stream: TileStream, contents: TileContents, steps: int,
          viewer: dict, x0: float = -3.0, t0: float = 0.0, note: bool = True):
    """Drive the tank along +x, an update every 5 steps (each step noted to the builder
    unless `note` is False); yields (update specs, scene, viewer before the update)."""
    for k in range(steps):
        pose = VehiclePose.from_xy_yaw(x0 + 0.1 * k, 0.0, 0.0, speed=5.0)
        sim.step({'tank': pose}, 0.02)
        if note:
            builder.note_step(sim)
        if k % 5 == 4:
            now = int((t0 + 0.02 * (k + 1)) * 1e9)
            scene = builder.capture(sim, LOD, (x0 + 0.1 * k, 0.0, 0.0), MAX_BLADES)
            [specs] = builder.stream_specs(scene, HEADER, contents, [stream], now)
            before = dict(viewer)
            apply(viewer, specs)
            yield specs, scene, before


def blades_by_root(points: np.ndarray, per: int) -> np.ndarray:
    """(k, per, 3) blades of LINE_LIST points, sorted by their root (which never moves)."""
    blades = np.asarray(points, np.float64).reshape(-1, per, 3)
    return blades[np.lexsort(blades[:, 0].T[::-1])]


@pytest.mark.parametrize('note', [True, False])
def test_stream_rebuilds_the_full_redraw(sim: Simulation, note: bool) -> None:
    sim.reset()
    builder = markers.GrassMarkers(sim, 0.005)
    stream, contents, viewer = TileStream(refresh_s=0.5), TileContents(), {}
    deltas = 0
    for specs, scene, _ in drive(sim, builder, stream, contents, 40, viewer, note=note):
        full_refresh = specs[0].action == cdr.DELETEALL
        deltas += not full_refresh
        full = {s.ns: s for s in builder.specs(scene, HEADER)}   # the one-marker redraw
        blades = [s for (ns, _), s in viewer.items() if ns == 'blades']
        got = blades_by_root(np.concatenate([s.points for s in blades]), 4)
        # The redraw's 4 segments per blade (8 points: nodes 0-1, 1-2, 2-3, 3-4); the
        # tiles draw 2 of them: nodes 0-2, 2-4.
        redraw = blades_by_root(full['blades'].points, 8)
        want = redraw[:, [0, 3, 3, 7]]
        assert got.shape == want.shape
        tolerance = 1e-6 if full_refresh else MOVE_THRESHOLD + 1e-6
        moved = np.linalg.norm(got - want, axis=2)
        assert moved.max() <= tolerance
        # One colour per marker, alpha = the redraw's vertex alpha Kp rounded up to quarters.
        alpha = blades_by_root(np.concatenate([
            np.column_stack([s.points[:, :2], np.full(len(s.points), s.color[3])])
            for s in blades]), 4)[:, 0, 2]
        assert all(s.colors is None or len(s.colors) == 0 for s in blades)
        redraw_alpha = full['blades'].colors[0::8, 3][
            np.lexsort(full['blades'].points.reshape(-1, 8, 3)[:, 0].T[::-1])]
        assert np.all((alpha >= redraw_alpha - 1e-6) & (alpha <= redraw_alpha + 0.25 + 1e-6))
        # Every tile's lines lie in that tile (brute force over the tile squares).
        for s in blades:
            roots = s.points[0::4]
            edge = builder.tiles.tile_size
            tile = s.id // markers.BLADE_MARKERS_PER_TILE
            tx, ty = tile % builder.tiles.tiles_x, tile // builder.tiles.tiles_x
            x0, y0 = sim.field.origin[0] + tx * edge, sim.field.origin[1] + ty * edge
            assert np.all((roots[:, 0] >= x0 - 0.5) & (roots[:, 0] <= x0 + edge + 0.5))
            assert np.all((roots[:, 1] >= y0 - 0.5) & (roots[:, 1] <= y0 + edge + 0.5))
        # Billboards: the redraw's quads (one per patch) tile by tile; a tile drawn per patch
        # holds the same quads' bottom edges' midpoints (patch centres), the others are
        # coarse tiles (one colour, test_marker_coarse) of tiles the redraw draws.
        mid = lambda p: np.round(0.5 * (p[0::6] + p[1::6]), 6)                   # noqa: E731
        redraw_mid = mid(full['billboards'].points)
        edge = builder.tiles.tile_size
        redraw_tile = (np.floor((redraw_mid[:, 1] - sim.field.origin[1]) / edge)
                       * builder.tiles.tiles_x
                       + np.floor((redraw_mid[:, 0] - sim.field.origin[0]) / edge)).astype(int)
        billboards = {i: s for (ns, i), s in viewer.items() if ns == 'billboards'}
        fine = {i for i, s in billboards.items() if s.colors is not None and len(s.colors)}
        assert set(billboards) == set(redraw_tile.tolist()) and fine
        quads = np.concatenate([billboards[i].points for i in fine])
        in_fine = np.isin(redraw_tile, list(fine))
        np.testing.assert_allclose(np.sort(mid(quads), axis=0),
                                   np.sort(redraw_mid[in_fine], axis=0), atol=1e-5)
        # Vehicles: one mesh marker at the tank's pose.
        tank = viewer[('vehicles', 0)]
        assert tank.type == cdr.MESH_RESOURCE
        assert tank.pose.position == pytest.approx(scene.poses['tank'].position)
    assert deltas == 6                      # 8 updates, full ones at 0.1 s and 0.6 s


def test_a_marker_is_resent_past_the_movement_threshold() -> None:
    contents, stream = TileContents(), TileStream(refresh_s=100.0)
    points = np.zeros((4, 3))

    def put(dz: float, items=(1, 2)) -> None:
        moved = points.copy()
        moved[3, 2] = dz                    # the last vertex (a tip) moves up by dz [m]
        contents.put_tile(('blades', 0), {('blades', 5): TileMarker(
            cdr.LINE_LIST, (0.01, 0.0, 0.0), moved, None, (0.2, 0.5, 0.1, 1.0),
            np.array(items))}, MOVE_THRESHOLD)

    put(0.0)
    assert stream.plan(contents, 0)[1] == [('blades', 5)]          # the first: full
    put(0.6 * MOVE_THRESHOLD)                                     # within: not resent
    assert stream.plan(contents, 10**8)[1] == [] and contents.pending
    put(1.2 * MOVE_THRESHOLD)           # 1.2 threshold from what the viewer holds: resent
    assert stream.plan(contents, 2 * 10**8)[1] == [('blades', 5)]
    assert not contents.pending
    held = contents.markers[('blades', 5)].points[3, 2]
    assert held == pytest.approx(1.2 * MOVE_THRESHOLD)
    put(held, items=(1, 3))                  # other blades, same place: resent
    assert stream.plan(contents, 3 * 10**8)[1] == [('blades', 5)]
    put(held + 0.1 * MOVE_THRESHOLD, items=(1, 3))
    contents.put_tile(('blades', 0), {}, MOVE_THRESHOLD)         # the tile left: deleted
    assert stream.plan(contents, 4 * 10**8)[2] == [('blades', 5)]


@pytest.mark.parametrize('journal_factor', [4, 0], ids=['journal', 'journal_cleared'])
def test_streams_send_what_differs_from_what_they_hold(journal_factor, monkeypatch) -> None:
    """Two viewers planning at different times (one every update, one every third) get, in
    each message, exactly the markers whose version differs from the one they hold and a
    DELETE for each they hold that is gone (brute force over every marker), whether the
    contents' journal is read or was cleared meanwhile; applied, they hold the contents."""
    from grass_sim.ros import marker_tiles

    monkeypatch.setattr(marker_tiles, 'JOURNAL_FACTOR', journal_factor)
    if journal_factor == 0:
        monkeypatch.setattr(marker_tiles, 'JOURNAL_SLACK', 5)     # cleared every few puts
    rng = np.random.default_rng(3)
    contents = TileContents()
    streams = [TileStream(refresh_s=100.0), TileStream(refresh_s=100.0)]
    held: list[dict] = [{}, {}]
    for update in range(60):
        for tile in rng.choice(40, size=8, replace=False):
            count = int(rng.integers(0, 3))       # 0: the tile leaves
            contents.put_tile(('ground', int(tile)), {('ground', int(tile) * 10 + k): TileMarker(
                cdr.TRIANGLE_LIST, (1.0, 1.0, 1.0), rng.integers(0, 3, (3, 3)).astype(float),
                None) for k in range(count)}, 0.0)
        for which, (stream, viewer) in enumerate(zip(streams, held)):
            if which == 1 and update % 3:
                continue
            now = {key: m.version for key, m in contents.markers.items()}
            full, send, gone = stream.plan(contents, update * 10**8)
            if full:
                viewer.clear()
            else:
                assert set(send) == {k for k, v in now.items() if viewer.get(k) != v}
                assert set(gone) == set(viewer) - set(now)
                assert len(send) == len(set(send)) and len(gone) == len(set(gone))
            for key in gone:
                del viewer[key]
            viewer.update((key, now[key]) for key in send)
            assert viewer == now
    assert (contents.epoch > 0) == (journal_factor == 0)


def test_unchanged_tiles_are_not_resent(sim: Simulation) -> None:
    sim.reset()
    builder = markers.GrassMarkers(sim, 0.005)
    stream, contents, viewer = TileStream(refresh_s=100.0), TileContents(), {}
    sent = 0
    for specs, _, before in drive(sim, builder, stream, contents, 30, viewer):
        if specs[0].action == cdr.DELETEALL:
            continue
        for s in specs:
            if s.action == cdr.ADD and s.ns != 'vehicles':
                sent += 1
                old = before.get((s.ns, s.id))
                assert old is None or not (          # a coarse tile's alpha is its `color`
                    np.array_equal(old.points, s.points) and np.array_equal(old.colors, s.colors)
                    and old.color == s.color)
    assert sent > 0
    # No step, same viewpoint: nothing of the grass is sent again.
    scene = builder.capture(sim, LOD, (-0.1, 0.0, 0.0), MAX_BLADES)
    builder.stream_specs(scene, HEADER, contents, [stream], 2 * 10**9)
    [again] = builder.stream_specs(scene, HEADER, contents, [stream], 3 * 10**9)
    assert [s.ns for s in again] == ['vehicles']


def test_tiles_leaving_the_drawn_area_are_deleted(sim: Simulation) -> None:
    sim.reset()
    builder = markers.GrassMarkers(sim, 0.005)
    stream, contents, viewer = TileStream(refresh_s=100.0), TileContents(), {}
    near = builder.capture(sim, LOD, (-3.0, -3.0, 0.0), MAX_BLADES)
    apply(viewer, builder.stream_specs(near, HEADER, contents, [stream], 0)[0])
    far = builder.capture(sim, LOD, (3.0, 3.0, 0.0), MAX_BLADES)
    [specs] = builder.stream_specs(far, HEADER, contents, [stream], 10**8)
    deleted = {(s.ns, s.id) for s in specs if s.action == cdr.DELETE}
    old_blades = {key for key in viewer if key[0] == 'blades'}
    apply(viewer, specs)
    new_blades = {key for key in viewer if key[0] == 'blades'}
    assert old_blades - new_blades and old_blades - new_blades <= deleted
    # The tiles drawn as blades around the new viewpoint: within blade reach of it.
    centers = builder.tiles.tile_center([key[1] // markers.BLADE_MARKERS_PER_TILE
                                         for key in new_blades])
    reach = LOD.billboard_far + builder.tiles.tile_size
    assert np.all(np.hypot(centers[:, 0] - 3.0, centers[:, 1] - 3.0) < reach)


def test_full_refresh_every_refresh_s() -> None:
    contents = TileContents()
    contents.update({('ground', 3): TileMarker(cdr.TRIANGLE_LIST, (1.0, 1.0, 1.0),
                                               np.zeros((6, 3)), np.ones((6, 4), np.float32))})
    stream = TileStream(refresh_s=2.0)
    full = [t for t in np.arange(0.0, 6.0, 0.1)
            if stream.plan(contents, int(round(t * 1e9)))[0]]
    assert full == pytest.approx([0.0, 2.0, 4.0])
    assert stream.plan(contents, 10**9)[0]          # the clock went back: full again
    every = TileStream(refresh_s=0.0)
    assert all(every.plan(contents, k * 10**8)[0] for k in range(5))


def test_vehicle_mesh_file_loads_with_the_tank_triangles(sim: Simulation, tmp_path) -> None:
    builder = markers.GrassMarkers(sim, 0.005)
    triangles = len(load_vehicle_mesh('builtin:tank').faces)
    path = markers.export_vehicle_mesh(builder.vehicle_points['tank'], tmp_path)
    assert len(trimesh.load(path, force='mesh').faces) == triangles
    uri = builder.mesh_uris()['tank']
    loaded = trimesh.load(unquote(urlparse(uri).path), force='mesh')
    assert urlparse(uri).scheme == 'file' and len(loaded.faces) == triangles
    # Vertices in the vehicle frame: the mesh's own bounds.
    np.testing.assert_allclose(loaded.bounds, load_vehicle_mesh('builtin:tank').bounds,
                               atol=1e-5)


@pytest.mark.parametrize('value', [-1.0, math.nan, math.inf])
def test_bad_refresh_s_is_a_one_line_error(value: float) -> None:
    values = {p.name: p.default for p in all_params(['tank'])}
    values['markers.refresh_s'] = value
    with pytest.raises(ParameterError, match='markers.refresh_s') as info:
        settings_from_values(values)
    assert '\n' not in str(info.value)


def test_tile_grid_maps_cells_both_ways() -> None:
    grid = TileGrid(cells_x=7, cells_y=5, tile_cells=2, patches_per_cell=2)
    assert (grid.tiles_x, grid.tiles_y, grid.count) == (4, 3, 12)
    seen = []
    for tile in range(grid.count):
        rows, cols = grid.cells_of(tile)
        assert np.all(grid.tile_of(rows, cols) == tile)
        seen.extend(zip(rows.tolist(), cols.tolist()))
    assert sorted(seen) == [(r, c) for r in range(5) for c in range(7)]
    # Patch (row 5, col 9) of 2 x 2 patches per cell is in cell (2, 4): tile 1 * 4 + 2.
    assert grid.tile_of_patch(5 * 14 + 9) == 6
