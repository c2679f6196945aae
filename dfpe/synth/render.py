"""Compose a scene into an RGB image, an instance mask, labels and ground truth.

Layers, back to front: backdrop and far branches (defocused), the branch each fruit hangs
from, the fruits (z-buffered against each other), the pedicel of fruits whose stem faces
the camera, then leaves and branches in front. The mask says, per pixel, which fruit is
seen (k + 1 for truth fruit k), ``OCCLUDER`` for a front leaf or branch, 0 for background.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timezone
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from ..schema import Annotation, Box, Fruit, ImageRecord, Keypoint, Orientation, Provenance
from . import backdrop
from .camera import Camera
from .fruit import intersect, pole_self_visible, shade
from .scene import Scene, rotate_to_z, sample_scene
from .truth import CameraTruth, FruitTruth, ImageTruth, KeypointTruth, LightTruth

U8 = NDArray[np.uint8]
OCCLUDER = -1
#: Fruits hidden more than this are not labelled (the paper's annotation rule).
MAX_OCCLUSION = 0.5
ANNOTATOR = "synth"
#: Labels carry a fixed timestamp so that the same seed gives byte-identical files.
CREATED_AT = datetime(2026, 1, 1, tzinfo=timezone.utc)
LABEL_DECIMALS = 2


@dataclass(frozen=True)
class SynthSample:
    name: str
    image: U8  #: H×W×3 RGB
    annotation: Annotation  #: the labelled fruits (not the ignored ones)
    truth: ImageTruth
    mask: NDArray[np.int16]  #: H×W: 0 background, k+1 fruit k of truth.fruits, -1 occluder


def sample_name(seed: int, index: int) -> str:
    return f"synth_s{seed}_{index:06d}"


@lru_cache(maxsize=4)
def _noise_field(h: int, w: int) -> NDArray[np.int16]:
    """Unit-σ sensor noise ×16 for one frame size (plus a margin for random offsets)."""
    g = np.random.default_rng(20260101).standard_normal((h + 32, w + 32, 3), dtype=np.float32)
    return np.clip(g * 16.0, -127, 127).astype(np.int16)


def _add_noise(img: U8, amp: float, rng: np.random.Generator) -> U8:
    """Sensor noise of σ = ``amp`` grey levels: a shifted crop of a fixed field."""
    h, w = img.shape[:2]
    oy, ox = (int(x) for x in rng.integers(0, 32, 2))
    crop = _noise_field(h, w)[oy : oy + h, ox : ox + w]
    return cv2.addWeighted(img.astype(np.int16), 1.0, crop, float(amp) / 16.0, 0.0, dtype=cv2.CV_8U)


def _wrap180(x: float) -> float:
    x = (x + 180.0) % 360.0 - 180.0
    return x + 360.0 if x <= -180.0 else x


def _fold90(x: float) -> float:
    x = (x + 90.0) % 180.0 - 90.0
    return x + 180.0 if x <= -90.0 else x


def _angles(d: NDArray) -> tuple[float, float, float]:
    direction = _wrap180(math.degrees(math.atan2(-d[1], d[0])))
    yaw = math.degrees(math.asin(max(-1.0, min(1.0, -d[2]))))
    return direction, _fold90(direction), yaw


def _compose(scene: Scene, rng: np.random.Generator) -> tuple[U8, NDArray[np.int16], U8, list]:
    """The image, the instance mask, the occluder map (0 none, 1 leaf, 2 branch) and each
    fruit's full silhouette (patch bounds and hit mask)."""
    cam = scene.camera
    w, h = cam.width, cam.height
    hw, hh = max(2, w // 2), max(2, h // 2)
    # the backdrop is out of focus: compose it at a quarter of the size, branches at half
    tiny = backdrop.background(rng, scene.background, max(2, h // 4), max(2, w // 4), scene.bg_brightness)
    small = cv2.resize(tiny, (hw, hh), interpolation=cv2.INTER_LINEAR)
    far_gain = scene.bg_brightness * (0.75 if scene.light.direction == "back" else 0.95)
    for br in scene.far_branches:
        backdrop.draw_branch(small, br.centre * (hw / w), br.width * (hw / w), br.colour, far_gain * 0.8, br.scallops)
    small = cv2.GaussianBlur(small, (0, 0), 1.2)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)

    lit = scene.light.ambient + scene.light.diffuse * 0.55
    for pf in scene.fruits:
        br = pf.attach
        backdrop.draw_branch(img, br.centre, br.width, br.colour, lit, br.scallops)

    mask = np.zeros((h, w), np.int16)
    silhouettes: list[tuple[int, int, int, int, NDArray[np.bool_]]] = []
    zbuf = np.full((h, w), np.inf, np.float32)
    for k, pf in enumerate(scene.fruits):
        x0, y0 = max(0, int(math.floor(pf.box[0]))), max(0, int(math.floor(pf.box[1])))
        x1, y1 = min(w, int(math.ceil(pf.box[2]))), min(h, int(math.ceil(pf.box[3])))
        u = (np.arange(x0, x1, dtype=np.float64) + 0.5)[None, :]
        v = (np.arange(y0, y1, dtype=np.float64) + 0.5)[:, None]
        origin, direction = cam.ray_grid(u, v)
        hit, depth, rel = intersect(pf.spec, origin, direction)
        hit = np.broadcast_to(hit, (y1 - y0, x1 - x0))
        silhouettes.append((y0, y1, x0, x1, hit))
        zpatch = zbuf[y0:y1, x0:x1]
        upd = hit & (depth < zpatch)
        rel_hits = tuple(np.broadcast_to(c, upd.shape)[upd] for c in rel)
        view = cam.ray(float(pf.centre_px[0]), float(pf.centre_px[1]))
        rgb = shade(pf.spec, rel_hits, scene.light, view)
        img[y0:y1, x0:x1][upd] = (rgb * 255.0 + 0.5).astype(np.uint8)
        zpatch[upd] = depth[upd]
        mask[y0:y1, x0:x1][upd] = k + 1

    # Pedicels of fruits whose stem faces the camera, over their own fruit only.
    for k, pf in enumerate(scene.fruits):
        stem_self, _ = pole_self_visible(pf.spec, cam)
        if not stem_self:
            continue
        start = pf.stem_px
        end = start + pf.stub_dir * pf.length_px * 0.45
        bx0 = max(0, int(min(start[0], end[0]) - pf.length_px * 0.2))
        by0 = max(0, int(min(start[1], end[1]) - pf.length_px * 0.2))
        bx1 = min(w, int(max(start[0], end[0]) + pf.length_px * 0.2) + 1)
        by1 = min(h, int(max(start[1], end[1]) + pf.length_px * 0.2) + 1)
        if bx1 <= bx0 or by1 <= by0:
            continue
        crop = img[by0:by1, bx0:bx1].copy()
        off = np.array([bx0, by0], float)
        backdrop.draw_stub(crop, start - off, end - off, pf.length_px * 0.05, pf.length_px * 0.12, pf.attach.colour, lit)
        allowed = (mask[by0:by1, bx0:bx1] == k + 1) | (mask[by0:by1, bx0:bx1] == 0)
        region = img[by0:by1, bx0:bx1]
        region[allowed] = crop[allowed]

    occ_kind = np.zeros((h, w), np.uint8)  # 0 none, 1 leaf, 2 branch
    for oc in scene.occluders:
        code = 1 if oc.kind == "leaf" else 2
        if oc.kind == "leaf":
            backdrop.draw_leaf(img, oc.centre, oc.length, oc.width, oc.angle, oc.colour, lit, occ_kind, code)
        else:
            br = oc.branch
            backdrop.draw_branch(img, br.centre, br.width, br.colour, lit, br.scallops, occ_kind, code)
    mask[occ_kind > 0] = OCCLUDER
    if scene.blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), scene.blur_sigma)
    levels = np.arange(256, dtype=np.float32)[:, None] * (scene.gain * np.asarray(scene.white_balance, np.float32))[None]
    img = cv2.LUT(img, np.clip(levels + 0.5, 0, 255).astype(np.uint8).reshape(256, 1, 3))
    img = _add_noise(img, scene.noise, rng)
    return img, mask, occ_kind, silhouettes


def label_fruit(box: tuple, orientation: Orientation, kps: list) -> Fruit:
    """The LabelMe fruit of a rendered one: coordinates rounded to ``LABEL_DECIMALS``."""
    r = LABEL_DECIMALS
    return Fruit(
        box=Box(x1=round(box[0], r), y1=round(box[1], r), x2=round(box[2], r), y2=round(box[3], r)),
        orientation=orientation,
        stem=Keypoint(x=round(kps[0].x, r), y=round(kps[0].y, r), visible=kps[0].visible),
        navel=Keypoint(x=round(kps[1].x, r), y=round(kps[1].y, r), visible=kps[1].visible),
        provenance=Provenance.manual,
        annotator=ANNOTATOR,
    )


def render_scene(scene: Scene, rng: np.random.Generator, name: str, seed: int, index: int, image_rel: str) -> SynthSample:
    cam = scene.camera
    img, mask, kind_map, silhouettes = _compose(scene, rng)
    h, w = mask.shape
    fruits_truth: list[FruitTruth] = []
    labelled: list[Fruit] = []
    for k, pf in enumerate(scene.fruits):
        spec = pf.spec
        d = np.asarray(spec.axis)
        ray = cam.ray(float(pf.centre_px[0]), float(pf.centre_px[1]))
        d_ray = rotate_to_z(d, ray)
        direction, roll, yaw = _angles(d)
        direction_r, roll_r, yaw_r = _angles(d_ray)
        front = yaw_r > 0 or (yaw_r == 0 and direction_r >= 0)
        # occlusion: share of the silhouette's pixels where this fruit is not what is seen
        y0, y1, x0, x1, hit = silhouettes[k]
        full = int(hit.sum())
        seen = int((hit & (mask[y0:y1, x0:x1] == k + 1)).sum())
        occlusion = 1.0 - seen / full if full else 1.0
        self_vis = pole_self_visible(spec, cam)
        kps = []
        for uv, sv in zip((pf.stem_px, pf.navel_px), self_vis):
            px, py = min(w - 1, max(0, int(math.floor(uv[0])))), min(h - 1, max(0, int(math.floor(uv[1]))))
            mval = int(mask[py, px])
            cover = None
            if mval == OCCLUDER:
                cover = "leaf" if kind_map[py, px] == 1 else "branch"
            elif mval > 0 and mval != k + 1:
                cover = "fruit"
            kps.append(KeypointTruth(x=float(uv[0]), y=float(uv[1]), visible=bool(sv and cover is None), self_hidden=not sv, covered_by=cover))
        ignored = occlusion > MAX_OCCLUSION
        label_index = None if ignored else len(labelled)
        if not ignored:
            labelled.append(label_fruit(pf.box, Orientation.front if front else Orientation.back, kps))
        fruits_truth.append(
            FruitTruth(
                index=k,
                label_index=label_index,
                ignored=ignored,
                ignored_reason=f"{occlusion:.0%} occluded (> {MAX_OCCLUSION:.0%})" if ignored else None,
                orientation=Orientation.front if front else Orientation.back,
                m=spec.m,
                semi_axes=(spec.A, spec.B),
                centre=spec.centre,
                axis=spec.axis,
                direction_deg=direction,
                roll_deg=roll,
                yaw_deg=yaw,
                direction_ray_deg=direction_r,
                roll_ray_deg=roll_r,
                yaw_ray_deg=yaw_r,
                box=pf.box,
                stem=kps[0],
                navel=kps[1],
                length_px=pf.length_px,
                occlusion=min(1.0, max(0.0, occlusion)),
            )
        )
    intr = cam.intrinsics()
    camera_truth = CameraTruth(
        model=cam.kind,
        width=w,
        height=h,
        fx=intr.fx if intr else None,
        fy=intr.fy if intr else None,
        cx=intr.cx if intr else None,
        cy=intr.cy if intr else None,
        hfov_deg=cam.hfov_deg if intr else None,
        units="px" if cam.ortho else "m",
    )
    lt = scene.light
    truth = ImageTruth(
        name=name,
        seed=seed,
        index=index,
        image=image_rel,
        camera=camera_truth,
        light=LightTruth(direction=lt.direction, strength=lt.strength, vector=lt.vector),
        background=scene.background,
        fruits=fruits_truth,
    )
    annotation = Annotation(
        image=ImageRecord(path=f"images/{name}.jpg", width=w, height=h),
        annotator=ANNOTATOR,
        fruits=labelled,
        provenance=Provenance.manual,
        created_at=CREATED_AT,
    )
    return SynthSample(name=name, image=img, annotation=annotation, truth=truth, mask=mask)


RENDERERS = ("v1", "v2")


def render_sample(
    seed: int,
    index: int,
    size: tuple[int, int] = (640, 640),
    camera: str = "ortho",
    fov_deg: float = 60.0,
    layout: str = "orchard",
    renderer: str = "v1",
    label_stages: str | tuple[str, ...] = "mature",
    backdrops: str | tuple[str, ...] | None = None,
) -> SynthSample:
    """Image ``index`` of the set made with ``seed``: a pure function of its arguments.

    ``size`` is (width, height). Each image has its own generator, seeded from
    (seed, index), so images are independent and may be rendered in any order.
    ``layout`` (:data:`~dfpe.synth.scene.LAYOUTS`): "closeup" renders one fruit filling
    most of the frame; the default renders what every seed always rendered.
    ``renderer``: "v1" (the default: what every seed always rendered) or "v2" (3D bracts,
    ripeness stages, cladodes, more backdrops, camera effects); ``label_stages`` (v2 only):
    which ripeness stages get labels ("mature", "all" or a comma list or tuple of stages);
    ``backdrops`` (v2 only): the backdrop families to draw from (None: all).
    """
    if renderer not in RENDERERS:
        raise ValueError(f"renderer = {renderer!r} is not one of {RENDERERS}")
    width, height = int(size[0]), int(size[1])
    if width < 64 or height < 64:
        raise ValueError(f"size = {width}x{height} is too small (at least 64x64)")
    cam = Camera.make(camera, width, height, fov_deg)
    rng = np.random.default_rng([int(seed), int(index)])
    name = sample_name(seed, index)
    if renderer == "v2":
        from .fruit_v2 import parse_label_stages
        from .render_v2 import render_scene_v2
        from .scene_v2 import sample_scene_v2

        stages = parse_label_stages(label_stages) if isinstance(label_stages, str) else parse_label_stages(",".join(label_stages))
        from .backdrop_v2 import parse_backdrops

        fams = parse_backdrops(backdrops if backdrops is None or isinstance(backdrops, str) else ",".join(backdrops))
        return render_scene_v2(sample_scene_v2(cam, rng, layout, fams), rng, name, seed, index, f"../images/{name}.jpg", stages)
    scene = sample_scene(cam, rng, layout)
    return render_scene(scene, rng, name, seed, index, f"../images/{name}.jpg")
