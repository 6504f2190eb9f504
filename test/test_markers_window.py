# SPDX-License-Identifier: Apache-2.0
"""Markers of a huge lazily resident field are drawn from a window around the viewpoint
(`GrassMarkers.windowed`, issue 15): on a 2 km x 2 km field (64 M patches nominal) every
per-patch array of the markers is the window's, and what they draw equals what the markers of a
small field resident whole draw, the two fields sharing their lower-left corner (the same tiles
and blades, `field.plant_tile`) and driven alike. A viewer following the delta stream across a
move of the window ends with the full redraw's blades."""

from __future__ import annotations

import tracemalloc

from lazy_support import driven_pair
import numpy as np
import pytest

from grass_sim import Simulation
from grass_sim.core.lod import LodConfig
from grass_sim.io import cdr
from grass_sim.ros import markers
from grass_sim.ros.marker_tiles import TileContents, TileStream

LOD = LodConfig(blade_far=2.0, billboard_far=3.0, ground_near=5.0, ground_far=7.0)
VIEW = (-4.0, 0.3, 0.0)
MAX_BLADES = 200_000
HEADER = cdr.HeaderSpec.from_nanoseconds(1, 'map')


@pytest.fixture(scope='module')
def pair() -> tuple[Simulation, Simulation]:
    return driven_pair()


def segments(points: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """LINE_LIST points and colours as sorted rows (start, end, colour of the start)."""
    rows = np.column_stack([np.asarray(points, np.float64).reshape(-1, 6),
                            np.asarray(colors, np.float64)[0::2]])
    return rows[np.lexsort(rows.T[::-1])]


def test_the_window_draws_what_the_whole_small_field_draws(pair):
    small, big = pair
    a, b = markers.GrassMarkers(small, 0.005), markers.GrassMarkers(big, 0.005)
    assert not a.windowed and b.windowed
    tracemalloc.start()
    try:
        scene_b = b.capture(big, LOD, VIEW, MAX_BLADES)
        specs_b = {s.ns: s for s in b.specs(scene_b, HEADER)}
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 64e6          # a float32 per nominal patch alone would be 256 MB
    # The window: the cells within ground_far (7 m) of the viewpoint, columns 13..27 and rows
    # 9..23 of the field (corner (-24, -16)), and 16 cells around them, cut at the field's
    # lower-left edge.
    assert b.window == (0, 44, 0, 40)
    x0, x1, y0, y1 = b.window
    n = (x1 - x0) * (y1 - y0) * 16
    for array in (b.centers, b.heights, b.patch_tile, b._moved_at, b._store,
                  scene_b.patch_flat, scene_b.levels.level.ravel()):
        assert len(array) == n
    scene_a = a.capture(small, LOD, VIEW, MAX_BLADES)
    specs_a = {s.ns: s for s in a.specs(scene_a, HEADER)}
    blades_a = segments(specs_a['blades'].points, specs_a['blades'].colors)
    blades_b = segments(specs_b['blades'].points, specs_b['blades'].colors)
    assert len(blades_a) > 1000 and np.array_equal(blades_a, blades_b)
    # Billboards: the same quads' bottom edges' midpoints (patch centres, float32 on the
    # small field, float64 here); their heights those of the small field where the patch is
    # resident, else the mean rest height (0.21 m: nothing planted for drawing alone).
    qa, qb = specs_a['billboards'].points, specs_b['billboards'].points
    assert len(qa) == len(qb) > 0
    mid = lambda p: 0.5 * (p[0::6] + p[1::6])              # noqa: E731
    order = lambda m: np.lexsort(np.round(m[:, :2], 4).T[::-1])   # noqa: E731
    ma, mb = mid(qa)[order(mid(qa))], mid(qb)[order(mid(qb))]
    np.testing.assert_allclose(ma[:, :2], mb[:, :2], atol=1e-5)
    top = lambda p: p[2::6, 2][order(mid(p))]               # noqa: E731 - a top corner
    ha, hb = top(qa), top(qb)
    same = np.isclose(ha, hb, atol=1e-6)
    assert same.mean() > 0.1 and np.all(hb[~same] > 0.05)
    # Ground: the window's map, inside the window.
    ground = specs_b['ground'].points
    assert len(ground) and ground[:, 0].min() >= b.field.origin[0] - 1e-9
    assert ground[:, 0].max() <= b.field.origin[0] + b.field.size[0] + 1e-9


def test_a_viewer_following_the_stream_across_a_window_move_ends_with_the_redraw(pair):
    _, big = pair
    builder = markers.GrassMarkers(big, 0.005)
    stream, contents, viewer = TileStream(refresh_s=100.0), TileContents(), {}

    def update(view, now):
        scene = builder.capture(big, LOD, view, 20_000)
        [specs] = builder.stream_specs(scene, HEADER, contents, [stream], now)
        for s in specs:
            if s.action == cdr.DELETEALL:
                viewer.clear()
            elif s.action == cdr.DELETE:
                viewer.pop((s.ns, s.id), None)
            else:
                viewer[(s.ns, s.id)] = s
        return scene, specs

    update(VIEW, 0)
    first = builder.window
    far = (VIEW[0] + 200.0, VIEW[1] + 150.0, 0.0)
    scene, specs = update(far, 10**8)
    assert builder.window != first and specs[0].action != cdr.DELETEALL      # a delta
    assert any(s.action == cdr.DELETE for s in specs)
    full = {s.ns: s for s in builder.specs(scene, HEADER)}
    blades = np.concatenate([s.points for (ns, _), s in viewer.items() if ns == 'blades'])
    # The redraw's 4 segments per blade; the tiles draw 2 of them (nodes 0-2, 2-4).
    want = np.asarray(full['blades'].points, np.float64).reshape(-1, 8, 3)[:, [0, 3, 3, 7]]
    got = np.asarray(blades, np.float64).reshape(-1, 4, 3)
    order = lambda b: b[np.lexsort(b[:, 0].T[::-1])]       # noqa: E731 - by root
    assert got.shape == want.shape and np.allclose(order(got), order(want), atol=1e-6)
    roots = got[:, 0, :2]
    assert np.all(np.hypot(roots[:, 0] - far[0], roots[:, 1] - far[1]) < LOD.billboard_far + 1)
    assert big.resident_tiles > 0
