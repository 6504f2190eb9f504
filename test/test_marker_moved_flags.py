# SPDX-License-Identifier: Apache-2.0
"""The resident step's per-patch moved flags (`SolverCache.moved`, OR-ed by `finish_patches`,
taken by the markers once per update): the flags name exactly the patches the host-culled
step lists as deformed (`SolverCache.touched`: the independent expectation, a twin simulation
stepped the same way on the host path), also with levels of detail and on a lazily resident
field whose storage grows; after resident steps the marker tiles rebuild only the blade tiles
holding such patches (spied), and their messages equal those of a full rebuild (a fresh set of
tiles built from the same scene)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from grass_sim import FieldConfig, LodConfig, Simulation, SolverConfig, VehiclePose, VehicleSpec
from grass_sim.io import cdr
from grass_sim.ros import markers
from grass_sim.ros.marker_tiles import TileContents, TileStream
from grass_sim.solver.solver import SolverTrample

FIELD = FieldConfig(size=(24.0, 8.0), blades_per_cell=64, patches_per_cell=2)
LOD = LodConfig(blade_far=2.0, billboard_far=3.0, ground_near=6.0, ground_far=8.0,
                vehicle_radius=5.0)
DRAW = LodConfig(blade_far=3.0, billboard_far=4.0, ground_near=6.0, ground_far=8.0)
HEADER = cdr.HeaderSpec.from_nanoseconds(1, 'map')


def make(resident: bool, lod: LodConfig | None = None, residency: str = 'all') -> Simulation:
    sim = Simulation(FIELD, [VehicleSpec(scale=(0.5, 0.5, 0.5))], SolverConfig(precision=3),
                     device='cpu', threads=1, lod=lod, residency=residency)
    if resident:
        sim.solver = SolverTrample(sim.model, sim.solver_config, threads=1, resident=True)
    assert sim.solver.takes_resident == resident
    return sim


def pose(k: int) -> dict[str, VehiclePose]:
    """The tank drives +x along the field's middle, turning a little."""
    return {'tank': VehiclePose.from_xy_yaw(-9.0 + 0.2 * k, 0.3, 0.01 * k, speed=10.0)}


def grid_of(sim: Simulation, storage: np.ndarray) -> set[int]:
    """Flat grid patches of storage slots (`TilePool.grid_index`)."""
    grid = sim.model.pool.grid_index()[np.asarray(storage, np.int64)]
    return set(grid[grid >= 0].tolist())


@pytest.mark.parametrize('lod, residency', [(None, 'all'), (LOD, 'all'), (LOD, 'lazy')],
                         ids=['plain', 'lod', 'lod_lazy'])
def test_moved_flags_are_the_host_steps_touched_patches(lod, residency) -> None:
    host, dev = make(False, lod, residency), make(True, lod, residency)
    if lod is not None:
        for sim in (host, dev):
            sim.set_viewpoint(-6.0, 0.0, 0.0)
    sizes, seen = set(), 0
    for k in range(45):
        if k == 25 and lod is not None:       # patches leave and enter blade level
            for sim in (host, dev):
                sim.set_viewpoint(1.0, 1.0, math.pi)
        poses = pose(k) if k < 35 else {}     # then the grass springs back
        host.step(poses, 0.02)
        dev.step(poses, 0.02)
        cache = dev.solver.cache(dev.state)
        assert cache.last_resident and not host.solver.cache(host.state).last_resident
        assert cache.moved.shape == (dev.model.patch_count,)
        sizes.add(dev.model.patch_count)
        want = grid_of(host, host.solver.cache(host.state).touched)
        got = grid_of(dev, cache.take_moved())
        assert got == want
        assert not cache.moved.numpy().any()          # taken: cleared
        seen += bool(want)
    assert seen > 20                                  # the drive moved patches most steps
    if residency == 'lazy':
        assert len(sizes) > 1                         # the storage grew on the way
    np.testing.assert_array_equal(dev.state.nodes.numpy(), host.state.nodes.numpy())


def spy_blade_tiles(contents: TileContents) -> list[int]:
    """Record the blade tiles `contents` is given rebuilt (`put_tile`)."""
    rebuilt: list[int] = []
    put = contents.put_tile

    def spy(ns_tile, new, threshold):
        if ns_tile[0] == 'blades':
            rebuilt.append(ns_tile[1])
        put(ns_tile, new, threshold)

    contents.put_tile = spy
    return rebuilt


def as_dict(specs: list[cdr.MarkerSpec]) -> dict:
    """A message's grass markers by (ns, id): type, scale, colour, points, colours."""
    out = {}
    for s in specs:
        if s.action == cdr.DELETEALL or s.ns == 'vehicles':
            continue
        out[(s.ns, s.id)] = (s.type, tuple(s.scale), s.color,
                             np.asarray(s.points).tobytes(),
                             None if s.colors is None else np.asarray(s.colors).tobytes())
    return out


def test_markers_rebuild_only_the_tiles_resident_steps_moved() -> None:
    host, dev = make(False), make(True)
    builder = markers.GrassMarkers(dev, 0.005)
    contents, stream = TileContents(), TileStream(refresh_s=0.0)   # exact every update
    rebuilt = spy_blade_tiles(contents)
    view = (-4.0, 0.0, 0.0)
    moved: set[int] = set()
    partial = 0
    for k in range(40):
        poses = pose(k) if k < 30 else {}
        host.step(poses, 0.02)
        dev.step(poses, 0.02)
        builder.note_step(dev)
        moved |= grid_of(host, host.solver.cache(host.state).touched)
        if k % 5 != 4:
            continue
        scene = builder.capture(dev, DRAW, view, 100000)
        rebuilt.clear()
        [specs] = builder.stream_specs(scene, HEADER, contents, [stream], k)
        drawn = scene.selection.patches[scene.selection.counts > 0]
        drawn_tiles = set(builder.patch_tile[drawn].tolist())
        if k > 4:       # the first update builds everything
            want = set(builder.patch_tile[np.intersect1d(drawn, sorted(moved))].tolist())
            assert set(rebuilt) == want
            partial += 0 < len(want) < len(drawn_tiles)
        moved.clear()
        # The independent expectation: every tile rebuilt from the same scene.
        [full] = builder.stream_specs(scene, HEADER, TileContents(), [TileStream(0.0)], k)
        assert as_dict(specs) == as_dict(full)
    assert partial >= 3          # updates that rebuilt some drawn blade tiles, not all


def test_markers_after_resident_lod_steps_on_a_lazy_field_equal_a_full_rebuild() -> None:
    """Levels change and tiles are planted on the way (the storage slots the flags name
    change with them): the streamed tiles still equal a full rebuild at every update."""
    dev = make(True, LOD, 'lazy')
    dev.plant_ahead_s = ()            # the tiles planted as reached, between the updates
    dev.set_viewpoint(-6.0, 0.0, 0.0)
    builder = markers.GrassMarkers(dev, 0.005)
    assert not builder.windowed
    contents, stream = TileContents(), TileStream(refresh_s=0.0)
    rebuilt = spy_blade_tiles(contents)
    versions, partial = set(), 0
    for k in range(40):
        if k == 25:
            dev.set_viewpoint(1.0, 1.0, math.pi)
        dev.step(pose(k) if k < 32 else {}, 0.02)
        builder.note_step(dev)
        if k % 4 != 3:
            continue
        versions.add(dev.model.pool.version)
        scene = builder.capture(dev, LOD, (0.0, 0.0, 0.0), 100000)
        rebuilt.clear()
        [specs] = builder.stream_specs(scene, HEADER, contents, [stream], k)
        [full] = builder.stream_specs(scene, HEADER, TileContents(), [TileStream(0.0)], k)
        assert as_dict(specs) == as_dict(full)
        drawn = scene.selection.patches[scene.selection.counts > 0]
        partial += k > 3 and len(set(rebuilt)) < len(set(builder.patch_tile[drawn].tolist()))
    assert len(versions) > 1          # tiles were planted between updates
    assert partial >= 3
