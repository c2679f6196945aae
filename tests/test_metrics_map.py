"""Detection mAP (boxes and keypoints) against pycocotools' COCOeval on the same data."""

from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest

from dfpe.metrics import (
    TIGHT_SIGMA,
    ImageDetections,
    ImageTruth,
    angle_error_deg,
    error_summary,
    evaluate_map,
    yolo_default_sigmas,
)

pycocotools = pytest.importorskip("pycocotools")
from pycocotools.coco import COCO  # noqa: E402
from pycocotools.cocoeval import COCOeval  # noqa: E402


def _random_set(seed: int, images: int = 30) -> tuple[list[ImageTruth], list[ImageDetections]]:
    """Noisy detections of random fruits, with misses, false positives, class flips,
    ground truths without labelled keypoints, images without fruit, and score ties."""
    rng = np.random.default_rng(seed)
    truths, dets = [], []
    for i in range(images):
        n = int(rng.integers(0, 6)) if i % 7 else 0
        xy = rng.uniform(0, 500, (n, 2))
        wh = rng.uniform(20, 140, (n, 2))
        boxes = np.concatenate([xy, xy + wh], 1)
        cls = rng.integers(0, 2, n)
        kps = xy[:, None, :] + rng.uniform(0, 1, (n, 2, 2)) * wh[:, None, :]
        vis = rng.choice([0, 1, 2], (n, 2), p=[0.15, 0.25, 0.6])
        truths.append(ImageTruth(boxes, cls, kps, vis))
        keep = rng.random(n) > 0.15
        jitter = rng.normal(0, 1, (n, 4)) * wh.repeat(2, 0).reshape(n, 4) * rng.uniform(0.0, 0.15, (n, 1))
        db = (boxes + jitter)[keep]
        db[:, 2:] = np.maximum(db[:, 2:], db[:, :2] + 2)
        dk = (kps + rng.normal(0, 1, kps.shape) * rng.uniform(0, 12, (n, 1, 1)))[keep]
        dc = np.where(rng.random(n) < 0.1, 1 - cls, cls)[keep]
        fp = int(rng.integers(0, 3))
        fxy = rng.uniform(0, 500, (fp, 2))
        db = np.concatenate([db, np.concatenate([fxy, fxy + rng.uniform(20, 100, (fp, 2))], 1)])
        dk = np.concatenate([dk, fxy[:, None, :] + rng.uniform(0, 60, (fp, 2, 2))])
        dc = np.concatenate([dc, rng.integers(0, 2, fp)])
        sc = np.round(rng.uniform(0.05, 1, len(db)), 1)  # rounding makes ties
        dets.append(ImageDetections(db, sc, dc.astype(np.int64), dk))
    return truths, dets


def _coco(truths: list[ImageTruth], dets: list[ImageDetections], kind: str, sigmas: np.ndarray | None):
    images, anns, results = [], [], []
    aid = 1
    for i, (g, d) in enumerate(zip(truths, dets)):
        images.append({"id": i, "width": 640, "height": 640})
        for j in range(len(g.boxes)):
            x1, y1, x2, y2 = g.boxes[j]
            kp = []
            for k in range(2):
                v = int(g.kp_vis[j, k])
                kp += [float(g.kps[j, k, 0]), float(g.kps[j, k, 1]), v] if v else [0.0, 0.0, 0]
            anns.append(
                {
                    "id": aid, "image_id": i, "category_id": int(g.classes[j]) + 1, "iscrowd": 0,
                    "bbox": [x1, y1, x2 - x1, y2 - y1], "area": (x2 - x1) * (y2 - y1),
                    "keypoints": kp, "num_keypoints": int((g.kp_vis[j] > 0).sum()),
                }
            )
            aid += 1
        for j in range(len(d.boxes)):
            x1, y1, x2, y2 = d.boxes[j]
            results.append(
                {
                    "image_id": i, "category_id": int(d.classes[j]) + 1, "score": float(d.scores[j]),
                    "bbox": [x1, y1, x2 - x1, y2 - y1],
                    "keypoints": [v for k in range(2) for v in (float(d.kps[j, k, 0]), float(d.kps[j, k, 1]), 1.0)],
                }
            )
    cats = [{"id": 1, "name": "fruit_front", "keypoints": ["stem", "navel"]}, {"id": 2, "name": "fruit_back", "keypoints": ["stem", "navel"]}]
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = {"images": images, "annotations": anns, "categories": cats}
        gt.createIndex()
        dt = gt.loadRes(results) if results else COCO()
        ev = COCOeval(gt, dt, "bbox" if kind == "box" else "keypoints")
        if sigmas is not None:
            ev.params.kpt_oks_sigmas = np.asarray(sigmas)
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return ev.stats


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_box_map_matches_pycocotools(seed: int) -> None:
    truths, dets = _random_set(seed)
    ours = evaluate_map(truths, dets, "box")
    stats = _coco(truths, dets, "box", None)
    assert ours.map50_95 == pytest.approx(stats[0], abs=1e-3)
    assert ours.map50 == pytest.approx(stats[1], abs=1e-3)
    assert ours.map75 == pytest.approx(stats[2], abs=1e-3)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("sigma", [TIGHT_SIGMA, 0.25])
def test_keypoint_map_matches_pycocotools(seed: int, sigma: float) -> None:
    truths, dets = _random_set(seed)
    sigmas = np.full(2, sigma)
    ours = evaluate_map(truths, dets, "kps", sigmas=sigmas)
    stats = _coco(truths, dets, "kps", sigmas)
    assert 0.0 < stats[0] < 1.0  # a real test: neither trivial end
    assert ours.map50_95 == pytest.approx(stats[0], abs=1e-3)
    assert ours.map50 == pytest.approx(stats[1], abs=1e-3)
    assert ours.map75 == pytest.approx(stats[2], abs=1e-3)
    assert ours.max_dets == 20


def test_perfect_detections_score_one() -> None:
    truths, _ = _random_set(3)
    dets = [ImageDetections(g.boxes.copy(), np.linspace(1, 0.5, len(g.boxes)), g.classes.copy(), g.kps.copy()) for g in truths]
    box = evaluate_map(truths, dets, "box")
    kps = evaluate_map(truths, dets, "kps", sigmas=np.full(2, TIGHT_SIGMA))
    assert box.map50_95 == pytest.approx(1.0) and kps.map50_95 == pytest.approx(1.0)
    assert box.precision == pytest.approx(1.0) and box.recall == pytest.approx(1.0)


def test_class_flip_costs_map_unless_class_agnostic() -> None:
    truths, _ = _random_set(4)
    dets = [ImageDetections(g.boxes.copy(), np.ones(len(g.boxes)), 1 - g.classes, g.kps.copy()) for g in truths]
    assert evaluate_map(truths, dets, "box").map50 == pytest.approx(0.0)
    assert evaluate_map(truths, dets, "box", class_agnostic=True).map50 == pytest.approx(1.0)


def test_yolo_sigma_and_angle_helpers() -> None:
    assert np.allclose(yolo_default_sigmas(4), 0.25)
    assert angle_error_deg(179.0, -179.0) == pytest.approx(2.0)
    assert angle_error_deg(89.0, -89.0, period=180.0) == pytest.approx(2.0)
    s = error_summary([1.0, 2.0, 3.0, np.nan])
    assert s["count"] == 3 and s["median"] == 2.0 and s["max"] == 3.0
