"""Random orchard scenes: fruits, their branches, occluders, light and backdrop.

Every random choice is drawn here, from one generator per image, so that rendering is a
pure function of the scene. Sizes are sampled in pixels (fruit length L) and turned into
3D: for the orthographic camera world units are pixels; for the pinhole camera a fruit
9–12 cm long is placed at the distance that makes it L pixels long.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .camera import Camera
from .fruit import FruitSpec, Light

F64 = NDArray[np.float64]

YAW_MAX_DEG = 80.0
M_RANGE = (1.25, 1.6)
#: The pinhole camera never comes nearer a fruit's centre than this (metres).
PINHOLE_MIN_DISTANCE = 0.25
BACKGROUNDS = ("sky", "soil", "canopy")
#: "orchard": the scenes every seed has always rendered (several fruits per frame);
#: "closeup": one fruit filling ``CLOSEUP_FILL`` of the frame, possibly cut by its border.
LAYOUTS = ("orchard", "closeup")
#: A close-up's fruit box (clipped to the frame) spans this share of the frame's width or
#: height, whichever it fills more.
CLOSEUP_FILL = (0.4, 0.9)
#: A close-up's fruit may be cut by the border, but keeps this share of its box in the frame
#: and both poles inside it (a labeller marks the stem and navel it sees).
CLOSEUP_MIN_INSIDE = 0.6
#: Close-ups are taken nearer than orchard views: the pinhole camera comes this near (metres).
CLOSEUP_MIN_DISTANCE = 0.08


@dataclass(frozen=True)
class Branch:
    centre: F64  #: n×2 centreline, pixels
    width: F64  #: n full widths
    colour: tuple[float, float, float]
    scallops: float


@dataclass(frozen=True)
class Occluder:
    kind: str  #: leaf | branch
    colour: tuple[float, float, float]
    centre: F64 | None = None  #: leaf centre
    length: float = 0.0
    width: float = 0.0
    angle: float = 0.0
    branch: Branch | None = None
    target: int | None = None  #: the fruit it was placed on, if any


@dataclass(frozen=True)
class PlacedFruit:
    spec: FruitSpec
    box: tuple[float, float, float, float]
    stem_px: F64
    navel_px: F64
    centre_px: F64
    length_px: float
    attach: Branch  #: the branch the stem hangs from, drawn behind the fruit
    stub_dir: F64  #: image direction of the pedicel (unit)


@dataclass
class Scene:
    camera: Camera
    background: str
    bg_brightness: float
    light: Light
    far_branches: list[Branch] = field(default_factory=list)
    fruits: list[PlacedFruit] = field(default_factory=list)
    occluders: list[Occluder] = field(default_factory=list)
    blur_sigma: float = 0.6
    noise: float = 3.0
    gain: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)


def unit_axis(direction_deg: float, yaw_deg: float) -> F64:
    """Stem→navel axis for a seen direction φ and signed yaw ψ (DESIGN §4.5, v down)."""
    p, y = math.radians(direction_deg), math.radians(yaw_deg)
    return np.array([math.cos(y) * math.cos(p), -math.cos(y) * math.sin(p), -math.sin(y)])


def rotate_z_to(vec: F64, ray: F64) -> F64:
    """The minimal rotation taking +z onto the unit ``ray``, applied to ``vec``."""
    v = np.array([-ray[1], ray[0], 0.0])
    c = ray[2]
    vx = np.cross(v, vec)
    return vec + vx + np.cross(v, vx) / (1.0 + c)


def rotate_to_z(vec: F64, ray: F64) -> F64:
    """The inverse of ``rotate_z_to``: the minimal rotation taking ``ray`` onto +z."""
    v = np.array([ray[1], -ray[0], 0.0])
    c = ray[2]
    vx = np.cross(v, vec)
    return vec + vx + np.cross(v, vx) / (1.0 + c)


def sample_light(rng: np.random.Generator) -> Light:
    direction = ("front", "side", "back")[rng.integers(3)]
    strength = ("weak", "moderate", "strong")[rng.integers(3)]
    if direction == "front":
        vec = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.5, 0.1), -1.0])
    elif direction == "side":
        vec = np.array([rng.choice([-1.0, 1.0]), rng.uniform(-0.5, 0.2), rng.uniform(-0.3, 0.3)])
    else:
        vec = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.6, 0.0), 1.0])
    vec /= np.linalg.norm(vec)
    ambient, diffuse, specular = {"weak": (0.42, 0.38, 0.04), "moderate": (0.32, 0.78, 0.12), "strong": (0.22, 1.15, 0.25)}[strength]
    rim = {"weak": 0.12, "moderate": 0.25, "strong": 0.4}[strength] if direction == "back" else 0.0
    if direction == "back":
        ambient += 0.08
    return Light(direction, strength, (float(vec[0]), float(vec[1]), float(vec[2])), ambient, diffuse, specular, rim)


def _green(rng: np.random.Generator) -> tuple[float, float, float]:
    g = rng.uniform(0.42, 0.62)
    return (rng.uniform(0.18, 0.36), g, rng.uniform(0.10, 0.24))


def sample_branch(rng: np.random.Generator, start: F64, direction: F64, length: float, width: float) -> Branch:
    d = direction / (np.linalg.norm(direction) + 1e-9)
    end = start + d * length
    sag = np.array([0.0, 1.0]) * length * rng.uniform(-0.1, 0.35)  # branches droop
    ctrl = (start + end) / 2 + sag + np.array([-d[1], d[0]]) * length * rng.uniform(-0.2, 0.2)
    from .backdrop import bezier

    centre = bezier(start, ctrl, end, n=max(8, min(40, int(length / 12))))
    taper = np.linspace(1.0, rng.uniform(0.6, 1.0), len(centre))
    return Branch(centre, width * taper, _green(rng), float(rng.uniform(1.5, 5.0) * length / max(width, 1) / 2))


def _fruit_appearance(rng: np.random.Generator) -> dict:
    skin = np.array([0.80, 0.12, 0.42]) + rng.uniform(-0.07, 0.07, 3)
    if rng.random() < 0.15:  # not quite ripe: redder, greener tips
        skin = skin * np.array([1.0, 1.4, 0.75])
    bract = np.clip(skin * 1.08 + np.array([0.06, 0.10, 0.06]), 0, 1)
    tip = np.array([0.48, 0.66, 0.22]) + rng.uniform(-0.08, 0.08, 3)
    return {
        "skin": tuple(float(x) for x in np.clip(skin, 0, 1)),
        "bract": tuple(float(x) for x in bract),
        "tip": tuple(float(x) for x in np.clip(tip, 0, 1)),
        "rows": int(rng.integers(3, 6)),
        "cols": int(rng.integers(4, 7)),
        "phase": float(rng.random()),
        "twist": float(rng.uniform(-0.3, 0.3)),
    }


def _sizes(camera: Camera, rng: np.random.Generator) -> tuple[int, float, float]:
    """Fruit count and the range of fruit length L (pixels) for this frame."""
    w, h = camera.width, camera.height
    if max(w, h) >= 1280:  # field frames: several small, distant fruits
        return int(rng.integers(3, 13)), 40.0, min(w, h) * 0.3
    # close-ups
    return int(rng.choice([1, 1, 2, 2, 3, 4, 5])), 40.0, min(w, h) * 0.85


def _overlap(a: tuple, b: tuple) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    small = min((a[2] - a[0]) * (a[3] - a[1]), (b[2] - b[0]) * (b[3] - b[1]))
    return ix * iy / small if small > 0 else 0.0


def place_in_space(camera: Camera, rng: np.random.Generator, u0: float, v0: float, L: float, lo: float,
                   phi: float, psi: float, closeup: bool) -> tuple[float, NDArray, NDArray, float]:
    """(A, centre, axis, L) of a fruit whose centre projects to (u0, v0) with a long side of
    about ``L`` px (shortened where a pinhole camera may not come that near), its axis at
    roll ``phi`` and yaw ``psi`` to the viewing ray."""
    d_ray = unit_axis(phi, psi)
    if camera.ortho:
        return L / 2, np.array([u0, v0, 400.0 + 1.0e5 / L]), d_ray, L
    A = float(rng.uniform(0.045, 0.06))
    # no nearer than PINHOLE_MIN_DISTANCE, unless a very wide lens needs it to show a fruit lo px long
    nearest = CLOSEUP_MIN_DISTANCE if closeup else PINHOLE_MIN_DISTANCE
    L = min(L, camera.f * 2 * A / min(nearest, camera.f * 2 * A / lo))
    centre = camera.unproject_centre(u0, v0, camera.f * 2 * A / L)
    return A, centre, rotate_z_to(d_ray, centre / np.linalg.norm(centre)), L


def place_fruit(camera: Camera, rng: np.random.Generator, lo: float, hi: float, closeup: bool = False) -> PlacedFruit | None:
    """One fruit with a random pose, wholly inside the frame, or None if it did not fit.
    ``closeup``: the fruit may be cut by the border (its box is then clipped to the frame),
    its centre lies in the middle half of the frame and its box fills ``CLOSEUP_FILL``."""
    w, h = camera.width, camera.height
    L = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    m = float(rng.uniform(*M_RANGE))
    phi = float(rng.uniform(-180.0, 180.0))
    psi = float(rng.uniform(-YAW_MAX_DEG, YAW_MAX_DEG))
    if closeup:
        u0, v0 = float(rng.uniform(0.25 * w, 0.75 * w)), float(rng.uniform(0.25 * h, 0.75 * h))
    else:
        margin = L / 2 + 2
        if w <= 2 * margin or h <= 2 * margin:
            return None
        u0, v0 = float(rng.uniform(margin, w - margin)), float(rng.uniform(margin, h - margin))
    A, centre, axis, L = place_in_space(camera, rng, u0, v0, L, lo, phi, psi, closeup)
    spec = FruitSpec(tuple(float(x) for x in centre), tuple(float(x) for x in axis / np.linalg.norm(axis)), float(A), m, **_fruit_appearance(rng))
    box = camera.ellipsoid_bbox(np.asarray(spec.centre), spec.shape_matrix())
    if closeup:
        if (box := _closeup_box(box, w, h)) is None:
            return None
    elif box[0] < 1 or box[1] < 1 or box[2] > w - 1 or box[3] > h - 1:
        return None
    if box[2] - box[0] < 4 or box[3] - box[1] < 4 or (not camera.ortho and np.linalg.norm(spec.centre) < 1.5 * A):
        return None  # degenerate silhouettes of extreme wide-angle views
    stem, navel = camera.project(np.stack(spec.poles()))
    if closeup and not all(2 <= p[0] <= w - 2 and 2 <= p[1] <= h - 2 for p in (stem, navel)):
        return None
    centre_px = camera.project(np.asarray(spec.centre)[None])[0]
    seen = navel - stem
    if np.linalg.norm(seen) < 1e-6:
        seen = np.array([math.cos(math.radians(phi)), -math.sin(math.radians(phi))])
    away = -seen / np.linalg.norm(seen)
    turn = math.radians(rng.uniform(-70, 70))
    c, s = math.cos(turn), math.sin(turn)
    bdir = np.array([c * away[0] - s * away[1], s * away[0] + c * away[1]])
    minor_px = (box[2] - box[0] + box[3] - box[1]) / 2 / m
    attach = sample_branch(rng, stem - away * 0.1 * L, bdir, L * rng.uniform(1.5, 4.0), max(4.0, minor_px * rng.uniform(0.35, 0.6)))
    return PlacedFruit(spec, box, stem, navel, centre_px, L, attach, away)


def _closeup_box(box: tuple[float, float, float, float], w: int, h: int) -> tuple[float, float, float, float] | None:
    """The silhouette box clipped to the frame, or None if the close-up's rules reject it."""
    x0, y0, x1, y1 = max(0.0, box[0]), max(0.0, box[1]), min(float(w), box[2]), min(float(h), box[3])
    if x1 - x0 < 4 or y1 - y0 < 4:
        return None
    inside = (x1 - x0) * (y1 - y0) / ((box[2] - box[0]) * (box[3] - box[1]))
    fill = max((x1 - x0) / w, (y1 - y0) / h)
    if inside < CLOSEUP_MIN_INSIDE or not CLOSEUP_FILL[0] <= fill <= CLOSEUP_FILL[1]:
        return None
    return (x0, y0, x1, y1)


def sample_scene(camera: Camera, rng: np.random.Generator, layout: str = "orchard") -> Scene:
    """``layout``: one of ``LAYOUTS``; "orchard" draws exactly what it always drew."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout = {layout!r} is not one of {LAYOUTS}")
    light = sample_light(rng)
    kind = BACKGROUNDS[rng.integers(len(BACKGROUNDS))]
    bright = {"weak": 0.7, "moderate": 0.95, "strong": 1.12}[light.strength] * (1.1 if light.direction == "back" else 1.0)
    scene = Scene(camera, kind, bright, light)
    w, h = camera.width, camera.height
    for _ in range(int(rng.integers(2, 9))):
        start = np.array([rng.uniform(0, w), rng.uniform(-0.1 * h, h)])
        ang = rng.uniform(0, 2 * math.pi)
        scene.far_branches.append(sample_branch(rng, start, np.array([math.cos(ang), math.sin(ang)]), rng.uniform(0.3, 1.0) * max(w, h), rng.uniform(0.03, 0.08) * min(w, h)))

    closeup = layout == "closeup"
    if closeup:  # one fruit; lengths that give boxes of CLOSEUP_FILL once yaw has shortened them
        count, lo, hi = 1, CLOSEUP_FILL[0] * min(w, h), 1.4 * CLOSEUP_FILL[1] * max(w, h)
    else:
        count, lo, hi = _sizes(camera, rng)
    tries = 0
    while len(scene.fruits) < count and tries < count * (200 if closeup else 12):
        tries += 1
        pf = place_fruit(camera, rng, lo, hi, closeup)
        if pf is None:
            continue
        ok = True
        for other in scene.fruits:
            ov = _overlap(pf.box, other.box)
            if ov <= 0:
                continue
            gap = abs(pf.spec.centre[2] - other.spec.centre[2]) - (pf.spec.A + other.spec.A) * 1.05
            if ov > 0.6 or gap < 0:
                ok = False
                break
        if ok:
            scene.fruits.append(pf)

    # Occluders: some aimed at a fruit's stem or navel, a few anywhere.
    for i, pf in enumerate(scene.fruits):
        if rng.random() >= 0.35:
            continue
        target = pf.stem_px if rng.random() < 0.5 else pf.navel_px
        length = pf.length_px * rng.uniform(0.35, 0.9)
        ang = rng.uniform(0, math.pi)
        along = np.array([math.cos(ang), math.sin(ang)])
        centre = target + along * length * rng.uniform(-0.3, 0.3)
        if rng.random() < 0.3:
            br = sample_branch(rng, centre - along * length, along, 2 * length, pf.length_px * rng.uniform(0.15, 0.3))
            scene.occluders.append(Occluder("branch", br.colour, branch=br, target=i))
        else:
            scene.occluders.append(Occluder("leaf", _green(rng), centre, length, length * rng.uniform(0.2, 0.4), ang, target=i))
    for _ in range(int(rng.poisson(1.0 if max(w, h) < 1280 else 3.0))):
        length = rng.uniform(0.08, 0.3) * min(w, h)
        scene.occluders.append(
            Occluder("leaf", _green(rng), np.array([rng.uniform(0, w), rng.uniform(0, h)]), length, length * rng.uniform(0.2, 0.4), rng.uniform(0, math.pi))
        )
    scene.blur_sigma = float(rng.uniform(0.4, 1.0))
    scene.noise = float(rng.uniform(1.0, 5.0))
    scene.gain = float(rng.uniform(0.9, 1.1))
    warm = float(rng.uniform(-0.08, 0.08))  # colour temperature of the light / camera
    scene.white_balance = (1.0 + warm, 1.0, 1.0 - warm)
    return scene
