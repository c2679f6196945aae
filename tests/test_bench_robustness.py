"""bench.robustness says where the false boxes on close-ups sit (issue 14: boxes per fruit)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bench.robustness import SITS_ON, false_box_places, false_boxes
from dfpe.model.data import Sample
from dfpe.model.decode import Detections
from dfpe.model.sources import load_samples
from dfpe.synth import write_dataset


def _dets(boxes: list[list[float]], scores: list[float]) -> Detections:
    n = len(boxes)
    return Detections(np.array(boxes, np.float64).reshape(-1, 4), np.array(scores, np.float64), np.zeros(n, bool),
                      np.zeros(n), np.zeros((n, 2, 2)), np.ones((n, 2)), np.ones((n, 2)), np.ones((n, 2)))


def test_each_false_box_is_placed_once() -> None:
    s = Sample(Path("x.jpg"), np.array([[100.0, 100, 300, 300]]), np.full((1, 2, 2), np.nan), np.zeros((1, 2), np.int64),
               np.zeros(1, bool), extra={"unlabelled_boxes": np.array([[400.0, 50, 600, 400]]),
                                         "unlabelled_stages": ["unripe"],
                                         "ignore_boxes": np.array([[0.0, 500, 100, 600]])})
    det = _dets([[102, 101, 299, 303],    # the labelled fruit: matched, not false
                 [405, 55, 598, 395],     # the unripe fruit, whole
                 [480, 200, 530, 250],    # its navel cavity
                 [150, 150, 200, 200],    # a part of the labelled fruit
                 [10, 10, 60, 60],        # background
                 [2, 505, 98, 598],       # the ignored (hidden) fruit: neither
                 [200, 420, 260, 480]],   # below the confidence: not counted
                [0.9, 0.8, 0.85, 0.6, 0.5, 0.7, 0.1])
    places = false_box_places([s], [det])
    assert places == {"unlabelled fruit": 1, "part of an unlabelled fruit": 1, "part of a labelled fruit": 1,
                      "background": 1}
    assert list(places) == list(SITS_ON)
    assert sum(places.values()) == false_boxes([s], [det])[2]


def test_v2_renders_carry_their_unlabelled_fruit(tmp_path: Path) -> None:
    write_dataset(tmp_path / "d", 12, seed=5, size=(320, 320), progress=False, layout="closeup", renderer="v2")
    samples = [s for s, _ in load_samples(tmp_path / "d", progress=False)]
    want = 0
    for s in samples:
        truth = json.loads((tmp_path / "d" / "truth" / (s.image.stem + ".json")).read_text())
        unl = [f for f in truth["fruits"] if f["label_index"] is None and not f["ignored"]]
        want += len(unl)
        got = s.extra["unlabelled_boxes"]
        assert got.shape == (len(unl), 4)
        np.testing.assert_allclose(got, np.array([f["box"] for f in unl]).reshape(-1, 4))
        assert s.extra["unlabelled_stages"] == [f["ripeness"] for f in unl]
        assert set(s.extra["unlabelled_stages"]) <= {"unripe", "turning"}
    assert want > 0  # the seed renders some: the test means something
