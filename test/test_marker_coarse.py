# SPDX-License-Identifier: Apache-2.0
"""Marker tiles of untouched grass (issue 15, "Viewers that keep up" on the 2 km default field):

* a billboard tile with no patch of the blade level (d < d2) and no trampled patch is drawn
  coarse, one uniformly coloured marker of 2 x 2 quads 0.5 m wide (one 1 m quad while it fades
  into the ground), its alpha the mean of its patches' billboard alpha (eqs. 1, 5) rounded up
  to quarters (at least one); every other drawn tile keeps one quad per drawn patch
  (expectations from the patch centres' distances written out here, and the trampling from
  the field's own map);
* every blade of eq. 3 near the viewpoint is still drawn;
* a coarse tile is resent only when its alpha quarter or its 45 degree facing changes;
* on the 2 km field (drawn from a window) tile ids are the whole field's: after a window move
  a tile drawing the same is not resent, a tile that left the drawn area gets a DELETE, the
  viewer then holds what a full refresh draws, and a full refresh is a fraction of the
  one-marker redraw's points.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.lod import LodConfig
from grass_sim.core.simulation import Simulation
from grass_sim.io import cdr
from grass_sim.ros import markers
from grass_sim.ros.marker_tiles import TileContents, TileStream

D1, D2, D1P, D2P = 2.0, 3.0, 5.0, 7.0
LOD = LodConfig(blade_far=D1, billboard_far=D2, ground_near=D1P, ground_far=D2P)
ORIGIN = -8.0                      # the 16 m field's lower-left corner (x and y) [m]
PATCH = 0.25
N = 16                             # blades per patch (256 per cell)
VIEW = (0.3, -2.2, 0.0)
HEADER = cdr.HeaderSpec.from_nanoseconds(1, 'map')


@pytest.fixture(scope='module')
def driven() -> Simulation:
    """A 16 m field (no levels of detail in the simulation: the markers' own), the tank
    driven 1 m along y = 0."""
    sim = Simulation(FieldConfig(size=(16.0, 16.0), blades_per_cell=256), [VehicleSpec()],
                     SolverConfig(precision=3), device='cpu', threads=1)
    for k in range(11):
        sim.step({'tank': VehiclePose.from_xy_yaw(-1.0 + 0.1 * k, 0.0, 0.0, speed=5.0)}, 0.02)
    return sim


def full_refresh(builder, sim, view, contents=None, max_blades=1_000_000, lod=LOD):
    """{(ns, id): spec} of a full refresh for `view`."""
    scene = builder.capture(sim, lod, view, max_blades)
    [specs] = builder.stream_specs(scene, HEADER, contents or TileContents(),
                                   [TileStream(refresh_s=0.0)], 0)
    assert specs[0].action == cdr.DELETEALL
    return {(s.ns, s.id): s for s in specs[1:] if s.ns != 'vehicles'}


def patch_grid(view) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(64, 64) patch centres x, y [m] and their distance to `view`, row = y."""
    c = ORIGIN + (np.arange(64) + 0.5) * PATCH
    gx, gy = np.meshgrid(c, c)
    return gx, gy, np.hypot(gx - view[0], gy - view[1])


def billboard_alpha(d: np.ndarray) -> np.ndarray:
    """Eqs. 1 and 5 written out: Kb up to d2, 1 between the bands, 1 - Kt beyond."""
    kb = np.clip((d - D1) / (D2 - D1), 0.0, 1.0)
    kt = np.clip((d - D1P) / (D2P - D1P), 0.0, 1.0)
    return np.minimum(kb, 1.0 - kt)


def per_tile(a: np.ndarray) -> np.ndarray:
    """(16, 16) tiles (1 m cells, row = y) of (64, 64) patch values: (16, 16, 16)."""
    return a.reshape(16, 4, 16, 4).transpose(0, 2, 1, 3).reshape(16, 16, 16)


def test_untouched_tiles_beyond_the_blade_level_are_coarse_the_others_per_patch(driven):
    sim = driven
    builder = markers.GrassMarkers(sim, 0.005)
    drawn = full_refresh(builder, sim, VIEW)
    _, _, d = patch_grid(VIEW)
    alpha = per_tile(billboard_alpha(d))
    near = per_tile(d < D2).any(axis=2)                      # a patch of the blade level
    flat = per_tile(sim.patch_flattened()).max(axis=2)
    trampled = flat > 0.5 / 63                               # off upright's colour step
    assert trampled.sum() >= 10                               # the tank's tracks
    _, _, _, heights = sim.patch_state()
    heights = per_tile(heights.reshape(64, 64))
    billboards = {i: s for (ns, i), s in drawn.items() if ns == 'billboards'}
    want_tiles = {int(ty * 16 + tx) for ty, tx in zip(*np.nonzero((alpha > 0).any(axis=2)))}
    assert set(billboards) == want_tiles
    coarse = fine = fading = 0
    for tile, spec in billboards.items():
        ty, tx = divmod(tile, 16)
        x0, y0 = ORIGIN + tx, ORIGIN + ty
        quads = spec.points.reshape(-1, 6, 3)
        mid = 0.5 * (quads[:, 0] + quads[:, 1])              # bottom edges' midpoints
        width = np.linalg.norm(quads[:, 1] - quads[:, 0], axis=1)
        if near[ty, tx] or trampled[ty, tx]:
            fine += 1
            assert len(quads) == int((alpha[ty, tx] > 0).sum())     # a quad per drawn patch
            assert spec.colors is not None and len(spec.colors) == len(spec.points)
            np.testing.assert_allclose(width, PATCH, atol=1e-5)
            continue
        coarse += 1
        step = max(1, math.ceil(4.0 * alpha[ty, tx].mean() - 1e-4)) / 4.0
        assert is_coarse(spec)
        assert spec.color[3] == pytest.approx(step)
        if step < 1.0:                                        # fading: the tile, one quad
            fading += 1
            centres = np.array([[x0 + 0.5, y0 + 0.5]])
            h = heights[ty, tx].mean()[None]
        else:                                                 # 2 x 2 quads 0.5 m wide
            centres = np.array([[x0 + 0.25 + 0.5 * i, y0 + 0.25 + 0.5 * j]
                                for j in range(2) for i in range(2)])
            h = heights[ty, tx].reshape(2, 2, 2, 2).mean(axis=(1, 3)).ravel()
        assert len(quads) == len(centres)
        order = np.lexsort(mid[:, :2].T[::-1])
        np.testing.assert_allclose(mid[order, :2], centres[np.lexsort(centres.T[::-1])],
                                   atol=1e-5)
        np.testing.assert_allclose(width, 1.0 / len(centres) ** 0.5, atol=1e-5)
        np.testing.assert_allclose(quads[:, 2, 2], h[np.lexsort(centres.T[::-1])][
            np.argsort(order)], atol=1e-5)                    # upright, at rest height
        assert np.all(mid[:, 2] == 0.0)
    assert coarse >= 20 and fine >= 20 and 0 < fading < coarse


def test_every_blade_of_eq_3_near_the_viewpoint_is_drawn(driven):
    sim = driven
    builder = markers.GrassMarkers(sim, 0.005)
    drawn = full_refresh(builder, sim, VIEW)
    _, _, d = patch_grid(VIEW)
    kp = np.clip((D2 - d) / (D2 - D1), 0.0, 1.0)
    want = int(np.floor(N * kp + 1e-9).sum())
    got = sum(len(s.points) // 4 for (ns, _), s in drawn.items() if ns == 'blades')
    assert want > 1000 and got == want


def is_coarse(spec) -> bool:
    """Whether a billboard marker is a coarse tile's (one colour, no per-vertex colours)."""
    return spec.colors is None or len(spec.colors) == 0


def facing(tile: int, view) -> int:
    """A tile's facing step (45 degrees) towards `view`, from its centre."""
    ty, tx = divmod(tile, 16)
    return round(math.atan2(ORIGIN + ty + 0.5 - view[1], ORIGIN + tx + 0.5 - view[0])
                 / math.radians(45.0))


def test_a_coarse_tile_is_resent_only_when_its_alpha_quarter_or_facing_changes(driven):
    sim = driven
    builder = markers.GrassMarkers(sim, 0.005)
    contents, stream = TileContents(), TileStream(refresh_s=100.0)
    views = [(VIEW[0] + 0.07 * k, VIEW[1] + 0.05 * k, 0.0) for k in range(12)]
    held: dict = {}
    resent_coarse = kept_coarse = 0
    for k, view in enumerate(views):
        scene = builder.capture(sim, LOD, view, 1_000_000)
        [specs] = builder.stream_specs(scene, HEADER, contents, [stream], k * 10**8)
        sent = {s.id: s for s in specs if s.ns == 'billboards' and s.action == cdr.ADD}
        if k:
            _, _, d = patch_grid(view)
            _, _, d0 = patch_grid(views[k - 1])
            step, step0 = (np.maximum(1, np.ceil(4.0 * per_tile(billboard_alpha(v)).mean(
                axis=2) - 1e-4)) for v in (d, d0))
            for tile, spec in held.items():
                if not is_coarse(spec):
                    continue                                  # per patch
                ty, tx = divmod(tile, 16)
                same = step[ty, tx] == step0[ty, tx] and facing(tile, view) == facing(
                    tile, views[k - 1])
                if tile in sent and is_coarse(sent[tile]):
                    resent_coarse += 1
                    assert not same, f'coarse tile {tile} resent unchanged'
                elif same:
                    kept_coarse += 1
        for s in specs:
            if s.ns == 'billboards':
                if s.action == cdr.DELETE:
                    held.pop(s.id, None)
                elif s.action == cdr.ADD:
                    held[s.id] = s
    assert resent_coarse > 0 and kept_coarse > 10 * resent_coarse


# ---- the 2 km field: drawn from a window ---------------------------------------------------

def test_tiles_keep_their_ids_across_a_window_move_on_a_2_km_field():
    sim = Simulation(FieldConfig(size=(2000.0, 2000.0)), [VehicleSpec()], device='cpu',
                     threads=1)
    lod = LodConfig()
    builder = markers.GrassMarkers(sim, 0.005)
    assert builder.windowed
    contents, stream, viewer = TileContents(), TileStream(refresh_s=100.0), {}

    def update(view, now):
        scene = builder.capture(sim, lod, view, 25_000)
        [specs] = builder.stream_specs(scene, HEADER, contents, [stream], now)
        before = dict(viewer)
        for s in specs:
            if s.action == cdr.DELETEALL:
                viewer.clear()
            elif s.action == cdr.DELETE:
                viewer.pop((s.ns, s.id), None)
            elif s.ns != 'vehicles':
                viewer[(s.ns, s.id)] = s
        return scene, specs, before

    first_view = (3.0, 2.0, 0.0)
    update(first_view, 0)
    window = builder.window
    view = (first_view[0] + 20.0, first_view[1], 0.0)       # past the 16 m margin
    scene, specs, before = update(view, 10**8)
    assert builder.window != window and specs[0].action != cdr.DELETEALL
    sent = {(s.ns, s.id) for s in specs if s.action == cdr.ADD and s.ns != 'vehicles'}
    deleted = {(s.ns, s.id) for s in specs if s.action == cdr.DELETE}
    fresh = full_refresh(markers.GrassMarkers(sim, 0.005), sim, view, max_blades=25_000,
                         lod=lod)
    for ns in ('billboards', 'ground'):
        assert {k for k in viewer if k[0] == ns} == {k for k in fresh if k[0] == ns}
    assert {k for k in before if k not in fresh} == deleted
    same = [k for k in fresh if k in before and k[0] == 'billboards'
            and np.array_equal(fresh[k].points, before[k].points)
            and fresh[k].color == before[k].color]
    assert len(same) > 100 and not sent & set(same)         # not resent
    assert len(sent) <= len(fresh) - len(same)
    # Ids name tiles of the whole field (1 m, from its lower-left corner (-1000, -1000)).
    for (ns, tile), s in fresh.items():
        if ns in ('billboards', 'ground') and len(s.points):
            ty, tx = divmod(tile, 2000)
            quads = s.points.reshape(-1, 6, 3)
            middle = (0.5 * (quads[:, 0] + quads[:, 2]) if ns == 'ground'
                      else 0.5 * (quads[:, 0] + quads[:, 1]))[:, :2]
            assert np.all(np.floor(middle[:, 0] + 1000.0) == tx), (ns, tile)
            assert np.all(np.floor(middle[:, 1] + 1000.0) == ty), (ns, tile)
    # The full refresh is a fraction of the one-marker redraw's points: the billboards out to
    # ground_far are mostly coarse (at most 96 points for a tile within billboard_far of the
    # viewpoint, widened by a tile's diagonal, else 24), none per patch beyond.
    points = {ns: sum(len(s.points) for (n, _), s in fresh.items() if n == ns)
              for ns in ('billboards', 'ground')}
    redraw = {s.ns: len(s.points) for s in builder.specs(scene, HEADER) if s.points is not None}
    r_near, r_far = lod.billboard_far + 1.5, lod.ground_far + 1.5
    bound = 96 * math.pi * r_near ** 2 + 24 * math.pi * r_far ** 2
    assert points['billboards'] <= bound < 0.5 * redraw['billboards']
