"""Renderer v2's backdrops, cladodes, posts, trellis wires and distractor shapes.

Backdrop families: the v1 three (sky, soil, canopy) plus grass, shade net, table, lab and
random texture (domain randomisation). All drawn with cv2/numpy at low resolution where
they are out of focus.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from .backdrop import SHIFT, _fix, _rgb, background, branch_polygons, smooth_noise

U8 = NDArray[np.uint8]
F64 = NDArray[np.float64]

FAMILIES = ("sky", "soil", "canopy", "grass", "net", "table", "lab", "texture")
#: Harvested-fruit scenes: no cactus, no posts.
INDOOR = ("table", "lab")


def parse_backdrops(text: str | None) -> tuple[str, ...] | None:
    """None or 'all' → None (every family); else a comma list of ``FAMILIES`` (a held-out
    style is rendered by giving the others to training and it alone to the test set)."""
    if text is None or text.strip().lower() == "all":
        return None
    parts = tuple(p.strip().lower() for p in text.split(",") if p.strip())
    bad = [p for p in parts if p not in FAMILIES]
    if not parts or bad:
        raise ValueError(f"backdrops = {text!r}: expected 'all' or a comma list of {', '.join(FAMILIES)}")
    return tuple(f for f in FAMILIES if f in parts)


def backdrop(rng: np.random.Generator, kind: str, h: int, w: int, brightness: float) -> U8:
    """One of ``FAMILIES``, h×w×3 RGB."""
    if kind in ("sky", "soil", "canopy"):
        return background(rng, kind, h, w, brightness)
    yy = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]
    n1 = smooth_noise(rng, h, w, max(8, w // 8))[..., None]
    n2 = smooth_noise(rng, h, w, max(2, w // 80))[..., None]
    if kind == "grass":
        base = np.array([0.28, 0.46, 0.16], np.float32) * rng.uniform(0.7, 1.2)
        dry = np.array([0.62, 0.56, 0.32], np.float32)
        mix = np.clip(n1 * 1.4 - 0.5, 0, 1) * rng.uniform(0.2, 0.9)
        img = (base * (1 - mix) + dry * mix) * (0.6 + 0.7 * n2)
        blades = (smooth_noise(rng, h, max(2, w // 3), 2)[..., None] - 0.5) * 0.35
        img = img * (1 + cv2.resize(blades, (w, h))[..., None])
    elif kind == "net":  # a shade net over sky and canopy
        img = background(rng, "sky" if rng.random() < 0.5 else "canopy", h, w, brightness).astype(np.float32) / 255.0
        shade = np.array([0.12, 0.14, 0.12], np.float32) if rng.random() < 0.7 else np.array([0.10, 0.24, 0.12], np.float32)
        img = img * rng.uniform(0.45, 0.7) + shade * 0.4
        step = int(rng.integers(3, 8))
        grid = ((np.arange(h)[:, None] % step == 0) | (np.arange(w)[None, :] % step == 0)).astype(np.float32)[..., None]
        img = img * (1 - 0.5 * grid) + shade * 0.5 * grid
    elif kind == "table":
        wood = rng.random() < 0.5
        col = np.array([0.55, 0.38, 0.22] if wood else rng.uniform(0.3, 0.9, 3), np.float32)
        grain = smooth_noise(rng, max(2, h // 30), w, max(2, w // 40))
        grain = cv2.resize(grain, (w, h))[..., None] if wood else n2
        img = col * (0.75 + 0.35 * grain + 0.15 * (n1 - 0.5))
        far = rng.uniform(0.0, 0.35)  # a wall behind the table edge
        wall = np.array([0.8, 0.78, 0.72], np.float32) * rng.uniform(0.6, 1.1)
        img = np.where(yy < far, wall * (0.9 + 0.1 * n1), img)
    elif kind == "lab":
        grey = rng.uniform(0.45, 0.9)
        tint = rng.uniform(-0.04, 0.04, 3).astype(np.float32)
        img = (grey + tint) * (0.85 + 0.2 * n1 + 0.04 * (n2 - 0.5)) * np.ones((1, 1, 3), np.float32)
        img = img * (1.05 - 0.15 * yy)
    elif kind == "texture":  # domain randomisation: random colours, blobs and stripes
        c1, c2 = rng.uniform(0, 1, 3).astype(np.float32), rng.uniform(0, 1, 3).astype(np.float32)
        pattern = smooth_noise(rng, h, w, max(2, int(w * rng.uniform(0.02, 0.2))))[..., None]
        if rng.random() < 0.5:
            ang = rng.uniform(0, math.pi)
            xx = np.arange(w, dtype=np.float32)[None, :, None]
            stripes = (np.sin((xx * math.cos(ang) + yy * h * math.sin(ang)) * rng.uniform(0.05, 0.5)) > 0).astype(np.float32)
            pattern = 0.5 * pattern + 0.5 * stripes
        img = c1 * (1 - pattern) + c2 * pattern
    else:
        raise ValueError(f"backdrop = {kind!r} is not one of {FAMILIES}")
    return (np.clip(img * brightness, 0, 1) * 255).astype(np.uint8)


def draw_cladode(
    img: U8,
    centre: F64,
    width: F64,
    colour: tuple[float, float, float],
    gain: float,
    waves: float,
    mask: NDArray | None = None,
    code: int = 255,
    areoles: bool = True,
) -> None:
    """A three-winged cactus stem: two lit wings either side of the near rib, wavy margins
    with an areole at each crest, a pale rib line."""
    n = len(centre)
    left, right, ridge = branch_polygons(centre, width, waves)
    cv2.fillPoly(img, [_fix(left)], _rgb(colour, gain * 1.12), cv2.LINE_AA, SHIFT)
    cv2.fillPoly(img, [_fix(right)], _rgb(colour, gain * 0.72), cv2.LINE_AA, SHIFT)
    thick = max(1, int(round(float(np.mean(width)) * 0.05)))
    cv2.polylines(img, [_fix(ridge)], False, _rgb(colour, gain * 1.45), thick, cv2.LINE_AA, SHIFT)
    for poly in (left, right):
        edge = poly[n:]
        cv2.polylines(img, [_fix(edge)], False, _rgb((0.55, 0.55, 0.3), gain * 0.9), thick, cv2.LINE_AA, SHIFT)
    if areoles and float(np.mean(width)) > 12:
        s = np.linspace(0.0, 1.0, n)
        crest = np.abs(np.sin(math.pi * waves * s))
        idx = np.flatnonzero((crest[1:-1] < crest[:-2]) & (crest[1:-1] <= crest[2:])) + 1  # notches
        r = max(1, int(round(float(np.mean(width)) * 0.035)))
        for poly in (left[::-1][:n], right[::-1][:n]):
            for i in idx:
                p = poly[i]
                cv2.circle(img, (int(p[0] * 16), int(p[1] * 16)), r * 16, _rgb((0.55, 0.48, 0.35), gain), -1, cv2.LINE_AA, SHIFT)
    if mask is not None:
        cv2.fillPoly(mask, [_fix(left), _fix(right)], code, cv2.LINE_8, SHIFT)


def draw_post(img: U8, x: float, width: float, top: float, gain: float, rng: np.random.Generator, ring: bool) -> None:
    """A square concrete post from ``top`` to the bottom, lit from one side, with a ring
    (the crossbar tyre or concrete ring the cactus is trained over) at its top."""
    h = img.shape[0]
    grey = rng.uniform(0.5, 0.72)
    x0, x1, y0 = int(x - width / 2), int(x + width / 2), int(max(0, top))
    if x1 <= 0 or x0 >= img.shape[1]:
        return
    mid = int(x + width * rng.uniform(-0.15, 0.15))
    cv2.rectangle(img, (x0, y0), (mid, h), _rgb((grey, grey, grey * 0.95), gain * 1.1), -1)
    cv2.rectangle(img, (mid, y0), (x1, h), _rgb((grey, grey, grey * 0.95), gain * 0.75), -1)
    if ring:
        cx, cy = int(x), y0
        ax = (int(width * rng.uniform(2.0, 3.5)), int(width * rng.uniform(0.5, 0.9)))
        cv2.ellipse(img, (cx, cy), ax, 0, 0, 360, _rgb((0.2, 0.2, 0.2) if rng.random() < 0.5 else (grey,) * 3, gain * 0.8), max(2, int(width * 0.25)), cv2.LINE_AA)


def draw_wire(img: U8, p0: F64, p1: F64, sag: float, gain: float) -> None:
    mid = (np.asarray(p0) + np.asarray(p1)) / 2 + np.array([0.0, sag])
    t = np.linspace(0, 1, 24)[:, None]
    pts = (1 - t) ** 2 * p0 + 2 * (1 - t) * t * mid + t * t * p1
    cv2.polylines(img, [_fix(pts)], False, _rgb((0.25, 0.25, 0.25), gain), 1, cv2.LINE_AA, SHIFT)


def draw_distractors(img: U8, rng: np.random.Generator, count: int) -> None:
    """Random shapes of random colours (domain randomisation; Tobin et al. 2017)."""
    h, w = img.shape[:2]
    for _ in range(count):
        col = _rgb(rng.uniform(0, 1, 3))
        c = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        size = rng.uniform(0.02, 0.15) * min(w, h)
        kind = rng.integers(3)
        if kind == 0:
            cv2.ellipse(img, c, (int(size), int(size * rng.uniform(0.3, 1.0))), float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
        elif kind == 1:
            ang = rng.uniform(0, 2 * math.pi)
            pts = np.array([[math.cos(ang + a), math.sin(ang + a)] for a in np.sort(rng.uniform(0, 2 * math.pi, int(rng.integers(3, 7))))])
            cv2.fillPoly(img, [_fix(np.asarray(c) + pts * size)], col, cv2.LINE_AA, SHIFT)
        else:
            p1 = (c[0] + int(size * rng.uniform(0.5, 2)), c[1] + int(size * rng.uniform(0.2, 1)))
            cv2.rectangle(img, c, p1, col, -1)


def draw_pot(img: U8, x: float, y: float, size: float, gain: float, rng: np.random.Generator) -> None:
    """A nursery pot: a black or terracotta trapezoid with a lit rim, standing at (x, y)."""
    col = (0.08, 0.08, 0.08) if rng.random() < 0.6 else (0.62, 0.33, 0.2)
    top, bottom, height = size, size * 0.75, size * 0.9
    poly = np.array([[x - top / 2, y - height], [x + top / 2, y - height], [x + bottom / 2, y], [x - bottom / 2, y]])
    cv2.fillPoly(img, [_fix(poly)], _rgb(col, gain), cv2.LINE_AA, SHIFT)
    cv2.polylines(img, [_fix(poly[:2])], False, _rgb(np.asarray(col) + 0.15, gain * 1.2), max(1, int(size * 0.06)), cv2.LINE_AA, SHIFT)


def draw_person(img: U8, x: float, y: float, height: float, gain: float, rng: np.random.Generator) -> None:
    """A worker in the rows, out of focus: head, torso, legs in random clothing colours."""
    skin = np.array([0.75, 0.55, 0.42]) * rng.uniform(0.5, 1.1)
    shirt, trousers = rng.uniform(0.1, 0.9, 3), rng.uniform(0.05, 0.5, 3)
    hd = height * 0.13
    cv2.ellipse(img, (int(x), int(y - height + hd / 2)), (int(hd * 0.4), int(hd / 2)), 0, 0, 360, _rgb(skin, gain), -1, cv2.LINE_AA)
    cv2.rectangle(img, (int(x - height * 0.12), int(y - height + hd)), (int(x + height * 0.12), int(y - height * 0.45)), _rgb(shirt, gain), -1)
    cv2.rectangle(img, (int(x - height * 0.1), int(y - height * 0.45)), (int(x + height * 0.1), int(y)), _rgb(trousers, gain), -1)
    if rng.random() < 0.5:  # a hat
        cv2.ellipse(img, (int(x), int(y - height + hd * 0.2)), (int(hd * 0.9), int(hd * 0.18)), 0, 0, 360, _rgb((0.8, 0.75, 0.55), gain), -1, cv2.LINE_AA)
