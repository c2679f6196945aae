"""The review workflow end to end on a real project store in tmp_path: blind comparison
opens disputes, the queue orders them, resolutions write consensus, the YOLO export holds
the consensus, and every step is in the audit log."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from dfpe.formats.yolo import parse_yolo_labels
from dfpe.review import ReviewError
from dfpe.review.workflow import blind_compare, blind_compare_all, cross_verify, resolve, resolve_image
from dfpe.schema import Orientation
from dfpe.store import CONSENSUS, Project

from .review_fixtures import W, H, moved, noise_project, spheroid_fruit


@pytest.fixture()
def project(tmp_path: Path) -> Project:
    p = noise_project(tmp_path / "proj", 3, seed=0)
    yield p
    p.close()


def _scene() -> list:
    return [
        spheroid_fruit(200, 200, 150, 40, 90, navel_visible=False),
        spheroid_fruit(500, 300, 180, -30, 100),
        spheroid_fruit(780, 420, 160, 20, 60),
    ]


def _ids(project: Project) -> list[int]:
    return [r.id for r in project.page("all")]


def _yolo_fruits(out: Path, image_name: str) -> list:
    (label,) = list(out.glob(f"labels/*/{Path(image_name).stem}.txt"))
    return parse_yolo_labels(label.read_text(), W, H, label)


def test_blind_comparison_disputes_resolution_and_export(project: Project, tmp_path: Path) -> None:
    img = _ids(project)[0]
    a_fruits = _scene()
    b_fruits = [moved(a_fruits[0], "navel", 15.0, 0.0), a_fruits[1]]  # navel 15 px off, third fruit missed
    ra = project.save(img, "alice", a_fruits, None)
    assert project.image(img).state == "second_pass"
    rb = project.save(img, "bob", b_fruits, None)

    out = blind_compare(project, img, actor="carol")
    assert (out.a_annotator, out.b_annotator) == ("alice", "bob")
    assert len(out.dispute_ids) == 2
    assert project.image(img).state == "disputed"
    queue = project.disputes("open")
    assert [d.cause for d in queue] == ["occluded_keypoint_position", "missed_fruit"]
    occl, missed = queue
    assert occl.priority > missed.priority
    assert (occl.a_revision_id, occl.b_revision_id) == (ra.id, rb.id) == (out.a_revision_id, out.b_revision_id)
    assert occl.detail["keypoints"]["navel"]["distance_px"] == pytest.approx(15.0)
    assert occl.detail["a_annotator"] == "alice" and occl.detail["mode"] == "blind"
    assert missed.detail["only_in"] == "a" and missed.detail["a_index"] == 2

    # comparing the same revisions again opens nothing new
    again = blind_compare(project, img)
    assert again.already_compared and project.dispute_count("open") == 2
    assert blind_compare_all(project)[0].already_compared

    with pytest.raises(ReviewError, match="comment"):
        resolve(project, occl.id, "carol", "b", "  ")
    c1 = resolve(project, occl.id, "carol", "b", "the navel shows through the leaves at the right")
    assert c1.annotator == CONSENSUS and c1.author == "carol" and c1.provenance == "consensus"
    assert "took B" in c1.comment and "leaves" in c1.comment
    assert project.image(img).state == "disputed"  # one still open
    c2 = resolve(project, missed.id, "carol", "a", "there is a third fruit behind the branch")
    assert c2.parent_id == c1.id
    assert project.image(img).state == "done"
    assert project.dispute(occl.id).resolved_by == "carol" and project.dispute(occl.id).resolution_revision_id == c1.id
    with pytest.raises(ReviewError, match="already resolved"):
        resolve(project, occl.id, "carol", "a", "again")

    consensus = project.head(img, CONSENSUS).fruits
    assert len(consensus) == 3
    assert consensus[0].navel == b_fruits[0].navel and consensus[0].navel.visible is False
    assert consensus[1].box == a_fruits[1].box and consensus[2].box == a_fruits[2].box

    actions = [e["action"] for e in project.audit_log(img)]
    for needed in ("save", "blind_compare", "dispute_open", "consensus", "dispute_resolve"):
        assert needed in actions, needed

    # exports default to consensus: the YOLO label holds bob's navel, marked occluded (v=1)
    rep = project.export("yolo", tmp_path / "yolo", progress=False)
    assert rep.from_consensus == 1
    got = _yolo_fruits(tmp_path / "yolo", project.image(img).path)
    assert len(got) == 3
    nav = got[0].navel
    assert (nav.x, nav.y) == pytest.approx((b_fruits[0].navel.x, b_fruits[0].navel.y), abs=1e-3)
    assert nav.visible is False
    assert (nav.x, nav.y) != pytest.approx((a_fruits[0].navel.x, a_fruits[0].navel.y), abs=1.0)


def test_identical_blind_annotations_open_nothing(project: Project) -> None:
    img = _ids(project)[1]
    project.save(img, "alice", _scene(), None)
    project.save(img, "bob", list(reversed(_scene())), None)
    out = blind_compare(project, img)
    assert out.dispute_ids == [] and out.comparison is not None and len(out.comparison.pairs) == 3
    assert project.image(img).state == "done" and project.dispute_count("open") == 0
    # after bob edits, the new revision is compared anew
    rb = project.head(img, "bob")
    project.save(img, "bob", [moved(_scene()[1], "stem", 0, 0, visible=False)], rb.id)
    out2 = blind_compare(project, img)
    assert not out2.already_compared
    causes = sorted(project.dispute(i).cause for i in out2.dispute_ids)
    assert causes == ["missed_fruit", "missed_fruit", "visibility"]


def test_cross_verification(project: Project, tmp_path: Path) -> None:
    img = _ids(project)[2]
    fruits = _scene()
    rev = project.save(img, "alice", fruits, None)
    with pytest.raises(ReviewError, match="own annotation"):
        cross_verify(project, img, "alice", rev.id, 0, "agreed")
    with pytest.raises(ReviewError, match="no proposal"):
        cross_verify(project, img, "bob", rev.id, 0, "agreed", proposal=fruits[0])

    v0, d0 = cross_verify(project, img, "bob", rev.id, 0, "disputed", moved(fruits[0], "navel", 15.0, 0.0),
                          "the hidden navel sits further right")
    v1, d1 = cross_verify(project, img, "bob", rev.id, 1, "agreed")
    v2, d2 = cross_verify(project, img, "bob", rev.id, 2, "disputed", None, "this is a leaf, not a fruit")
    extra = spheroid_fruit(700, 150, 120, 30, 80)
    v3, d3 = cross_verify(project, img, "bob", rev.id, None, "disputed", extra, "a fruit was missed")
    assert d1 is None and None not in (d0, d2, d3)
    assert [v.verdict for v in project.verdicts(img)] == ["disputed", "agreed", "disputed", "disputed"]
    queue = project.disputes("open")
    assert queue[0].id == d0 and queue[0].cause == "occluded_keypoint_position"
    assert queue[0].detail["comment"] == "the hidden navel sits further right" and queue[0].detail["mode"] == "cross"
    assert project.dispute(d2).cause == "missed_fruit" and project.dispute(d2).detail["only_in"] == "a"
    assert project.dispute(d3).detail["only_in"] == "b"

    resolve(project, d0, "bob", "b", "agreed in discussion with alice")
    resolve(project, d2, "alice", "b", "yes, a leaf")  # take the reviewer's side: no fruit
    final = resolve(project, d3, "alice", "b", "missed it")
    cons = final.fruits
    assert len(cons) == 3
    assert cons[0].navel.x == pytest.approx(fruits[0].navel.x + 15.0)
    assert cons[1].box == fruits[1].box and cons[2].box == extra.box
    assert project.image(img).state == "done"

    rep = project.export("yolo", tmp_path / "yolo", progress=False)
    assert rep.from_consensus == 1
    got = _yolo_fruits(tmp_path / "yolo", project.image(img).path)
    assert got[0].navel.x == pytest.approx(fruits[0].navel.x + 15.0, abs=1e-3)
    assert len(got) == 3


def test_reviewer_list_and_edit_resolution(project: Project) -> None:
    project.update_settings(reviewers=["bob", "rita"])
    img = _ids(project)[0]
    fruits = _scene()
    rev = project.save(img, "alice", fruits, None)
    with pytest.raises(ReviewError, match="not a reviewer"):
        cross_verify(project, img, "carol", rev.id, 0, "agreed")
    _, did = cross_verify(project, img, "bob", rev.id, 1, "disputed", fruits[1].model_copy(update={"orientation": Orientation.front}),
                          "navel faces us")
    assert project.dispute(did).cause == "orientation"
    with pytest.raises(ReviewError, match="may not settle"):
        resolve(project, did, "mallory", "a", "mine")
    edited = moved(fruits[1], "stem", 3.0, 0.0)
    for party in ("bob", "alice"):  # a reviewer who disputed, the annotator disputed: neither settles it
        with pytest.raises(ReviewError, match="may not settle"):
            resolve(project, did, party, "b", "I am right")
    cons = resolve(project, did, "rita", "edit", "neither: the stem is a bit to the right", edited=edited).fruits
    assert cons[1].stem == edited.stem and cons[1].orientation.value == "back"


def test_resolve_image_takes_one_side(project: Project) -> None:
    img = _ids(project)[1]
    project.save(img, "alice", _scene(), None)
    project.save(img, "bob", _scene()[:1], None)
    out = blind_compare(project, img)
    assert len(out.dispute_ids) == 2
    cons = resolve_image(project, img, "carol", "b", "bob is right: only one fruit is ripe enough to label")
    assert len(cons.fruits) == 1 and project.dispute_count("open") == 0
    assert {project.dispute(i).resolution_revision_id for i in out.dispute_ids} == {cons.id}


def test_two_people_resolving_one_image_at_once_lose_nothing(project: Project) -> None:
    img = _ids(project)[0]
    a = _scene()
    b = [moved(a[0], "navel", 15.0, 0.0), moved(a[1], "stem", 20.0, 0.0), moved(a[2], "stem", -20.0, 0.0)]
    project.save(img, "alice", a, None)
    project.save(img, "bob", b, None)
    ids = blind_compare(project, img).dispute_ids
    assert len(ids) == 3
    errors: list[BaseException] = []

    def settle(did: int, who: str) -> None:
        try:
            other = Project.open(project.root)
            try:
                resolve(other, did, who, "b", f"{who} checked it")
            finally:
                other.close()
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=settle, args=(d, f"r{k}")) for k, d in enumerate(ids)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    cons = project.head(img, CONSENSUS).fruits
    assert [f.stem for f in cons] == [f.stem for f in b] and cons[0].navel == b[0].navel
    assert len(project.history(img, CONSENSUS)) == 3


def test_blind_compare_all_equals_one_by_one(project: Project) -> None:
    from dfpe.review import compare_fruits
    from dfpe.review.compare import Thresholds

    ids = _ids(project)
    a = _scene()
    variants = [
        [moved(a[0], "navel", 15.0, 0.0), a[1]],
        [a[2], a[1].model_copy(update={"orientation": Orientation.front}), a[0], spheroid_fruit(100, 500, 100, 10, 0)],
    ]
    for img, b in zip(ids[:2], variants):
        project.save(img, "alice", a, None)
        project.save(img, "bob", b, None)
    outs = blind_compare_all(project, actor="lead", chunk=1)
    assert [o.image_id for o in outs] == ids[:2] and not any(o.already_compared for o in outs)
    th = Thresholds.from_settings(project.settings)
    for o, b in zip(outs, variants):
        want = [(d.cause, d.a_index, d.b_index, d.priority, d.causes) for d in compare_fruits(a, b, th).disputes()]
        got = [project.dispute(i) for i in o.dispute_ids]
        assert [(d.cause, d.detail["a_index"], d.detail["b_index"], d.priority, d.detail["causes"]) for d in got] == want
        assert all(d.created_by == "lead" for d in got)
    assert all(o.already_compared for o in blind_compare_all(project))


def test_a_fixed_disagreement_supersedes_its_old_dispute(project: Project) -> None:
    img = _ids(project)[2]
    a = _scene()
    project.save(img, "alice", a, None)
    rb = project.save(img, "bob", [a[0], moved(a[1], "stem", 25.0, 0.0), a[2]], None)
    (old,) = blind_compare(project, img).dispute_ids
    assert project.image(img).state == "disputed"
    # bob looks again and agrees with alice: the next comparison closes the stale dispute
    project.save(img, "bob", a, rb.id)
    out = blind_compare(project, img, actor="lead")
    assert out.dispute_ids == []
    d = project.dispute(old)
    assert d.status == "resolved" and d.resolution_revision_id is None and "superseded" in d.resolution_comment
    assert project.image(img).state == "done" and project.head(img, CONSENSUS) is None
    assert any(e["action"] == "dispute_superseded" for e in project.audit_log(img))
    from dfpe.review.summary import agreement_summary

    assert agreement_summary(project).disputes["superseded"] == 1
    # a disagreement that remains is disputed anew, against the new revisions
    rb2 = project.head(img, "bob")
    project.save(img, "bob", [a[0], a[1]], rb2.id)
    (new,) = blind_compare(project, img).dispute_ids
    assert project.dispute(new).b_revision_id == project.head(img, "bob").id


def test_a_party_cannot_settle_its_own_dispute_when_reviewers_are_accounts(project: Project) -> None:
    img = _ids(project)[2]
    project.save(img, "alice", _scene(), None)
    project.save(img, "bob", _scene()[:1], None)
    out = blind_compare(project, img)
    project.add_user("bob", "reviewer", "bob-password-1")  # bob became a reviewer: still a party here
    project.add_user("carol", "reviewer", "carol-password-1")
    for who in ("bob", "alice", "mallory"):
        with pytest.raises(ReviewError, match="may not settle"):
            resolve_image(project, img, who, "b", "mine is right")
        with pytest.raises(ReviewError, match="may not settle"):
            resolve(project, out.dispute_ids[0], who, "b", "mine is right")
    assert project.dispute_count("open") == len(out.dispute_ids)
    resolve_image(project, img, "carol", "b", "only one fruit is ripe enough to label")
    assert project.dispute_count("open") == 0


def test_annotators_in_order_first_labeller_first_with_or_without_a_snapshot(project: Project) -> None:
    from dfpe.review.workflow import annotators_in_order

    img = _ids(project)[0]
    for who in ("zed", "amy"):  # zed labels first: first, though "amy" sorts before it
        project.save(img, who, _scene(), base_revision_id=None)
    project.save(img, "zed", _scene()[:2], base_revision_id=project.head(img, "zed").id)  # a later head
    assert annotators_in_order(project, img) == ["zed", "amy"]
    assert annotators_in_order(project, img, project.image_snapshot(img)) == ["zed", "amy"]
    other = project.image_snapshot(_ids(project)[1])  # another image's snapshot is not used for this one
    assert annotators_in_order(project, img, other) == ["zed", "amy"]
