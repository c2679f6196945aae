"""One dragon fruit: a prolate spheroid, ray-traced inside its silhouette's rectangle.

The fruit's surface is parametrised like the spheroid itself,
``X = C + A·cos η·d + B·sin η·(cos α·e1 + sin α·e2)``, with ``d`` the unit stem→navel axis:
η = 0 is the navel pole, η = π the stem pole. Bracts, the green stem cap and the dark navel
cavity are painted in (η, α), so they stay glued to the 3D pose and a detector can learn
where the stem and the navel are from the texture, not only from the outline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from numpy.typing import NDArray

from .camera import Camera

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

#: Polar extent (fraction of π) of the navel zone (cavity + converging bract tips) and of
#: the stem cap. A keypoint counts as visible only if what is seen at its pixel lies within
#: its zone (see ``pole_self_visible``).
NAVEL_ZONE = 0.12
NAVEL_CAVITY = 0.05
STEM_ZONE = 0.12


@dataclass(frozen=True)
class Light:
    direction: str  #: front | side | back
    strength: str  #: weak | moderate | strong
    vector: tuple[float, float, float]  #: unit vector toward the light, camera frame
    ambient: float
    diffuse: float
    specular: float
    rim: float


@dataclass(frozen=True)
class FruitSpec:
    centre: tuple[float, float, float]
    axis: tuple[float, float, float]  #: unit stem→navel direction, camera frame
    A: float  #: semi-major axis (world units: pixels for ortho, metres for pinhole)
    m: float  #: A / B
    skin: tuple[float, float, float]  #: RGB in [0, 1]
    bract: tuple[float, float, float]
    tip: tuple[float, float, float]
    rows: int  #: bract rows from navel to stem
    cols: int  #: bracts per row
    phase: float
    twist: float

    @property
    def B(self) -> float:
        return self.A / self.m

    @cached_property
    def _basis(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        dx, dy, dz = (float(c) for c in self.axis)
        if abs(dz) < 0.9:  # e1 = d × z
            e1 = (dy, -dx, 0.0)
        else:  # e1 = d × x
            e1 = (0.0, dz, -dy)
        n = math.sqrt(sum(c * c for c in e1))
        e1 = tuple(c / n for c in e1)
        e2 = (dy * e1[2] - dz * e1[1], dz * e1[0] - dx * e1[2], dx * e1[1] - dy * e1[0])
        return (dx, dy, dz), e1, e2

    def basis(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """Orthonormal (d, e1, e2): the axis and two directions across it."""
        return self._basis

    def shape_matrix(self) -> F64:
        """M with (X−C)ᵀ M⁻¹ (X−C) = 1 on the surface: A²ddᵀ + B²(I − ddᵀ)."""
        d = np.asarray(self.axis, dtype=np.float64)
        dd = np.outer(d, d)
        return self.A**2 * dd + self.B**2 * (np.eye(3) - dd)

    def poles(self) -> tuple[F64, F64]:
        """Stem and navel poles, camera frame."""
        c = np.asarray(self.centre)
        d = np.asarray(self.axis)
        return c - self.A * d, c + self.A * d


def intersect(spec: FruitSpec, origin: tuple, direction: tuple) -> tuple[NDArray[np.bool_], F32, tuple]:
    """Nearest hit of rays (per-component, broadcastable; ``direction[2]`` a scalar) with
    the spheroid.

    Each ray is first advanced to the plane z = C_z, so the quadratic is solved about the
    fruit and float32 keeps sub-pixel accuracy. Returns the hit mask, the hit's camera depth
    z and the hit point relative to the centre (per component).
    """
    c = tuple(float(v) for v in spec.centre)
    d = tuple(float(v) for v in spec.axis)  # Python floats keep the arithmetic in float32
    ib2 = 1.0 / spec.B**2
    k = 1.0 / spec.A**2 - ib2
    t0 = (c[2] - origin[2]) / direction[2]
    px, py, pz = (np.asarray(origin[i] + t0 * direction[i] - c[i], dtype=np.float32) for i in range(3))
    dx, dy, dz = (np.asarray(x, dtype=np.float32) for x in direction)
    pd = px * d[0] + py * d[1] + pz * d[2]
    dd = dx * d[0] + dy * d[1] + dz * d[2]
    qa = (dx * dx + dy * dy + dz * dz) * ib2 + k * dd * dd
    qb = (px * dx + py * dy + pz * dz) * ib2 + k * pd * dd  # half of b
    qc = (px * px + py * py + pz * pz) * ib2 + k * pd * pd - 1.0
    disc = qb * qb - qa * qc
    hit = disc >= 0
    t = (-qb - np.sqrt(np.maximum(disc, 0))) / qa
    depth = np.float32(c[2]) + t * dz
    rel = (px + t * dx, py + t * dy, pz + t * dz)
    return np.asarray(hit), np.asarray(depth, dtype=np.float32), rel


def surface_coords(spec: FruitSpec, rel: tuple) -> tuple[F32, F32, F32]:
    """(s, α, t): s = η/π in [0, 1] (0 navel, 1 stem), α azimuth, t = cos η."""
    d, e1, e2 = spec.basis()
    x, y, z = rel
    t = np.clip((x * d[0] + y * d[1] + z * d[2]) / spec.A, -1.0, 1.0)
    r1 = x * e1[0] + y * e1[1] + z * e1[2]
    r2 = x * e2[0] + y * e2[1] + z * e2[2]
    s = np.arccos(t) * np.float32(1.0 / math.pi)
    alpha = np.arctan2(r2, r1)
    return s.astype(np.float32), alpha.astype(np.float32), t.astype(np.float32)


def _smooth(e0: float, e1: float, x: F32) -> F32:
    y = np.clip((x - e0) * np.float32(1.0 / (e1 - e0)), 0.0, 1.0)
    return y * y * (3 - 2 * y)


CAVITY_RGB = (0.30, 0.07, 0.10)
STEM_RGB = (0.33, 0.50, 0.16)
SCAR_RGB = (0.22, 0.34, 0.10)


def surface_normals(spec: FruitSpec, rel: tuple) -> tuple:
    """(s, alpha, (nx, ny, nz)): the surface coordinates and unit outward normals of the
    spheroid at hit points ``rel`` (each an n-vector), for every shader."""
    s, alpha, _ = surface_coords(spec, rel)
    d = spec.basis()[0]
    x, y, z = rel
    ib2 = np.float32(1.0 / spec.B**2)
    k = np.float32(1.0 / spec.A**2) - ib2
    yd = k * (x * d[0] + y * d[1] + z * d[2])
    nx, ny, nz = x * ib2 + yd * d[0], y * ib2 + yd * d[1], z * ib2 + yd * d[2]
    inv = 1.0 / np.sqrt(nx * nx + ny * ny + nz * nz)
    return s, alpha, (nx * inv, ny * inv, nz * inv)


def shade(spec: FruitSpec, rel: tuple, light: Light, view: F64) -> F32:
    """RGB in [0, 1] (n×3) for hit points ``rel`` (each an n-vector) under ``light``.

    Per channel on flat arrays, the navel and stem zones only on their own (few) pixels:
    this is the renderer's inner loop.
    """
    s, alpha, (nx, ny, nz) = surface_normals(spec, rel)
    L = tuple(float(c) for c in light.vector)  # Python floats: numpy scalars would promote to float64
    V = tuple(-float(c) for c in view)
    hv = np.asarray(L) + np.asarray(V)
    H = tuple(float(c) for c in hv / (np.linalg.norm(hv) + 1e-9))
    lam = np.clip(nx * L[0] + ny * L[1] + nz * L[2], 0.0, 1.0)
    nh = np.clip(nx * H[0] + ny * H[1] + nz * H[2], 0.0, 1.0)
    nv = np.abs(nx * V[0] + ny * V[1] + nz * V[2])

    # Bract lattice between the navel zone and the stem cap; tips point to the navel.
    s0, s1 = NAVEL_ZONE, 1.0 - STEM_ZONE
    rowc = (s - s0) * np.float32(spec.rows / (s1 - s0))
    row = np.floor(rowc)
    fv = rowc - row  # 0 at a bract's tip (navel side), 1 at its base (stem side)
    colc = alpha * np.float32(spec.cols / (2 * math.pi)) + 0.5 * row + np.float32(spec.twist) * rowc + np.float32(spec.phase)
    cell = np.floor(colc)
    fu = colc - cell
    # one pseudo-random number per bract (integer hash of its cell): no two bracts alike
    ci = np.mod(cell, spec.cols).astype(np.int32) * 19349663 ^ (row.astype(np.int32) + 7) * 73856093
    rnd = (ci & 255).astype(np.float32) * np.float32(1 / 255)
    fvc = np.clip(fv, 0.0, 1.0)
    width = (0.38 + 0.16 * rnd) * fvc * (1.35 - 0.35 * fvc)  # a pointed tip, a broad base
    edge = width - np.abs(fu - 0.5)  # > 0 inside the bract
    in_b = (edge > 0).astype(np.float32)  # blends below are arithmetic: np.where is slow here
    tipness = _smooth(0.3 + 0.25 * rnd, 0.8, 1.0 - fv) * in_b
    gap = 0.86 - 0.22 * _smooth(-0.05, 0.0, edge)  # the skin between bracts, shadowed at their edges
    relief = gap + in_b * (0.9 + 0.22 * fv - 0.25 * _smooth(0.04, 0.0, edge) - gap)
    wave = (alpha * 3 + s * 11) * np.float32(1 / (2 * math.pi))
    mottle = 0.95 + 0.2 * np.abs(wave - np.floor(wave) - 0.5)  # slow colour variation, no cos
    intensity = (light.ambient + light.diffuse * lam) * relief * mottle
    nh2 = nh * nh
    nh8 = nh2 * nh2
    nh8 *= nh8
    gloss = light.specular * (nh8 * nh8 * nh8)  # nh**24
    nv1 = 1.0 - nv
    rim = light.rim * (nv1 * nv1 * nv1)
    chans = []
    for c in range(3):
        bract_c = spec.bract[c] + (spec.tip[c] - spec.bract[c]) * tipness
        chans.append(spec.skin[c] + in_b * (bract_c - spec.skin[c]))
    # Navel: a ring of converging green bract tips around a dark cavity.
    nav = np.flatnonzero(s < s0)
    if nav.size:
        sn = s[nav]
        ring_mix = _smooth(NAVEL_CAVITY, s0, sn)
        cav = sn < NAVEL_CAVITY
        for c in range(3):
            ring = spec.tip[c] * 0.8 * (1 - ring_mix) + spec.bract[c] * ring_mix
            chans[c][nav] = np.where(cav, CAVITY_RGB[c], ring)
        intensity[nav] *= np.where(cav, 0.35 + 0.4 * _smooth(0.0, NAVEL_CAVITY, sn), (0.8 + 0.2 * np.cos(alpha[nav] * 7)) / relief[nav])
        gloss[nav] *= np.where(cav, 0.3, 1.0)
    # Stem cap: the skin turns green toward the pedicel, whose scar is a darker disc.
    cap = np.flatnonzero(s > s1)
    if cap.size:
        sc = s[cap]
        mix = _smooth(s1, s1 + 0.06, sc)
        scar = sc > 0.965
        for c in range(3):
            chans[c][cap] = np.where(scar, SCAR_RGB[c], chans[c][cap] * (1 - mix) + STEM_RGB[c] * mix)
        intensity[cap] *= (0.9 + 0.1 * np.cos(alpha[cap] * 5)) / relief[cap]
    rim_col = (1.0, 0.9, 0.8)
    out = np.empty((s.shape[0], 3), np.float32)
    for c in range(3):
        out[:, c] = chans[c] * intensity + gloss + rim * rim_col[c]
    return np.clip(out, 0.0, 1.0, out=out)


@lru_cache(maxsize=256)
def pole_self_visible(spec: FruitSpec, camera: Camera) -> tuple[bool, bool]:
    """Whether the stem and the navel are seen at their own pixels (not hidden by the body).

    A pole counts as visible when the first surface point the ray through its projection
    meets lies within the pole's zone (stem cap or navel zone, ``STEM_ZONE``/``NAVEL_ZONE``
    of π): the near pole always is; the far pole only while it is close to the limb.
    """
    out = []
    for pole, zone_ok in zip(spec.poles(), (lambda s: s >= 1.0 - STEM_ZONE, lambda s: s <= NAVEL_ZONE)):
        uv = camera.project(pole[None])[0]
        o, dvec = camera.ray_grid(np.float64(uv[0]), np.float64(uv[1]))
        hit, _, rel = intersect(spec, o, dvec)
        if not bool(hit):
            out.append(True)  # exactly on the limb
            continue
        s, _, _ = surface_coords(spec, tuple(np.atleast_1d(x) for x in rel))
        out.append(bool(zone_ok(float(s[0]))))
    return out[0], out[1]
