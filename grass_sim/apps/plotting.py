"""PNG pictures of trampling maps (matplotlib, imported on use, headless backend)."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from grass_sim.core.trampling_map import TramplingMap

OUTLINE_RATIO = 4.0
"""A map picture fits the field's outline when the field is at most this many times the map's
extent along each axis, else it is cropped to the map (`picture_crop`)."""


def picture_crop(extent: tuple[float, float, float, float],
                 field_rect: tuple[float, float, float, float] | None
                 ) -> tuple[float, float, float, float] | None:
    """Axis limits (x0, y0, x1, y1) [m] of a map picture of map extent (x0, x1, y0, y1)
    [m]: the map's own when the field outline `field_rect` (x0, y0, x1, y1) is more than
    `OUTLINE_RATIO` times it along an axis (a small trampled part of a big field would be a
    dot in its outline), else None (everything drawn fits)."""
    if field_rect is None:
        return None
    mx, my = extent[1] - extent[0], extent[3] - extent[2]
    fx, fy = field_rect[2] - field_rect[0], field_rect[3] - field_rect[1]
    if fx > OUTLINE_RATIO * mx or fy > OUTLINE_RATIO * my:
        return extent[0], extent[2], extent[1], extent[3]
    return None


def save_map_png(grid: TramplingMap, path: str | Path, *,
                 tracks: Mapping[str, np.ndarray] | None = None,
                 field_rect: tuple[float, float, float, float] | None = None,
                 title: str = 'Trampling map',
                 points: Mapping[str, np.ndarray] | None = None,
                 crop: tuple[float, float, float, float] | None = None) -> Path:
    """Write the map as a PNG: flattened percent in colour, metres on the axes.

    Args:
        grid: The map to draw.
        path: Output file; parent folders are created.
        tracks: Optional vehicle paths, name -> (K, 2) map-frame xy [m], drawn as lines.
        field_rect: (x0, y0, x1, y1) field outline in the map frame [m].
        title: Figure title.
        points: Optional point sets, label -> (K, 2) map-frame xy [m], drawn as small dots.
        crop: (x0, y0, x1, y1) map-frame axis limits [m]; None fits everything drawn, but
            for a field more than `OUTLINE_RATIO` times the map's extent along an axis (a
            2 km field, of which the global map covers the trampled tiles), which
            is cropped to the map (`picture_crop`).
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = np.ma.masked_less(grid.data.astype(np.float32), 0)
    x0, y0 = grid.origin
    extent = (x0, x0 + grid.width * grid.resolution, y0, y0 + grid.height * grid.resolution)
    fig, ax = plt.subplots(figsize=(7.5, 6.5), dpi=120)
    cmap = matplotlib.colormaps['YlGn_r'].with_extremes(bad='#dddddd')
    im = ax.imshow(data, origin='lower', extent=extent, cmap=cmap, vmin=0, vmax=100,
                   interpolation='nearest')
    fig.colorbar(im, ax=ax, label='flattened [%]', shrink=0.85)
    if crop is None and picture_crop(extent, field_rect) is not None:
        crop, field_rect = picture_crop(extent, field_rect), None     # the outline off view
    if field_rect is not None:
        fx0, fy0, fx1, fy1 = field_rect
        ax.plot([fx0, fx1, fx1, fx0, fx0], [fy0, fy0, fy1, fy1, fy0], color='black', lw=1.0,
                label='field')
    for i, (name, xy) in enumerate((tracks or {}).items()):
        xy = np.asarray(xy, dtype=np.float64)
        if xy.size:
            ax.plot(xy[:, 0], xy[:, 1], lw=0.8, ls='--', color=f'C{(i + 1) % 10}',
                    label=f'{name} path')
    for i, (label, xy) in enumerate((points or {}).items()):
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        ax.scatter(xy[:, 0], xy[:, 1], s=1.5, color=f'C{(i + 3) % 10}', label=label,
                   linewidths=0)
    if tracks or points or field_rect is not None:
        ax.legend(loc='upper right', fontsize=8, framealpha=0.8)
    ax.set_xlabel('x [m] (map frame)')
    ax.set_ylabel('y [m] (map frame)')
    ax.set_title(title)
    ax.set_aspect('equal')
    if crop is not None:       # after set_aspect, which would widen the limits again
        ax.set_xlim(crop[0], crop[2])
        ax.set_ylim(crop[1], crop[3])
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


PANELS = (('trampling', 'flattened [%]', 'YlGn_r'), ('damage', 'damaged [%]', 'OrRd'),
          ('track age', 'hours since last contact (100 = 100 h or more)', 'viridis'))
"""The three panels of `save_panels_png`: title, colour bar label, colour map."""


def save_panels_png(grids: tuple[TramplingMap, TramplingMap, TramplingMap], path: str | Path,
                    *, title: str = 'Grass', tracks: Mapping[str, np.ndarray] | None = None,
                    field_rect: tuple[float, float, float, float] | None = None) -> Path:
    """Write three maps of one grid side by side as a PNG: trampling | damage | track age.

    Args:
        grids: (trampling map, damage map, quantised track age map), each int8 0..100 with
            -1 (grey) no value, as the OccupancyGrids carry them
            (`grass_sim.core.trampling_map.slow_maps_on`).
        path: Output file; parent folders are created.
        title: Figure title.
        tracks: Optional vehicle paths, name -> (K, 2) map-frame xy [m], drawn on each panel.
        field_rect: (x0, y0, x1, y1) field outline in the map frame [m].
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 3, figsize=(15.0, 5.2), dpi=110)
    for ax, grid, (name, label, cmap_name) in zip(axes, grids, PANELS):
        data = np.ma.masked_less(grid.data.astype(np.float32), 0)
        x0, y0 = grid.origin
        extent = (x0, x0 + grid.width * grid.resolution, y0,
                  y0 + grid.height * grid.resolution)
        cmap = matplotlib.colormaps[cmap_name].with_extremes(bad='#dddddd')
        im = ax.imshow(data, origin='lower', extent=extent, cmap=cmap, vmin=0, vmax=100,
                       interpolation='nearest')
        fig.colorbar(im, ax=ax, label=label, shrink=0.8)
        if field_rect is not None:
            fx0, fy0, fx1, fy1 = field_rect
            ax.plot([fx0, fx1, fx1, fx0, fx0], [fy0, fy0, fy1, fy1, fy0], color='black',
                    lw=1.0)
        for i, xy in enumerate((tracks or {}).values()):
            xy = np.asarray(xy, dtype=np.float64)
            if xy.size:
                ax.plot(xy[:, 0], xy[:, 1], lw=0.6, ls='--', color=f'C{(i + 1) % 10}')
        ax.set_title(name)
        ax.set_xlabel('x [m] (map frame)')
        ax.set_aspect('equal')
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
    axes[0].set_ylabel('y [m] (map frame)')
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
