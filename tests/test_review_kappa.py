"""Cohen's κ against hand computations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dfpe.review import cohen_kappa, confusion, kappa_from_confusion


def test_kappa_binary_by_hand() -> None:
    # A: front×5 back×3, B: front×5 back×3, 6 of 8 agree.
    # p_o = 6/8 = 0.75; p_e = (5·5 + 3·3)/64 = 34/64; κ = (0.75 − 34/64)/(1 − 34/64) = 14/30
    a = [0, 0, 1, 1, 0, 1, 0, 0]
    b = [0, 1, 1, 1, 0, 0, 0, 0]
    assert cohen_kappa(a, b, 2) == pytest.approx(14 / 30)


def test_kappa_three_categories_by_hand() -> None:
    # The confusion matrix (rows A, columns B), n = 50:
    #   [[10, 2, 3], [1, 15, 4], [0, 5, 10]]
    # p_o = 35/50 = 0.7; row sums 15, 20, 15; column sums 11, 22, 17
    # p_e = (15·11 + 20·22 + 15·17)/2500 = (165 + 440 + 255)/2500 = 860/2500 = 0.344
    # κ = (0.7 − 0.344)/(1 − 0.344) = 0.356/0.656
    cm = np.array([[10, 2, 3], [1, 15, 4], [0, 5, 10]])
    a = np.repeat(np.repeat(np.arange(3), 3), cm.ravel())
    b = np.repeat(np.tile(np.arange(3), 3), cm.ravel())
    assert cohen_kappa(a, b, 3) == pytest.approx(0.356 / 0.656)
    np.testing.assert_array_equal(confusion(a, b, 3)[0], cm)


def test_kappa_extremes() -> None:
    assert cohen_kappa([0, 1, 2, 1], [0, 1, 2, 1], 3) == pytest.approx(1.0)
    # systematic disagreement: κ = −1 for a perfectly swapped binary rating with equal margins
    assert cohen_kappa([0, 1, 0, 1], [1, 0, 1, 0], 2) == pytest.approx(-1.0)
    # chance-level: independent margins give κ = 0
    assert cohen_kappa([0, 0, 1, 1], [0, 1, 0, 1], 2) == pytest.approx(0.0)
    # one category only for both: p_e = 1, κ undefined (NaN), not 1
    assert math.isnan(cohen_kappa([1, 1, 1], [1, 1, 1], 2))
    assert math.isnan(cohen_kappa([], [], 2))


def test_kappa_per_group_matches_separate_computations() -> None:
    rng = np.random.default_rng(3)
    g = rng.integers(0, 4, 500)
    a = rng.integers(0, 3, 500)
    b = np.where(rng.random(500) < 0.7, a, rng.integers(0, 3, 500))
    per = cohen_kappa(a, b, 3, groups=g, n_groups=5)
    assert per.shape == (5,) and math.isnan(per[4])  # an empty group
    for k in range(4):
        assert per[k] == pytest.approx(cohen_kappa(a[g == k], b[g == k], 3))
    stacked = kappa_from_confusion(confusion(a, b, 3, g))
    np.testing.assert_allclose(stacked, per[:4])


def test_kappa_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="same items"):
        cohen_kappa([0, 1], [0], 2)
    with pytest.raises(ValueError, match="category codes"):
        cohen_kappa([0, 2], [0, 1], 2)


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2), st.integers(0, 2)), min_size=1, max_size=60))
def test_kappa_properties(pairs: list[tuple[int, int]]) -> None:
    a = np.array([p[0] for p in pairs])
    b = np.array([p[1] for p in pairs])
    k = cohen_kappa(a, b, 3)
    if math.isnan(k):  # only when both raters used one and the same category
        assert len(set(a.tolist()) | set(b.tolist())) == 1
        return
    assert -1.0 - 1e-9 <= k <= 1.0 + 1e-9
    assert k == pytest.approx(cohen_kappa(b, a, 3))  # symmetric in the raters
    assert (k == pytest.approx(1.0)) == bool((a == b).all())
