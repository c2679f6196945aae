"""Renderer v2's random scenes: fruit of every ripeness stage on the edge of three-winged
cladodes, posts and trellis wires, eight backdrop families, domain randomisation and the
camera's effects. Like v1, every random choice is drawn here from the image's generator.

Boxes: ``body_box`` is the spheroid's silhouette box (what the geometry assumes),
``label_box`` the labeller's box (the tight box of the body and its bracts), both
unclipped; the label carries ``label_box`` clipped to the frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .backdrop_v2 import FAMILIES, INDOOR
from .camera import Camera
from .effects import Effects, sample_effects
from .fruit import FruitSpec, Light
from .fruit_v2 import STAGES, Flaps, Look, flap_points, remnant_curve, sample_flaps, sample_look
from .scene import (
    CLOSEUP_FILL,
    CLOSEUP_MIN_INSIDE,
    LAYOUTS,
    M_RANGE,
    YAW_MAX_DEG,
    Branch,
    Occluder,
    _overlap,
    _sizes,
    place_in_space,
    sample_branch,
    sample_light,
)

F64 = NDArray[np.float64]

#: Share of each stage among the fruits of a scene (orchards hold all stages at once).
STAGE_P = {"unripe": 0.25, "turning": 0.15, "ripe": 0.5, "yellow": 0.10}
#: An orchard fruit may be cut by the border with this probability (keeping both poles and
#: ``CLOSEUP_MIN_INSIDE`` of its labeller's box in the frame).
P_TRUNCATED = 0.2
#: Probability of a dried flower remnant by stage (young fruit carry it).
P_REMNANT = {"unripe": 0.35, "turning": 0.25, "ripe": 0.08, "yellow": 0.08}
P_POSTS = 0.4
P_WIRES = 0.3
P_DISTRACTORS = 0.2
P_POTS = 0.15
P_PEOPLE = 0.08
#: Backdrop family weights (``texture`` is domain randomisation).
FAMILY_P = {"sky": 0.16, "soil": 0.14, "canopy": 0.18, "grass": 0.12, "net": 0.1, "table": 0.1, "lab": 0.08, "texture": 0.12}


@dataclass(frozen=True)
class PlacedFruitV2:
    spec: FruitSpec
    look: Look
    flaps: Flaps
    remnant: tuple[F64, float] | None
    body_box: tuple[float, float, float, float]
    label_box: tuple[float, float, float, float]
    box: tuple[float, float, float, float]  #: label_box clipped to the frame (the label's)
    stem_px: F64
    navel_px: F64
    centre_px: F64
    length_px: float
    attach: Branch | None  #: the cladode the fruit grows on (None on tables)


@dataclass
class SceneV2:
    camera: Camera
    background: str
    bg_brightness: float
    light: Light
    effects: Effects
    far_branches: list[Branch] = field(default_factory=list)
    posts: list[tuple[float, float, float, bool]] = field(default_factory=list)  #: x, width, top, ring
    wires: list[tuple[F64, F64, float]] = field(default_factory=list)
    distractors: int = 0
    pots: list[tuple[float, float, float]] = field(default_factory=list)  #: x, y (bottom), size
    people: list[tuple[float, float, float]] = field(default_factory=list)  #: x, y (feet), height
    fruits: list[PlacedFruitV2] = field(default_factory=list)
    occluders: list[Occluder] = field(default_factory=list)


def _clip(box: tuple, w: int, h: int) -> tuple[float, float, float, float]:
    return (max(0.0, box[0]), max(0.0, box[1]), min(float(w), box[2]), min(float(h), box[3]))


def _area(b: tuple) -> float:
    return max(0.0, b[2] - b[0]) * max(0.0, b[3] - b[1])


def place_fruit_v2(camera: Camera, rng: np.random.Generator, lo: float, hi: float, closeup: bool, indoor: bool) -> PlacedFruitV2 | None:
    w, h = camera.width, camera.height
    L = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    m = float(rng.uniform(*M_RANGE))
    phi = float(rng.uniform(-180.0, 180.0))
    psi = float(rng.uniform(-YAW_MAX_DEG, YAW_MAX_DEG))
    cut = closeup or rng.random() < P_TRUNCATED
    if closeup:
        u0, v0 = float(rng.uniform(0.25 * w, 0.75 * w)), float(rng.uniform(0.25 * h, 0.75 * h))
    elif cut:  # the centre near one border, the axis along it (both poles stay in the frame)
        side = int(rng.integers(4))
        inset = float(rng.uniform(0.15, 0.45) * L / M_RANGE[0])
        u0, v0 = float(rng.uniform(0.0, 1.0) * w), float(rng.uniform(0.0, 1.0) * h)
        u0, v0 = {0: (inset, v0), 1: (w - inset, v0), 2: (u0, inset), 3: (u0, h - inset)}[side]
        phi = float(rng.uniform(-25, 25) + (90.0 if side < 2 else 0.0) + 180.0 * int(rng.integers(2)))
    else:
        margin = 0.7 * L + 2
        if w <= 2 * margin or h <= 2 * margin:
            return None
        u0, v0 = float(rng.uniform(margin, w - margin)), float(rng.uniform(margin, h - margin))
    A, centre, axis, L = place_in_space(camera, rng, u0, v0, L, lo, phi, psi, closeup)
    stage = STAGES[int(rng.choice(len(STAGES), p=[STAGE_P[s] for s in STAGES]))]
    look = sample_look(rng, stage)
    spec = FruitSpec(
        tuple(float(x) for x in centre), tuple(float(x) for x in axis / np.linalg.norm(axis)), float(A), m,
        look.skin, look.bract_base, look.bract_tip,
        int(rng.integers(3, 6)), int(rng.integers(5, 8)), float(rng.random()), 0.0,
    )
    if not camera.ortho and np.linalg.norm(spec.centre) < 2.0 * A:
        return None
    body = camera.ellipsoid_bbox(np.asarray(spec.centre), spec.shape_matrix())
    flaps = sample_flaps(spec, rng, stage)
    pts = flap_points(flaps)
    if not camera.ortho and (pts[:, 2] <= 1e-3).any():
        return None
    px = camera.project(pts)
    label = (min(body[0], px[:, 0].min()), min(body[1], px[:, 1].min()), max(body[2], px[:, 0].max()), max(body[3], px[:, 1].max()))
    box = _clip(label, w, h)
    if box[2] - box[0] < 4 or box[3] - box[1] < 4:
        return None
    if cut:
        inside = _area(box) / _area(label)
        if inside < CLOSEUP_MIN_INSIDE:
            return None
        if closeup and not CLOSEUP_FILL[0] <= max((box[2] - box[0]) / w, (box[3] - box[1]) / h) <= CLOSEUP_FILL[1]:
            return None
    elif label[0] < 1 or label[1] < 1 or label[2] > w - 1 or label[3] > h - 1:
        return None
    stem, navel = camera.project(np.stack(spec.poles()))
    if not all(2 <= p[0] <= w - 2 and 2 <= p[1] <= h - 2 for p in (stem, navel)):
        return None
    centre_px = camera.project(np.asarray(spec.centre)[None])[0]
    remnant = remnant_curve(spec, rng) if rng.random() < P_REMNANT[stage] else None
    attach = None
    if not indoor:  # the fruit sits on the edge of a cladode that runs past its stem
        seen = navel - stem
        n = float(np.linalg.norm(seen))
        away = -seen / n if n > 1e-6 else np.array([0.0, -1.0])
        across = np.array([-away[1], away[0]]) * (1 if rng.random() < 0.5 else -1)
        bdir = across + away * rng.uniform(-0.4, 0.6)
        minor_px = (body[2] - body[0] + body[3] - body[1]) / 2 / m
        width = max(5.0, minor_px * rng.uniform(0.5, 0.9))
        length = L * rng.uniform(2.0, 4.5)
        start = stem + away * width * 0.35 - bdir / np.linalg.norm(bdir) * length * rng.uniform(0.3, 0.7)
        attach = sample_branch(rng, start, bdir, length, width)
    return PlacedFruitV2(spec, look, flaps, remnant, body, label, box, stem, navel, centre_px, L, attach)


def sample_scene_v2(camera: Camera, rng: np.random.Generator, layout: str = "orchard", backdrops: tuple[str, ...] | None = None) -> SceneV2:
    """``backdrops``: the families to draw from (None: all of ``FAMILIES``, by ``FAMILY_P``)."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout = {layout!r} is not one of {LAYOUTS}")
    w, h = camera.width, camera.height
    light = sample_light(rng)
    fams = FAMILIES if backdrops is None else tuple(backdrops)
    weights = np.array([FAMILY_P[f] for f in fams])
    kind = fams[int(rng.choice(len(fams), p=weights / weights.sum()))]
    indoor = kind in INDOOR
    bright = {"weak": 0.7, "moderate": 0.95, "strong": 1.12}[light.strength] * (1.1 if light.direction == "back" else 1.0)
    scene = SceneV2(camera, kind, bright, light, sample_effects(rng, w, h))
    if not indoor:
        for _ in range(int(rng.integers(3, 12))):  # cladodes arching down in masses
            start = np.array([rng.uniform(0, w), rng.uniform(-0.2 * h, 0.8 * h)])
            ang = rng.uniform(0.1, math.pi - 0.1) if rng.random() < 0.7 else rng.uniform(0, 2 * math.pi)
            scene.far_branches.append(
                sample_branch(rng, start, np.array([math.cos(ang), math.sin(ang)]), rng.uniform(0.3, 0.9) * max(w, h), rng.uniform(0.03, 0.09) * min(w, h))
            )
        if rng.random() < P_POSTS:
            for _ in range(int(rng.integers(1, 4))):
                scene.posts.append((float(rng.uniform(0, w)), float(rng.uniform(0.02, 0.08) * w), float(rng.uniform(-0.1, 0.5) * h), bool(rng.random() < 0.5)))
        if kind in ("sky", "soil", "grass") and rng.random() < P_POTS:  # a nursery: pots standing on the ground
            for _ in range(int(rng.integers(1, 6))):
                scene.pots.append((float(rng.uniform(0, w)), float(rng.uniform(0.6, 1.05) * h), float(rng.uniform(0.05, 0.15) * min(w, h))))
        if rng.random() < P_PEOPLE:
            scene.people.append((float(rng.uniform(0, w)), float(rng.uniform(0.7, 1.1) * h), float(rng.uniform(0.3, 0.8) * h)))
        if rng.random() < P_WIRES:
            for _ in range(int(rng.integers(1, 4))):
                y0, y1 = rng.uniform(0, h, 2)
                scene.wires.append((np.array([-5.0, y0]), np.array([w + 5.0, y1]), float(rng.uniform(0, 0.08) * h)))
    if kind == "texture" or rng.random() < P_DISTRACTORS:
        scene.distractors = int(rng.integers(3, 13))

    closeup = layout == "closeup"
    if closeup:
        count, lo, hi = 1, CLOSEUP_FILL[0] * min(w, h), 1.2 * CLOSEUP_FILL[1] * max(w, h)
    else:
        count, lo, hi = _sizes(camera, rng)
        if indoor:
            count = int(rng.integers(1, 4))
    tries = 0
    while len(scene.fruits) < count and tries < count * (200 if closeup else 12):
        tries += 1
        pf = place_fruit_v2(camera, rng, lo, hi, closeup, indoor)
        if pf is None:
            continue
        ok = True
        for other in scene.fruits:
            ov = _overlap(pf.label_box, other.label_box)
            if ov <= 0:
                continue
            gap = abs(pf.spec.centre[2] - other.spec.centre[2]) - (pf.spec.A + other.spec.A) * 1.3
            if ov > 0.6 or gap < 0:
                ok = False
                break
        if ok:
            scene.fruits.append(pf)

    if not indoor:
        for i, pf in enumerate(scene.fruits):
            if rng.random() >= 0.3:
                continue
            target = pf.stem_px if rng.random() < 0.5 else pf.navel_px
            length = pf.length_px * rng.uniform(0.35, 0.9)
            ang = rng.uniform(0, math.pi)
            along = np.array([math.cos(ang), math.sin(ang)])
            centre = target + along * length * rng.uniform(-0.3, 0.3)
            br = sample_branch(rng, centre - along * length, along, 2 * length, pf.length_px * rng.uniform(0.15, 0.35))
            scene.occluders.append(Occluder("branch", br.colour, branch=br, target=i))
        for _ in range(int(rng.poisson(0.7 if max(w, h) < 1280 else 2.0))):
            length = rng.uniform(0.15, 0.5) * min(w, h)
            start = np.array([rng.uniform(0, w), rng.uniform(0, h)])
            ang = rng.uniform(0, 2 * math.pi)
            br = sample_branch(rng, start, np.array([math.cos(ang), math.sin(ang)]), length, rng.uniform(0.03, 0.07) * min(w, h))
            scene.occluders.append(Occluder("branch", br.colour, branch=br))
    return scene


__all__ = ["SceneV2", "PlacedFruitV2", "sample_scene_v2", "place_fruit_v2", "STAGE_P", "FAMILY_P"]
