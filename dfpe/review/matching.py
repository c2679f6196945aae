"""Which fruit of annotator A is which fruit of annotator B (Hungarian on IoU).

Over a whole project most images are easy: every fruit overlaps at most one fruit of the
other annotator above the minimum IoU, so the assignment is forced. Those are matched in
one vectorised pass; only images with competing overlaps go through
``scipy.optimize.linear_sum_assignment``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from dfpe.metrics import TIGHT_SIGMA, iou_matrix, oks_matrix

from .arrays import FruitArrays

IntArray = NDArray[np.intp]
#: OKS constant used for agreement (declared in every report): COCO's σ for eyes.
REVIEW_SIGMAS = np.array([TIGHT_SIGMA, TIGHT_SIGMA])
#: Pairs per oks_matrix call when scoring matched pairs (its diagonal is what we keep).
_OKS_CHUNK = 32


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
    from scipy.optimize import linear_sum_assignment  # only contested images need it (a slow import)

    iou = iou_matrix(boxes_a, boxes_b)
    ra, rb = linear_sum_assignment(np.where(iou >= min_iou, iou, 0.0), maximize=True)
    keep = iou[ra, rb] >= min_iou
    return ra[keep].astype(np.intp), rb[keep].astype(np.intp), iou[ra[keep], rb[keep]]


def pair_oks(a: FruitArrays, b: FruitArrays, ia: IntArray, ib: IntArray) -> NDArray[np.float64]:
    """OKS of given pairs, A as the reference (its labelled keypoints and box area), as
    pycocotools takes the ground truth: the diagonal of ``oks_matrix`` on chunks of pairs."""
    out = np.empty(ia.size)
    area = a.area[ia]
    for s in range(0, ia.size, _OKS_CHUNK):
        e = min(s + _OKS_CHUNK, ia.size)
        ga, gb = ia[s:e], ib[s:e]
        out[s:e] = np.diagonal(oks_matrix(a.kps[ga], a.vis[ga], area[s:e], b.kps[gb], REVIEW_SIGMAS))
    return out


def _candidates(a: FruitArrays, a_offsets: IntArray, b: FruitArrays, b_offsets: IntArray) -> tuple[IntArray, IntArray, IntArray]:
    """Every (A fruit, B fruit) pair within the same image: global indices and the image."""
    na, nb = np.diff(a_offsets), np.diff(b_offsets)
    per = na * nb
    img = np.repeat(np.arange(per.size), per)
    k = np.arange(per.sum()) - np.repeat(np.cumsum(per) - per, per)  # rank within the image
    nb_img = nb[img]
    return a_offsets[img] + k // np.maximum(nb_img, 1), b_offsets[img] + k % np.maximum(nb_img, 1), img


def match_batch(
    a: FruitArrays, a_offsets: IntArray, b: FruitArrays, b_offsets: IntArray, min_iou: float
) -> Matching:
    """Match per image; image ``i`` holds A's fruits ``a_offsets[i]:a_offsets[i+1]`` (same for B)."""
    a_offsets = np.asarray(a_offsets, np.intp)
    b_offsets = np.asarray(b_offsets, np.intp)
    n_img = len(a_offsets) - 1
    if len(b_offsets) - 1 != n_img:
        raise ValueError("A and B must cover the same images")
    ca, cb, cimg = _candidates(a, a_offsets, b, b_offsets)
    # IoU of each candidate pair (the same formula as iou_matrix, on pairs instead of a grid)
    ba, bb = a.boxes[ca], b.boxes[cb]
    ix = np.clip(np.minimum(ba[:, 2], bb[:, 2]) - np.maximum(ba[:, 0], bb[:, 0]), 0, None)
    iy = np.clip(np.minimum(ba[:, 3], bb[:, 3]) - np.maximum(ba[:, 1], bb[:, 1]), 0, None)
    inter = ix * iy
    union = a.area[ca] + b.area[cb] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        ciou = np.where(union > 0, inter / union, 0.0)
    ok = ciou >= min_iou
    # forced images: every fruit has at most one candidate above the minimum IoU
    deg_a = np.bincount(ca[ok], minlength=len(a))
    deg_b = np.bincount(cb[ok], minlength=len(b))
    contested = np.zeros(n_img, bool)
    contested[cimg[ok & ((deg_a[ca] > 1) | (deg_b[cb] > 1))]] = True
    easy = ok & ~contested[cimg]
    pa, pb, pim, piou = [ca[easy]], [cb[easy]], [cimg[easy]], [ciou[easy]]
    for i in np.flatnonzero(contested):  # competing overlaps: the real assignment problem
        a0, a1, b0, b1 = a_offsets[i], a_offsets[i + 1], b_offsets[i], b_offsets[i + 1]
        ra, rb, iou = match_image(a.boxes[a0:a1], b.boxes[b0:b1], min_iou)
        pa.append(ra + a0)
        pb.append(rb + b0)
        pim.append(np.full(ra.size, i, np.intp))
        piou.append(iou)
    ia, ib = np.concatenate(pa).astype(np.intp), np.concatenate(pb).astype(np.intp)
    image, iou = np.concatenate(pim).astype(np.intp), np.concatenate(piou)
    order = np.lexsort((ia, image))  # by image, then A's fruit order
    ia, ib, image, iou = ia[order], ib[order], image[order], iou[order]

    img_a = np.repeat(np.arange(n_img), np.diff(a_offsets))
    img_b = np.repeat(np.arange(n_img), np.diff(b_offsets))
    a_left = np.ones(len(a), bool)
    a_left[ia] = False
    b_left = np.ones(len(b), bool)
    b_left[ib] = False
    a_only, b_only = np.flatnonzero(a_left), np.flatnonzero(b_left)
    return Matching(
        a=ia, b=ib, image=image, iou=iou, oks=pair_oks(a, b, ia, ib),
        a_only=a_only, a_only_image=img_a[a_only], b_only=b_only, b_only_image=img_b[b_only],
    )
