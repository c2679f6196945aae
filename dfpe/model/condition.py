"""Input conditioning: a noisy photo is smoothed into the range of images the detector was
trained on before it looks; a flat one can be stretched (off by default: see below).

Sensor noise (high ISO at dusk) sinks a render-trained detector while a labeller still sees
every fruit: under ImageNet-C's Gaussian noise at severity 3, tens of false boxes per image on
the grain (`bench.robustness`). Noise is measured cheaply on the image itself and undone only
where the measure says so, so an ordinary photo passes unchanged:

- *noise*: σ of additive noise by Immerkær's estimator (1996: the mean absolute response to a
  Laplacian-difference mask, which cancels smooth image content). Above ``max_noise`` a
  Gaussian filter wide enough to bring white noise of that σ down to ``residual_noise`` is
  applied (a Gaussian of width s divides white noise by about 2·√π·s). The training renders'
  noise σ is under 1 for most and under 10 for all (v2's own camera noise: 5 % above 5.6), so
  smoothing starts above the training range (12) and then aims low (5): starting at 5 touched
  11 of 120 clean diagnostic renders (seed 20261905) for a small loss (box recall 0.988 →
  0.982), starting at 12 none, with the same figures under noise. On diagnostic seed 20261904
  (40 renders), noise at severity 3 went from 24 boxes per image to 2.0 and box recall from
  0.93 to 0.98, the clean renders keeping their figures.
- *contrast* (``min_contrast`` > 0 turns it on): an image whose grey-level std is below
  ``min_contrast`` (and below ``max_relative_contrast`` × its mean: a dark scene's deviations
  are small because its mean is) is stretched about its mean to ``target_contrast`` (the
  training renders' median, 31). On diagnostic renders it lifted box recall under ImageNet-C
  contrast at severity 3 from 0.25 to 0.97, but on the renders that are flat by nature (29 of
  800 of seed 20261906, which the detector was trained to read) it took tight keypoint mAP50
  from 0.905 to 0.587 and boxes per image from 1.3 to 3.7; no global statistic tried (std,
  std ÷ mean, chroma) told the two apart. Flat photos want contrast in training, not a stretch.

Both are measured at the detector's first pyramid level (``analysis_side``), where they
matter: a 12-megapixel phone photo shrunk to 1920 px averages most of its grain away.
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
    min_contrast: float = 0.0  #: grey-level std below which the image is stretched (0: never; 15 was tried)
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
