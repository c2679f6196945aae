"""Sky, soil and canopy backgrounds; cactus branches and leaves as filled polygons.

Everything is drawn with cv2 on uint8 RGB images (no per-pixel Python). Backgrounds are
drawn at half resolution and scaled up, which is both faster and the defocus a real
camera gives the orchard behind the fruit.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

U8 = NDArray[np.uint8]
F64 = NDArray[np.float64]
SHIFT = 4  # cv2 fixed-point bits: sub-pixel polygon vertices
_ONE = 1 << SHIFT


def _fix(pts: F64) -> NDArray[np.int32]:
    return np.round(np.asarray(pts) * _ONE).astype(np.int32).reshape(-1, 1, 2)


def _rgb(c: tuple[float, float, float] | NDArray, gain: float = 1.0) -> tuple[int, int, int]:
    return tuple(min(255, max(0, int(v * gain * 255.0))) for v in c)  # type: ignore[return-value]


def smooth_noise(rng: np.random.Generator, h: int, w: int, cell: int) -> NDArray[np.float32]:
    """Value noise in [0, 1] with features about ``cell`` pixels across."""
    small = rng.random((max(2, h // cell + 2), max(2, w // cell + 2)), dtype=np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1)


def _soft(x: NDArray[np.float32], lo: float, hi: float) -> NDArray[np.float32]:
    return np.clip((x - lo) * (1.0 / (hi - lo)), 0.0, 1.0)


def background(rng: np.random.Generator, kind: str, h: int, w: int, brightness: float) -> U8:
    """A sky-over-soil, a soil or a canopy backdrop, h×w×3 RGB."""
    yy = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]
    n1 = smooth_noise(rng, h, w, max(8, w // 10))[..., None]
    n2 = smooth_noise(rng, h, w, max(3, w // 60))[..., None]
    soil = np.array([0.42, 0.32, 0.22], np.float32) * rng.uniform(0.8, 1.15)
    soil_img = soil * (0.75 + 0.35 * n1 + 0.25 * (n2 - 0.5))
    if kind == "sky":
        horizon = rng.uniform(0.35, 0.75)
        top = np.array([0.35, 0.55, 0.85], np.float32) * rng.uniform(0.85, 1.1)
        low = np.array([0.80, 0.86, 0.92], np.float32)
        mix = np.clip(yy / horizon, 0, 1)
        sky = top * (1 - mix) + low * mix
        sky = sky + (0.5 * np.clip(n1 - 0.45, 0, 1)) * rng.uniform(0.3, 1.0)  # clouds
        ground = soil_img
        band = np.array([0.15, 0.30, 0.12], np.float32) * (0.7 + 0.6 * n2)  # distant rows
        t = (yy - horizon) / 0.08
        img = np.where(yy < horizon, sky, np.where(t < 1.0, band, ground))
    elif kind == "soil":
        grass = np.array([0.30, 0.45, 0.18], np.float32) * (0.7 + 0.5 * n2)
        cover = _soft(n1 * 0.6 + n2 * 0.4, 0.55, 0.7)
        img = soil_img * (1 - cover) + grass * cover
    else:  # canopy
        green = np.array([0.12, 0.26, 0.10], np.float32) * rng.uniform(0.7, 1.2)
        img = green * (0.55 + 0.8 * n1 + 0.4 * (n2 - 0.5))
        gaps = np.array([0.75, 0.82, 0.88], np.float32)
        hole = _soft(n1 * 0.7 + n2 * 0.3, 0.62, 0.75)  # sky through the canopy
        img = img * (1 - hole) + gaps * hole
    return (np.clip(img * brightness, 0, 1) * 255).astype(np.uint8)


def bezier(p0: F64, p1: F64, p2: F64, n: int = 24) -> F64:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t * t * p2


def branch_polygons(centre: F64, width: F64, scallops: float) -> tuple[F64, F64, F64]:
    """Left half, right half (each a closed polygon) and the ridge of a three-ribbed cactus
    branch along the centreline ``centre`` (n×2) with full widths ``width`` (n)."""
    tang = np.gradient(centre, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True) + 1e-9
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    s = np.linspace(0.0, 1.0, len(centre))
    wave = 1.0 - 0.18 * np.abs(np.sin(math.pi * scallops * s))  # notches at the areoles
    half = (width * wave / 2)[:, None]
    left = centre + normal * half
    right = centre - normal * half
    return np.concatenate([centre, left[::-1]]), np.concatenate([centre, right[::-1]]), centre


def draw_branch(
    img: U8,
    centre: F64,
    width: F64,
    colour: tuple[float, float, float],
    gain: float,
    scallops: float,
    mask: U8 | None = None,
    code: int = 255,
) -> None:
    """A cactus branch: a lit and a shaded face either side of a pale ridge, dark edges."""
    left, right, ridge = branch_polygons(centre, width, scallops)
    cv2.fillPoly(img, [_fix(left)], _rgb(colour, gain * 1.15), cv2.LINE_AA, SHIFT)
    cv2.fillPoly(img, [_fix(right)], _rgb(colour, gain * 0.75), cv2.LINE_AA, SHIFT)
    thick = max(1, int(round(float(np.mean(width)) * 0.06)))
    cv2.polylines(img, [_fix(ridge)], False, _rgb(colour, gain * 1.5), thick, cv2.LINE_AA, SHIFT)
    for poly in (left, right):
        cv2.polylines(img, [_fix(poly[len(centre):])], False, _rgb(colour, gain * 0.5), thick, cv2.LINE_AA, SHIFT)
    if mask is not None:
        cv2.fillPoly(mask, [_fix(left), _fix(right)], code, cv2.LINE_8, SHIFT)


def leaf_polygon(centre: F64, length: float, width: float, angle: float, n: int = 20) -> F64:
    t = np.linspace(0.0, 1.0, n)
    x = (t - 0.5) * length
    y = width / 2 * np.sin(math.pi * t) ** 0.8
    pts = np.concatenate([np.stack([x, y], 1), np.stack([x[::-1], -y[::-1]], 1)])
    c, s = math.cos(angle), math.sin(angle)
    return pts @ np.array([[c, s], [-s, c]]) + np.asarray(centre)


def draw_leaf(
    img: U8,
    centre: F64,
    length: float,
    width: float,
    angle: float,
    colour: tuple[float, float, float],
    gain: float,
    mask: U8 | None = None,
    code: int = 255,
) -> None:
    poly = leaf_polygon(centre, length, width, angle)
    cv2.fillPoly(img, [_fix(poly)], _rgb(colour, gain), cv2.LINE_AA, SHIFT)
    c, s = math.cos(angle), math.sin(angle)
    tip = np.array([c, s]) * length / 2
    rib = np.stack([np.asarray(centre) - tip * 0.95, np.asarray(centre) + tip * 0.95])
    cv2.polylines(img, [_fix(rib)], False, _rgb(colour, gain * 1.35), max(1, int(width * 0.05)), cv2.LINE_AA, SHIFT)
    if mask is not None:
        cv2.fillPoly(mask, [_fix(poly)], code, cv2.LINE_8, SHIFT)


def draw_stub(img: U8, start: F64, end: F64, w0: float, w1: float, colour: tuple[float, float, float], gain: float) -> NDArray[np.int32]:
    """The pedicel: a tapered quad from the stem point outward; returns its polygon."""
    d = np.asarray(end) - np.asarray(start)
    d = d / (np.linalg.norm(d) + 1e-9)
    nrm = np.array([-d[1], d[0]])
    poly = np.stack([start + nrm * w0 / 2, end + nrm * w1 / 2, end - nrm * w1 / 2, start - nrm * w0 / 2])
    cv2.fillPoly(img, [_fix(poly)], _rgb(colour, gain), cv2.LINE_AA, SHIFT)
    return _fix(poly)
