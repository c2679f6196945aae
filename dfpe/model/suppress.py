"""One fruit, one box: drop a detection that lies mostly inside a more confident one, after
rescoring the small boxes on parts of a much bigger confident one.

NMS compares boxes by IoU, which is small between a whole fruit and a box on one of its
bracts or on a part of it (a bract's box is a few percent of the fruit's), so NMS keeps
both. The pyramid makes such boxes: a coarse level sees the whole fruit, a finer level
(whose band keeps only small boxes) sees a bract or a patch of skin as a small "fruit".
Containment, intersection / the less confident box's own area, is near 1 for those and
small for two fruits of which one is partly behind the other (the renderer never lets
one fruit's box cover more than 60 % of another's).

A fine level's bract box can score higher than the whole fruit's box from a coarse level
(a big fruit cut by the border scores 0.5–0.6, a bract 0.9): so a bigger box scoring at
least ``PART_MIN_SCORE`` outranks the boxes inside it whatever their scores. A bract on
the fruit's outline is only half inside it, and containment keeps it. So first a box at
most ``PART_AREA`` of a confident box's area, with at least ``PART_INSIDE`` of it inside
that box, has its score (and pose score) multiplied by 1 − that share: a bract wholly on
the fruit goes to 0, one half on it to half its score, and a small fruit really in front
of a big one keeps a rank (it is rescored, not dropped, so mAP still sees it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .decode import Detections

#: A box with at least this share of its area inside a box that outranks it (more
#: confident, or bigger and scoring ≥ ``PART_MIN_SCORE``) is dropped.
#: The constants here were chosen on the validation renders (seed 7: 100 orchard and 100
#: close-up renders at 640×640, never the held-out or bench seeds): false boxes per
#: close-up at conf 0.3 1.97 → 0.29 (0.7, the more confident box only) → 0.15 (with the
#: rescoring) → 0.11 (bigger confident boxes outrank too); on the orchard renders 0.65 →
#: 0.03 with box recall 1.000 and tight keypoint mAP50 0.877 → 0.878. 0.5 lost recall
#: (0.996), 0.6 sits at the renderer's own overlap limit (and lost close-up recall, 0.98).
CONTAINMENT = 0.7
#: Rescoring of parts: a box at most this share of a confident box's area …
PART_AREA = 0.1
#: … with at least this share of its own area inside it …
PART_INSIDE = 0.5
#: … where the big box scores at least this (the default confidence threshold).
PART_MIN_SCORE = 0.3


@dataclass(frozen=True)
class SuppressSettings:
    """How boxes inside boxes are treated at prediction (``None`` for a step: skipped)."""

    containment: float | None = CONTAINMENT
    #: A bigger box scoring at least this drops a box mostly inside it even if less confident.
    bigger_min_score: float | None = PART_MIN_SCORE
    part_area: float | None = PART_AREA
    part_inside: float = PART_INSIDE
    part_min_score: float = PART_MIN_SCORE

    def __post_init__(self) -> None:
        for name in ("containment", "part_area", "part_inside"):
            v = getattr(self, name)
            if v is not None and not 0.0 < v <= 1.0:
                raise ValueError(f"{name} = {v!r} must lie in (0, 1]")


def containment_matrix(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """N×M: the share of each box ``b[j]``'s area that lies inside box ``a[i]`` (a box of no
    area counts as inside where its centre is)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    ix = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    iy = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    cx, cy = (b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2
    centre_in = (a[:, None, 0] <= cx) & (cx <= a[:, None, 2]) & (a[:, None, 1] <= cy) & (cy <= a[:, None, 3])
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(area_b[None] > 0, ix * iy / area_b[None], centre_in.astype(np.float64))


def contained_keep(
    boxes: NDArray[np.float64], scores: NDArray[np.float64], threshold: float = CONTAINMENT,
    bigger_min_score: float | None = PART_MIN_SCORE,
) -> NDArray[np.int64]:
    """Indices (best first) of the boxes not mostly inside a box that outranks them.

    A box outranks another that is more confident, and also (``bigger_min_score``) a
    smaller one when it is bigger and scores at least this: the box that sees the whole
    fruit judges what lies inside it, even when a finer pyramid level scored a bract higher
    than a coarse level scored the fruit cut by the border. A confident small box inside a
    big box below ``bigger_min_score`` is kept, and so is the big box. Not greedy: a box is
    judged against every box that outranks it, dropped or not, so the result is one
    matrix; where two boxes would drop each other the more confident one stays."""
    order = np.argsort(-np.asarray(scores), kind="stable")
    if len(order) == 0:
        return order.astype(np.int64)
    b, s = np.asarray(boxes, np.float64)[order], np.asarray(scores, np.float64)[order]
    n = len(order)
    better = np.triu(np.ones((n, n), bool), 1)  # [i, j]: i ranks before j
    outranks = better.copy()
    if bigger_min_score is not None:
        area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        outranks |= (area[:, None] > area[None, :]) & (s[:, None] >= bigger_min_score)
    drops = (containment_matrix(b, b) >= threshold) & outranks
    np.fill_diagonal(drops, False)
    drops &= ~drops.T | better  # mutual: the better-ranked one stays
    return order[~drops.any(0)].astype(np.int64)


def suppress_contained(det: Detections, threshold: float = CONTAINMENT, bigger_min_score: float | None = PART_MIN_SCORE) -> Detections:
    """``det`` without the boxes mostly inside a box that outranks them (ordered best first)."""
    return det.select(contained_keep(det.boxes, det.scores, threshold, bigger_min_score))


def rescore_parts(
    det: Detections, area: float = PART_AREA, inside: float = PART_INSIDE, min_score: float = PART_MIN_SCORE
) -> Detections:
    """``det`` with each small box on a part of a much bigger confident box rescored by
    1 − the share of it inside that box (the module's docstring says why); re-sorted best first."""
    if len(det) == 0:
        return det
    b = det.boxes
    own = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    c = containment_matrix(b, b)  # [i, j]: share of j inside i
    part = (own[None, :] <= area * own[:, None]) & (det.scores[:, None] >= min_score) & (c >= inside)
    share = np.where(part, c, 0.0).max(0)
    if not share.any():
        return det
    out = Detections(**{k: v.copy() for k, v in det.__dict__.items()})
    out.scores = det.scores * (1.0 - share)
    out.pose_scores = det.pose_scores * (1.0 - share)
    return out.select(np.argsort(-out.scores, kind="stable"))


def apply(det: Detections, settings: SuppressSettings) -> Detections:
    """Both steps in order: rescore the parts, then drop the contained boxes."""
    if settings.part_area is not None:
        det = rescore_parts(det, settings.part_area, settings.part_inside, settings.part_min_score)
    if settings.containment is not None:
        det = suppress_contained(det, settings.containment, settings.bigger_min_score)
    return det
