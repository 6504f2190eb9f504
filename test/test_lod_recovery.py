"""Grass that remembers at billboard level (issue 14): a pass made over billboards records the
same slow state as the blades' (damage, contact time, passes: `damage_map`, `track_age_map`),
and the track re-erects with `advance` by the closed-form curve of `core.recovery`.

The field, vehicle and levels are those of `test_lod_response` (the built-in tank along +x at
y = 0, tracks along y = +-1.45; a viewpoint near every patch puts all at blade level, one far
from every patch all at billboard level).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_lod_response import drive, FAR, make_sim, NEAR, settle, tuft_blades

from grass_sim.core.recovery import RecoveryProfile

HOUR = 3600.0


def passed(viewpoint: tuple[float, float], **solver):
    sim = make_sim(viewpoint, **solver)
    drive(sim)
    settle(sim)
    assert sim.patch_levels().simulated.all() == (viewpoint == NEAR)
    return sim


@pytest.fixture
def both():
    """The same pass at blade level and at billboard level (default precision)."""
    return passed(NEAR), passed(FAR)


def test_a_billboard_pass_records_damage_and_contact_as_blades_do(both):
    blades, boards = both
    d0, d1 = blades.damage_map().data, boards.damage_map().data
    assert d0.max() > 5.0 and d1.max() > 5.0           # a tank pass damages (`core.recovery`)
    # per cell within 3 points of damage (a tuft's blades share its severity; measured 1)
    np.testing.assert_allclose(d1, d0, atol=3.0)
    a0, a1 = blades.track_age_map().data, boards.track_age_map().data
    touched = a0 >= 0.0
    assert touched.sum() > 50
    # The same cells touched, but for a few at the tracks' outer edges, where the force spread
    # over the blade grid (§3.3.1) and over the tuft grid differ in detail and a blade beside
    # the track meets its rear at blade level that its tuft, pushed aside, does not (measured
    # 8 of 227 cells, all in the outermost touched row); none touched at billboard level only.
    assert not (a1[~touched] >= 0.0).any()
    assert (a1[touched] < 0.0).sum() <= 0.05 * touched.sum()
    both_ = touched & (a1 >= 0.0)
    # the hours since the last contact: both levels saw the track at the same steps, but for
    # cells where the tracks' rear touched a blade again later at blade level (a blade springs
    # back and is met again, a tuft differs; measured: 84 % of the cells to the step, the
    # others up to 1.2 s later; the 16 m drive lasts 3.2 s)
    t0 = blades.time - a0[both_] * HOUR                 # the latest contact's time [s]
    t1 = boards.time - a1[both_] * HOUR                 # (the settling took other times)
    later = np.abs(t1 - t0)
    assert np.mean(later < 0.03) >= 0.75 and later.max() < 2.0
    assert (boards.state.passes.numpy() > 0).sum() > 500


def lodged_angles(sim) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each tuft's blades: (rest directions, lodged directions, lodged angle [rad])."""
    idx = tuft_blades(sim)
    r0 = sim.model.rest_dir.numpy().astype(np.float64)[idx]
    lodge = sim.state.lodge.numpy().astype(np.float64)[idx]
    theta = np.arccos(np.clip((r0 * lodge).sum(-1), -1.0, 1.0))
    return r0, lodge, theta


def expected_flattened(sim, r0: np.ndarray, lodge: np.ndarray, theta: np.ndarray,
                       hours: float, profile: RecoveryProfile) -> np.ndarray:
    """Per grid patch, the flattened fraction `hours` after the pass by the closed-form
    re-erection (recovery-model.md): no rise for onset_h, then joints x joint_angle_deg over
    joint_duration_h, at most joints x joint_angle_deg; each blade rotated back toward its rest
    direction in its lodging plane; a tuft's height ratio the mean of its blades' lodge.z /
    r0.z, a patch's flattened fraction the mean of its (equal-weight) tufts' 1 - ratio."""
    rate = profile.joints * math.radians(profile.joint_angle_deg) / profile.joint_duration_h
    rise = min(rate * max(hours - profile.onset_h, 0.0),
               profile.joints * math.radians(profile.joint_angle_deg))
    now = np.maximum(theta - rise, 0.0)
    u = lodge - np.cos(theta)[..., None] * r0
    norm = np.linalg.norm(u, axis=-1, keepdims=True)
    u = np.where(norm > 1e-9, u / np.maximum(norm, 1e-12), 0.0)
    d = np.cos(now)[..., None] * r0 + np.sin(now)[..., None] * u
    ratio = np.clip(d[..., 2] / r0[..., 2], 0.0, 1.0).mean(axis=1)
    bb = sim.lod.billboards
    return (1.0 - ratio).reshape(-1, bb.tufts).mean(axis=1)


def test_a_billboard_track_re_erects_by_the_closed_form_curve(both):
    blades, boards = both
    profile = RecoveryProfile()
    r0, lodge, theta = lodged_angles(boards)
    assert np.degrees(theta).max() > 60.0               # the track lodged
    flat0 = boards.patch_flattened().ravel().copy()
    np.testing.assert_allclose(flat0, expected_flattened(boards, r0, lodge, theta, 0.0,
                                                         profile), atol=0.01)
    done = 0.0
    for hours in (0.5, 12.0, 30.0, 72.0):
        for sim in (blades, boards):
            sim.advance((hours - done) * HOUR)
        done = hours
        flat = boards.patch_flattened().ravel()
        np.testing.assert_allclose(
            flat, expected_flattened(boards, r0, lodge, theta, hours, profile), atol=0.01)
        # and as the blade-level track fades (issue 13: within 10 points)
        assert np.abs(flat - blades.patch_flattened().ravel()).max() <= 0.10
        if hours == 0.5:
            np.testing.assert_array_equal(flat, flat0)  # nothing in the onset delay
    assert boards.patch_flattened().max() < 0.02        # 72 h: every unbroken blade stood up
    assert boards.track_age_map().data.max() == pytest.approx(72.0, abs=0.01)


def test_broken_tufts_stay_down():
    """A pass that breaks the blades (damage >= break_damage) at billboard level: they do not
    re-erect (`core.recovery`: not until regrown below break_damage, weeks)."""
    profile = RecoveryProfile(damage_rate=50.0)
    sim = passed(FAR, recovery=profile)
    flat0 = sim.patch_flattened().copy()
    assert flat0.max() > 0.5
    assert sim.damage_map().data.max() > 50.0
    sim.advance(72 * HOUR)
    np.testing.assert_allclose(sim.patch_flattened(), flat0, atol=1e-6)


def test_a_tuft_pressed_below_the_yield_leaves_no_damage():
    sim = passed(FAR, recovery=RecoveryProfile(yield_severity=1e3))
    assert (sim.track_age_map().data >= 0.0).sum() > 50  # the pass touched the grass
    assert sim.damage_map().data.max() == 0.0
    assert (sim.state.passes.numpy() == 0).all() and (sim.state.damage.numpy() == 0.0).all()
    assert sim.patch_flattened().max() == 0.0            # every tuft sprang back upright
    assert not sim.state.recovering.numpy().any()




def test_billboard_re_erection_does_not_depend_on_the_steps():
    """One advance(12 h) and 11 x advance(1 h) then 1 h of 60 s vehicle-free steps give the
    same billboard track within 1 point (issue 14's warp equality, at billboard level)."""
    once, steps = passed(FAR), passed(FAR)
    np.testing.assert_allclose(once.patch_flattened(), steps.patch_flattened(), atol=1e-6)
    once.advance(12 * HOUR)
    for _ in range(11):
        steps.advance(HOUR)
    for _ in range(60):
        steps.step({}, 60.0)
    assert abs(steps.time - once.time) < 1.0
    flat = once.patch_flattened()
    assert 0.05 < flat.max() < 0.8                      # half way up
    np.testing.assert_allclose(steps.patch_flattened(), flat, atol=0.01)
