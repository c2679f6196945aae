"""Matching metrics shared by evaluation (model) and review (two annotators).

OKS follows pycocotools exactly: ``exp(-d² / (2·s²·k²))`` with ``s²`` the ground-truth
object area and ``k = 2σ`` per keypoint, averaged over the labelled (v > 0) ground-truth
keypoints. ``sigmas`` are given in COCO's σ convention.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

#: YOLO-pose's default for custom keypoints: σ = 1/K for K keypoints (very lenient).
def yolo_default_sigmas(num_keypoints: int) -> F64:
    return np.full(num_keypoints, 1.0 / num_keypoints)


#: A tight constant: COCO's σ for eyes (0.025) — a fruit's stem or navel is a point feature
#: about as well defined as an eye on a face.
TIGHT_SIGMA = 0.025


def iou_matrix(a: ArrayLike, b: ArrayLike) -> F64:
    """IoU of every box in ``a`` (N×4, x1 y1 x2 y2) with every box in ``b`` (M×4): N×M."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    ix = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    iy = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = ix * iy
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(union > 0, inter / union, 0.0)
    return out


def oks_matrix(
    gt_kps: ArrayLike,
    gt_vis: ArrayLike,
    gt_area: ArrayLike,
    pred_kps: ArrayLike,
    sigmas: ArrayLike,
) -> F64:
    """OKS of every ground truth (N) against every prediction (M): N×M.

    ``gt_kps`` N×K×2, ``gt_vis`` N×K (> 0 labelled), ``gt_area`` N, ``pred_kps`` M×K×2
    (NaN where the prediction has no point: it scores 0 for that keypoint). A ground truth
    with no labelled keypoint has OKS 0 (pycocotools ignores it; callers should too).
    """
    g = np.asarray(gt_kps, dtype=np.float64)
    p = np.asarray(pred_kps, dtype=np.float64)
    vis = np.asarray(gt_vis) > 0
    area = np.asarray(gt_area, dtype=np.float64)
    k2 = (2 * np.asarray(sigmas, dtype=np.float64)) ** 2
    d2 = ((g[:, None] - p[None]) ** 2).sum(-1)  # N×M×K
    e = d2 / (2 * k2[None, None] * (area[:, None, None] + np.spacing(1)))
    score = np.where(np.isfinite(e), np.exp(-np.nan_to_num(e, nan=np.inf)), 0.0) * vis[:, None]
    n_lab = vis.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n_lab[:, None] > 0, score.sum(-1) / np.maximum(n_lab[:, None], 1), 0.0)
