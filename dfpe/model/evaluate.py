"""Evaluation: COCO mAP for boxes and keypoints, keypoint pixel errors, orientation, and —
where the data has ground-truth pose — roll and yaw errors binned by true yaw.

Categories are the two orientations (front, back), as in YOLO-pose with ``nc = 2``: a
fruit detected with the wrong orientation is a miss for mAP. OKS uses the box area as the
object area (COCO ``area`` = w·h) and is reported with two constants: YOLO-pose's default
for the pseudo four-keypoint layout (σ = 1/4; its two empty slots have v = 0 and do not
count, so this is the same OKS on stem and navel) and the tight σ = ``TIGHT_SIGMA``.
Per-fruit errors come from a one-to-one matching (Hungarian on IoU ≥ 0.5, orientation
ignored) of the detections above ``conf`` to the ground truth.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dfpe.geometry import OK, estimate_pose
from dfpe.metrics import (
    TIGHT_SIGMA,
    ImageDetections,
    ImageTruth,
    angle_error_deg,
    error_summary,
    evaluate_map,
    iou_matrix,
    yolo_default_sigmas,
)

from .data import Sample
from .decode import Detections

YAW_BINS = (0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.01)
DEFAULT_M = 1.4


def truths_of(samples: Sequence[Sample]) -> list[ImageTruth]:
    """COCO-style truth: ignored fruits (synth: > 50 % occluded) absorb a detection, never count."""
    out = []
    for s in samples:
        ign = np.asarray(s.extra.get("ignore_boxes", np.zeros((0, 4))), np.float64).reshape(-1, 4)
        boxes = np.concatenate([s.boxes.reshape(-1, 4), ign])
        kps = np.concatenate([s.kps.reshape(-1, 2, 2), np.zeros((len(ign), 2, 2))])
        vis = np.concatenate([s.kp_state.reshape(-1, 2), np.zeros((len(ign), 2), np.int64)])
        classes = np.concatenate([s.back.astype(np.int64), np.zeros(len(ign), np.int64)])
        kps = np.where(np.isfinite(kps), kps, 0.0)
        ignore = np.concatenate([np.zeros(len(s), bool), np.ones(len(ign), bool)])
        out.append(ImageTruth(boxes, classes, kps, vis, ignore=ignore))
    return out


def detections_of(dets: Sequence[Detections], pose: bool = False) -> list[ImageDetections]:
    """``pose``: ranked by the pose score (keypoint mAP), else by the fruit's score."""
    return [ImageDetections(d.boxes, d.pose_scores if pose else d.scores, d.back.astype(np.int64), d.kps) for d in dets]


def match(gt_boxes: NDArray[np.float64], det_boxes: NDArray[np.float64], min_iou: float = 0.5) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """One-to-one (Hungarian on IoU) pairs with IoU ≥ ``min_iou``: (gt indices, det indices)."""
    from scipy.optimize import linear_sum_assignment

    if len(gt_boxes) == 0 or len(det_boxes) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    iou = iou_matrix(gt_boxes, det_boxes)
    gi, di = linear_sum_assignment(-iou)
    ok = iou[gi, di] >= min_iou
    return gi[ok].astype(np.int64), di[ok].astype(np.int64)


def _pose(boxes, kps, back, m):  # noqa: ANN001, ANN202
    return estimate_pose(boxes, kps[:, 0], kps[:, 1], ~back, m)


def evaluate_detections(
    samples: Sequence[Sample],
    dets: Sequence[Detections],
    *,
    conf: float = 0.3,
    tight_sigma: float = TIGHT_SIGMA,
    m: float | None = None,
) -> dict[str, Any]:
    """The full report for detections ``dets[i]`` of image ``samples[i]``.

    ``m``: the axis ratio used for the pose of predictions and labels; None uses each
    fruit's true m where the data has it (isolating the detector's error), else 1.4.
    """
    truths = truths_of(samples)
    dts, pose_dts = detections_of(dets), detections_of(dets, pose=True)
    tight = np.full(2, tight_sigma)
    loose = yolo_default_sigmas(4)[:2]
    box = evaluate_map(truths, dts, "box")
    kp_tight = evaluate_map(truths, pose_dts, "kps", sigmas=tight)
    kp_loose = evaluate_map(truths, pose_dts, "kps", sigmas=loose)
    box_agnostic = evaluate_map(truths, dts, "box", class_agnostic=True)

    # Per-fruit errors on matched pairs.
    rows: dict[str, list[NDArray[np.float64]]] = {k: [] for k in ("orient_ok", "stem_err", "navel_err", "vis_ok", "iou", "body_iou")}
    pose_rows: dict[str, list[NDArray[np.float64]]] = {k: [] for k in ("roll", "yaw", "yaw_abs", "true_yaw", "status_ok", "label_roll", "label_yaw")}
    n_gt = n_det = n_matched = 0
    for s, d in zip(samples, dets):
        d = d.select(d.scores >= conf)
        n_gt += len(s)
        n_det += len(d)
        gi, di = match(s.boxes.reshape(-1, 4), d.boxes)
        n_matched += len(gi)
        if len(gi) == 0:
            continue
        gb, db = s.boxes[gi], d.boxes[di]
        diag = np.hypot(gb[:, 2] - gb[:, 0], gb[:, 3] - gb[:, 1])
        rows["iou"].append(np.diag(iou_matrix(gb, db)))
        rows["orient_ok"].append((s.back[gi] == d.back[di]).astype(float))
        err = np.linalg.norm(s.kps[gi] - d.kps[di], axis=-1) / diag[:, None]  # P×2
        labelled = s.kp_state[gi] > 0
        rows["stem_err"].append(np.where(labelled[:, 0], err[:, 0], np.nan))
        rows["navel_err"].append(np.where(labelled[:, 1], err[:, 1], np.nan))
        vis_ok = ((d.kp_visible[di] >= 0.5) == (s.kp_state[gi] == 2)).astype(float)
        rows["vis_ok"].append(np.where(labelled, vis_ok, np.nan).ravel())
        has_truth = s.truth is not None and "roll_deg" in s.truth
        if m is not None:
            mm = np.full(len(gi), float(m))
        elif has_truth and "m" in s.truth:
            mm = s.truth["m"][gi]
        else:
            mm = np.full(len(gi), DEFAULT_M)
        # The geometry assumes the body box (bracts excluded): a body head's reading, else the box.
        pred = _pose(d.body_boxes[di], d.kps[di], d.back[di], mm)
        if (body := s.extra.get("body_boxes")) is not None:
            rows["body_iou"].append(np.diag(iou_matrix(np.asarray(body)[gi], d.body_boxes[di])))
        label = _pose(gb, s.kps[gi], s.back[gi], mm)
        if has_truth:
            true_roll, true_yaw = s.truth["roll_deg"][gi], s.truth["yaw_deg"][gi]
        else:  # no rendered truth: the labels' own pose is the reference
            true_roll, true_yaw = label.roll_deg, label.yaw_deg
        both = labelled.all(1)
        pose_rows["roll"].append(np.where(both, angle_error_deg(pred.roll_deg, true_roll, 180.0), np.nan))
        pose_rows["yaw"].append(np.where(both, np.abs(pred.yaw_deg - true_yaw), np.nan))
        pose_rows["yaw_abs"].append(np.where(both, np.abs(np.abs(pred.yaw_deg) - np.abs(true_yaw)), np.nan))
        pose_rows["true_yaw"].append(np.abs(true_yaw))
        pose_rows["status_ok"].append((pred.status == OK).astype(float))
        pose_rows["label_roll"].append(np.where(both, angle_error_deg(label.roll_deg, true_roll, 180.0), np.nan))
        pose_rows["label_yaw"].append(np.where(both, np.abs(label.yaw_deg - true_yaw), np.nan))

    def cat(v: list[NDArray[np.float64]]) -> NDArray[np.float64]:
        return np.concatenate(v) if v else np.zeros(0)

    r = {k: cat(v) for k, v in rows.items()}
    p = {k: cat(v) for k, v in pose_rows.items()}
    has_truth = any(s.truth is not None and "roll_deg" in s.truth for s in samples)
    bins = []
    for lo, hi in zip(YAW_BINS[:-1], YAW_BINS[1:]):
        sel = (p["true_yaw"] >= lo) & (p["true_yaw"] < hi)
        bins.append(
            {
                "true_abs_yaw_deg": [lo, min(hi, 90.0)],
                "count": int(sel.sum()),
                "roll": error_summary(p["roll"][sel]),
                "yaw": error_summary(p["yaw"][sel]),
                "orientation_accuracy": float(r["orient_ok"][sel].mean()) if sel.any() else float("nan"),
            }
        )
    report: dict[str, Any] = {
        "images": len(samples),
        "fruits": n_gt,
        "oks": {
            "area": "box w*h (COCO 'area')",
            "sigma_tight": float(tight_sigma),
            "sigma_yolo_default": float(loose[0]),
            "note": "sigma in COCO's convention (OKS = exp(-d^2 / (2 s^2 (2 sigma)^2))); YOLO-pose's default for "
            "kpt_shape [4, 3] is sigma = 1/4, its empty slots (v = 0) do not count",
        },
        "box": box.summary(),
        "box_class_agnostic": box_agnostic.summary(),
        "pose_tight": kp_tight.summary(),
        "pose_yolo_sigma": kp_loose.summary(),
        "matched": {
            "conf": conf,
            "detections": n_det,
            "matched": n_matched,
            "recall": n_matched / n_gt if n_gt else float("nan"),
            "mean_iou": float(r["iou"].mean()) if r["iou"].size else float("nan"),
            #: the pose's box against the true body box (renders of v2 only)
            "mean_body_iou": float(r["body_iou"].mean()) if r["body_iou"].size else float("nan"),
            "orientation_accuracy": float(r["orient_ok"].mean()) if r["orient_ok"].size else float("nan"),
            "visibility_accuracy": float(np.nanmean(r["vis_ok"])) if np.isfinite(r["vis_ok"]).any() else float("nan"),
            "stem_error_frac_diag": error_summary(r["stem_err"]),
            "navel_error_frac_diag": error_summary(r["navel_err"]),
        },
        "angles": {
            "reference": "rendered ground truth" if has_truth else "pose of the labels",
            "m": "true per fruit" if (m is None and has_truth) else (m if m is not None else DEFAULT_M),
            "roll_deg": error_summary(p["roll"]),
            "yaw_deg": error_summary(p["yaw"]),
            "abs_yaw_deg": error_summary(p["yaw_abs"]),
            "pose_status_ok_fraction": float(p["status_ok"].mean()) if p["status_ok"].size else float("nan"),
            "labels_vs_truth": {"roll_deg": error_summary(p["label_roll"]), "yaw_deg": error_summary(p["label_yaw"])},
            "by_true_yaw": bins,
        },
    }
    return report


def evaluate_model(predictor: Any, samples: Sequence[Sample], batch: int = 4, progress: bool = True, **kw: Any) -> dict[str, Any]:
    """Predict every sample's image (``predictor``: a :class:`~dfpe.model.predict.Predictor`), then evaluate."""
    from tqdm import tqdm

    dets: list[Detections] = []
    paths = [s.image for s in samples]
    for _, _, d in tqdm(predictor.predict_paths(paths, batch=batch), total=len(paths), desc="eval", disable=not progress, unit="img"):
        dets.append(d)
    return evaluate_detections(samples, dets, **kw)


def bars(report: dict[str, Any]) -> list[tuple[str, float, str, float, bool]]:
    """The issue's bars: (name, value, comparison, bar, met)."""
    a = report["angles"]
    checks = [
        ("mAP50(P) tight", report["pose_tight"]["mAP50"], ">=", 0.90),
        ("orientation accuracy", report["matched"]["orientation_accuracy"], ">=", 0.95),
        ("roll median (deg)", a["roll_deg"]["median"], "<=", 3.0),
        ("yaw median (deg)", a["yaw_deg"]["median"], "<=", 8.0),
        ("roll p95 (deg)", a["roll_deg"]["p95"], "<=", 15.0),
        ("yaw p95 (deg)", a["yaw_deg"]["p95"], "<=", 15.0),
    ]
    return [(n, float(v), c, b, bool(v >= b if c == ">=" else v <= b)) for n, v, c, b in checks]
