"""The default field (issue 15): 2 km x 2 km, the same in FieldConfig, the node's `field.size`
and the shipped parameter file; it builds lazily resident, with nothing planted; the headless
drive and the map picture on a big field."""

from __future__ import annotations

import math
from pathlib import Path

import yaml

from grass_sim import FieldConfig, LodConfig, Simulation
from grass_sim.apps.plotting import OUTLINE_RATIO, picture_crop
from grass_sim.apps.scenarios import CROSS_MAX, drive_across
from grass_sim.core.parameters import STATIC_PARAMS


def test_the_default_field_is_one_default_everywhere():
    size = list(FieldConfig().size)
    assert next(p for p in STATIC_PARAMS if p.name == 'field.size').default == size
    shipped = yaml.safe_load((Path(__file__).parents[1] / 'config' / 'grass_sim.yaml')
                             .read_text())['grass_sim']['ros__parameters']
    assert shipped['field.size'] == size


def test_the_default_field_is_2_km_and_builds_with_nothing_resident():
    """Large enough that a robot does not drive off it (issue 15), lazily resident."""
    field = FieldConfig(size=(2000.0, 2000.0))
    assert FieldConfig() == field
    sim = Simulation(device='cpu', threads=1, lod=LodConfig())
    assert sim.field == field and sim.residency == 'lazy'
    assert sim.resident_tiles == 0 and sim.resident_bytes == 0
    assert sim.lod.billboards.height.shape[0] == 0       # no billboard of the nominal field


def test_picture_crop_fits_the_outline_of_a_small_field_and_crops_a_big_one():
    extent = (-24.0, 24.0, -16.0, 16.0)                  # x0, x1, y0, y1 of the map [m]
    assert picture_crop(extent, None) is None
    assert picture_crop(extent, (-16.0, -16.0, 16.0, 16.0)) is None
    edge = OUTLINE_RATIO * 48.0
    assert picture_crop(extent, (-0.5 * edge, -16.0, 0.5 * edge, 16.0)) is None
    big = (-1000.0, -1000.0, 1000.0, 1000.0)
    assert picture_crop(extent, big) == (-24.0, -16.0, 24.0, 16.0)


def test_drive_on_a_wide_field_crosses_cross_max_through_its_centre(tmp_path):
    field = FieldConfig(size=(64.0, 16.0), center=(8.0, 0.0), blades_per_cell=16)
    out = drive_across(out_dir=tmp_path, field=field, speed=20.0, progress_bar=False)
    assert out['steps'] == math.ceil(CROSS_MAX / (20.0 * 0.02))
    assert (tmp_path / 'drive_map.png').stat().st_size > 0
    # the tank's tracks (two ~0.6 m wide runs) over CROSS_MAX of the field, not all of it
    assert 0.5 * CROSS_MAX < out['trampled_area_m2'] < 4.0 * (CROSS_MAX + 8.0)
