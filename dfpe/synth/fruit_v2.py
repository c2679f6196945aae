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
from .fruit import CAVITY_RGB, NAVEL_CAVITY, NAVEL_ZONE, SCAR_RGB, STEM_RGB, STEM_ZONE, FruitSpec, Light, _smooth, surface_normals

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
class Flaps:
    """All bracts of one fruit (F of them, S = FLAP_STEPS points along each): left and
    right edges (F×S×3, camera frame), unit normals per segment (F×(S−1)×3, outward), the
    bases' outward surface normals (F×3) and mean depths (F)."""

    left: F64
    right: F64
    normals: F64
    base_normal: F64
    depth: F64
    alpha: F64  #: azimuth of each base (for the turning fruit's blush)
    s: F64  #: η/π of each base (0 navel, 1 stem)

    def __len__(self) -> int:
        return len(self.depth)

    def take(self, idx: NDArray) -> "Flaps":
        return Flaps(self.left[idx], self.right[idx], self.normals[idx], self.base_normal[idx], self.depth[idx], self.alpha[idx], self.s[idx])


def sample_flaps(spec: FruitSpec, rng: np.random.Generator, stage: str) -> Flaps:
    """The bracts of one fruit: ``spec.rows`` rows plus the navel crown, ``spec.cols`` per row."""
    d, e1, e2 = (np.asarray(v, np.float64) for v in spec.basis())
    c = np.asarray(spec.centre, np.float64)
    A, B = spec.A, spec.B
    scale = 0.55 if stage == "yellow" else 1.0  # the yellow variety's bracts are small
    rows = spec.rows + 1
    etas_row = np.linspace(0.17 * math.pi, 0.80 * math.pi, rows)  # row 0: the crown by the navel
    cols = np.array([spec.cols + (2 if i == 0 else 0) for i in range(rows)])
    row = np.repeat(np.arange(rows), cols)
    j = np.concatenate([np.arange(n) for n in cols])
    n = len(row)
    eta = etas_row[row]
    free = 1.0 - row / max(1, rows - 1)  # 1 at the crown, 0 at the stem end
    al = 2 * math.pi * (j + 0.5 * row + spec.phase) / cols[row] + rng.uniform(-0.15, 0.15, n)
    ca, sa = np.cos(al)[:, None], np.sin(al)[:, None]
    r_hat, bn = ca * e1 + sa * e2, -sa * e1 + ca * e2
    se, ce = np.sin(eta)[:, None], np.cos(eta)[:, None]
    base = c + A * ce * d + B * se * r_hat
    tang = A * se * d - B * ce * r_hat  # along the skin toward the navel
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    nrm = ce / A * d + se / B * r_hat
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    length = scale * B * rng.uniform(0.5, 0.78, n) * (1.0 + 0.1 * free)
    lift = np.radians(rng.uniform(0, 4, n) + free * rng.uniform(6, 20, n))  # flat near the stem, free toward the navel
    curl = np.radians(rng.uniform(6, 14, n) + free * rng.uniform(8, 30, n))  # tips curl outward
    half0 = np.minimum(0.8 * math.pi * B * se[:, 0] / cols[row], 0.6 * length) * rng.uniform(0.85, 1.1, n)
    t = np.linspace(0.0, 1.0, FLAP_STEPS)
    theta = lift[:, None] + curl[:, None] * t * t
    dirs = np.cos(theta)[..., None] * tang[:, None] + np.sin(theta)[..., None] * nrm[:, None]
    seg = (length / (FLAP_STEPS - 1))[:, None, None]
    pts = base[:, None] + np.concatenate([np.zeros((n, 1, 3)), np.cumsum(dirs[:, :-1] * seg, axis=1)], axis=1)
    half = half0[:, None] * (1.0 - t**1.5) ** 0.8
    left, right = pts + half[..., None] * bn[:, None], pts - half[..., None] * bn[:, None]
    sd = np.diff(pts, axis=1)
    b3 = np.broadcast_to(bn[:, None], sd.shape)
    normals = np.stack([sd[..., 1] * b3[..., 2] - sd[..., 2] * b3[..., 1], sd[..., 2] * b3[..., 0] - sd[..., 0] * b3[..., 2], sd[..., 0] * b3[..., 1] - sd[..., 1] * b3[..., 0]], -1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True) + 1e-12
    normals *= np.where(np.sum(normals * nrm[:, None], axis=-1, keepdims=True) < 0, -1.0, 1.0)
    return Flaps(left, right, normals, nrm, pts[..., 2].mean(axis=1), al, eta / math.pi)


def flap_points(flaps: Flaps) -> F64:
    return np.concatenate([flaps.left.reshape(-1, 3), flaps.right.reshape(-1, 3)])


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


def blush_weight(look: Look, alpha: NDArray, s: NDArray) -> NDArray:
    """0…1: how pink a turning fruit is at azimuth α and η/π = s (one side first, the navel
    half more than the stem's)."""
    b = np.cos(alpha - look.blush_dir) * 0.5 + 0.5
    return _smooth(1.0 - look.blush_amount, 1.0, (b * (1.15 - 0.3 * s)).astype(np.float32))


def shade_body(spec: FruitSpec, look: Look, rel: tuple, light: Light, view: F64) -> F32:
    """RGB in [0, 1] (n×3) of the bare skin: blush, dust, a waxy double specular lobe, the
    navel cavity and the green stem cap (the bracts are drawn over it as flaps)."""
    s, alpha, (nx, ny, nz) = surface_normals(spec, rel)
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
    w = blush_weight(look, alpha, s) if look.blush_amount > 0 else None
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


def flap_colours(flaps: Flaps, look: Look, light: Light, view: F64) -> NDArray[np.uint8]:
    """RGB (F×(S−1)×3, uint8) per segment: base colour to tip colour, lit by the segment's
    normal (two-sided: the underside of a curled tip is darker), a waxy glint."""
    L = np.asarray(light.vector)
    V = -np.asarray(view)
    n = flaps.normals
    facing = np.where(n @ V < 0, -1.0, 1.0)[..., None]
    n2 = n * facing
    lam = np.clip(n2 @ L, 0.0, 1.0)
    under = (facing[..., 0] < 0) * 0.25
    h = L + V
    h /= np.linalg.norm(h) + 1e-9
    glint = np.clip(n2 @ h, 0, 1) ** 20 * max(0.08, light.specular * 1.5) * look.gloss
    t = (np.arange(FLAP_STEPS - 1) + 0.5) / (FLAP_STEPS - 1)
    mix = (np.clip((t - 0.3) / 0.6, 0.0, 1.0) ** 1.3)[:, None]
    base = np.broadcast_to(np.asarray(look.bract_base, np.float64), (len(flaps), 3))
    if look.blush_amount > 0:
        w = blush_weight(look, flaps.alpha, flaps.s)[:, None]
        base = base * (1 - w) + np.asarray(look.blush) * w
    col = base[:, None] * (1 - mix[None]) + np.asarray(look.bract_tip) * mix[None]
    inten = (light.ambient + light.diffuse * lam) * (1.0 - under)
    rgb = np.clip(col * inten[..., None] + glint[..., None], 0.0, 1.0)
    return (rgb * 255.0).astype(np.uint8)


def projected_flap_quads(flaps: Flaps, camera: Camera) -> NDArray[np.int32]:
    """The flaps' quads, one per segment, in cv2 fixed point (F×(S−1)×4×2, ``SHIFT`` bits)."""
    f, s = flaps.left.shape[:2]
    lp = camera.project(flaps.left.reshape(-1, 3)).reshape(f, s, 2)
    rp = camera.project(flaps.right.reshape(-1, 3)).reshape(f, s, 2)
    q = np.stack([lp[:, :-1], lp[:, 1:], rp[:, 1:], rp[:, :-1]], axis=2)
    return np.round(q * 16.0).astype(np.int32)
