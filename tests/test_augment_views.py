"""Augmented views resample only the window they show, and their labels stay on the pixels.

The views are drawn first (zoom, mirror, turn, crop) and only the source pixels that land
on the canvas are resampled, at a grid up to half a pixel off the whole scaled image's; a
JPEG is decoded already shrunk where the view shrinks it. These tests hold the labels to
the pixels exactly through all of that.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dfpe.model.data import (
    AugmentConfig,
    Sample,
    augment,
    augment_file,
    carry_labels,
    load_rgb,
    plan_view,
    render_view,
)


def _probes(w: int, h: int, margin: float, n: int = 16) -> Sample:
    """A sample whose 'keypoints' are a grid of probe points inside a w×h image."""
    xs, ys = np.meshgrid(np.linspace(margin, w - margin, n), np.linspace(margin, h - margin, n))
    pts = np.stack([xs.ravel(), ys.ravel()], -1).reshape(-1, 2, 2)
    boxes = np.tile([0.0, 0.0, w, h], (len(pts), 1))  # whole-image boxes: no probe is ever dropped
    return Sample(Path(), boxes, pts, np.full(pts.shape[:2], 2), np.zeros(len(pts), bool))


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Values at continuous (corner-convention) coordinates: pixel i's centre is i + 0.5."""
    u, v = x - 0.5, y - 0.5
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    a, b = (u - u0)[:, None], (v - v0)[:, None]
    return (img[v0, u0] * (1 - a) * (1 - b) + img[v0, u0 + 1] * a * (1 - b) + img[v0 + 1, u0] * (1 - a) * b + img[v0 + 1, u0 + 1] * a * b)


@pytest.mark.parametrize("scale", [(0.3, 0.6), (0.8, 1.25), (1.5, 3.0)])
def test_every_pixel_shows_the_source_point_its_labels_say(scale: tuple[float, float]) -> None:
    """A float image whose pixels hold their own source coordinates: area and bilinear
    resampling keep a linear image linear, so each probe's landing point on the canvas must
    read back exactly where it came from, through zoom, sub-pixel shift, mirror and turns.
    OpenCV's area resampler itself strays up to 0.08 source px from exact (measured on a
    whole-image resize), its bilinear one ~1e-3; a slip of the labels would be ≥ 0.25 px."""
    h, w = 230, 310
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32) + 0.5
    img = np.stack([xs, ys, np.zeros_like(xs)], -1)
    s = _probes(w, h, margin=12.0)
    cfg = AugmentConfig(scale=scale, flip=0.5, rot90=0.75, min_area_kept=0.0)
    checked, shifted, turned = 0, 0, set()
    for seed in range(24):
        view = plan_view(s, (w, h), np.random.default_rng(seed), 128, cfg, base_size=310)
        canvas, shift = render_view(img, view)
        b, k, _, _, _ = carry_labels(s, view, shift, cfg)
        assert len(b) == len(s)
        pts, src = k.reshape(-1, 2), s.kps.reshape(-1, 2)
        inside = ((pts >= 2) & (pts <= 126)).all(1)
        got = _bilinear(canvas, pts[inside, 0], pts[inside, 1])
        atol = 0.1 if max(view.scale) < 1 else 0.01
        np.testing.assert_allclose(got[:, :2], src[inside], atol=atol, err_msg=f"seed {seed}")
        checked += int(inside.sum())
        shifted += bool(np.abs(shift).max() > 0.05)
        turned.add((view.flip, view.turns))
    assert checked > 200 and shifted > 5 and len(turned) >= 4


def _dotted_jpeg(tmp_path: Path, w: int = 640, h: int = 480) -> Sample:
    s = _probes(w, h, margin=40.0, n=8)
    img = np.zeros((h, w, 3), np.uint8)
    for x, y in s.kps.reshape(-1, 2):
        img[int(y) - 8 : int(y) + 8, int(x) - 8 : int(x) + 8] = 255
    path = tmp_path / "dots.jpg"
    assert cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    s.image = path
    s.extra["size"] = (h, w)
    return s


def test_a_jpeg_decoded_shrunk_keeps_its_labels_on_the_pixels(tmp_path: Path) -> None:
    s = _dotted_jpeg(tmp_path)
    cfg = AugmentConfig(scale=(0.15, 0.45), flip=0.5, rot90=0.75, hsv=(0, 0, 0), blur=0, min_area_kept=0.0)
    reductions = set()
    for seed in range(16):
        view = plan_view(s, (640, 480), np.random.default_rng([seed]), 128, cfg)
        reductions.add(view.reduction())
        out, _, k, _, _, _ = augment_file(s, [seed], 128, cfg)
        pts = k.reshape(-1, 2)
        inside = ((pts >= 2) & (pts <= 126)).all(1)
        assert inside.sum() >= 4
        bright = _bilinear(out.astype(np.float64), pts[inside, 0], pts[inside, 1]).mean(1)
        assert (bright > 180).all(), (seed, bright.min())
        # The whole decoded image gives the same draws and the same labels, to the half
        # pixel each by which either resampled grid may sit off the scaled image's.
        _, _, k2, _, _, _ = augment(load_rgb(s.image), s, np.random.default_rng([seed]), 128, cfg)
        np.testing.assert_allclose(k, k2, atol=1.0 + 1e-9)
    assert {2, 4} <= reductions


def test_a_wrong_recorded_size_falls_back_to_the_whole_image(tmp_path: Path) -> None:
    s = _dotted_jpeg(tmp_path)
    s.extra["size"] = (400, 600)  # not the file's 480×640
    cfg = AugmentConfig(scale=(0.2, 0.3))
    got = augment_file(s, [3], 128, cfg)
    want = augment(load_rgb(s.image), s, np.random.default_rng([3]), 128, cfg)
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)
    again = augment_file(s, [3], 128, cfg)
    np.testing.assert_array_equal(got[0], again[0])
