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


# --- Detection metrics: P, R, mAP50, mAP50-95 for boxes (IoU) and keypoints (OKS) -------------
#
# The matching and averaging replicate pycocotools' COCOeval (evaluateImg + accumulate +
# summarize) for area range "all": per image and category, detections sorted by score and
# cut to ``max_dets``; greedy matching at each threshold to the best unmatched ground truth;
# ignored ground truths (keypoints: those with no labelled keypoint) absorb a detection
# without counting; precision made monotone and sampled at 101 recall points; mean over
# the categories that have ground truth. pycocotools' defaults are max_dets 100 for boxes
# and 20 for keypoints. P and R are Ultralytics-style: at threshold 0.5, at the score
# threshold that maximises the class-mean F1.

from dataclasses import dataclass, field  # noqa: E402

#: COCO's thresholds 0.50:0.05:0.95.
THRESHOLDS: F64 = np.linspace(0.5, 0.95, 10)
RECALL_POINTS: F64 = np.linspace(0.0, 1.0, 101)


@dataclass
class ImageTruth:
    """One image's ground truth as arrays (N fruits, K keypoints)."""

    boxes: F64  #: N×4 x1 y1 x2 y2
    classes: NDArray[np.int64]  #: N category ids (0 front, 1 back)
    kps: F64 | None = None  #: N×K×2
    kp_vis: NDArray[np.int64] | None = None  #: N×K, > 0 labelled
    area: F64 | None = None  #: N, defaults to the box area
    #: N, True for fruits that may absorb a detection but never count (like pycocotools'
    #: keypoint-less ground truth); None: none ignored.
    ignore: NDArray[np.bool_] | None = None


@dataclass
class ImageDetections:
    boxes: F64  #: M×4
    scores: F64  #: M
    classes: NDArray[np.int64]  #: M
    kps: F64 | None = None  #: M×K×2


@dataclass
class MapResult:
    """AP per threshold and summary figures; ``precision`` is T×R×C as pycocotools' (−1: no gt)."""

    kind: str
    thresholds: F64
    ap: F64  #: T, mean over categories
    map50: float
    map75: float
    map50_95: float
    precision: float  #: Ultralytics-style P at threshold 0.5
    recall: float
    score_threshold: float  #: the score at which P and R were taken
    max_recall: float  #: pycocotools' recall at 0.5 (all detections)
    per_class_ap50: dict[int, float] = field(default_factory=dict)
    sigmas: list[float] | None = None
    max_dets: int = 100

    def summary(self) -> dict[str, object]:
        out: dict[str, object] = {
            "P": self.precision,
            "R": self.recall,
            "mAP50": self.map50,
            "mAP75": self.map75,
            "mAP50-95": self.map50_95,
            "score_threshold_for_PR": self.score_threshold,
            "max_recall50": self.max_recall,
            "max_dets": self.max_dets,
        }
        if self.sigmas is not None:
            out["sigmas"] = self.sigmas
        return out


def _oks_no_keypoints(gt_boxes: F64, gt_area: F64, pred_kps: F64, sigmas: F64) -> F64:
    """pycocotools' OKS for a ground truth without labelled keypoints (N×M).

    Distances are measured to a box twice the ground truth's size; such ground truths are
    ignored anyway, but the value decides which ignored one absorbs a detection.
    """
    k2 = (2 * sigmas) ** 2
    x, y = gt_boxes[:, 0], gt_boxes[:, 1]
    w, h = gt_boxes[:, 2] - x, gt_boxes[:, 3] - y
    x0, x1, y0, y1 = x - w, x + 2 * w, y - h, y + 2 * h
    px, py = pred_kps[None, :, :, 0], pred_kps[None, :, :, 1]  # 1×M×K
    dx = np.maximum(0, x0[:, None, None] - px) + np.maximum(0, px - x1[:, None, None])
    dy = np.maximum(0, y0[:, None, None] - py) + np.maximum(0, py - y1[:, None, None])
    e = (dx**2 + dy**2) / k2[None, None] / (gt_area[:, None, None] + np.spacing(1)) / 2
    return np.exp(-e).mean(-1)


def _similarity(gt: ImageTruth, gsel: NDArray[np.int64], dt: ImageDetections, dsel: NDArray[np.int64], kind: str, sigmas: F64 | None) -> F64:
    """Detections × ground truths (pycocotools' ``ious`` layout)."""
    if kind == "box":
        return iou_matrix(dt.boxes[dsel], gt.boxes[gsel])
    assert gt.kps is not None and gt.kp_vis is not None and dt.kps is not None and sigmas is not None
    area = _area(gt)[gsel]
    vis = gt.kp_vis[gsel]
    o = oks_matrix(gt.kps[gsel], vis, area, dt.kps[dsel], sigmas)
    none = (vis > 0).sum(-1) == 0
    if none.any():
        o[none] = _oks_no_keypoints(gt.boxes[gsel][none], area[none], dt.kps[dsel], sigmas)
    return o.T


def _area(gt: ImageTruth) -> F64:
    if gt.area is not None:
        return np.asarray(gt.area, np.float64)
    b = gt.boxes
    return (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])


def _match_image(sim: F64, gt_ignore: NDArray[np.bool_], thresholds: F64) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """pycocotools' evaluateImg greedy matching. ``sim`` D×G with dets sorted by score and
    gts sorted non-ignored first. Returns matched (T×D) and ignored (T×D)."""
    t_count, d_count, g_count = len(thresholds), sim.shape[0], sim.shape[1]
    matched = np.zeros((t_count, d_count), bool)
    ignored = np.zeros((t_count, d_count), bool)
    if d_count == 0 or g_count == 0:
        return matched, ignored
    idx = np.arange(g_count)
    for ti, thr in enumerate(thresholds):
        thr = min(thr, 1 - 1e-10)
        gt_taken = np.zeros(g_count, bool)
        for d in range(d_count):
            ok = ~gt_taken & (sim[d] >= thr)
            if not ok.any():
                continue
            for pool in (ok & ~gt_ignore, ok & gt_ignore):  # non-ignored first, as pycocotools
                if pool.any():
                    best = sim[d][pool].max()
                    m = idx[pool & (sim[d] == best)][-1]  # ties: the last, as pycocotools
                    break
            gt_taken[m] = True
            matched[ti, d] = True
            ignored[ti, d] = gt_ignore[m]
    return matched, ignored


def evaluate_map(
    truths: list[ImageTruth],
    detections: list[ImageDetections],
    kind: str = "box",
    *,
    sigmas: ArrayLike | None = None,
    max_dets: int | None = None,
    class_agnostic: bool = False,
    thresholds: F64 = THRESHOLDS,
) -> MapResult:
    """COCO mAP (``kind`` "box" on IoU or "kps" on OKS) over images paired by position."""
    if len(truths) != len(detections):
        raise ValueError(f"{len(truths)} ground-truth images but {len(detections)} detection images")
    if kind not in ("box", "kps"):
        raise ValueError(f"kind = {kind!r} must be 'box' or 'kps'")
    sig = None if sigmas is None else np.asarray(sigmas, np.float64)
    if kind == "kps" and sig is None:
        raise ValueError("keypoint mAP needs sigmas")
    max_dets = max_dets if max_dets is not None else (100 if kind == "box" else 20)
    t_count = len(thresholds)
    cls_of = (lambda c: np.zeros_like(np.asarray(c, np.int64))) if class_agnostic else (lambda c: np.asarray(c, np.int64))
    categories = sorted({int(c) for g in truths for c in cls_of(g.classes)} | {int(c) for d in detections for c in cls_of(d.classes)})
    per_cat: dict[int, dict[str, list]] = {c: {"scores": [], "matched": [], "ignored": [], "npig": [0]} for c in categories}
    for gt, dt in zip(truths, detections):
        gcls, dcls = cls_of(gt.classes), cls_of(dt.classes)
        if kind == "kps":
            assert gt.kp_vis is not None
            gt_ign_all = (np.asarray(gt.kp_vis) > 0).sum(-1) == 0
        else:
            gt_ign_all = np.zeros(len(gcls), bool)
        if gt.ignore is not None:
            gt_ign_all = gt_ign_all | np.asarray(gt.ignore, bool)
        for c in categories:
            gsel = np.flatnonzero(gcls == c)
            gsel = gsel[np.argsort(gt_ign_all[gsel], kind="mergesort")]
            dsel = np.flatnonzero(dcls == c)
            dsel = dsel[np.argsort(-np.asarray(dt.scores)[dsel], kind="mergesort")][:max_dets]
            gign = gt_ign_all[gsel]
            rec = per_cat[c]
            rec["npig"][0] += int((~gign).sum())
            if len(dsel) == 0:
                continue
            sim = _similarity(gt, gsel, dt, dsel, kind, sig) if len(gsel) else np.zeros((len(dsel), 0))
            matched, ignored = _match_image(sim, gign, thresholds)
            rec["scores"].append(np.asarray(dt.scores, np.float64)[dsel])
            rec["matched"].append(matched)
            rec["ignored"].append(ignored)
    precision = -np.ones((t_count, len(RECALL_POINTS), len(categories)))
    recall_at = -np.ones((t_count, len(categories)))
    curves: dict[int, tuple[F64, F64, F64, int]] = {}
    for ci, c in enumerate(categories):
        rec = per_cat[c]
        npig = rec["npig"][0]
        if npig == 0:
            continue
        if rec["scores"]:
            scores = np.concatenate(rec["scores"])
            order = np.argsort(-scores, kind="mergesort")
            matched = np.concatenate(rec["matched"], axis=1)[:, order]
            ignored = np.concatenate(rec["ignored"], axis=1)[:, order]
            scores = scores[order]
        else:
            scores, matched, ignored = np.zeros(0), np.zeros((t_count, 0), bool), np.zeros((t_count, 0), bool)
        tps = np.cumsum(matched & ~ignored, axis=1).astype(np.float64)
        fps = np.cumsum(~matched & ~ignored, axis=1).astype(np.float64)
        for ti in range(t_count):
            tp, fp = tps[ti], fps[ti]
            rc = tp / npig
            pr = tp / (fp + tp + np.spacing(1))
            recall_at[ti, ci] = rc[-1] if len(tp) else 0.0
            pr = np.maximum.accumulate(pr[::-1])[::-1] if len(pr) else pr
            q = np.zeros(len(RECALL_POINTS))
            inds = np.searchsorted(rc, RECALL_POINTS, side="left")
            valid = inds < len(pr)
            q[valid] = pr[inds[valid]]
            precision[ti, :, ci] = q
        keep0 = ~ignored[0]
        curves[c] = (scores[keep0], matched[0][keep0].astype(np.float64), scores, npig)
    ap = np.array([precision[ti][precision[ti] > -1].mean() if (precision[ti] > -1).any() else -1.0 for ti in range(t_count)])
    valid = precision > -1
    map50_95 = float(precision[valid].mean()) if valid.any() else -1.0
    i50 = int(np.argmin(np.abs(thresholds - 0.5)))
    i75 = int(np.argmin(np.abs(thresholds - 0.75)))
    p, r, thr = _pr_at_best_f1(curves)
    per_class = {c: float(precision[i50, :, ci].mean()) for ci, c in enumerate(categories) if precision[i50, 0, ci] > -1}
    rec50 = recall_at[i50][recall_at[i50] > -1]
    return MapResult(
        kind=kind,
        thresholds=thresholds,
        ap=ap,
        map50=float(ap[i50]),
        map75=float(ap[i75]),
        map50_95=map50_95,
        precision=p,
        recall=r,
        score_threshold=thr,
        max_recall=float(rec50.mean()) if rec50.size else -1.0,
        per_class_ap50=per_class,
        sigmas=None if sig is None else [float(s) for s in sig],
        max_dets=max_dets,
    )


def _pr_at_best_f1(curves: dict[int, tuple[F64, F64, F64, int]]) -> tuple[float, float, float]:
    """Class-mean P and R at the score threshold (1000-point grid) of best class-mean F1."""
    if not curves:
        return 0.0, 0.0, 0.0
    grid = np.linspace(0, 1, 1001)
    ps, rs = [], []
    for scores, tp, _, npig in curves.values():
        # Detections with score ≥ g, for every grid point g.
        n_at = (scores[None, :] >= grid[:, None]).sum(1)
        tp_at = ((scores[None, :] >= grid[:, None]) * tp[None, :]).sum(1)
        ps.append(np.where(n_at > 0, tp_at / np.maximum(n_at, 1), 1.0))
        rs.append(tp_at / npig)
    p, r = np.mean(ps, axis=0), np.mean(rs, axis=0)
    f1 = 2 * p * r / np.maximum(p + r, 1e-16)
    i = int(np.argmax(f1))
    return float(p[i]), float(r[i]), float(grid[i])


# --- Angle errors -------------------------------------------------------------------------


def angle_error_deg(a: ArrayLike, b: ArrayLike, period: float = 360.0) -> F64:
    """|a − b| on a circle of ``period`` degrees (180 for line inclinations such as roll)."""
    d = np.mod(np.asarray(a, np.float64) - np.asarray(b, np.float64) + period / 2, period) - period / 2
    return np.abs(d)


def error_summary(errors: ArrayLike) -> dict[str, float | int]:
    """Mean, median, p95, max of absolute errors (NaN-free input; count 0 gives NaN)."""
    e = np.asarray(errors, np.float64)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {"count": 0, "mean": float("nan"), "median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {
        "count": int(e.size),
        "mean": float(e.mean()),
        "median": float(np.median(e)),
        "p95": float(np.percentile(e, 95)),
        "max": float(e.max()),
    }
