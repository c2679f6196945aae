"""Pose geometry (DESIGN §4) against exact orthographic renders of spheroids."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dfpe.geometry import (
    BOX_CONTRADICTS_AXIS,
    ILL_CONDITIONED,
    INVALID_BOX,
    KEYPOINT_OUTSIDE_BOX,
    MISSING_KEYPOINT,
    OK,
    STATUS_NAMES,
    calibrate_m,
    ellipse_polylines,
    estimate_pose,
    pose_of_fruits,
)
from dfpe.schema import Box, CameraIntrinsics, Fruit, Keypoint, Orientation

from .spheroids import angle_diff_deg, band_distance_deg, render

ROUNDING_SIGMA = 1 / np.sqrt(12)  # std of rounding to whole pixels


def _pose(s, boxes=None, stems=None, navels=None, **kw):
    return estimate_pose(
        s.boxes if boxes is None else boxes,
        s.stems if stems is None else stems,
        s.navels if navels is None else navels,
        s.front,
        s.m,
        **kw,
    )


def test_exact_spheroids_recover_roll_yaw_axis_and_m():
    s = render(2000, seed=1)
    r = _pose(s)
    outside_band = band_distance_deg(s.roll_deg) > 3.0
    inside_band = band_distance_deg(s.roll_deg) < 3.0
    assert outside_band.sum() >= 500
    assert np.all(r.status[outside_band] == OK)
    assert np.all(r.status[inside_band] == ILL_CONDITIONED)
    ok = r.ok
    assert angle_diff_deg(r.roll_deg, s.roll_deg)[ok].max() < 0.05
    assert np.abs(r.yaw_deg - s.yaw_deg)[ok].max() < 0.1
    axis_err = np.degrees(np.arccos(np.clip((r.axis * s.axis).sum(1), -1, 1)))
    assert axis_err[ok].max() < 0.1
    # the full direction knows which end is the stem
    true_dir = np.degrees(np.arctan2(-s.axis[:, 1], s.axis[:, 0]))
    assert angle_diff_deg(r.direction_deg, true_dir, 360.0)[ok].max() < 0.05
    assert np.all(np.sign(r.yaw_deg[ok]) == np.where(s.front[ok], 1, -1))
    # per-fruit m to 1 %
    valid = ok & r.m_estimate_valid
    assert valid.sum() >= 0.95 * ok.sum()
    assert np.abs(r.m_estimate[valid] / s.m[valid] - 1).max() < 0.01
    # the silhouette-only yaw agrees where a/b carries information
    assert np.abs(np.abs(r.yaw_silhouette_deg) - np.abs(s.yaw_deg))[ok].max() < 0.1


def test_rounded_pixels_error_bounds_measured():
    """Boxes and keypoints rounded to whole pixels on fruits about 200 px long.

    Bounds measured on 20,000 fruits (seed 3): roll p95 0.65°, max 3.5° (max at |yaw| > 75°,
    where |SN| is short); yaw p95 3.9°, max 17.4°, all of it near yaw 0° where yaw from
    foreshortening is second-order (DESIGN §4.7); the ±2σ interval covers the truth 95 %.
    """
    s = render(20000, seed=3, length_px=(190, 210))
    r = _pose(s, np.round(s.boxes), np.round(s.stems), np.round(s.navels), pixel_sigma=ROUNDING_SIGMA)
    ok = r.ok & (band_distance_deg(s.roll_deg) > 3)
    assert ok.mean() > 0.9
    droll = angle_diff_deg(r.roll_deg, s.roll_deg)[ok]
    dyaw = np.abs(r.yaw_deg - s.yaw_deg)[ok]
    true_yaw = np.abs(s.yaw_deg)[ok]
    assert np.percentile(droll, 95) < 0.8 and droll.max() < 4.0
    assert droll[true_yaw < 60].max() < 0.8
    assert np.percentile(dyaw, 95) < 4.5 and dyaw.max() < 20.0
    for lo, bound in [(20, 8.5), (40, 5.5), (60, 1.6), (75, 0.8)]:
        assert dyaw[true_yaw >= lo].max() < bound, lo
    covered = (true_yaw >= r.yaw_abs_lo_deg[ok] - 1e-9) & (true_yaw <= r.yaw_abs_hi_deg[ok] + 1e-9)
    assert covered.mean() > 0.93


def test_yaw_interval_widest_side_on():
    """DESIGN §4.7: yaw from foreshortening is far less certain side-on than at 60°.

    The interval is ±2σ of n with σ = 1 px on every coordinate (box sides included), so it is
    wider than the one-pixel-in-|SN| figures of the design notes (8° side-on, ±0.4° at 60°).
    """
    s = render(2000, seed=4, length_px=(199, 201))
    r = _pose(s, pixel_sigma=1.0)
    width = r.yaw_abs_hi_deg - r.yaw_abs_lo_deg
    ty = np.abs(s.yaw_deg)
    ok = r.ok
    assert np.median(width[ok & (ty < 3)]) > 8.0
    at60 = np.median(width[ok & (ty > 55) & (ty < 65)])
    assert at60 < 4.5
    assert np.median(width[ok & (ty < 3)]) > 3 * at60


def test_calibrate_m_robust_on_rounded_labels():
    s = render(3000, seed=5, length_px=(150, 300), m_range=(1.5, 1.5))
    r = _pose(s, np.round(s.boxes), np.round(s.stems), np.round(s.navels))
    cal = calibrate_m(r)
    assert cal.fruits_used > 500 and cal.fruits_total == 3000
    assert abs(cal.m - 1.5) < 0.03
    empty = calibrate_m(estimate_pose(np.zeros((0, 4)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool)))
    assert empty.fruits_used == 0 and empty.m == 1.4


def test_axis_aligned_special_cases():
    boxes = [[0, 0, 200, 100], [0, 0, 100, 200]]
    stems = [[0, 50], [50, 200]]
    navels = [[200, 50], [50, 0]]
    r = estimate_pose(boxes, stems, navels, [True, False])
    assert list(r.status) == [OK, OK]
    np.testing.assert_allclose(r.a, [100, 100])
    np.testing.assert_allclose(r.b, [50, 50])
    np.testing.assert_allclose(r.roll_deg, [0, 90])
    np.testing.assert_allclose(r.direction_deg, [0, 90])
    np.testing.assert_allclose(r.yaw_deg, [0, 0], atol=1e-9)
    np.testing.assert_allclose(r.axis, [[1, 0, 0], [0, -1, 0]], atol=1e-12)


def test_statuses_for_bad_configurations():
    boxes = np.array([[0, 0, 100, 60]] * 5, dtype=float)
    boxes[4] = [10, 10, 10, 50]  # empty box
    stems = np.array([[5, 30], [5, 30], [-30, 30], [50, 5], [10, 20]], dtype=float)
    navels = np.array([[95, 30], [np.nan, np.nan], [95, 30], [50, 55], [10, 40]], dtype=float)
    r = estimate_pose(boxes, stems, navels, np.ones(5, bool))
    assert [STATUS_NAMES[x] for x in r.status] == [
        "ok",
        "missing_keypoint",
        "keypoint_outside_box",
        "box_contradicts_axis",  # vertical stem→navel in a wide box
        "invalid_box",
    ]
    assert r.status[3] == BOX_CONTRADICTS_AXIS and r.status[4] == INVALID_BOX
    assert r.status[1] == MISSING_KEYPOINT and r.status[2] == KEYPOINT_OUTSIDE_BOX
    for arr in (r.roll_deg, r.yaw_deg, r.a, r.b, r.n, r.axis):
        assert np.isfinite(arr).all()


def test_perspective_correction_rotates_by_viewing_ray():
    cam = CameraIntrinsics.from_fov(1920, 1080, 90.0)
    # a fruit seen end-on (n = 0: |ψ| = 90°, navel toward the camera) far off-centre
    box = [[1700, 100, 1800, 200]]
    r0 = estimate_pose(box, [[1750, 150]], [[1750, 150]], [True])
    r1 = estimate_pose(box, [[1750, 150]], [[1750, 150]], [True], intrinsics=cam)
    np.testing.assert_allclose(r0.axis[0], [0, 0, -1], atol=1e-12)
    ray = np.array([(1750 - cam.cx) / cam.fx, (150 - cam.cy) / cam.fy, 1.0])
    ray /= np.linalg.norm(ray)
    np.testing.assert_allclose(r1.axis[0], -ray, atol=1e-12)
    # at the principal point the correction is the identity
    s = render(50, seed=6)
    shift = np.array([cam.cx, cam.cy]) - (s.boxes[:, :2] + s.boxes[:, 2:]) / 2
    boxes = s.boxes + np.tile(shift, 2)
    a = estimate_pose(boxes, s.stems + shift, s.navels + shift, s.front, s.m)
    b = estimate_pose(boxes, s.stems + shift, s.navels + shift, s.front, s.m, intrinsics=cam)
    np.testing.assert_allclose(a.axis, b.axis, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(b.axis, axis=1), 1.0, atol=1e-12)


def test_vectorised_equals_one_at_a_time_and_schema_entry():
    s = render(40, seed=7)
    whole = _pose(s)
    for i in range(0, 40, 7):
        one = estimate_pose(s.boxes[i], s.stems[i], s.navels[i], s.front[i], s.m[i])
        assert one.row(0) == whole.row(i)
    fruits = [
        Fruit(
            box=Box(x1=b[0], y1=b[1], x2=b[2], y2=b[3]),
            orientation=Orientation.front if f else Orientation.back,
            stem=Keypoint(x=st_[0], y=st_[1]),
            navel=Keypoint(x=nv[0], y=nv[1], visible=False),
        )
        for b, st_, nv, f in zip(s.boxes[:5], s.stems[:5], s.navels[:5], s.front[:5])
    ]
    via_schema = pose_of_fruits(fruits, m=1.4)
    direct = estimate_pose(s.boxes[:5], s.stems[:5], s.navels[:5], s.front[:5], 1.4)
    np.testing.assert_array_equal(via_schema.yaw_deg, direct.yaw_deg)


def test_ellipse_polyline_touches_box_sides():
    s = render(200, seed=8)
    r = _pose(s)
    pts = ellipse_polylines(r, points=4096)
    ok = r.ok
    np.testing.assert_allclose(pts[ok, :, 0].min(1), s.boxes[ok, 0], atol=0.05)
    np.testing.assert_allclose(pts[ok, :, 0].max(1), s.boxes[ok, 2], atol=0.05)
    np.testing.assert_allclose(pts[ok, :, 1].min(1), s.boxes[ok, 1], atol=0.05)
    np.testing.assert_allclose(pts[ok, :, 1].max(1), s.boxes[ok, 3], atol=0.05)


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
maybe = st.one_of(finite, st.just(float("nan")))


@settings(max_examples=300, deadline=None)
@given(
    boxes=arrays(np.float64, (6, 4), elements=finite),
    stems=arrays(np.float64, (6, 2), elements=maybe),
    navels=arrays(np.float64, (6, 2), elements=maybe),
    front=arrays(np.bool_, 6),
    m=st.floats(min_value=-10, max_value=10, allow_nan=False),
    sigma=st.floats(min_value=0, max_value=100),
)
def test_property_any_input_gives_finite_output(boxes, stems, navels, front, m, sigma):
    cam = CameraIntrinsics(fx=1000, fy=1000, cx=960, cy=540)
    for intr in (None, cam):
        r = estimate_pose(boxes, stems, navels, front, m, intrinsics=intr, pixel_sigma=sigma)
        for name in (
            "roll_deg", "direction_deg", "center", "a", "b", "n", "yaw_deg", "yaw_abs_lo_deg",
            "yaw_abs_hi_deg", "yaw_silhouette_deg", "m_estimate", "axis", "ellipse_angle_img_deg",
        ):
            assert np.isfinite(getattr(r, name)).all(), name
        assert set(r.status.tolist()) <= set(range(len(STATUS_NAMES)))
        assert ((r.roll_deg > -90) & (r.roll_deg <= 90)).all()
        assert ((r.direction_deg > -180) & (r.direction_deg <= 180)).all()
        assert ((r.n >= 0) & (r.n <= 1)).all()
        ok = r.ok
        np.testing.assert_allclose(np.linalg.norm(r.axis[ok], axis=1), 1.0, atol=1e-9)


@pytest.mark.parametrize("theta", [44.0, 45.0, 46.5, -45.0, 135.0])
def test_ill_conditioned_band_is_flagged_and_finite(theta):
    t = np.radians(theta)
    c = np.array([500.0, 500.0])
    d = np.array([np.cos(t), -np.sin(t)]) * 100
    box = [[400, 420, 600, 580]]
    r = estimate_pose(box, [c - d * 0.8], [c + d * 0.8], [True])
    assert r.status[0] == ILL_CONDITIONED
    assert np.isfinite(r.yaw_deg).all() and r.b[0] > 0 and r.a[0] >= r.b[0]
