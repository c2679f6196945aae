"""A model's doubt about unlabelled images and its disagreement with labelled ones.

*Uncertainty first* (active learning by least confidence): the next image to label is the one
the model is least sure of, so each label teaches it the most. An image's doubt is its most
doubtful fruit's: a fruit confidence near 0.5 (is it a fruit at all?), an unsure front/back
or an unsure keypoint on a fruit it does believe in, or no confident fruit at all.

*Label QC* (label-error detection, as SLEAP 1.6 added it): on labelled images, where a
confident model and the saved labels disagree most — a confident fruit nobody labelled, a
labelled fruit the model does not see, a front/back the model is sure is the other way, a
keypoint far from where the model is sure it is.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .decode import Detections

if TYPE_CHECKING:
    from dfpe.schema import Fruit
    from dfpe.store import Project


#: Detections below this confidence are noise, not candidate fruits.
CANDIDATE = 0.05
#: The model "believes" a fruit above this confidence (its orientation and keypoints count).
BELIEVED = 0.3
#: QC trusts the model only where it is at least this confident.
QC_CONFIDENT = 0.6
#: A keypoint this far from the model's (fraction of the box diagonal) is "far off".
QC_KP_FAR = 0.1


def _margin(p: NDArray[np.float64]) -> NDArray[np.float64]:
    """1 at p = 0.5, 0 at p = 0 or 1: how undecided a probability is."""
    return 1.0 - np.abs(2.0 * np.asarray(p, np.float64) - 1.0)


def image_doubt(det: Detections) -> tuple[float, dict[str, Any]]:
    """(doubt in [0, 1], why) for one image's detections."""
    s = det.scores
    cand = s >= CANDIDATE
    best = float(s.max()) if len(s) else 0.0
    parts = {"no_confident_fruit": 1.0 - best if best < BELIEVED else 0.0}
    if cand.any():
        box = _margin(s[cand])
        believed = s[cand] >= BELIEVED
        orient = np.where(believed, s[cand] * _margin(det.p_back[cand]), 0.0)
        kp = np.where(believed, s[cand] * (1.0 - det.kp_confidence[cand].min(axis=1)), 0.0)
        parts.update(box=float(box.max()), orientation=float(orient.max()), keypoint=float(kp.max()))
    reason = max(parts, key=parts.get)  # type: ignore[arg-type]
    return float(max(parts.values())), {"reason": reason, "best_confidence": best, **parts}


def label_disagreement(labels: Sequence[Fruit], det: Detections) -> tuple[float, dict[str, Any]]:
    """(disagreement ≥ 0, the disagreements) between saved fruits and a model's detections."""
    from .data import arrays_from_fruits
    from .evaluate import match

    boxes, kps, _state, back = arrays_from_fruits(list(labels))
    sure = det.select(det.scores >= QC_CONFIDENT)
    seen = det.select(det.scores >= BELIEVED)
    found: list[dict[str, Any]] = []
    gi, di = match(boxes, sure.boxes, 0.5)
    if len(gi):
        diag = np.hypot(boxes[gi, 2] - boxes[gi, 0], boxes[gi, 3] - boxes[gi, 1])
        p = sure.p_back[di]
        swapped = (back[gi] != (p >= 0.5)) & (_margin(p) < 0.4)
        for g, d, pr in zip(gi[swapped], di[swapped], p[swapped]):
            found.append({"kind": "front_back", "fruit": int(g), "weight": float(sure.scores[d] * (1 - _margin(pr)))})
        dist = np.linalg.norm(kps[gi] - sure.kps[di], axis=-1) / diag[:, None]  # N×2 (stem, navel)
        conf = sure.kp_confidence[di]
        far = (dist > QC_KP_FAR) & (conf >= 0.5) & np.isfinite(dist)
        for j, k in zip(*np.nonzero(far)):
            found.append({"kind": "keypoint", "fruit": int(gi[j]), "which": ("stem", "navel")[k],
                          "off": float(dist[j, k]), "weight": float(sure.scores[di[j]] * conf[j, k])})
    un_d = np.setdiff1d(np.arange(len(sure)), di)
    for d in un_d:
        found.append({"kind": "missed_fruit", "box": [round(float(v), 1) for v in sure.boxes[d]], "weight": float(sure.scores[d])})
    gi2, _ = match(boxes, seen.boxes, 0.3)
    for g in np.setdiff1d(np.arange(len(boxes)), gi2):
        found.append({"kind": "unseen_label", "fruit": int(g), "weight": 0.5})
    found.sort(key=lambda f: -f["weight"])
    return float(sum(f["weight"] for f in found)), {"disagreements": found[:20]}


def score_project(
    project: Project,
    model_name: str,
    predict: Callable[[list[NDArray[np.uint8]]], list[Detections]],
    *,
    batch: int = 4,
    which: str = "consensus",
    images: Sequence[Any] | None = None,
    on_progress: Callable[[int, int], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> dict[str, int]:
    """One pass of a model (``predict``: a batch of RGB images → detections) over the project:
    doubt for each unlabelled image, disagreement for each labelled one (its ``which``
    annotation), stored under ``model_name`` (that model's earlier scores replaced). Returns
    how many images got each. ``images`` (ImageRows) limits the pass; the scores of other
    images are then kept."""
    from dfpe.errors import DfpeError

    labelled = {it.image_id: it.fruits for it in project.export_items(which=which)}
    rows, offset = list(images or []), 0
    while images is None and (page := project.page("all", offset=offset, limit=1000)):
        rows += page
        offset += len(page)
    pending: dict[str, list[tuple[int, float, dict[str, Any]]]] = {"uncertainty": [], "qc": []}
    counts = {"uncertainty": 0, "qc": 0, "failed": 0}
    first = {"uncertainty": images is None, "qc": images is None}

    def flush() -> None:
        for kind, items in pending.items():
            if items:
                project.put_image_scores(kind, model_name, items, clear=first[kind])
                first[kind] = False
                items.clear()

    from dfpe.imageio import read_image

    done = 0
    for lo in range(0, len(rows), batch):
        chunk = []
        for row in rows[lo: lo + batch]:
            try:
                chunk.append((row, read_image(row.abs_path)))
            except DfpeError:  # an unreadable image gets no score; the pass goes on
                counts["failed"] += 1
        for (row, _), det in zip(chunk, predict([im for _, im in chunk])):
            if row.id in labelled:
                score, detail = label_disagreement(labelled[row.id], det)
                pending["qc"].append((row.id, score, detail))
                counts["qc"] += 1
            else:
                score, detail = image_doubt(det)
                pending["uncertainty"].append((row.id, score, detail))
                counts["uncertainty"] += 1
        done = min(lo + batch, len(rows))
        if on_progress is not None:
            on_progress(done, len(rows))
        if len(pending["uncertainty"]) + len(pending["qc"]) >= 64:
            flush()
        if stop is not None and stop():
            break
    flush()
    return counts
