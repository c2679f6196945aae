"""The one rule for a keypoint near the edge of its box (DESIGN §4 step 1, §5).

The paper's box is tight around the fruit and its stem and navel lie on the fruit, so on the
box's edge at worst; a point a hair outside is a slip of the hand or of rounding, one well
outside is a wrong label. So every route — LabelMe, COCO and YOLO readers, ``dfpe
convert``, ``dfpe import``, the store's exports, the pose geometry and through it the app's
⚠ status — uses this one rule:

* a keypoint within ``tolerance_px`` of its box (outside the box by at most
  max(``MIN_PX``, ``FRACTION`` × the box diagonal), per axis) is the fruit's own: it is
  kept as labelled, assigned to that box, and clamped onto the box edge where it is
  exported to YOLO (and before the pose maths, so every route gives the same pose). In
  LabelMe's flat shapes a point that some box contains goes to such a box; only a point
  that no box contains looks at the tolerance bands;
* beyond it the fruit is ``keypoint_outside_box``: readers refuse the file (naming file,
  fruit and keypoint; ``--skip-invalid`` skips it instead), exports skip the image, the
  pose says ``keypoint_outside_box`` and the app shows it while the point is dragged.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dfpe.schema import Box, Fruit, Keypoint

#: Fraction of the box diagonal a keypoint may lie outside its box (2 %: 4 px on a 200-px fruit).
FRACTION = 0.02
#: …but never less than this many pixels (label rounding on a small fruit).
MIN_PX = 2.0


def tolerance_px(boxes: ArrayLike) -> NDArray[np.float64]:
    """Per box (B×4, x1 y1 x2 y2): how far outside it, in pixels, a keypoint is still its own."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    with np.errstate(all="ignore"):
        diag = np.hypot(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1])
    return np.maximum(MIN_PX, FRACTION * np.nan_to_num(diag, nan=0.0, posinf=0.0))


def overshoot_px(points: ArrayLike, boxes: ArrayLike) -> NDArray[np.float64]:
    """P×B: how far point p lies outside box b along the worse axis (0 inside)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    x, y = p[:, 0:1], p[:, 1:2]
    dx = np.maximum(b[None, :, 0] - x, x - b[None, :, 2])
    dy = np.maximum(b[None, :, 1] - y, y - b[None, :, 3])
    return np.maximum(np.maximum(dx, dy), 0.0)


def box_tolerance(box: Box) -> float:
    """:func:`tolerance_px` of one box (plain Python: it runs per fruit on every export)."""
    return max(MIN_PX, FRACTION * math.hypot(box.x2 - box.x1, box.y2 - box.y1))


def keeps(box: Box, kp: Keypoint) -> bool:
    """Does the rule give ``kp`` to ``box``?"""
    tol = box_tolerance(box)
    return box.x1 - tol <= kp.x <= box.x2 + tol and box.y1 - tol <= kp.y <= box.y2 + tol


def clamp(points: ArrayLike, boxes: ArrayLike) -> NDArray[np.float64]:
    """Points (N×2, or N×K×2: K per box) clamped onto their own box (N×4): what YOLO gets
    for a point kept just outside the edge."""
    p = np.asarray(points, dtype=np.float64)
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, *([1] * (p.ndim - 2)), 4)
    out = np.empty_like(p)
    out[..., 0] = np.clip(p[..., 0], b[..., 0], b[..., 2])
    out[..., 1] = np.clip(p[..., 1], b[..., 1], b[..., 3])
    return out


def clamp_xy(x: float, y: float, box: Box) -> tuple[float, float]:
    """One point onto ``box``: :func:`clamp` in plain Python, for per-fruit loops."""
    return min(max(x, box.x1), box.x2), min(max(y, box.y1), box.y2)


def describe(name: str, kp: Keypoint, box: Box) -> str:
    """'navel (x, y) lies 7.3 px outside its box (…); at most 4.1 px is allowed (…)'."""
    over = float(overshoot_px([(kp.x, kp.y)], [box.as_tuple()])[0, 0])
    return (f"{name} ({kp.x:.6g}, {kp.y:.6g}) lies {over:.3g} px outside its box ({box.x1:.6g}, {box.y1:.6g}, "
            f"{box.x2:.6g}, {box.y2:.6g}); at most {box_tolerance(box):.3g} px is allowed "
            f"({FRACTION:.0%} of the box diagonal, at least {MIN_PX:g} px)")


def fruit_problem(fruit: Fruit) -> str | None:
    """Why the rule refuses ``fruit`` (its first keypoint beyond the tolerance), or None."""
    for name in ("stem", "navel"):
        kp: Keypoint | None = getattr(fruit, name)
        if kp is not None and not keeps(fruit.box, kp):
            return describe(name, kp, fruit.box)
    return None


def fruits_problem(fruits: Sequence[Fruit]) -> str | None:
    """'fruit #2: navel … lies … outside its box …' for the first refused fruit, or None."""
    for i, f in enumerate(fruits):
        why = fruit_problem(f)
        if why is not None:
            return f"fruit #{i + 1}: {why}"
    return None


__all__ = ["FRACTION", "MIN_PX", "tolerance_px", "overshoot_px", "box_tolerance", "keeps", "clamp", "clamp_xy", "describe",
           "fruit_problem", "fruits_problem"]
