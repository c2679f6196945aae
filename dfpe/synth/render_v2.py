"""Renderer v2: compose a ``SceneV2`` into an image, an instance mask, labels and truth.

Layers, back to front: the backdrop (its far cladodes, posts and wires out of focus),
distractor shapes, the cladodes fruits grow on, then the fruits far to near (per fruit:
the bracts on its far side, the body, the near bracts far to near, the flower remnant),
then the cladodes in front, then the camera's effects. The mask says which fruit each pixel
shows (k + 1 for truth fruit k, bracts included), ``OCCLUDER`` for a front cladode, 0
otherwise. A fruit's occlusion is measured on its body's silhouette, as in v1.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from ..schema import Annotation, Fruit, ImageRecord, Orientation, Provenance
from . import backdrop_v2
from .backdrop import SHIFT, _rgb
from .effects import apply_effects
from .fruit import intersect, pole_self_visible
from .fruit_v2 import Flaps, flap_colours, projected_flap_quads, shade_body
from .render import ANNOTATOR, CREATED_AT, MAX_OCCLUSION, OCCLUDER, SynthSample, _angles, label_fruit
from .scene import rotate_to_z
from .scene_v2 import PlacedFruitV2, SceneV2
from .truth import CameraTruth, FruitTruth, ImageTruth, KeypointTruth, LightTruth

U8 = NDArray[np.uint8]
RENDERER = "v2"
REMNANT_RGB = (0.42, 0.30, 0.17)


def _draw_flaps(img: U8, mask: NDArray[np.int16], pf: PlacedFruitV2, flaps: Flaps, scene: SceneV2, view: NDArray, code: int) -> None:
    if not len(flaps):
        return
    rgb = flap_colours(flaps, pf.look, scene.light, view)
    cols = rgb.tolist()
    quads = projected_flap_quads(flaps, scene.camera)
    # large fruit: a thin, darker rim on each flap, so overlapping flaps read as separate
    rims = (rgb.astype(np.int32) * 3 // 4).tolist() if pf.length_px > 150 else None
    for i, (fq, fc) in enumerate(zip(quads, cols)):
        for q, c in zip(fq, fc):
            cv2.fillPoly(img, [q], c, cv2.LINE_AA, SHIFT)
            cv2.fillPoly(mask, [q], code, cv2.LINE_8, SHIFT)
        if rims is not None:
            outline = np.concatenate([fq[:, 0], fq[-1:, 1], fq[::-1, 2]])  # left edge to the tip, back down the right
            cv2.polylines(img, [outline], False, rims[i][len(fc) // 2], 1, cv2.LINE_AA, SHIFT)


def _draw_remnant(img: U8, mask: NDArray[np.int16], pf: PlacedFruitV2, scene: SceneV2, code: int) -> None:
    pts, width = pf.remnant  # type: ignore[misc]
    cam = scene.camera
    px = cam.project(pts)
    scale = pf.length_px / (2 * pf.spec.A)  # pixels per world unit at the fruit
    wpx = max(1.0, width * scale)
    gain = scene.light.ambient + scene.light.diffuse * 0.5
    for i in range(len(px) - 1):
        t = i / (len(px) - 1)
        th = max(1, int(round(wpx * (1.0 - 0.5 * t))))
        col = _rgb(np.asarray(REMNANT_RGB) * (1.0 - 0.3 * t), gain)
        a, b = (int(px[i][0] * 16), int(px[i][1] * 16)), (int(px[i + 1][0] * 16), int(px[i + 1][1] * 16))
        cv2.line(img, a, b, col, th, cv2.LINE_AA, SHIFT)
        cv2.line(mask, a, b, code, th, cv2.LINE_8, SHIFT)


def _compose(scene: SceneV2, rng: np.random.Generator) -> tuple[U8, NDArray[np.int16], list]:
    cam = scene.camera
    w, h = cam.width, cam.height
    hw, hh = max(2, w // 2), max(2, h // 2)
    tiny = backdrop_v2.backdrop(rng, scene.background, max(2, h // 4), max(2, w // 4), scene.bg_brightness)
    small = cv2.resize(tiny, (hw, hh), interpolation=cv2.INTER_LINEAR)
    far_gain = scene.bg_brightness * (0.75 if scene.light.direction == "back" else 0.95)
    for x, pw, top, ring in scene.posts:
        backdrop_v2.draw_post(small, x * hw / w, pw * hw / w, top * hh / h, far_gain, rng, ring)
    k = hw / w
    for x, y, ph in scene.people:
        backdrop_v2.draw_person(small, x * k, y * k, ph * k, far_gain, rng)
    for x, y, size in scene.pots:
        backdrop_v2.draw_pot(small, x * k, y * k, size * k, far_gain, rng)
    for br in scene.far_branches:
        backdrop_v2.draw_cladode(small, br.centre * (hw / w), br.width * (hw / w), br.colour, far_gain * 0.85, br.scallops, areoles=False)
    for p0, p1, sag in scene.wires:
        backdrop_v2.draw_wire(small, p0 * (hw / w), p1 * (hw / w), sag * hh / h, far_gain)
    small = cv2.GaussianBlur(small, (0, 0), 1.0)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    if scene.distractors:
        backdrop_v2.draw_distractors(img, rng, scene.distractors)
    lit = scene.light.ambient + scene.light.diffuse * 0.55
    for pf in scene.fruits:
        if pf.attach is not None:
            br = pf.attach
            backdrop_v2.draw_cladode(img, br.centre, br.width, br.colour, lit, br.scallops)

    mask = np.zeros((h, w), np.int16)
    silhouettes: list = [None] * len(scene.fruits)
    order = sorted(range(len(scene.fruits)), key=lambda k: -scene.fruits[k].spec.centre[2])
    for k in order:
        pf = scene.fruits[k]
        code = k + 1
        view = cam.ray(float(pf.centre_px[0]), float(pf.centre_px[1]))
        facing = pf.flaps.base_normal @ view
        back = pf.flaps.take(np.flatnonzero(facing > 0))
        near = np.flatnonzero(facing <= 0)
        front = pf.flaps.take(near[np.argsort(-pf.flaps.depth[near], kind="stable")])
        navel_front = float(np.asarray(pf.spec.axis) @ view) < 0
        if pf.remnant is not None and not navel_front:
            _draw_remnant(img, mask, pf, scene, code)
        _draw_flaps(img, mask, pf, back, scene, view, code)
        bx = pf.body_box
        x0, y0 = max(0, int(math.floor(bx[0]))), max(0, int(math.floor(bx[1])))
        x1, y1 = min(w, int(math.ceil(bx[2]))), min(h, int(math.ceil(bx[3])))
        u = (np.arange(x0, x1, dtype=np.float64) + 0.5)[None, :]
        v = (np.arange(y0, y1, dtype=np.float64) + 0.5)[:, None]
        origin, direction = cam.ray_grid(u, v)
        hit, _, rel = intersect(pf.spec, origin, direction)
        hit = np.broadcast_to(hit, (y1 - y0, x1 - x0))
        silhouettes[k] = (y0, y1, x0, x1, hit)
        rel_hits = tuple(np.broadcast_to(c, hit.shape)[hit] for c in rel)
        rgb = shade_body(pf.spec, pf.look, rel_hits, scene.light, view)
        img[y0:y1, x0:x1][hit] = (rgb * 255.0 + 0.5).astype(np.uint8)
        mask[y0:y1, x0:x1][hit] = code
        _draw_flaps(img, mask, pf, front, scene, view, code)
        if pf.remnant is not None and navel_front:
            _draw_remnant(img, mask, pf, scene, code)

    occ = np.zeros((h, w), np.uint8)
    for oc in scene.occluders:
        br = oc.branch
        backdrop_v2.draw_cladode(img, br.centre, br.width, br.colour, lit, br.scallops, occ, 2)
    mask[occ > 0] = OCCLUDER
    img = apply_effects(img, scene.effects, rng)
    return img, mask, silhouettes


def render_scene_v2(
    scene: SceneV2, rng: np.random.Generator, name: str, seed: int, index: int, image_rel: str, label_stages: tuple[str, ...]
) -> SynthSample:
    cam = scene.camera
    img, mask, silhouettes = _compose(scene, rng)
    h, w = mask.shape
    fruits_truth: list[FruitTruth] = []
    labelled: list[Fruit] = []
    for k, pf in enumerate(scene.fruits):
        spec = pf.spec
        d = np.asarray(spec.axis)
        ray = cam.ray(float(pf.centre_px[0]), float(pf.centre_px[1]))
        direction, roll, yaw = _angles(d)
        direction_r, roll_r, yaw_r = _angles(rotate_to_z(d, ray))
        front = yaw_r > 0 or (yaw_r == 0 and direction_r >= 0)
        y0, y1, x0, x1, hit = silhouettes[k]
        full = int(hit.sum())
        seen = int((hit & (mask[y0:y1, x0:x1] == k + 1)).sum())
        occlusion = 1.0 - seen / full if full else 1.0
        kps = []
        for uv, sv in zip((pf.stem_px, pf.navel_px), pole_self_visible(spec, cam)):
            px, py = min(w - 1, max(0, int(math.floor(uv[0])))), min(h - 1, max(0, int(math.floor(uv[1]))))
            mval = int(mask[py, px])
            cover = "branch" if mval == OCCLUDER else ("fruit" if mval > 0 and mval != k + 1 else None)
            kps.append(KeypointTruth(x=float(uv[0]), y=float(uv[1]), visible=bool(sv and cover is None), self_hidden=not sv, covered_by=cover))
        ignored = occlusion > MAX_OCCLUSION
        stage_ok = pf.look.stage in label_stages
        unlabelled = None if ignored or stage_ok else f"{pf.look.stage} is not a label stage ({', '.join(label_stages)})"
        label_index = len(labelled) if not ignored and stage_ok else None
        orient = Orientation.front if front else Orientation.back
        if label_index is not None:
            labelled.append(label_fruit(pf.box, orient, kps))
        fruits_truth.append(
            FruitTruth(
                index=k, label_index=label_index, ignored=ignored,
                ignored_reason=f"{occlusion:.0%} occluded (> {MAX_OCCLUSION:.0%})" if ignored else None,
                orientation=orient, m=spec.m, semi_axes=(spec.A, spec.B), centre=spec.centre, axis=spec.axis,
                direction_deg=direction, roll_deg=roll, yaw_deg=yaw,
                direction_ray_deg=direction_r, roll_ray_deg=roll_r, yaw_ray_deg=yaw_r,
                box=pf.box, stem=kps[0], navel=kps[1], length_px=pf.length_px,
                occlusion=min(1.0, max(0.0, occlusion)),
                ripeness=pf.look.stage, body_box=pf.body_box, label_box=pf.label_box,
                unlabelled_reason=unlabelled, remnant=pf.remnant is not None,
            )
        )
    intr = cam.intrinsics()
    lt = scene.light
    truth = ImageTruth(
        name=name, seed=seed, index=index, image=image_rel,
        camera=CameraTruth(
            model=cam.kind, width=w, height=h,
            fx=intr.fx if intr else None, fy=intr.fy if intr else None, cx=intr.cx if intr else None, cy=intr.cy if intr else None,
            hfov_deg=cam.hfov_deg if intr else None, units="px" if cam.ortho else "m",
        ),
        light=LightTruth(direction=lt.direction, strength=lt.strength, vector=lt.vector),
        background=scene.background, fruits=fruits_truth,
        renderer=RENDERER, label_stages=list(label_stages), effects=scene.effects.record(),
    )
    annotation = Annotation(
        image=ImageRecord(path=f"images/{name}.jpg", width=w, height=h), annotator=ANNOTATOR, fruits=labelled,
        provenance=Provenance.manual, created_at=CREATED_AT,
    )
    return SynthSample(name=name, image=img, annotation=annotation, truth=truth, mask=mask)
