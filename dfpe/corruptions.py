"""Image corruptions at five severities, ImageNet-C style (Hendrycks & Dietterich 2019), to
measure how a detector degrades under camera and light conditions it was not trained on.

Noise, blur, JPEG, brightness and contrast use ImageNet-C's constants (blur scaled from its
224-pixel images to the image's short side); saturation and hue, which ImageNet-C lacks or
drives non-monotonically, use constants here that grow monotonically with severity. Every
function takes and returns an H×W×3 RGB uint8 image; noise draws from ``seed``, so a
corruption is a pure function of its arguments.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

U8 = NDArray[np.uint8]
SEVERITIES = (1, 2, 3, 4, 5)

#: Gaussian noise σ, fraction of full scale (ImageNet-C ``gaussian_noise``).
NOISE_SIGMA = (0.08, 0.12, 0.18, 0.26, 0.38)
#: Gaussian blur σ in pixels of a 224-pixel image (ImageNet-C ``gaussian_blur``).
BLUR_SIGMA_224 = (1.0, 2.0, 3.0, 4.0, 6.0)
#: JPEG quality (ImageNet-C ``jpeg_compression``).
JPEG_QUALITY = (25, 18, 15, 10, 7)
#: Added to HSV value, fraction of full scale (ImageNet-C ``brightness``).
BRIGHTNESS = (0.1, 0.2, 0.3, 0.4, 0.5)
#: Contrast kept around the image mean (ImageNet-C ``contrast``).
CONTRAST = (0.4, 0.3, 0.2, 0.1, 0.05)
#: HSV saturation kept (1: unchanged, 0: grey).
SATURATION = (0.7, 0.5, 0.3, 0.15, 0.0)
#: Hue rotation, degrees (a magenta fruit turns red or violet).
HUE_DEG = (5.0, 10.0, 20.0, 30.0, 45.0)


def _check(image: U8, severity: int) -> None:
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an H×W×3 uint8 image, got {image.dtype} {image.shape}")
    if severity not in SEVERITIES:
        raise ValueError(f"severity = {severity!r} is not one of {SEVERITIES}")


def _u8(x: NDArray[np.float32]) -> U8:
    return np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _hsv(image: U8) -> NDArray[np.float32]:
    """H in [0, 360), S and V in [0, 1]."""
    return cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_RGB2HSV)


def _rgb(hsv: NDArray[np.float32]) -> U8:
    return _u8(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB))


def noise(image: U8, severity: int, seed: int = 0) -> U8:
    _check(image, severity)
    rng = np.random.default_rng(seed)
    g = rng.standard_normal(image.shape, dtype=np.float32) * np.float32(NOISE_SIGMA[severity - 1])
    return _u8(image.astype(np.float32) / 255.0 + g)


def blur(image: U8, severity: int, seed: int = 0) -> U8:
    _check(image, severity)
    sigma = BLUR_SIGMA_224[severity - 1] * min(image.shape[:2]) / 224.0
    return cv2.GaussianBlur(image, (0, 0), sigma)


def jpeg(image: U8, severity: int, seed: int = 0) -> U8:
    _check(image, severity)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY[severity - 1]])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def brightness(image: U8, severity: int, seed: int = 0) -> U8:
    _check(image, severity)
    hsv = _hsv(image)
    hsv[..., 2] = np.clip(hsv[..., 2] + BRIGHTNESS[severity - 1], 0, 1)
    return _rgb(hsv)


def contrast(image: U8, severity: int, seed: int = 0) -> U8:
    _check(image, severity)
    x = image.astype(np.float32) / 255.0
    mean = x.mean(axis=(0, 1), keepdims=True)
    return _u8((x - mean) * CONTRAST[severity - 1] + mean)


def saturation(image: U8, severity: int, seed: int = 0) -> U8:
    _check(image, severity)
    hsv = _hsv(image)
    hsv[..., 1] *= SATURATION[severity - 1]
    return _rgb(hsv)


def hue(image: U8, severity: int, seed: int = 0) -> U8:
    _check(image, severity)
    hsv = _hsv(image)
    hsv[..., 0] = (hsv[..., 0] + HUE_DEG[severity - 1]) % 360.0
    return _rgb(hsv)


Corruption = Callable[[U8, int, int], U8]
CORRUPTIONS: dict[str, Corruption] = {
    "noise": noise,
    "blur": blur,
    "jpeg": jpeg,
    "brightness": brightness,
    "contrast": contrast,
    "saturation": saturation,
    "hue": hue,
}


def corrupt(image: U8, name: str, severity: int, seed: int = 0) -> U8:
    """``image`` under corruption ``name`` (one of ``CORRUPTIONS``) at ``severity`` 1–5."""
    if name not in CORRUPTIONS:
        raise ValueError(f"corruption = {name!r} is not one of {tuple(CORRUPTIONS)}")
    return CORRUPTIONS[name](image, severity, seed)
