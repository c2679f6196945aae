"""The second stage at prediction: each detected fruit's poles and box re-read from its
own crop by the :class:`~dfpe.model.refiner.PoleRefiner` (orientation and visibility stay
the detector's)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from . import crops
from .decode import KP_CONFIDENCE_RADIUS, Detections, clip_to_image
from .refiner import PoleRefiner

#: Detections below this score keep the detector's reading (they are not worth a crop; a
#: 640×640 image has ~20 detections above 0.05 and ~3 above 0.2). On the validation
#: renders 0.05, 0.2 and 0.3 gave the same tight keypoint mAP50 (0.869).
MIN_SCORE = 0.2


@dataclass(frozen=True)
class RefineSettings:
    """How the refiner is read. The defaults were chosen on the validation renders (seed 7,
    120 images; never the held-out set): against one plain reading, the mirror average gave
    tight keypoint mAP50 +0.013 and the rescoring +0.02; a second reading fed the first's
    output and a pull toward symmetry did not help."""

    refine_box: bool = True
    min_score: float = MIN_SCORE
    #: Read each crop and its mirror image and average the two readings.
    flip_average: bool = True
    #: Rescoring (as top-down pose estimators do for COCO): a refined fruit's pose score is
    #: its score times its mean keypoint confidence to this power (0: the score itself).
    #: The fruit's own score, which thresholds and the app use, is left alone.
    rescore: float = 1.0
    #: A pole the detector calls hidden while the other is visible is put where the
    #: spheroid's symmetry says: the visible one mirrored about the body box's centre (the
    #: poles are symmetric about the centre of the silhouette's ellipse; on renders of v2
    #: the true poles' midpoint is within 1e-4 of the diagonal of the body box's centre).
    #: The refiner's own reading of a hidden pole, which it has to guess from the outline,
    #: was the worse of the two: on 120 v2 renders (seed 20261901, kept for this choice)
    #: tight keypoint mAP50 0.578 → 0.632; default-v1 on 80 v1 renders (seed 20261903):
    #: 0.915 either way.
    mirror_hidden: bool = True
    #: Both poles called hidden: each is moved halfway to the other mirrored about the body
    #: box's centre, so that the pair keeps the spheroid's symmetry. The refiner guesses both
    #: from the outline and its two guesses drift apart. Chosen on the model loop's diagnostic
    #: seed (50 labelled v1 renders of seed 20261821, fine-tuned `default`, its held-out seed
    #: + 1): tight keypoint mAP50 0.764 → 0.779, the fruits with both poles hidden being 14 %
    #: of those matched; on 120 v2 renders (seed 20261901) with `default`: 0.625 either way.
    symmetric_unseen: bool = True


def _mirror_x(p: NDArray[np.float64]) -> NDArray[np.float64]:
    q = p.copy()
    q[..., 0] = crops.SIZE - q[..., 0]
    return q


def _mirror_box(b: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.stack([crops.SIZE - b[:, 2], b[:, 1], crops.SIZE - b[:, 0], b[:, 3]], axis=1)


def _inputs(
    stored: Tensor, centre: NDArray[np.float64], side: NDArray[np.float64],
    prior_kps: NDArray[np.float64], prior_box: NDArray[np.float64], mirror: bool,
) -> Tensor:
    """The refiner's input for each crop, or for its mirror image (``mirror``)."""
    flip = torch.full((len(stored),), mirror, dtype=torch.bool)
    kp_in, box_in = (_mirror_x(prior_kps), _mirror_box(prior_box)) if mirror else (prior_kps, prior_box)
    return torch.cat(
        [
            crops.views(stored, torch.from_numpy(centre), torch.from_numpy(side), flip),
            crops.prior_maps(torch.from_numpy(kp_in).float(), torch.from_numpy(box_in).float()),
        ],
        dim=1,
    )


def _unmirror(out: dict[str, NDArray[np.float64]]) -> dict[str, NDArray[np.float64]]:
    """Readings of mirror images in the un-mirrored view's pixels."""
    res = {"kps": _mirror_x(out["kps"]), "box": _mirror_box(out["box"]), "prob": out["prob"][..., ::-1]}
    if "body" in out:
        res["body"] = _mirror_box(out["body"])
    return res


def _ordered(b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Corners as (min x, min y, max x, max y) whatever order the sides came in."""
    return np.stack([np.minimum(b[:, 0], b[:, 2]), np.minimum(b[:, 1], b[:, 3]),
                     np.maximum(b[:, 0], b[:, 2]), np.maximum(b[:, 1], b[:, 3])], axis=1)


@torch.no_grad()
def refine(model: PoleRefiner, image: NDArray[np.uint8], det: Detections, settings: RefineSettings | None = None) -> Detections:
    """``det`` (one image's detections, its pixels) with its confident fruits refined."""
    st = settings or RefineSettings()
    sel = np.flatnonzero(det.scores >= st.min_score)
    if len(sel) == 0:
        return det
    boxes = det.boxes[sel]
    stored, origin, scale = crops.stored_crops(image, boxes)
    centre, side = crops.centre_windows(boxes, origin, scale)

    def to_view(p: NDArray[np.float64]) -> NDArray[np.float64]:
        return crops.to_view((p - origin[:, None]) * scale[:, None, None], centre, side)

    def to_image(q: NDArray[np.float64]) -> NDArray[np.float64]:
        return crops.from_view(q, centre, side) / scale[:, None, None] + origin[:, None]

    prior_kps = to_view(det.kps[sel])
    prior_box = to_view(boxes.reshape(-1, 2, 2)).reshape(-1, 4)
    images = torch.from_numpy(stored).permute(0, 3, 1, 2).float().div_(255.0)
    x = [_inputs(images, centre, side, prior_kps, prior_box, False)]
    if st.flip_average:  # the crops and their mirror images in one batch
        x.append(_inputs(images, centre, side, prior_kps, prior_box, True))
    was_training = model.training
    model.eval()
    try:
        raw = model(torch.cat(x).to(next(model.parameters()).device))
    finally:
        model.train(was_training)
    n = len(sel)
    out = {k: v[:n].double().cpu().numpy() for k, v in raw.items()}
    if st.flip_average:
        mirrored = _unmirror({k: v[n:].double().cpu().numpy() for k, v in raw.items()})
        out = {k: (v + mirrored[k]) / 2 for k, v in out.items()}
    box_v = _ordered(out["box"] if st.refine_box else prior_box)
    # Confidence: the refiner's probability mass within 5 % of the diagonal of its point.
    prob = out["prob"]  # M×2×h×w
    ww = prob.shape[3]
    g = (np.arange(ww) + 0.5) * crops.SIZE / ww
    diag_v = np.hypot(box_v[:, 2] - box_v[:, 0], box_v[:, 3] - box_v[:, 1])
    d2 = (g[None, None, None, :] - out["kps"][..., 0, None, None]) ** 2 + (g[None, None, :, None] - out["kps"][..., 1, None, None]) ** 2
    near = d2 <= (KP_CONFIDENCE_RADIUS * diag_v)[:, None, None, None] ** 2
    conf = (prob * near).sum((2, 3))

    res = Detections(**{k: v.copy() for k, v in det.__dict__.items()})
    res.kps[sel] = to_image(out["kps"])
    res.boxes[sel] = to_image(box_v.reshape(-1, 2, 2)).reshape(-1, 4)
    if "body" in out:  # the body box stays unclipped: a fruit cut by the border has its body beyond
        res.body_boxes[sel] = to_image(_ordered(out["body"]).reshape(-1, 2, 2)).reshape(-1, 4)
    res.kp_confidence[sel] = conf
    if st.rescore > 0:
        res.pose_scores[sel] = det.scores[sel] * np.clip(conf.mean(1), 1e-6, 1.0) ** st.rescore
    if st.mirror_hidden:
        body = res.body_boxes[sel] if "body" in out else res.boxes[sel]
        res.kps[sel] = mirror_hidden(res.kps[sel], body, det.kp_visible[sel] >= 0.5, st.symmetric_unseen)
    res = clip_to_image(res, image.shape[:2])
    if "body" not in out:  # no body head: the geometry gets the (refined) box, as before
        res.body_boxes = res.boxes.copy()
    return res


def mirror_hidden(kps: NDArray[np.float64], body: NDArray[np.float64], visible: NDArray[np.bool_],
                  symmetric_unseen: bool = False) -> NDArray[np.float64]:
    """``kps`` (N×2×2, stem and navel) with each pole that is hidden while the other is
    visible moved to the visible one mirrored about the centre of ``body`` (N×4);
    ``symmetric_unseen``: a pair with both poles hidden made symmetric about that centre
    (each pole the mean of itself and the other's mirror image)."""
    centre = np.stack([(body[:, 0] + body[:, 2]) / 2, (body[:, 1] + body[:, 3]) / 2], axis=1)
    out = kps.copy()
    for hidden, seen in ((1, 0), (0, 1)):
        sel = visible[:, seen] & ~visible[:, hidden]
        out[sel, hidden] = 2 * centre[sel] - kps[sel, seen]
    if symmetric_unseen:
        sel = ~visible.any(axis=1)
        out[sel] = (kps[sel] + 2 * centre[sel, None] - kps[sel, ::-1]) / 2
    return out
