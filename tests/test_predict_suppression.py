"""One fruit, one box: containment suppression and the rescoring of parts on constructed
detections, and a single-fruit close-up through the shipped weights."""

from __future__ import annotations

import numpy as np
import pytest

from dfpe.metrics import iou_matrix
from dfpe.model.decode import Detections
from dfpe.model.suppress import (
    SuppressSettings,
    apply,
    containment_matrix,
    contained_keep,
    rescore_parts,
    suppress_contained,
)


def dets(boxes: list[list[float]], scores: list[float]) -> Detections:
    n = len(boxes)
    d = Detections.empty()
    return Detections(
        np.asarray(boxes, float).reshape(-1, 4), np.asarray(scores, float), np.zeros(n, bool), np.zeros(n),
        np.zeros((n, 2, 2)), np.ones((n, 2)), np.ones((n, 2)), np.ones((n, 2)),
    ) if n else d


def test_containment_matrix_is_the_share_of_the_second_box() -> None:
    big, small = [0, 0, 100, 100], [50, 50, 150, 150]
    c = containment_matrix(np.array([big]), np.array([small, big]))
    assert c[0, 0] == pytest.approx(0.25) and c[0, 1] == pytest.approx(1.0)


def test_a_box_of_no_area_is_inside_where_its_centre_is() -> None:
    c = containment_matrix(np.array([[0, 0, 10, 10], [20, 20, 30, 30]], float), np.array([[5, 5, 5, 5]], float))
    assert c[:, 0].tolist() == [1.0, 0.0]


def test_a_box_inside_a_more_confident_box_is_dropped() -> None:
    fruit, bract, part = [100, 100, 400, 420], [150, 160, 210, 220], [100, 250, 330, 420]  # part: 100 % inside
    d = suppress_contained(dets([bract, fruit, part], [0.6, 0.9, 0.5]))
    assert d.boxes.tolist() == [fruit] and d.scores.tolist() == [0.9]


def test_two_overlapping_fruits_both_survive() -> None:
    front, behind = [100, 100, 300, 300], [200, 100, 400, 300]  # one partly behind the other
    assert iou_matrix([front], [behind])[0, 0] == pytest.approx(0.3, abs=0.05)
    d = apply(dets([front, behind], [0.9, 0.6]), SuppressSettings())
    assert sorted(d.boxes.tolist()) == sorted([front, behind]) and sorted(d.scores.tolist()) == [0.6, 0.9]


def test_a_less_confident_big_box_and_a_confident_small_one_inside_it() -> None:
    # Decided: a bigger box scoring at least PART_MIN_SCORE (0.3) sees the whole fruit and
    # drops a confident small box mostly inside it (a finer level's bract scored above a
    # fruit cut by the border); below 0.3 the big box judges nothing and both stay (the
    # big one may be a fruit that the small one partly hides).
    small, big = [200, 200, 330, 330], [150, 150, 450, 450]  # small is 19 % of big: not a "part"
    boxes = np.array([small, big], float)
    assert contained_keep(boxes, np.array([0.9, 0.4])).tolist() == [1]
    assert contained_keep(boxes, np.array([0.9, 0.2])).tolist() == [0, 1]
    assert contained_keep(boxes, np.array([0.9, 0.4]), bigger_min_score=None).tolist() == [0, 1]


def test_two_boxes_that_would_drop_each_other_keep_the_more_confident() -> None:
    a, b = [0, 0, 100, 100], [0, 0, 100, 90]  # b is 90 % of a, each ≥ 70 % inside the other
    assert contained_keep(np.array([a, b], float), np.array([0.5, 0.8])).tolist() == [1]


def test_equal_boxes_keep_the_better_one() -> None:
    b = [10, 10, 60, 60]
    assert contained_keep(np.array([b, b], float), np.array([0.3, 0.8])).tolist() == [1]


def test_parts_of_a_confident_box_are_rescored_by_the_share_inside() -> None:
    fruit = [0, 0, 400, 400]  # area 160000
    on_edge = [380, 100, 420, 140]  # area 1600, half inside: score halved, even though higher
    inside = [100, 100, 140, 140]  # wholly inside: score 0
    outside = [500, 500, 540, 540]  # next to the fruit: untouched
    d = rescore_parts(dets([fruit, on_edge, inside, outside], [0.55, 0.9, 0.8, 0.7]))
    got = {tuple(b): (s, p) for b, s, p in zip(d.boxes.tolist(), d.scores.tolist(), d.pose_scores.tolist())}
    assert got[tuple(on_edge)][0] == pytest.approx(0.45) and got[tuple(on_edge)][1] == pytest.approx(0.45)
    assert got[tuple(inside)][0] == pytest.approx(0.0)
    assert got[tuple(outside)][0] == pytest.approx(0.7) and got[tuple(fruit)][0] == pytest.approx(0.55)
    assert list(d.scores) == sorted(d.scores, reverse=True)


def test_parts_need_a_confident_and_much_bigger_box() -> None:
    fruit, bract = [0, 0, 400, 400], [100, 100, 140, 140]
    weak = rescore_parts(dets([fruit, bract], [0.2, 0.8]))  # the big box is below PART_MIN_SCORE
    assert sorted(weak.scores.tolist()) == [0.2, 0.8]
    near_size = [100, 100, 250, 250]  # 14 % of the fruit's area: a fruit in front, not a part
    kept = rescore_parts(dets([fruit, near_size], [0.9, 0.8]))
    assert sorted(kept.scores.tolist()) == [0.8, 0.9]


def test_empty_and_off() -> None:
    assert len(apply(Detections.empty(), SuppressSettings())) == 0
    d = dets([[0, 0, 100, 100], [10, 10, 20, 20]], [0.9, 0.5])
    assert len(apply(d, SuppressSettings(containment=None, part_area=None))) == 2
    with pytest.raises(ValueError, match="containment"):
        SuppressSettings(containment=1.5)


@pytest.fixture(scope="module")
def closeup():
    from dfpe.synth import render_sample

    # A representative v1 close-up of a fresh seed: without the suppression the v1-trained
    # shipped weights put two more boxes on bracts of the fruit (3 at conf 0.3).
    return render_sample(20261400, 3, (640, 640), "ortho", 60.0, "closeup")


@pytest.mark.parametrize("precision", ["fp32", "auto"])
def test_a_closeup_gives_one_box_at_the_default_confidence(closeup, precision: str) -> None:
    from dfpe.model.predict import Predictor

    truth = np.array([f.box for f in closeup.truth.fruits])
    assert len(truth) == 1
    p = Predictor("default-v1", device="cpu", precision=precision)
    assert p.suppress == SuppressSettings()  # on by default
    full = p.predict([closeup.image])[0]
    p.suppress = None
    off = p.predict([closeup.image])[0]
    on, off_conf = full.select(full.scores >= 0.3), off.select(off.scores >= 0.3)
    assert len(off_conf) > 1  # the test can fail: the unsuppressed prediction has several boxes
    assert len(on) == 1 and iou_matrix(on.boxes, truth)[0, 0] > 0.9
    # the prediction path's suppression is exactly apply() on the unsuppressed detections
    assert np.array_equal(apply(off, SuppressSettings()).boxes, full.boxes)
