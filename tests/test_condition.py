"""Input conditioning (issue 14, robustness): a noisy photo is smoothed before the detector
looks (and a flat one stretched, when asked); an ordinary one passes untouched."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dfpe.corruptions import contrast, noise
from dfpe.imageio import read_image
from dfpe.model.condition import ConditionSettings, condition, measure

SAMPLE = Path(__file__).resolve().parent.parent / "sample_data"
#: The stretch is off by default; these are the constants it was tried with.
STRETCH = ConditionSettings(min_contrast=15.0)


def _scene(h: int = 480, w: int = 640) -> np.ndarray:
    """A smooth scene (gradients and soft blobs): no content Immerkær's mask responds to."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    r = 90 + 80 * np.sin(x / 70) * np.cos(y / 55)
    g = 120 + 60 * np.cos(x / 90 + y / 120)
    b = 60 + 0.2 * x
    return np.clip(np.stack([r, g, b], -1), 0, 255).astype(np.uint8)


def _grain(image: np.ndarray, sigma: float, seed: int = 0) -> np.ndarray:
    g = np.random.default_rng(seed).normal(0, sigma, image.shape)
    return np.clip(image + g, 0, 255).astype(np.uint8)


def test_noise_is_measured_on_a_smooth_scene() -> None:
    clean = _scene()
    assert measure(clean).noise < 1.0
    # Grey = weighted channel sum, each channel with its own noise: σ_grey = σ·|w| ≈ 0.67 σ.
    sigma = 20 * float(np.linalg.norm([0.299, 0.587, 0.114]))
    assert measure(_grain(clean, 20)).noise == pytest.approx(sigma, rel=0.15)


def test_an_ordinary_image_passes_untouched() -> None:
    settings = ConditionSettings()
    passed = 0
    for f in sorted((SAMPLE / "images").glob("*.jpg")):
        image = read_image(f)
        m = measure(image, 1920)
        if not m.flat(settings) and not m.noisy(settings):
            assert condition(image, settings, 1920) is image, f.name
            passed += 1
    assert passed >= 20  # sample_data's renders are nearly all in the training range


def test_a_dark_image_is_not_taken_for_a_flat_one() -> None:
    """Small deviations about a small mean are a dark scene: stretching one painted the soil
    of a diagnostic render magenta (16 false boxes)."""
    settings = STRETCH
    image = read_image(SAMPLE / "images" / "synth_s7_000001.jpg")
    dark = (image.astype(np.float32) * 0.15).astype(np.uint8)
    m = measure(dark)
    assert m.contrast < settings.min_contrast and not m.flat(settings)
    assert condition(dark, settings) is dark
    assert measure(contrast(image, 3)).flat(settings)  # the same deviations about a mid-grey mean


def test_a_flat_image_is_stretched_about_its_mean_only_when_asked() -> None:
    settings = STRETCH
    image = read_image(SAMPLE / "images" / "synth_s7_000001.jpg")
    flat = contrast(image, 3)
    assert condition(flat, ConditionSettings()) is flat  # the default leaves contrast alone
    assert measure(flat).contrast < settings.min_contrast
    out = condition(flat, settings)
    assert measure(out).contrast == pytest.approx(settings.target_contrast, abs=1.5)
    np.testing.assert_allclose(out.mean(axis=(0, 1)), flat.mean(axis=(0, 1)), atol=2.0)


def test_a_noisy_image_is_smoothed_to_the_residual_noise() -> None:
    settings = ConditionSettings()
    image = read_image(SAMPLE / "images" / "synth_s7_000001.jpg")
    grainy = noise(image, 3)
    assert measure(grainy).noise > 2 * settings.max_noise
    out = condition(grainy, settings)
    assert measure(out).noise <= settings.residual_noise * 1.5
    assert measure(out).contrast >= STRETCH.min_contrast  # not flat: a stretch would not add to it


def test_grain_is_judged_at_the_size_the_detector_reads() -> None:
    """A phone photo's grain averages away when it is shrunk to the first pyramid level; the
    same grain on a small image is what the detector sees."""
    settings = ConditionSettings()
    big = _grain(_scene(3000, 4000), 25)
    small = _grain(_scene(480, 640), 25)
    assert measure(big, 1920).noise < settings.max_noise < measure(small, 1920).noise
    assert condition(big, settings, 1920) is big
    assert condition(small, settings, 1920) is not small


def test_off_means_off() -> None:
    image = contrast(read_image(SAMPLE / "images" / "synth_s7_000001.jpg"), 5)
    never = ConditionSettings(min_contrast=0.0, max_noise=float("inf"))
    assert condition(image, never) is image


@pytest.mark.slow
def test_the_shipped_weights_see_through_grain_only_when_conditioned() -> None:
    """Gaussian noise at severity 3 (ImageNet-C) on sample_data's close-ups: without
    conditioning the shipped weights propose boxes on the grain; with it, about one a fruit."""
    from dfpe.formats.labelme import read_labelme
    from dfpe.model.evaluate import match
    from dfpe.model.predict import Predictor

    on = Predictor("default", device="cpu", score_threshold=0.3)
    off = Predictor("default", device="cpu", score_threshold=0.3, condition=None)
    found = {"on": 0, "off": 0}
    extra = {"on": 0, "off": 0}
    total = 0
    for k, f in enumerate(sorted((SAMPLE / "labels" / "alice").glob("*.json"))[:8]):
        image = read_image(SAMPLE / "images" / f"{f.stem}.jpg")
        if max(image.shape) > 640:
            continue
        truth = np.array([x.box.as_tuple() for x in read_labelme(f, roots=[SAMPLE]).annotation.fruits], np.float64).reshape(-1, 4)
        grainy = noise(image, 3, seed=k)
        total += len(truth)
        for name, p in (("on", on), ("off", off)):
            det = p.predict([grainy])[0]
            det = det.select(det.scores >= 0.3)
            hit = len(match(truth, det.boxes, min_iou=0.5)[0])
            found[name] += hit
            extra[name] += len(det) - hit
    print(found, extra, total)
    assert total >= 5
    assert found["on"] >= 0.8 * total
    assert extra["on"] <= total and extra["on"] < extra["off"]
