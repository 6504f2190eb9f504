# SPDX-License-Identifier: Apache-2.0
"""Marker geometry of the grass by level of detail, as numpy arrays (no rclpy).

What `~/markers` shows follows the levels of `grass_sim.core.lod` (paper §2.2, eqs. 1-5), from the
simulation's snapshot (`Simulation.snapshot().levels`) when it runs with a `LodConfig`, else
computed for drawing alone from the same bands and the viewpoint given:

* `blades` (LINE_LIST): the blades of level-0 patches, thinned to the first K = floor(n Kp(d))
  of each patch's fixed `draw_order` (eq. 3), vertex alpha Kp (eq. 2), coloured from the root
  colour to a tip colour by flattening. At most `max_blades` blades: when the blade level holds
  more, the patches nearest the viewpoint keep their blades and the others become billboards.
* `billboards` (TRIANGLE_LIST): one quad per patch facing the viewpoint, as wide as the patch;
  its bottom edge on the ground at the patch centre, its top edge at bottom + height * slope
  (the simulation's billboard slope, so tilted billboards are tilted quads; upright and lowered
  by the flattened fraction where no slope is known); vertex alpha Kb in [d1, d2], 1 between
  the bands, Kb' = 1 - Kt in [d1', d2'] (eqs. 1, 5).
* `ground` (TRIANGLE_LIST): blocks of the trampling map at z = 0 coloured by it, vertex alpha
  Kt (eq. 4) from each corner's distance; blocks that are fully transparent are left out.
* nothing of the grass in cells culled by the field of view (their alphas and K are 0).
* `vehicles` (TRIANGLE_LIST): each placed vehicle's mesh at its pose.

All coordinates are in the map frame [m]. `MarkerScene` is what `GrassMarkers.capture` copies
from the simulation's snapshot (call it under the simulation's lock; it never sets the
simulation's viewpoint, an input); `GrassMarkers.specs` then builds the
`cdr.MarkerSpec` list without touching the simulation. The colours and the geometry of the
layers are `grass_sim.ros.marker_geometry`'s (re-exported here). The offline replay shares
`ground` and `vehicle_markers`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from grass_sim.core.control import VehiclePose
from grass_sim.core.lod import compute_levels, LodConfig, PatchLevels
from grass_sim.io import cdr
from grass_sim.ros.marker_geometry import (  # noqa: F401 - re-exported: replay and tests
    billboard_quads,
    blade_lines,
    color_level,
    COLOR_LEVELS,
    FLATTENED_COLOR,
    grass_color,
    ground,
    GROUND_CELLS,
    GROUND_SHADE,
    GroundFade,
    quads,
    ROOT_COLOR,
    UPRIGHT_COLOR,
    VEHICLE_COLOR,
)

NAMESPACES = ('blades', 'billboards', 'ground', 'vehicles')
"""Marker namespaces, in the order they appear after the DELETEALL."""


# ---- vehicles --------------------------------------------------------------------------------

def vehicle_markers(header: cdr.HeaderSpec, poses: Mapping[str, VehiclePose | None],
                    points: Mapping[str, np.ndarray]) -> list[cdr.MarkerSpec]:
    """One TRIANGLE_LIST per placed vehicle, namespace `vehicles`, id = its index in `poses`.

    Args:
        header: Stamp and frame of the markers.
        poses: Last pose per vehicle name (None: not placed yet, left out), map frame.
        points: Triangle vertices per vehicle, (3 T, 3) in the vehicle frame [m].
    """
    specs = []
    for index, (name, pose) in enumerate(poses.items()):
        if pose is not None:
            specs.append(cdr.MarkerSpec(
                header=header, ns='vehicles', id=index, type=cdr.TRIANGLE_LIST,
                pose=cdr.PoseSpec(tuple(map(float, pose.position)),
                                  tuple(map(float, pose.orientation))),
                color=VEHICLE_COLOR, points=points[name]))
    return specs


# ---- blade selection -------------------------------------------------------------------------

@dataclass(frozen=True)
class BladeSelection:
    """Which blades the markers draw: K of eq. 3 per patch, nearest patches first."""

    ids: np.ndarray
    """Blade indices (storage order), patch by patch: `draw_order[:K]` of each, int64."""
    patches: np.ndarray
    """Flat indices of the patches whose blades are drawn, nearest first, int64."""
    counts: np.ndarray
    """Blades drawn per patch of `patches` (K of eq. 3), int64."""
    cut: np.ndarray
    """Flat indices of blade-level patches left out for `max_blades` (drawn as billboards)."""

    @property
    def total(self) -> int:
        """Blades selected."""
        return len(self.ids)


def select_blades(levels: PatchLevels, blades_per_patch: int, draw_order: np.ndarray,
                  max_blades: int) -> BladeSelection:
    """The blades to draw: K of eq. 3 per level-0 patch, nearest patches first.

    As many patches as fit in `max_blades` (the last one possibly with fewer than its K, so
    that exactly `max_blades` are drawn when the blade level holds more).

    Args:
        levels: Levels and K per patch (K is 0 in culled cells).
        blades_per_patch: n, blades in a patch.
        draw_order: A permutation of a patch's local blade indices; the first K are drawn.
        max_blades: Most blades in total.
    """
    count = levels.blade_count.ravel()
    candidates = np.flatnonzero((levels.level.ravel() == 0) & (count > 0))
    k = count[candidates].astype(np.int64)
    if k.sum() > max_blades:
        order = np.argsort(levels.distance.ravel()[candidates], kind='stable')
        candidates, k = candidates[order], k[order]
    total = np.cumsum(k)
    kept = int(np.searchsorted(total, max_blades, side='right'))
    if kept < len(candidates) and (total[kept - 1] if kept else 0) < max_blades:
        kept += 1                # the budget's last patch: only its first blades
        k = k.copy()
        k[kept - 1] -= int(total[kept - 1]) - max_blades
    patches, k, cut = candidates[:kept], k[:kept], candidates[kept:]
    drawn = int(k.sum())
    starts = np.repeat(total[:kept] - k, k)
    local = np.asarray(draw_order, np.int64)[np.arange(drawn) - starts]
    ids = np.repeat(patches * blades_per_patch, k) + local
    return BladeSelection(ids, patches, k, cut)


# ---- scenes ----------------------------------------------------------------------------------

@dataclass
class MarkerScene:
    """What one MarkerArray draws, copied from the simulation."""

    viewpoint: tuple[float, float, float]
    """(x [m], y [m], yaw [rad]) in the map frame the levels are for."""
    lod: LodConfig
    """Bands and field of view the levels are for."""
    levels: PatchLevels
    """Levels, weights and culling per patch."""
    selection: BladeSelection
    """The blades drawn."""
    blade_nodes: np.ndarray
    """(segments + 1, k, 3) float32 vertices of the selected blades [m]."""
    blade_flat: np.ndarray
    """(k,) flattened fraction of the selected blades."""
    patch_flat: np.ndarray
    """(P,) flattened fraction per patch."""
    grid: Any
    """The trampling map (`grass_sim.core.trampling_map.TramplingMap`)."""
    poses: dict[str, VehiclePose | None]
    """Last pose per vehicle."""


class GrassMarkers:
    """Builds the grass_sim MarkerArray of one simulation (see the module docstring)."""

    def __init__(self, sim: Any, line_width: float) -> None:
        """Cache the static arrays of `sim` (a `grass_sim.core.simulation.Simulation`).

        Args:
            sim: The simulation; its field, model and vehicles do not change afterwards.
            line_width: LINE_LIST width of the blades [m].
        """
        model = sim.model
        self.line_width = float(line_width)
        self.field = sim.field
        self.blades_per_patch = model.layout.blades_per_patch
        self.rest_tip_z = np.asarray(model.rest_tip_z.numpy(), np.float32).copy()
        self.centers, self.patch_size, _, self.heights = sim.patch_state()
        self.draw_order = (sim.lod.draw_order if sim.lod is not None else
                           np.random.default_rng(self.field.seed).permutation(
                               self.blades_per_patch).astype(np.int32))
        self.vehicle_points = {
            name: np.ascontiguousarray(sim.vehicle_triangles(name).reshape(-1, 3), np.float64)
            for name in sim.vehicle_names}
        self._levels_key: tuple | None = None
        self._levels: PatchLevels | None = None

    def levels(self, sim: Any, lod: LodConfig, viewpoint: Sequence[float]
               ) -> tuple[PatchLevels, tuple[float, float, float]]:
        """Return the levels and viewpoint of the simulation's snapshot if it has a lod, else
        compute them for `lod` and `viewpoint` ((x [m], y [m], yaw [rad]), map frame)."""
        snap = sim.snapshot()
        if snap.levels is not None:
            return snap.levels, snap.viewpoint
        view = tuple(float(v) for v in viewpoint)
        if self._levels_key != (lod, view):
            self._levels = compute_levels(self.field, lod, *view)
            self._levels_key = (lod, view)
        return self._levels, view

    def capture(self, sim: Any, lod: LodConfig, viewpoint: Sequence[float],
                max_blades: int) -> MarkerScene:
        """Copy what the markers need from `sim.snapshot()` (hold the simulation's lock
        meanwhile).

        Args:
            sim: The simulation (the one given to the constructor).
            lod: Bands and field of view to draw by when the simulation has no lod.
            viewpoint: (x, y, yaw) of the viewpoint, map frame [m, m, rad], when the
                simulation has no lod (else its own viewpoint is used).
            max_blades: Most blades drawn.
        """
        snap = sim.snapshot()
        levels, view = self.levels(sim, lod, viewpoint)
        config = snap.lod if snap.lod is not None else lod
        selection = select_blades(levels, self.blades_per_patch, self.draw_order, max_blades)
        nodes = snap.blade_nodes(selection.ids)
        rest = self.rest_tip_z[selection.ids]
        flat = np.clip(1.0 - nodes[-1, :, 2] / np.maximum(rest, 1e-6), 0.0, 1.0)
        poses = {name: snap.poses.get(name) for name in self.vehicle_points}
        return MarkerScene(view, config, levels, selection, nodes, flat, snap.patch_flat,
                           snap.trampling_map, poses)

    def specs(self, scene: MarkerScene, header: cdr.HeaderSpec) -> list[cdr.MarkerSpec]:
        """Return the markers: DELETEALL, blades, billboards, ground, vehicles.

        Grass layers are left out when empty and have id 0; vehicles have their index as id.
        """
        layers = [('blades', cdr.LINE_LIST, (self.line_width, 0.0, 0.0), self.blades(scene)),
                  ('billboards', cdr.TRIANGLE_LIST, (1.0, 1.0, 1.0), self.billboards(scene)),
                  ('ground', cdr.TRIANGLE_LIST, (1.0, 1.0, 1.0), self.ground(scene))]
        specs = [cdr.MarkerSpec(header=header, action=cdr.DELETEALL)]
        for ns, kind, scale, (points, colors) in layers:
            if len(points):
                specs.append(cdr.MarkerSpec(header=header, ns=ns, id=0, type=kind, scale=scale,
                                            points=points, colors=colors))
        specs.extend(vehicle_markers(header, scene.poses, self.vehicle_points))
        return specs

    def blades(self, scene: MarkerScene) -> tuple[np.ndarray, np.ndarray]:
        """LINE_LIST of the selected blades, alpha Kp of their patch."""
        sel = scene.selection
        alpha = np.repeat(scene.levels.blade_alpha.ravel()[sel.patches], sel.counts)
        return blade_lines(scene.blade_nodes, scene.blade_flat, alpha, node_major=True)

    def billboards(self, scene: MarkerScene) -> tuple[np.ndarray, np.ndarray]:
        """Billboards where their alpha is > 0, opaque ones where `max_blades` cut blades."""
        levels = scene.levels
        alpha = levels.billboard_alpha.ravel().copy()
        alpha[scene.selection.cut] = 1.0
        ids = np.flatnonzero(alpha > 0.0)
        slope = None
        if levels.slope is not None:
            slope = levels.slope.reshape(-1, 3)[ids]
            is_cut = np.zeros(alpha.shape, dtype=bool)
            is_cut[scene.selection.cut] = True
            cut = is_cut[ids]
            if cut.any():    # simulated as blades near the viewpoint: no billboard state
                f = np.clip(scene.patch_flat[ids[cut]], 0.0, 1.0)
                slope[cut] = 0.0
                slope[cut, 2] = 1.0 - 0.9 * f
        return billboard_quads(self.centers[ids], self.patch_size, self.heights[ids],
                               scene.patch_flat[ids], alpha[ids], scene.viewpoint[:2], slope)

    def ground(self, scene: MarkerScene) -> tuple[np.ndarray, np.ndarray]:
        """Ground blocks coloured by the map, alpha Kt, none in culled cells."""
        lod, grid = scene.lod, scene.grid
        fade = GroundFade(scene.viewpoint[:2], lod.ground_near, lod.ground_far,
                          scene.levels.cell_visible, tuple(self.field.origin),
                          self.field.cell_size)
        return ground(grid.data, grid.origin, grid.resolution, fade=fade)
