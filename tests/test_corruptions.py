"""The corruption suite: pure functions of their arguments, uint8 in and out, growing with severity."""

from __future__ import annotations

import numpy as np
import pytest

from dfpe.corruptions import CORRUPTIONS, SEVERITIES, corrupt


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    from dfpe.synth import render_sample

    return render_sample(3, 0, (160, 120)).image


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_deterministic_and_keeps_dtype_and_shape(image: np.ndarray, name: str) -> None:
    before = image.copy()
    for sev in SEVERITIES:
        a, b = corrupt(image, name, sev, seed=5), corrupt(image, name, sev, seed=5)
        assert a.dtype == np.uint8 and a.shape == image.shape
        assert np.array_equal(a, b)
    assert np.array_equal(image, before)  # the input is not modified


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_changes_grow_with_severity(image: np.ndarray, name: str) -> None:
    change = [np.abs(corrupt(image, name, s, seed=1).astype(int) - image).mean() for s in SEVERITIES]
    assert change[0] > 0.2
    assert change[-1] > change[0]
    if name != "jpeg":  # JPEG's error is not strictly monotone in quality on a small image
        assert all(b >= a - 1e-9 for a, b in zip(change, change[1:])), change


def test_noise_depends_on_its_seed_only(image: np.ndarray) -> None:
    assert not np.array_equal(corrupt(image, "noise", 2, seed=1), corrupt(image, "noise", 2, seed=2))


def test_bad_arguments_are_refused(image: np.ndarray) -> None:
    with pytest.raises(ValueError, match="severity"):
        corrupt(image, "blur", 6)
    with pytest.raises(ValueError, match="corruption"):
        corrupt(image, "fog", 1)
    with pytest.raises(ValueError, match="uint8"):
        corrupt(image.astype(np.float32), "hue", 1)
