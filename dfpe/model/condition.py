"""Input conditioning: a flat or a noisy photo is brought back into the range of images the
detector was trained on before it looks.

Two camera conditions sink a render-trained detector while a labeller still sees every fruit
(`bench.robustness`): low contrast (haze, backlight, a flat exposure: under ImageNet-C's
contrast at severity 3 box recall fell to 0.24) and sensor noise (high ISO at dusk: tens of
false boxes per image on the grain). Both are measured cheaply on the image itself, and each
is undone only where the measure says so, so an ordinary photo passes unchanged:

- *contrast*: the standard deviation of the grey levels. Below ``min_contrast`` the image is
  stretched about its mean to ``target_contrast`` (the training renders' median): a low
  contrast image is most likely a typical scene seen flat, not a flat scene. A *dark* one is
  left alone: its deviations are small because its mean is, and stretching one (grey-level
  std over mean above ``max_relative_contrast``) turned brown soil into magenta blotches, 16
  false boxes on one diagnostic render.
- *noise*: σ of additive noise by Immerkær's estimator (1996: the mean absolute response to a
  Laplacian-difference mask, which cancels smooth image content). Above ``max_noise`` a
  Gaussian filter wide enough to bring white noise of that σ down to ``max_noise`` is applied
  (a Gaussian of width s divides white noise by about 2·√π·s).

Both are measured at the detector's first pyramid level (``analysis_side``), where they
matter: a 12-megapixel phone photo shrunk to 1920 px averages most of its grain away.

The constants were chosen on diagnostic renders (seed 20261904, never a benchmark seed);
the training renders' grey-level std spans 6–82 (5th percentile 12, median 31) and their
noise σ is under 1 for most and under 10 for all (v2's own camera noise: 5 % above 5.6), so
smoothing starts above the training range (12) and then aims low (5): starting at 5 touched
11 of 120 clean diagnostic renders (seed 20261905) for a small loss (box recall 0.988 →
0.982), starting at 12 none, with the same figures under noise. On that seed (40 renders), at severity 3 of ImageNet-C, contrast
went from box recall 0.25 to 0.97 (3.6 boxes per image against 2.0 clean), noise from 24 boxes
per image to 2.0 and recall 0.93 to 0.98, blur from recall 0.69 to 0.72; the clean renders kept
their figures (tight keypoint mAP50 0.693 → 0.694, 2.0 boxes per image). Of the training renders 3.7 % count as
flat (12.7 % by the std alone), of their contrast-reduced copies at severity 3, 99 %.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

U8 = NDArray[np.uint8]

#: Immerkær's mask: the difference of two Laplacians, zero on any locally planar image.
_MASK = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


@dataclass(frozen=True)
class ConditionSettings:
    min_contrast: float = 15.0  #: grey-level std below which the image is stretched (0: never)
    target_contrast: float = 31.0  #: the std it is stretched to
    max_relative_contrast: float = 0.15  #: …and only while std ÷ mean stays below this
    max_noise: float = 12.0  #: noise σ (grey levels) above which the image is smoothed (inf: never)
    residual_noise: float = 5.0  #: the σ the smoothing aims for


@dataclass(frozen=True)
class ImageCondition:
    """What :func:`measure` found, in grey levels at the analysis size."""

    contrast: float  #: grey-level standard deviation
    mean: float  #: grey-level mean
    noise: float  #: Immerkær's σ

    def flat(self, settings: ConditionSettings) -> bool:
        return self.contrast < settings.min_contrast and self.contrast < settings.max_relative_contrast * self.mean

    def noisy(self, settings: ConditionSettings) -> bool:
        return self.noise > settings.max_noise


def _analysis_grey(image: U8, analysis_side: int | None) -> tuple[NDArray[np.float32], float]:
    """The grey image at most ``analysis_side`` long, and its scale against ``image``."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    s = 1.0
    long_side = max(grey.shape)
    if analysis_side is not None and long_side > analysis_side:
        s = analysis_side / long_side
        size = (max(int(round(grey.shape[1] * s)), 3), max(int(round(grey.shape[0] * s)), 3))
        grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    return grey.astype(np.float32), s


def noise_sigma(grey: NDArray[np.float32]) -> float:
    """Immerkær's σ of additive white noise in a grey image (0 for one smaller than 3×3)."""
    if min(grey.shape) < 3:
        return 0.0
    response = cv2.filter2D(grey, -1, _MASK, borderType=cv2.BORDER_REPLICATE)[1:-1, 1:-1]
    return float(np.sqrt(np.pi / 2) * np.abs(response).mean() / 6)


def _measure(grey: NDArray[np.float32]) -> ImageCondition:
    return ImageCondition(contrast=float(grey.std()), mean=float(grey.mean()), noise=noise_sigma(grey))


def measure(image: U8, analysis_side: int | None = None) -> ImageCondition:
    return _measure(_analysis_grey(image, analysis_side)[0])


def condition(image: U8, settings: ConditionSettings, analysis_side: int | None = None) -> U8:
    """``image`` smoothed and/or stretched where :func:`measure` says it needs it; the same
    array, untouched, where it does not."""
    if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 3:
        return image
    grey, scale = _analysis_grey(image, analysis_side)
    m = _measure(grey)
    out = image
    if m.noisy(settings):
        width = m.noise / settings.residual_noise / (2 * np.sqrt(np.pi)) / scale  # in full-size pixels
        out = cv2.GaussianBlur(out, (0, 0), max(width, 0.5))
    if m.flat(settings):
        x = out.astype(np.float32)
        mean = x.mean(axis=(0, 1), keepdims=True)
        gain = settings.target_contrast / max(m.contrast, 1.0)
        out = np.clip((x - mean) * gain + mean + 0.5, 0, 255).astype(np.uint8)
    return out
