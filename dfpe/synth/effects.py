"""Renderer v2's camera: defocus, motion blur, exposure, white balance, vignetting, noise,
JPEG, and the domain-randomisation colour shift, each drawn with its own probability.

``sample_effects`` draws the settings (from the image's generator) and ``apply_effects``
applies them; both are cheap next to the fruit's ray tracing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

U8 = NDArray[np.uint8]

P_DEFOCUS = 0.15
P_MOTION = 0.10
P_VIGNETTE = 0.30
P_HEAVY_NOISE = 0.15
P_JPEG = 0.30
P_COLOUR_SHIFT = 0.15


@dataclass(frozen=True)
class Effects:
    blur_sigma: float  #: the lens's ordinary softness (Gaussian σ, px)
    defocus_px: float  #: disc radius of a missed focus (0: none)
    motion_px: float  #: length of a motion streak (0: none)
    motion_angle: float
    exposure: float  #: multiplicative gain
    white_balance: tuple[float, float, float]
    vignette: float  #: corner darkening, 0 none … 0.5
    noise: float  #: σ in grey levels
    jpeg_quality: int  #: 0: no extra JPEG round trip
    hue_shift: float  #: degrees (domain randomisation), 0 none
    saturation: float  #: multiplier

    def record(self) -> dict[str, float | int]:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.__dict__.items() if k != "white_balance"} | {
            "white_balance": [round(x, 4) for x in self.white_balance]
        }


def sample_effects(rng: np.random.Generator, width: int, height: int) -> Effects:
    scale = max(width, height) / 640.0
    defocus = float(rng.uniform(1.5, 4.0) * scale) if rng.random() < P_DEFOCUS else 0.0
    motion = float(rng.uniform(3.0, 9.0) * scale) if rng.random() < P_MOTION else 0.0
    wb = rng.uniform(-0.12, 0.12)
    tint = rng.uniform(-0.05, 0.05)
    heavy = rng.random() < P_HEAVY_NOISE
    shift = rng.random() < P_COLOUR_SHIFT
    return Effects(
        blur_sigma=float(rng.uniform(0.3, 0.9)),
        defocus_px=defocus,
        motion_px=motion,
        motion_angle=float(rng.uniform(0, math.pi)),
        exposure=float(math.exp(rng.uniform(-0.35, 0.3))),
        white_balance=(float(1 + wb), float(1 + tint), float(1 - wb)),
        vignette=float(rng.uniform(0.15, 0.5)) if rng.random() < P_VIGNETTE else 0.0,
        noise=float(rng.uniform(4.0, 14.0) if heavy else rng.uniform(0.8, 4.0)),
        jpeg_quality=int(rng.integers(25, 86)) if rng.random() < P_JPEG else 0,
        hue_shift=float(rng.uniform(-10, 10)) if shift else 0.0,
        saturation=float(rng.uniform(0.7, 1.3)) if shift else 1.0,
    )


def _disc(radius: float) -> NDArray[np.float32]:
    r = int(math.ceil(radius))
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    k = np.clip(radius + 0.5 - np.sqrt(xx * xx + yy * yy), 0, 1).astype(np.float32)
    return k / k.sum()


def _line(length: float, angle: float) -> NDArray[np.float32]:
    n = int(math.ceil(length)) | 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    dx, dy = math.cos(angle) * length / 2, math.sin(angle) * length / 2
    cv2.line(k, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, 1, cv2.LINE_AA)
    return k / max(k.sum(), 1e-9)


def _vignette_map(h: int, w: int, strength: float) -> NDArray[np.float32]:
    yy = (np.arange(h, dtype=np.float32) - h / 2) / (h / 2)
    xx = (np.arange(w, dtype=np.float32) - w / 2) / (w / 2)
    r2 = (yy[:, None] ** 2 + xx[None, :] ** 2) / 2
    return 1.0 - strength * r2


def apply_effects(img: U8, fx: Effects, rng: np.random.Generator) -> U8:
    """The camera's effects on a rendered RGB image (a new array)."""
    from .render import _add_noise

    if fx.blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), fx.blur_sigma)
    if fx.defocus_px > 0:
        img = cv2.filter2D(img, -1, _disc(fx.defocus_px), borderType=cv2.BORDER_REFLECT)
    if fx.motion_px > 0:
        img = cv2.filter2D(img, -1, _line(fx.motion_px, fx.motion_angle), borderType=cv2.BORDER_REFLECT)
    if fx.hue_shift or fx.saturation != 1.0:
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV_FULL)
        hue = (np.arange(256) + fx.hue_shift * 256 / 360).astype(np.int32) % 256
        sat = np.clip(np.arange(256) * fx.saturation, 0, 255)
        lut = np.stack([hue, sat, np.arange(256)], 1).astype(np.uint8).reshape(256, 1, 3)
        img = cv2.cvtColor(cv2.LUT(hsv, lut), cv2.COLOR_HSV2RGB_FULL)
    gain = fx.exposure * np.asarray(fx.white_balance, np.float32)
    h, w = img.shape[:2]
    if fx.vignette > 0:
        vig = _vignette_map(h, w, fx.vignette)
        img = np.clip(img.astype(np.float32) * (vig[..., None] * gain[None, None]) + 0.5, 0, 255).astype(np.uint8)
    else:
        levels = np.arange(256, dtype=np.float32)[:, None] * gain[None]
        img = cv2.LUT(img, np.clip(levels + 0.5, 0, 255).astype(np.uint8).reshape(256, 1, 3))
    img = _add_noise(img, fx.noise, rng)
    if fx.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, fx.jpeg_quality])
        if ok:
            img = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return img
