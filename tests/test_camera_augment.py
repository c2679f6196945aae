"""Camera degradations of a training view (defocus, flat exposure, sensor noise): they change
pixels only, never the labels or the view's geometry, off they change nothing at all, and
each does what it claims to the pixels."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from dfpe.model.data import AugmentConfig, Sample, augment, camera_faults


def _scene() -> tuple[np.ndarray, Sample]:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)  # every pixel its own: high frequency everywhere
    boxes = np.array([[40.0, 30.0, 140.0, 170.0], [170.0, 60.0, 280.0, 150.0]])
    kps = np.array([[[60.0, 40.0], [120.0, 160.0]], [[180.0, 100.0], [270.0, 80.0]]])
    return img, Sample(Path(), boxes, kps, np.full((2, 2), 2), np.array([False, True]))


def test_off_is_the_old_augmentation_and_on_keeps_every_label() -> None:
    img, s = _scene()
    base = AugmentConfig(scale=(0.6, 1.0), hsv=(0.015, 0.5, 0.35), blur=0.1)
    on = replace(base, camera=1.0)
    changed = 0
    for seed in range(8):
        a = augment(img, s, np.random.default_rng(seed), 128, base, base_size=320)
        b = augment(img, s, np.random.default_rng(seed), 128, replace(base, camera=0.0), base_size=320)
        c = augment(img, s, np.random.default_rng(seed), 128, on, base_size=320)
        assert all(np.array_equal(x, y) for x, y in zip(a, b))  # 0 draws nothing: byte-identical
        for x, y in zip(a[1:], c[1:]):  # boxes, keypoints, states, orientation, ignored: the same
            assert np.array_equal(x, y)
        changed += int(not np.array_equal(a[0], c[0]))
        again = augment(img, s, np.random.default_rng(seed), 128, on, base_size=320)
        assert np.array_equal(c[0], again[0])  # a pure function of the seed
    assert changed == 8


def test_each_degradation_does_what_it_says() -> None:
    img, _ = _scene()
    flat = AugmentConfig(camera=1.0, defocus_frac=(0.0, 0.0), contrast_span=(0.2, 0.2), noise_sigma=(0.0, 0.0))
    for seed in range(6):
        out = camera_faults(img, np.random.default_rng(seed), flat)
        assert int(out.max()) - int(out.min()) <= 0.2 * 255 + 1  # the tones squeezed into the span
        assert np.corrcoef(out.ravel(), img.ravel())[0, 1] > 0.99  # and their order kept
    blur = AugmentConfig(camera=1.0, defocus_frac=(0.03, 0.03), contrast_span=(1.0, 1.0), noise_sigma=(0.0, 0.0))
    out = camera_faults(img, np.random.default_rng(1), blur)

    def detail(x: np.ndarray) -> float:
        return float(np.abs(np.diff(x.astype(np.float64), axis=1)).mean())

    assert detail(out) < 0.3 * detail(img)  # defocus removes the fine detail
    assert abs(float(out.mean()) - float(img.mean())) < 2.0  # and keeps the brightness
    noisy = AugmentConfig(camera=1.0, defocus_frac=(0.0, 0.0), contrast_span=(1.0, 1.0), noise_sigma=(0.05, 0.05))
    grey = np.full((100, 100, 3), 128, np.uint8)
    out = camera_faults(grey, np.random.default_rng(2), noisy).astype(np.float64)
    assert abs(out.std() - 0.05 * 255) < 1.0 and abs(out.mean() - 128) < 0.5
