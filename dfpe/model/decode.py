"""From the head's raw maps to fruits: peaks, their boxes and keypoints, NMS, schema objects."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor
from torch.nn import functional as F

from dfpe.schema import Box, Fruit, Keypoint, Orientation, Provenance

from .loss import decode_box, decode_kps
from .targets import core_cells

#: A keypoint is "confident" when it is likely within this fraction of the box diagonal.
KP_CONFIDENCE_RADIUS = 0.05


@dataclass
class Detections:
    """One image's detections as arrays (length N), in the image's own pixels."""

    boxes: NDArray[np.float64]  #: N×4
    scores: NDArray[np.float64]  #: N fruit confidence
    back: NDArray[np.bool_]  #: N orientation (True = back)
    p_back: NDArray[np.float64]  #: N probability of back
    kps: NDArray[np.float64]  #: N×2×2 stem, navel
    kp_visible: NDArray[np.float64]  #: N×2 probability the keypoint is visible
    kp_confidence: NDArray[np.float64]  #: N×2 probability the point lies within 5 % of the diagonal
    kp_spread: NDArray[np.float64]  #: N×2 predicted Laplace scale, fraction of the diagonal
    #: N confidence of the fruit's whole pose (box, orientation and keypoints), which ranks
    #: detections for keypoint mAP as COCO keypoint results are ranked; the fruit's
    #: ``scores`` unless a second stage rescored it.
    pose_scores: NDArray[np.float64] | None = None
    #: N×4 the fruit's body box (its silhouette without the bracts), which the pose
    #: geometry assumes; the labeller's box where no stage reads it (a refiner with a body
    #: head does: :mod:`refiner`).
    body_boxes: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        if self.pose_scores is None:
            self.pose_scores = self.scores.copy()
        if self.body_boxes is None:
            self.body_boxes = self.boxes.copy()

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def select(self, keep: NDArray[np.bool_] | NDArray[np.int64]) -> "Detections":
        return Detections(**{k: v[keep] for k, v in self.__dict__.items()})

    @classmethod
    def empty(cls) -> "Detections":
        z = np.zeros
        return cls(z((0, 4)), z(0), z(0, bool), z(0), z((0, 2, 2)), z((0, 2)), z((0, 2)), z((0, 2)), z(0), z((0, 4)))


def nms(boxes: NDArray[np.float64], scores: NDArray[np.float64], iou: float) -> NDArray[np.int64]:
    """Greedy NMS; indices kept, best first."""
    from dfpe.metrics import iou_matrix

    order = np.argsort(-scores, kind="stable")
    if len(order) == 0:
        return order
    m = iou_matrix(boxes[order], boxes[order])
    keep = np.ones(len(order), dtype=bool)
    for i in range(len(order)):
        if keep[i]:
            keep[i + 1 :] &= m[i, i + 1 :] <= iou
    return order[keep]


def decode_batch(
    out: dict[str, Tensor],
    stride: int = 4,
    *,
    top_k: int = 100,
    score_threshold: float = 0.05,
    nms_iou: float = 0.6,
    scales: list[float] | None = None,
    sizes: list[tuple[int, int]] | None = None,
) -> list[Detections]:
    """Detections per image. ``scales``: input pixels per image pixel (letterbox factor);
    ``sizes``: each image's (H, W) to clip to."""
    heat = torch.sigmoid(out["heat"][:, 0])
    peaks = heat * (F.max_pool2d(heat[:, None], 3, 1, 1)[:, 0] == heat)
    b, hh, ww = heat.shape
    k = min(top_k, hh * ww)
    scores, idx = peaks.reshape(b, -1).topk(k, dim=1)
    results: list[Detections] = []
    for i in range(b):
        keep = scores[i] >= score_threshold
        ids = idx[i][keep]
        sc = scores[i][keep].double().numpy()
        yy = (ids // ww).double()
        xx = (ids % ww).double()
        px = ((xx + 0.5) * stride).numpy()
        py = ((yy + 0.5) * stride).numpy()

        def gather(name: str) -> NDArray[np.float64]:
            m = out[name][i].reshape(out[name].shape[1], -1)[:, ids]
            return m.T.double().numpy()

        ltrb_t = decode_box(torch.from_numpy(gather("box")))
        kp = decode_kps(torch.from_numpy(gather("kps")), ltrb_t).numpy().reshape(-1, 2, 2)
        ltrb = ltrb_t.numpy()
        boxes = np.stack([px - ltrb[:, 0], py - ltrb[:, 1], px + ltrb[:, 2], py + ltrb[:, 3]], axis=1)
        kps = kp + np.stack([px, py], axis=1)[:, None, :]
        spread = np.exp(np.clip(gather("kp_logb"), -9, 3))
        pooled = core_means(torch.cat([out["orient"][i], out["pol"][i]]).double().numpy(), boxes, stride)
        p_back = 1 / (1 + np.exp(-pooled[:, 0]))
        # The regressed poles are unordered: the pooled polarity (navel → stem) names them.
        swap = np.einsum("nd,nd->n", kps[:, 0] - kps[:, 1], pooled[:, 1:3]) < 0
        kps[swap] = kps[swap][:, ::-1]
        spread[swap] = spread[swap][:, ::-1]
        # Laplace per coordinate: P(|e_x| < r)·P(|e_y| < r) = (1 − e^(−r/b))².
        conf = (1 - np.exp(-KP_CONFIDENCE_RADIUS / spread)) ** 2
        if "kp_heat" in out:
            kps, snapped_score = _snap(out, i, kps, boxes, stride)
            conf = np.where(snapped_score > 0, snapped_score, conf)
        kps = symmetrise(kps, boxes, conf, SYMMETRY)
        vis = 1 / (1 + np.exp(-sample_at(out["vis"][i, 0].double().numpy(), kps, stride)))
        if "near" in out:  # back ⇔ the stem is the nearer pole
            near = sample_at(out["near"][i, 0].double().numpy(), kps, stride)
            p_back = 1 / (1 + np.exp(-(pooled[:, 0] + near[:, 0] - near[:, 1])))
        s = 1.0 if scales is None else scales[i]
        det = Detections(boxes / s, sc, p_back > 0.5, p_back, kps / s, vis, conf, spread)
        if sizes is not None:
            det = clip_to_image(det, sizes[i])
        det = det.select(np.all(np.isfinite(det.boxes), axis=1))
        wh_ok = (det.boxes[:, 2] - det.boxes[:, 0] > 1) & (det.boxes[:, 3] - det.boxes[:, 1] > 1)
        det = det.select(wh_ok)
        results.append(det.select(nms(det.boxes, det.scores, nms_iou)))
    return results


#: How far the poles are pulled onto a pair symmetric about the box centre (0: not at all);
#: 0.75 was best on the validation renders (seed 7): tight keypoint mAP50 0.70 → 0.75.
SYMMETRY = 0.75


def symmetrise(kps: NDArray[np.float64], boxes: NDArray[np.float64], weight: NDArray[np.float64], strength: float) -> NDArray[np.float64]:
    """A spheroid's poles project symmetrically about the centre of its silhouette, which is
    the centre of its tight box (exactly under an orthographic camera): each pole is one
    estimate of the half axis; their ``weight``-ed mean (the surer pole counts more) gives
    both poles back, blended in by ``strength``."""
    if strength <= 0 or len(kps) == 0:
        return kps
    c = np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2], axis=1)
    w = np.clip(weight, 1e-3, None)
    half = (w[:, 0:1] * (kps[:, 0] - c) + w[:, 1:2] * (c - kps[:, 1])) / (w[:, 0:1] + w[:, 1:2])
    sym = np.stack([c + half, c - half], axis=1)
    return (1 - strength) * kps + strength * sym


def core_means(maps: NDArray[np.float64], boxes: NDArray[np.float64], stride: int) -> NDArray[np.float64]:
    """C×h×w maps averaged over each box's core (``targets.core_cells``): N×C, through a
    summed-area table so that every box costs four lookups."""
    c, hh, ww = maps.shape
    if len(boxes) == 0:
        return np.zeros((0, c))
    sat = np.zeros((c, hh + 1, ww + 1))
    sat[:, 1:, 1:] = maps.cumsum(1).cumsum(2)
    i0, i1, j0, j1 = core_cells(boxes, stride, (hh, ww)).T
    total = sat[:, i1, j1] - sat[:, i0, j1] - sat[:, i1, j0] + sat[:, i0, j0]
    return (total / ((i1 - i0) * (j1 - j0))).T


def sample_at(m: NDArray[np.float64], pts: NDArray[np.float64], stride: int) -> NDArray[np.float64]:
    """Values of an h×w map at the cells holding points (…×2, input pixels)."""
    hh, ww = m.shape
    j = np.clip(np.floor(pts[..., 0] / stride), 0, ww - 1).astype(np.int64)
    i = np.clip(np.floor(pts[..., 1] / stride), 0, hh - 1).astype(np.int64)
    return m[i, j]


#: Keypoint-heatmap peaks below this score are not used.
SNAP_MIN_SCORE = 0.1
#: Scale (fraction of the box diagonal) of the preference for peaks near the regressed point.
SNAP_SCALE = 0.25


def _snap(out: dict[str, Tensor], i: int, kps: NDArray[np.float64], boxes: NDArray[np.float64], stride: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Replace each regressed keypoint by a keypoint-heatmap peak (with its sub-cell offset):
    among the peaks inside the fruit's box, the one with the best score × closeness to the
    regressed point, exp(−d² / 2(SNAP_SCALE·diag)²). Returns the points and the chosen
    peaks' scores (0 where the regression was kept)."""
    n = len(kps)
    score_out = np.zeros((n, 2))
    if n == 0:
        return kps, score_out
    kps = kps.copy()
    heat = torch.sigmoid(out["kp_heat"][i])  # 2×h×w
    peaks = heat * (F.max_pool2d(heat[None], 3, 1, 1)[0] == heat)
    ww = heat.shape[2]
    diag = np.hypot(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
    tol = stride / 2
    for k in range(2):
        flat = peaks[k].reshape(-1)
        sc, idx = flat.topk(min(300, flat.numel()))
        keep = sc >= SNAP_MIN_SCORE
        sc, idx = sc[keep].double().numpy(), idx[keep]
        if len(sc) == 0:
            continue
        off = out["kp_off"][i, 2 * k : 2 * k + 2].reshape(2, -1)[:, idx].double().numpy()
        px = ((idx % ww).double().numpy() + 0.5 + off[0]) * stride
        py = ((idx // ww).double().numpy() + 0.5 + off[1]) * stride
        inside = (
            (px[None] >= boxes[:, 0:1] - tol) & (px[None] <= boxes[:, 2:3] + tol)
            & (py[None] >= boxes[:, 1:2] - tol) & (py[None] <= boxes[:, 3:4] + tol)
        )  # N×P
        d2 = (kps[:, k, 0:1] - px[None]) ** 2 + (kps[:, k, 1:2] - py[None]) ** 2
        util = np.where(inside, sc[None] * np.exp(-d2 / (2 * (SNAP_SCALE * diag[:, None]) ** 2)), -1.0)
        j = np.argmax(util, axis=1)
        ok = util[np.arange(n), j] > 0
        kps[ok, k, 0] = px[j[ok]]
        kps[ok, k, 1] = py[j[ok]]
        score_out[ok, k] = sc[j[ok]]
    return kps, score_out


def clip_to_image(det: Detections, size: tuple[int, int]) -> Detections:
    """Boxes into the image, keypoints into their box (a fruit's stem and navel lie on it)."""
    h, w = size
    boxes = det.boxes.copy()
    boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
    boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
    kps = det.kps.copy()
    kps[..., 0] = kps[..., 0].clip(boxes[:, None, 0], boxes[:, None, 2])
    kps[..., 1] = kps[..., 1].clip(boxes[:, None, 1], boxes[:, None, 3])
    out = Detections(**det.__dict__)
    out.boxes, out.kps = boxes, kps
    return out


def to_fruits(det: Detections, annotator: str | None = None) -> list[Fruit]:
    """Schema fruits with provenance ``model``: visible = P(visible) ≥ 0.5."""
    fruits = []
    for i in range(len(det)):  # building pydantic objects; all maths above is vectorised
        x1, y1, x2, y2 = (float(v) for v in det.boxes[i])
        kps = [
            Keypoint(
                x=float(det.kps[i, k, 0]),
                y=float(det.kps[i, k, 1]),
                visible=bool(det.kp_visible[i, k] >= 0.5),
                confidence=float(np.clip(det.kp_confidence[i, k], 0.0, 1.0)),
            )
            for k in range(2)
        ]
        fruits.append(
            Fruit(
                box=Box(x1=x1, y1=y1, x2=x2, y2=y2),
                orientation=Orientation.back if det.back[i] else Orientation.front,
                stem=kps[0],
                navel=kps[1],
                provenance=Provenance.model,
                annotator=annotator,
                confidence=float(np.clip(det.scores[i], 0.0, 1.0)),
            )
        )
    return fruits
