"""Which fruit of annotator A is which fruit of annotator B (Hungarian on IoU)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from dfpe.metrics import TIGHT_SIGMA, iou_matrix, oks_matrix

from .arrays import FruitArrays

IntArray = NDArray[np.intp]
#: OKS constant used for agreement (declared in every report): COCO's σ for eyes.
REVIEW_SIGMAS = np.array([TIGHT_SIGMA, TIGHT_SIGMA])


@dataclass(frozen=True)
class Matching:
    """Global fruit indices of matched pairs and of the fruits left over, plus their image."""

    a: IntArray
    b: IntArray
    image: IntArray
    iou: NDArray[np.float64]
    oks: NDArray[np.float64]
    a_only: IntArray
    a_only_image: IntArray
    b_only: IntArray
    b_only_image: IntArray


def match_image(boxes_a: NDArray[np.float64], boxes_b: NDArray[np.float64], min_iou: float) -> tuple[IntArray, IntArray, NDArray[np.float64]]:
    """Maximum-total-IoU one-to-one matching, keeping pairs with IoU ≥ ``min_iou``."""
    if len(boxes_a) == 0 or len(boxes_b) == 0:
        e = np.empty(0, np.intp)
        return e, e, np.empty(0)
    iou = iou_matrix(boxes_a, boxes_b)
    ra, rb = linear_sum_assignment(np.where(iou >= min_iou, iou, 0.0), maximize=True)
    keep = iou[ra, rb] >= min_iou
    return ra[keep].astype(np.intp), rb[keep].astype(np.intp), iou[ra[keep], rb[keep]]


def match_batch(
    a: FruitArrays, a_offsets: IntArray, b: FruitArrays, b_offsets: IntArray, min_iou: float
) -> Matching:
    """Match per image; image ``i`` holds A's fruits ``a_offsets[i]:a_offsets[i+1]`` (same for B).

    OKS takes A as the reference (its labelled keypoints and box area), as pycocotools
    takes the ground truth.
    """
    n_img = len(a_offsets) - 1
    if len(b_offsets) - 1 != n_img:
        raise ValueError("A and B must cover the same images")
    pa, pb, pim, piou, poks = [], [], [], [], []
    for i in range(n_img):  # one small assignment problem per image
        a0, a1, b0, b1 = a_offsets[i], a_offsets[i + 1], b_offsets[i], b_offsets[i + 1]
        ra, rb, iou = match_image(a.boxes[a0:a1], b.boxes[b0:b1], min_iou)
        if ra.size == 0:
            continue
        ga, gb = ra + a0, rb + b0
        oks = oks_matrix(a.kps[ga], a.vis[ga], a.area[ga], b.kps[gb], REVIEW_SIGMAS)
        pa.append(ga)
        pb.append(gb)
        pim.append(np.full(ga.size, i, np.intp))
        piou.append(iou)
        poks.append(np.diagonal(oks))

    def cat(parts: list[np.ndarray], dtype: type) -> np.ndarray:
        return np.concatenate(parts).astype(dtype) if parts else np.empty(0, dtype)

    ia, ib = cat(pa, np.intp), cat(pb, np.intp)
    img_a = np.repeat(np.arange(n_img), np.diff(a_offsets))
    img_b = np.repeat(np.arange(n_img), np.diff(b_offsets))
    a_left = np.ones(len(a), bool)
    a_left[ia] = False
    b_left = np.ones(len(b), bool)
    b_left[ib] = False
    a_only, b_only = np.flatnonzero(a_left), np.flatnonzero(b_left)
    return Matching(
        a=ia,
        b=ib,
        image=cat(pim, np.intp),
        iou=cat(piou, np.float64),
        oks=cat(poks, np.float64),
        a_only=a_only,
        a_only_image=img_a[a_only],
        b_only=b_only,
        b_only_image=img_b[b_only],
    )
