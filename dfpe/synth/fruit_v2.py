"""Renderer v2's dragon fruit: ripeness colours, glossy skin, 3D bract flaps, flower remnant.

The body is still the ray-traced prolate spheroid of ``fruit.py`` (so the body box and the
poles are exactly what the geometry assumes); the bracts are thin 3D flaps attached to its
surface, each a short curve that leaves the skin at a lift angle and curls outward. They
lie nearly flat near the stem and stand up toward the navel, where the last row forms a
crown around the cavity. Flaps are projected and filled as polygons (cv2), so they stick
out of the silhouette as real bracts do, at a small cost per fruit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .camera import Camera
from .fruit import CAVITY_RGB, NAVEL_CAVITY, NAVEL_ZONE, SCAR_RGB, STEM_RGB, STEM_ZONE, FruitSpec, Light, _smooth, surface_coords

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

#: Ripeness stages. "yellow" is the yellow-skinned variety, ripe.
STAGES = ("unripe", "turning", "ripe", "yellow")
#: What ``--label-stages mature`` (the paper's convention) labels.
MATURE = ("ripe", "yellow")
#: Points along a bract's curve (its polygon has twice as many).
FLAP_STEPS = 5


def parse_label_stages(text: str) -> tuple[str, ...]:
    """'mature' (ripe and yellow), 'all', or a comma list of ``STAGES``."""
    t = text.strip().lower()
    if t == "mature":
        return MATURE
    if t == "all":
        return STAGES
    parts = tuple(p.strip() for p in t.split(",") if p.strip())
    bad = [p for p in parts if p not in STAGES]
    if not parts or bad:
        raise ValueError(f"label stages = {text!r}: expected 'mature', 'all' or a comma list of {', '.join(STAGES)}")
    return tuple(s for s in STAGES if s in parts)


@dataclass(frozen=True)
class Look:
    """Per-fruit colours (RGB in [0, 1]) and surface parameters of the v2 fruit."""

    stage: str
    skin: tuple[float, float, float]
    blush: tuple[float, float, float]
    blush_amount: float  #: 0 none … 1 the blush covers most of the fruit (turning)
    blush_dir: float  #: azimuth of the blush's centre
    bract_base: tuple[float, float, float]
    bract_tip: tuple[float, float, float]
    gloss: float  #: specular strength multiplier
    dust: float


def _jit(rng: np.random.Generator, c: tuple[float, float, float], a: float) -> tuple[float, float, float]:
    return tuple(float(x) for x in np.clip(np.asarray(c) + rng.uniform(-a, a, 3), 0.0, 1.0))  # type: ignore[return-value]


def sample_look(rng: np.random.Generator, stage: str) -> Look:
    green = (rng.uniform(0.30, 0.52), rng.uniform(0.52, 0.68), rng.uniform(0.12, 0.26))
    tip_green = _jit(rng, (0.55, 0.72, 0.25), 0.07)
    if stage == "ripe":
        base = [(0.82, 0.10, 0.45), (0.93, 0.22, 0.55), (0.80, 0.09, 0.20), (0.70, 0.08, 0.35)][rng.integers(4)]
        skin = _jit(rng, base, 0.05)
        return Look(stage, skin, skin, 0.0, 0.0, _jit(rng, skin, 0.04), tip_green, float(rng.uniform(0.8, 1.6)), float(rng.uniform(0.0, 0.25)))
    if stage == "yellow":
        skin = _jit(rng, (0.92, 0.78, 0.18), 0.05)
        return Look(stage, skin, skin, 0.0, 0.0, skin, _jit(rng, (0.70, 0.75, 0.25), 0.06), float(rng.uniform(0.8, 1.5)), float(rng.uniform(0.0, 0.3)))
    if stage == "turning":
        blush = _jit(rng, (0.86, 0.30, 0.45), 0.06)
        return Look(
            stage, green, blush, float(rng.uniform(0.3, 0.85)), float(rng.uniform(-math.pi, math.pi)), green, tip_green,
            float(rng.uniform(0.7, 1.3)), float(rng.uniform(0.0, 0.3)),
        )
    if stage != "unripe":
        raise ValueError(f"stage = {stage!r} is not one of {STAGES}")
    return Look(stage, green, green, 0.0, 0.0, _jit(rng, green, 0.03), tip_green, float(rng.uniform(0.6, 1.2)), float(rng.uniform(0.0, 0.35)))


@dataclass(frozen=True)
class Flap:
    """One bract: left and right edges (FLAP_STEPS×3 each, camera frame), per-segment
    unit normals ((FLAP_STEPS−1)×3) and the base's outward surface normal."""

    left: F64
    right: F64
    normals: F64
    base_normal: F64
    depth: float


def sample_flaps(spec: FruitSpec, rng: np.random.Generator, stage: str) -> list[Flap]:
    """The bracts of one fruit: ``spec.rows`` rows plus the navel crown, ``spec.cols`` per row."""
    d, e1, e2 = (np.asarray(v, np.float64) for v in spec.basis())
    c = np.asarray(spec.centre, np.float64)
    A, B = spec.A, spec.B
    scale = 0.55 if stage == "yellow" else 1.0  # the yellow variety's bracts are small
    rows = spec.rows + 1
    flaps: list[Flap] = []
    # η of each row's base: from the crown near the navel (row 0) to near the stem
    etas = np.linspace(0.17 * math.pi, 0.80 * math.pi, rows)
    for i, eta in enumerate(etas):
        cols = spec.cols + (2 if i == 0 else 0)
        free = 1.0 - i / max(1, rows - 1)  # 1 at the crown, 0 at the stem end
        for j in range(cols):
            al = 2 * math.pi * (j + 0.5 * i + spec.phase) / cols + rng.uniform(-0.15, 0.15)
            r_hat = math.cos(al) * e1 + math.sin(al) * e2
            bn = -math.sin(al) * e1 + math.cos(al) * e2
            se, ce = math.sin(eta), math.cos(eta)
            base = c + A * ce * d + B * se * r_hat
            tang = A * se * d - B * ce * r_hat  # toward the navel
            tang /= np.linalg.norm(tang)
            nrm = ce / A * d + se / B * r_hat
            nrm /= np.linalg.norm(nrm)
            length = scale * B * rng.uniform(0.45, 0.7) * (1.0 + 0.25 * free)
            lift = math.radians(rng.uniform(3, 10) + free * rng.uniform(25, 45))
            curl = math.radians(rng.uniform(10, 25) + free * rng.uniform(15, 45))
            half0 = min(0.55 * math.pi * B * se / cols, 0.45 * length) * rng.uniform(0.85, 1.1)
            t = np.linspace(0.0, 1.0, FLAP_STEPS)
            theta = lift + curl * t * t
            dirs = np.cos(theta)[:, None] * tang + np.sin(theta)[:, None] * nrm
            seg = length / (FLAP_STEPS - 1)
            pts = base + np.concatenate([np.zeros((1, 3)), np.cumsum(dirs[:-1] * seg, axis=0)])
            half = half0 * (1.0 - t) ** 0.85 * (1.0 + 0.35 * np.sin(math.pi * t))
            left, right = pts + half[:, None] * bn, pts - half[:, None] * bn
            seg_dir = np.diff(pts, axis=0)
            normals = np.cross(seg_dir, bn)
            normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
            normals *= np.sign(np.sum(normals * nrm, axis=1, keepdims=True) + 1e-12)
            flaps.append(Flap(left, right, normals, nrm, float(pts[:, 2].mean())))
    return flaps


def flap_points(flaps: list[Flap]) -> F64:
    if not flaps:
        return np.zeros((0, 3))
    return np.concatenate([np.concatenate([f.left, f.right]) for f in flaps])


def remnant_curve(spec: FruitSpec, rng: np.random.Generator) -> tuple[F64, float]:
    """A dried flower's tube hanging from the navel: 8×3 points and its width (world units)."""
    navel = np.asarray(spec.poles()[1])
    d = np.asarray(spec.axis)
    down = np.array([0.0, 1.0, 0.0])
    length = spec.A * rng.uniform(0.6, 1.2)
    t = np.linspace(0.0, 1.0, 8)[:, None]
    bend = rng.uniform(0.3, 0.9)
    pts = navel + length * (t * d * (1 - bend * t) + bend * t * t * down)
    return pts, spec.B * rng.uniform(0.10, 0.16)


def shade_body(spec: FruitSpec, look: Look, rel: tuple, light: Light, view: F64) -> F32:
    """RGB in [0, 1] (n×3) of the bare skin: blush, dust, a waxy double specular lobe, the
    navel cavity and the green stem cap (the bracts are drawn over it as flaps)."""
    s, alpha, _ = surface_coords(spec, rel)
    d = spec.basis()[0]
    x, y, z = rel
    ib2 = np.float32(1.0 / spec.B**2)
    k = np.float32(1.0 / spec.A**2) - ib2
    yd = k * (x * d[0] + y * d[1] + z * d[2])
    nx, ny, nz = x * ib2 + yd * d[0], y * ib2 + yd * d[1], z * ib2 + yd * d[2]
    inv = 1.0 / np.sqrt(nx * nx + ny * ny + nz * nz)
    nx, ny, nz = nx * inv, ny * inv, nz * inv
    L = tuple(float(c) for c in light.vector)
    V = tuple(-float(c) for c in view)
    hv = np.asarray(L) + np.asarray(V)
    H = tuple(float(c) for c in hv / (np.linalg.norm(hv) + 1e-9))
    lam = np.clip(nx * L[0] + ny * L[1] + nz * L[2], 0.0, 1.0)
    nh = np.clip(nx * H[0] + ny * H[1] + nz * H[2], 0.0, 1.0)
    nv = np.abs(nx * V[0] + ny * V[1] + nz * V[2])
    nh4 = (nh * nh) ** 2
    nh16 = nh4 * nh4
    nh16 *= nh16
    spec_k = max(0.12, light.specular * 2.2) * look.gloss
    gloss = spec_k * (0.55 * nh16 * nh16 * nh16 + 0.12 * nh16)  # a sharp waxy glint and a broad sheen
    intensity = light.ambient + light.diffuse * lam * (0.85 + 0.15 * nv)
    wave = (alpha * 2 + s * 7) * np.float32(1 / (2 * math.pi))
    intensity = intensity * (0.94 + 0.12 * np.abs(wave - np.floor(wave) - 0.5))
    nv1 = 1.0 - nv
    rim = light.rim * (nv1 * nv1 * nv1)
    if look.blush_amount > 0:
        b = np.cos(alpha - np.float32(look.blush_dir)) * 0.5 + 0.5
        w = _smooth(1.0 - look.blush_amount, 1.0, b * (1.15 - 0.3 * s))
    else:
        w = None
    chans = []
    for c in range(3):
        col = look.skin[c] if w is None else look.skin[c] + (look.blush[c] - look.skin[c]) * w
        dust = look.dust * (0.55 - col) * 0.3
        chans.append(np.broadcast_to(np.float32(col + dust), s.shape).copy() if w is None else col + dust)
    nav = np.flatnonzero(s < NAVEL_ZONE)
    if nav.size:
        cav = s[nav] < NAVEL_CAVITY
        for c in range(3):
            chans[c][nav] = np.where(cav, CAVITY_RGB[c], look.bract_base[c] * 0.85)
        intensity[nav] *= np.where(cav, 0.4 + 0.4 * _smooth(0.0, NAVEL_CAVITY, s[nav]), 0.9)
        gloss[nav] *= 0.3
    cap = np.flatnonzero(s > 1.0 - STEM_ZONE)
    if cap.size:
        sc = s[cap]
        mix = _smooth(1.0 - STEM_ZONE, 1.0 - STEM_ZONE + 0.06, sc)
        scar = sc > 0.965
        for c in range(3):
            chans[c][cap] = np.where(scar, SCAR_RGB[c], chans[c][cap] * (1 - mix) + STEM_RGB[c] * mix)
    out = np.empty((s.shape[0], 3), np.float32)
    for c in range(3):
        out[:, c] = chans[c] * intensity + gloss + rim * (1.0, 0.9, 0.8)[c]
    return np.clip(out, 0.0, 1.0, out=out)


def flap_colours(flap: Flap, look: Look, light: Light, view: F64) -> NDArray[np.float64]:
    """RGB in [0, 1] per segment ((FLAP_STEPS−1)×3): base colour to tip colour, lit by the
    segment's normal (two-sided: the underside of a curled tip is darker)."""
    L = np.asarray(light.vector)
    V = -np.asarray(view)
    n = flap.normals
    facing = np.sign(n @ V)[:, None]
    n2 = n * np.where(facing == 0, 1.0, facing)
    lam = np.clip(n2 @ L, 0.0, 1.0)
    under = (facing[:, 0] < 0) * 0.25
    h = L + V
    h /= np.linalg.norm(h) + 1e-9
    glint = np.clip(n2 @ h, 0, 1) ** 20 * max(0.08, light.specular * 1.5) * look.gloss
    t = (np.arange(FLAP_STEPS - 1) + 0.5) / (FLAP_STEPS - 1)
    mix = np.clip((t - 0.3) / 0.6, 0.0, 1.0)[:, None] ** 1.3
    col = np.asarray(look.bract_base) * (1 - mix) + np.asarray(look.bract_tip) * mix
    inten = (light.ambient + light.diffuse * lam) * (1.0 - under)
    return np.clip(col * inten[:, None] + glint[:, None], 0.0, 1.0)


def projected_flap_polys(flap: Flap, camera: Camera) -> list[F64]:
    """The flap's quads (one per segment) in pixel coordinates."""
    lp = camera.project(flap.left)
    rp = camera.project(flap.right)
    return [np.stack([lp[i], lp[i + 1], rp[i + 1], rp[i]]) for i in range(FLAP_STEPS - 1)]
