"""What the LabelMe reader (:mod:`dfpe.formats.labelme`) and its YOLO fast path
(:mod:`dfpe.formats.labelme_yolo`) share: the convention's names, the hostile-input bounds,
imagePath containment and the words for the keypoint assignment's choices. No numpy, no
pydantic: ``dfpe convert`` loads only this on a folder the fast path answers for.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

FRUIT_LABEL = "dragon_fruit"
#: The rectangle labels that carry the orientation, and whether each is the front
#: (:data:`dfpe.formats.labelme.ORIENTATION_LABELS` with the enum; a test pins them equal).
ORIENTATION_FRONT = {"fruit_front": True, "fruit_back": False}
KEYPOINT_LABELS = ("stem", "navel")

#: Refuse JSON files bigger than this (an embedded 20 MP JPEG is ~13 MB of base64).
MAX_JSON_BYTES = 50 * 1024 * 1024
MAX_SHAPES = 100_000
#: Largest coordinate or image side accepted (pixels); far beyond any camera.
MAX_COORD = 1e6
MAX_PATH_CHARS = 4096


def _within(p: str, roots: Sequence[str]) -> str | None:
    """The deepest root that contains ``p`` (all resolved, absolute strings), or None."""
    best = None
    for r in roots:
        if p == r or p.startswith(r if r.endswith(os.sep) else r + os.sep):
            if best is None or len(r) > len(best):
                best = r
    return best


def _realpath(p: str, cache: dict[str, str] | None) -> str:
    """os.path.realpath, with the folder part memoised in ``cache`` (one conversion's worth:
    thousands of images share a folder, and realpath lstat()s every component)."""
    if cache is None:
        return os.path.realpath(p)
    head, name = os.path.split(p)
    real_head = cache.get(head)
    if real_head is None:
        real_head = cache[head] = os.path.realpath(head)
    joined = os.path.join(real_head, name)
    if name in ("", ".", "..") or os.path.islink(joined):
        return os.path.realpath(joined)
    return joined


def _fmt(x: float, y: float) -> str:
    return f"({x:.6g}, {y:.6g})"


def assignment_warnings(result: Any, kps: dict[str, list[tuple[float, float, bool, int]]], box_shape: list[int],
                        path: Path | str, warnings: list[str]) -> None:
    """The words for every choice the keypoint assignment made (points outside every box
    are :mod:`dfpe.formats.labelme`'s business)."""
    for kind, p, reason, cand, got in result.notes:
        x, y, _, k = kps[kind][p]
        pt = f"shapes[{k}] {kind} at {_fmt(x, y)}"
        cands = ", ".join(f"shapes[{box_shape[b]}]" for b in cand)
        if reason == "outside":
            continue
        elif reason == "unassigned":
            warnings.append(f"{path}: {pt} not used: every box containing it ({cands}) already has a {kind}")
        else:
            warnings.append(f"{path}: {pt} lies in {len(cand)} boxes ({cands}); assigned to shapes[{box_shape[got]}]")
    for cluster, margin in result.close_calls:
        names = ", ".join(f"shapes[{box_shape[b]}]" for b in cluster)
        warnings.append(f"{path}: keypoint assignment among overlapping boxes {names} is a close call "
                        f"(next best differs by {margin:.3f}); check it")
    for cluster in result.approximate:
        names = ", ".join(f"shapes[{box_shape[b]}]" for b in cluster)
        warnings.append(f"{path}: {len(cluster)} overlapping boxes ({names}); assignment solved approximately")
