"""Blind comparison on constructed cases with known answers (DESIGN §7)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dfpe.review import Cause, FruitArrays, Thresholds, compare_batch, compare_fruits, select_second_pass
from dfpe.review.causes import OCCLUDED_TIER, cause_names, priorities
from dfpe.review.compare import offsets_of
from dfpe.review.matching import match_image
from dfpe.review.sampling import ReviewError, check_reviewer
from dfpe.schema import Box, Fruit, Orientation, ProjectSettings

from .review_fixtures import moved, spheroid_fruit

TH = Thresholds.from_settings(ProjectSettings())


def _scene() -> list[Fruit]:
    return [
        spheroid_fruit(300, 300, 200, 40, 80),
        spheroid_fruit(700, 320, 180, -30, 100),
        spheroid_fruit(1100, 500, 160, 20, 60, navel_visible=False),
    ]


def test_identical_annotations_have_no_dispute() -> None:
    fruits = _scene()
    c = compare_fruits(fruits, list(reversed(fruits)), TH)
    assert c.n_disputes == 0 and c.disputes() == []
    assert len(c.pairs) == 3
    np.testing.assert_allclose(c.pairs.iou, 1.0)
    np.testing.assert_allclose(c.pairs.oks, 1.0)
    np.testing.assert_allclose(c.pairs.kp_dist_px, 0.0, atol=1e-9)
    np.testing.assert_allclose(c.pairs.droll, 0.0, atol=1e-9)
    np.testing.assert_allclose(c.pairs.dyaw, 0.0, atol=1e-9)
    assert c.pairs.orientation_agree.all()
    # matched across the reversed order: A's fruit i is B's fruit 2 - i
    np.testing.assert_array_equal(c.pairs.b, 2 - c.pairs.a)


def test_swapped_orientation_is_an_orientation_dispute_only() -> None:
    a = spheroid_fruit(yaw_deg=40)
    b = a.model_copy(update={"orientation": Orientation.back})
    c = compare_fruits([a], [b], TH)
    (d,) = c.disputes()
    assert d.causes == ["orientation"] and d.cause == "orientation"
    assert c.pairs.orientation_agree.tolist() == [False]
    # the same silhouette and points: the yaw magnitude agrees, only its sign flips
    assert c.pairs.dyaw[0] == pytest.approx(-80.0, abs=1e-6)
    assert c.pairs.iou[0] == pytest.approx(1.0)


def test_missed_fruit_is_a_dispute_on_the_side_that_drew_it() -> None:
    fruits = _scene()
    c = compare_fruits(fruits, fruits[:1] + fruits[2:], TH)
    (d,) = c.disputes()
    assert d.cause == "missed_fruit" and d.a_index == 1 and d.b_index is None
    assert d.detail["only_in"] == "a"
    c2 = compare_fruits(fruits[:2], fruits, TH)
    (d2,) = c2.disputes()
    assert (d2.a_index, d2.b_index, d2.detail["only_in"]) == (None, 2, "b")
    # the B-only fruit has an occluded navel: the occluded tier puts it first
    assert d2.priority >= OCCLUDED_TIER


def test_occluded_navel_15px_off_is_the_most_urgent_dispute() -> None:
    # 150 px long, seen at 40°: a box diagonal near 170 px, so 5 % is about 8.5 px
    a = spheroid_fruit(400, 300, 150, 40, 90, navel_visible=False)
    b = moved(a, "navel", 15.0, 0.0)  # perpendicular to the (vertical) axis
    c = compare_fruits([a], [b], TH)
    assert c.pairs.kp_dist_px[0, 1] == pytest.approx(15.0)
    assert c.pairs.kp_dist_px[0, 0] == pytest.approx(0.0)
    diag = math.hypot(a.box.width, a.box.height)
    assert c.pairs.kp_dist_frac[0, 1] == pytest.approx(15.0 / diag)
    (d,) = c.disputes()
    assert d.cause == "occluded_keypoint_position"
    assert "keypoint_position" not in d.causes
    assert d.detail["keypoints"]["navel"] == {
        "a": "occluded", "b": "occluded", "distance_px": 15.0, "distance_fraction": round(15.0 / diag, 4)
    }
    # the same shift on a visible navel is an ordinary keypoint dispute, queued later
    av = spheroid_fruit(400, 300, 150, 40, 90)
    (dv,) = compare_fruits([av], [moved(av, "navel", 15.0, 0.0)], TH).disputes()
    assert "keypoint_position" in dv.causes and "occluded_keypoint_position" not in dv.causes
    assert d.priority > dv.priority >= 0
    assert dv.priority < OCCLUDED_TIER <= d.priority


def test_small_keypoint_shift_below_threshold_is_no_dispute() -> None:
    a = spheroid_fruit(400, 300, 150, 40, 90, navel_visible=False)
    c = compare_fruits([a], [moved(a, "navel", 4.0, 0.0)], TH)
    assert c.n_disputes == 0
    assert c.pairs.kp_dist_px[0, 1] == pytest.approx(4.0)


def test_visibility_mismatch() -> None:
    a = spheroid_fruit(stem_visible=True)
    b = moved(a, "stem", 0, 0, visible=False)
    (d,) = compare_fruits([a], [b], TH).disputes()
    assert d.causes == ["visibility"]
    assert d.detail["keypoints"]["stem"]["a"] == "visible" and d.detail["keypoints"]["stem"]["b"] == "occluded"
    assert d.priority >= OCCLUDED_TIER  # one side says the stem is hidden
    # a keypoint one side left out entirely
    c = compare_fruits([a], [a.model_copy(update={"navel": None})], TH)
    (d2,) = c.disputes()
    assert "visibility" in d2.causes and d2.detail["keypoints"]["navel"]["b"] == "absent"
    assert math.isnan(c.pairs.kp_dist_px[0, 1]) and math.isnan(c.pairs.dyaw[0])


def test_yaw_threshold_adapts_to_the_propagated_interval() -> None:
    """DESIGN §4.7: a 6° difference is noise at 5° yaw and a dispute at 60°."""
    near = compare_fruits([spheroid_fruit(yaw_deg=5)], [spheroid_fruit(yaw_deg=11)], TH)
    far = compare_fruits([spheroid_fruit(yaw_deg=60)], [spheroid_fruit(yaw_deg=66)], TH)
    assert near.pairs.dyaw[0] == pytest.approx(6.0) and far.pairs.dyaw[0] == pytest.approx(6.0)
    assert near.n_disputes == 0 and near.pairs.yaw_gap[0] == 0.0
    assert far.disputes()[0].causes == ["yaw"] and far.pairs.yaw_gap[0] > 0
    # side-on fruits: 0.5° against 15° is still within the (wide) intervals
    assert compare_fruits([spheroid_fruit(yaw_deg=0.5)], [spheroid_fruit(yaw_deg=15)], TH).n_disputes == 0
    # ... but not 0.5° against 45°
    assert "yaw" in compare_fruits([spheroid_fruit(yaw_deg=0.5)], [spheroid_fruit(yaw_deg=45)], TH).disputes()[0].causes


def test_roll_dispute_and_its_limit_widens_for_short_axes() -> None:
    a = spheroid_fruit(yaw_deg=30, direction_deg=90)
    b = spheroid_fruit(yaw_deg=30, direction_deg=90 + 25)
    c = compare_fruits([a], [b], TH)
    assert c.pairs.droll[0] == pytest.approx(25.0)
    assert "roll" in c.disputes()[0].causes
    # roll folds: directions 170° and -170° are lines 20° apart
    c2 = compare_fruits([spheroid_fruit(direction_deg=170)], [spheroid_fruit(direction_deg=-170)], TH)
    assert c2.pairs.droll[0] == pytest.approx(20.0)
    # nearly end-on (yaw 85°): |SN| is short, so the same 12° is within the widened limit
    end_a = spheroid_fruit(yaw_deg=85, direction_deg=90)
    end_b = spheroid_fruit(yaw_deg=85, direction_deg=102)
    ce = compare_fruits([end_a], [end_b], TH)
    assert ce.pairs.droll[0] == pytest.approx(12.0)
    assert ce.pairs.droll_limit[0] > 12.0 and "roll" not in cause_names(int(ce.pairs.causes[0]))


def test_box_dispute() -> None:
    a = spheroid_fruit(400, 300, 200, 40, 90)
    bx = a.box
    b = a.model_copy(update={"box": Box(x1=bx.x1, y1=bx.y1, x2=bx.x2 + 0.5 * bx.width, y2=bx.y2)})
    c = compare_fruits([a], [b], TH)
    assert c.pairs.iou[0] == pytest.approx(1 / 1.5)
    assert "box" in c.disputes()[0].causes


def test_hungarian_prefers_the_global_optimum() -> None:
    # greedy on A0 would take B0 (IoU 0.67) and leave A1 only B1 (0.05, no match); the
    # optimum pairs A0-B1 (0.43) and A1-B0 (0.54)
    a = np.array([[0, 0, 10, 10], [5, 0, 15, 10]], float)
    b = np.array([[2, 0, 12, 10], [-4, 0, 6, 10]], float)
    ra, rb, iou = match_image(a, b, 0.3)
    pairs = dict(zip(ra.tolist(), rb.tolist()))
    assert pairs == {0: 1, 1: 0}
    # below the minimum IoU two boxes are different fruits
    ra, rb, _ = match_image(a[:1], np.array([[8, 0, 18, 10]], float), 0.3)
    assert ra.size == 0


def test_batch_equals_per_image_and_keeps_image_indices() -> None:
    scenes_a = [_scene(), [], _scene()[:2]]
    scenes_b = [_scene()[1:], _scene()[:1], [moved(f, "stem", 20, 0) for f in _scene()[:2]]]
    fa = FruitArrays.concat([FruitArrays.from_fruits(s) for s in scenes_a])
    fb = FruitArrays.concat([FruitArrays.from_fruits(s) for s in scenes_b])
    batch = compare_batch(fa, offsets_of([len(s) for s in scenes_a]), fb, offsets_of([len(s) for s in scenes_b]), TH)
    per = [compare_fruits(sa, sb, TH) for sa, sb in zip(scenes_a, scenes_b)]
    assert batch.n_disputes == sum(c.n_disputes for c in per)
    got = [(d.image, d.cause, d.a_index, d.b_index) for d in batch.disputes()]
    want = [(i, d.cause, d.a_index, d.b_index) for i, c in enumerate(per) for d in c.disputes()]
    assert got == want
    assert {d.image for d in batch.disputes()} == {0, 1, 2}


def test_priorities_put_the_occluded_tier_first() -> None:
    masks = np.array([int(Cause.box), int(Cause.orientation), int(Cause.keypoint_position), int(Cause.box)])
    occ = np.array([False, False, False, True])
    p = priorities(masks, occ)
    assert p[3] > p[1] > p[2] > p[0]


def test_second_pass_sampling_is_stable_and_nested() -> None:
    keys = [f"img_{i:05d}.jpg" for i in range(20000)]
    sel = select_second_pass(keys, 0.1, seed=7)
    assert 0.09 < sel.mean() < 0.11
    # adding images does not reshuffle the ones already there
    more = select_second_pass(keys + [f"new_{i}" for i in range(5000)], 0.1, seed=7)
    np.testing.assert_array_equal(more[: len(keys)], sel)
    # a larger fraction only adds images; another seed draws another sample
    assert (select_second_pass(keys, 0.3, seed=7) | ~sel).all()
    assert (select_second_pass(keys, 0.1, seed=8) != sel).any()
    assert select_second_pass(keys[:10], 1.0, seed=7).all() and not select_second_pass(keys[:10], 0.0, seed=7).any()


def test_reviewer_rules() -> None:
    check_reviewer(ProjectSettings(), "bob", "alice")
    with pytest.raises(ReviewError, match="own annotation"):
        check_reviewer(ProjectSettings(), "alice", "alice")
    with pytest.raises(ReviewError, match="not a reviewer"):
        check_reviewer(ProjectSettings(reviewers=["carol"]), "bob", "alice")


def test_vectorised_matching_equals_hungarian_per_image() -> None:
    """The forced-assignment fast path and the Hungarian path agree on crowded random scenes."""
    from dfpe.metrics import oks_matrix
    from dfpe.review.matching import REVIEW_SIGMAS, match_batch

    rng = np.random.default_rng(11)
    n_img = 300
    na, nb = rng.integers(0, 6, n_img), rng.integers(0, 6, n_img)

    def boxes(n: int) -> np.ndarray:
        c = rng.uniform(0, 50, (n, 2))  # a small area: many competing overlaps
        s = rng.uniform(20, 60, (n, 2))
        return np.concatenate([c, c + s], axis=1)

    def fruits(n: int) -> FruitArrays:
        bx = boxes(n)
        kps = bx[:, None, :2] + rng.uniform(0, 20, (n, 2, 2))
        vis = rng.integers(0, 3, (n, 2)).astype(np.int8)
        kps[vis == 0] = np.nan
        return FruitArrays(bx, kps, vis, rng.random(n) < 0.5)

    a, b = fruits(int(na.sum())), fruits(int(nb.sum()))
    oa, ob = offsets_of(na), offsets_of(nb)
    m = match_batch(a, oa, b, ob, 0.3)
    got = {(int(i), int(x), int(y)) for i, x, y in zip(m.image, m.a, m.b)}
    want = set()
    contested_seen = 0
    for i in range(n_img):
        ra, rb, _ = match_image(a.boxes[oa[i]:oa[i + 1]], b.boxes[ob[i]:ob[i + 1]], 0.3)
        want |= {(i, int(x + oa[i]), int(y + ob[i])) for x, y in zip(ra, rb)}
        contested_seen += len(ra) > 1
    assert contested_seen > 20  # the scenes really exercise the assignment
    # the two may differ only where the optimum is tied; check the total IoU instead of identity
    def total(pairs: set) -> float:
        from dfpe.metrics import iou_matrix

        return sum(iou_matrix(a.boxes[[x]], b.boxes[[y]])[0, 0] for _, x, y in pairs)

    assert got == want or total(got) == pytest.approx(total(want))
    assert len(got) == len(want)
    for p in range(len(m.a)):
        want_oks = oks_matrix(a.kps[[m.a[p]]], a.vis[[m.a[p]]], a.area[[m.a[p]]], b.kps[[m.b[p]]], REVIEW_SIGMAS)[0, 0]
        assert m.oks[p] == pytest.approx(want_oks)
    assert set(m.a_only.tolist()) == set(range(len(a))) - set(m.a.tolist())


def test_empty_sides() -> None:
    assert compare_fruits([], [], TH).n_disputes == 0
    c = compare_fruits([], _scene()[:2], TH)
    assert [d.b_index for d in c.disputes()] == [0, 1] and all(d.cause == "missed_fruit" for d in c.disputes())
    assert len(c.pairs) == 0 and c.pairs.iou.shape == (0,)


def test_difference_lines_say_what_differs() -> None:
    from dfpe.review.explain import difference_lines

    a = spheroid_fruit(400, 300, 150, 40, 90, navel_visible=False)
    (d,) = compare_fruits([a], [moved(a, "navel", 15.0, 0.0)], TH).disputes()
    lines = difference_lines({**d.detail, "a_annotator": "alice", "b_annotator": "bob"})
    assert lines[0].startswith("navel: 15.0 px apart") and "occluded" in lines[0]
    (o,) = compare_fruits([a], [a.model_copy(update={"orientation": Orientation.back})], TH).disputes()
    assert any(line.startswith("orientation") for line in difference_lines(o.detail))
    (v,) = compare_fruits([a], [moved(a, "navel", 0, 0, visible=True)], TH).disputes()
    assert difference_lines({**v.detail, "a_annotator": "alice", "b_annotator": "bob"})[0] == \
        "navel: occluded for alice, visible for bob"
    assert "only bob has this fruit" in difference_lines({"only_in": "b", "b_annotator": "bob"})[0]
    (y,) = compare_fruits([spheroid_fruit(yaw_deg=60)], [spheroid_fruit(yaw_deg=66)], TH).disputes()
    assert difference_lines(y.detail)[0].startswith("yaw: 60.0° vs 66.0°")


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_comparison_is_symmetric_in_the_annotators(seed: int) -> None:
    """Swapping A and B finds the same disagreements (Δyaw only changes sign)."""
    rng = np.random.default_rng(seed)
    a = [spheroid_fruit(float(rng.uniform(150, 800)), float(rng.uniform(150, 500)), float(rng.uniform(80, 200)),
                        float(rng.uniform(-80, 80)) or 1.0, float(rng.uniform(-180, 180)),
                        navel_visible=bool(rng.random() < 0.7)) for _ in range(int(rng.integers(0, 5)))]
    b = [moved(f, "navel", float(rng.normal(0, 6)), float(rng.normal(0, 6)), visible=bool(rng.random() < 0.7))
         for f in a if rng.random() < 0.85]
    ab, ba = compare_fruits(a, b, TH), compare_fruits(b, a, TH)
    assert ab.n_disputes == ba.n_disputes
    assert sorted(int(c) for c in ab.pairs.causes) == sorted(int(c) for c in ba.pairs.causes)
    np.testing.assert_allclose(np.sort(ab.pairs.iou), np.sort(ba.pairs.iou))
    np.testing.assert_allclose(np.sort(np.nan_to_num(ab.pairs.dyaw)), np.sort(-np.nan_to_num(ba.pairs.dyaw)), atol=1e-9)
