"""Keypoint-to-box assignment: the three exact solvers agree, the approximate one is valid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dfpe.formats import assign
from dfpe.formats.assign import SINGLE_COST, UNASSIGNED_COST, assign_keypoints


def _cost(a: assign.Assignment, boxes: np.ndarray, stems: np.ndarray, navels: np.ndarray) -> float:
    cost = UNASSIGNED_COST * ((len(stems) - (a.stem_of_box >= 0).sum()) + (len(navels) - (a.navel_of_box >= 0).sum()))
    for b, (s, n) in enumerate(zip(a.stem_of_box, a.navel_of_box)):
        x1, y1, x2, y2 = boxes[b]
        if s >= 0 and n >= 0:
            mid = (stems[s] + navels[n]) / 2
            cost += math.hypot(mid[0] - (x1 + x2) / 2, mid[1] - (y1 + y2) / 2) / math.hypot(x2 - x1, y2 - y1)
        elif s >= 0 or n >= 0:
            cost += SINGLE_COST
    return float(cost)


def _valid(a: assign.Assignment, boxes: np.ndarray, stems: np.ndarray, navels: np.ndarray, tol: float) -> None:
    for of_box, pts in ((a.stem_of_box, stems), (a.navel_of_box, navels)):
        used = [p for p in of_box if p >= 0]
        assert len(used) == len(set(used))  # a point goes to one box at most
        for b, p in enumerate(of_box):
            if p >= 0:
                x1, y1, x2, y2 = boxes[b]
                assert x1 - tol <= pts[p][0] <= x2 + tol and y1 - tol <= pts[p][1] <= y2 + tol


def _problem(rng: np.random.Generator, nb: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c = rng.uniform(100, 140, (nb, 2))  # centres close together: heavy overlap
    half = rng.uniform(30, 60, (nb, 2))
    boxes = np.concatenate([c - half, c + half], axis=1)
    d = rng.uniform(-0.8, 0.8, (nb, 2)) * half
    stems, navels = c + d, c - d
    keep_s = rng.random(nb) > 0.15  # some keypoints absent
    keep_n = rng.random(nb) > 0.15
    extra = rng.uniform(60, 180, (rng.integers(0, 2), 2))  # and a stray point or so
    return boxes, np.concatenate([stems[keep_s], extra]), navels[keep_n]


@pytest.mark.parametrize("seed", range(40))
def test_exact_solvers_agree(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(seed)
    boxes, stems, navels = _problem(rng, int(rng.integers(2, 4)))
    small = assign_keypoints(boxes, stems, navels, 2.0)
    numpy_brute = assign_keypoints(boxes, stems, navels, 2.0, small_path=False)
    monkeypatch.setattr(assign, "BRUTE_FORCE_LIMIT", 0)  # forces enumeration + linear_sum_assignment
    lap = assign_keypoints(boxes, stems, navels, 2.0, small_path=False)
    costs = [_cost(a, boxes, stems, navels) for a in (small, numpy_brute, lap)]
    assert costs == pytest.approx([costs[0]] * 3, abs=1e-9)
    for a in (small, numpy_brute, lap):
        _valid(a, boxes, stems, navels, 2.0)
    assert np.array_equal(small.stem_of_box, numpy_brute.stem_of_box)
    assert np.array_equal(small.navel_of_box, numpy_brute.navel_of_box)
    assert small.notes == numpy_brute.notes


@pytest.mark.parametrize("seed", range(10))
def test_true_pairs_are_recovered(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    nb = 3
    c = rng.uniform(100, 120, (nb, 2))
    half = rng.uniform(40, 60, (nb, 2))
    boxes = np.concatenate([c - half, c + half], axis=1)
    d = rng.uniform(-0.8, 0.8, (nb, 2)) * half
    perm_s, perm_n = rng.permutation(nb), rng.permutation(nb)
    a = assign_keypoints(boxes, (c + d)[perm_s], (c - d)[perm_n], 2.0)
    assert [perm_s[i] for i in a.stem_of_box] == list(range(nb))
    assert [perm_n[i] for i in a.navel_of_box] == list(range(nb))


def test_big_cluster_falls_back_to_the_approximate_solver(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(7)
    boxes, stems, navels = _problem(rng, 9)
    monkeypatch.setattr(assign, "BRUTE_FORCE_LIMIT", 0)
    monkeypatch.setattr(assign, "MAX_ENUMERATION", 0)
    a = assign_keypoints(boxes, stems, navels, 2.0)
    assert a.approximate  # and says so
    _valid(a, boxes, stems, navels, 2.0)
    in_some_box = lambda p: any(x1 - 2 <= p[0] <= x2 + 2 and y1 - 2 <= p[1] <= y2 + 2 for x1, y1, x2, y2 in boxes)  # noqa: E731
    assert (a.stem_of_box >= 0).sum() == min(len(boxes), sum(map(in_some_box, stems)))


def test_empty_inputs() -> None:
    a = assign_keypoints(np.zeros((0, 4)), np.array([[1.0, 2.0]]), np.zeros((0, 2)), 2.0)
    assert a.notes == [("stem", 0, "outside", (), -1)] and len(a.stem_of_box) == 0
