"""Label QC as a navigation filter: the store walks a model's QC ranking highest first (ties by
image id), only above QC_ABOVE and without a blind pass's images; the app's Filter dropdown
"QC: model disagrees" makes Next/Prev, the position and Jump walk that list, says clearly
when there is no ranking yet, is refused to annotators and empty during a blind pass."""

from __future__ import annotations

import pytest

from app.image_list import QC_FILTER, QCList
from app.panels.navigation import QC_LABEL
from dfpe.store import Project
from dfpe.store.models import QC_ABOVE

from .app_harness import AppUnderTest, make_project, password_of
from .raw_client import RawClient, login_cookie, numbers_and_text


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    import importlib

    from app.panels import PANEL_MODULES

    for name in PANEL_MODULES:  # imported once here: a first connection on a busy machine is then quick
        importlib.import_module(name)
    a = AppUnderTest(make_project(tmp_path_factory.mktemp("qc") / "proj"),
                     users={"ann": "annotator", "rex": "reviewer"})
    yield a
    a.stop()


def _rank(project: Project, model: str) -> dict[str, int]:
    """QC scores on five labelled images: a tie, one the model fully agrees with (0)."""
    ids = sorted(it.image_id for it in project.export_items())
    assert len(ids) >= 5, "the sample project has labelled images"
    a, b, c, d, e = ids[:5]
    project.put_image_scores("qc", model, [(a, 0.9, {}), (b, 0.5, {}), (c, 0.5, {}), (d, 0.0, {}),
                                           (e, 1.7, {"disagreements": [{"kind": "missed_fruit", "weight": 1.7}]})],
                             clear=True)
    project.put_image_scores("uncertainty", model, [(d, 0.99, {})], clear=True)  # another ranking: not mixed in
    return {"a": a, "b": b, "c": c, "d": d, "e": e}


def _walk(project: Project, model: str, step: int, **kw) -> list[int]:
    out, at = [], None
    while (at := project.ranked_neighbour("qc", model, at, step, **kw)) is not None:
        out.append(at)
        assert len(out) < 50
    return out


def test_the_store_walks_a_ranking_highest_first_above_the_threshold(tmp_path):
    with Project.open(make_project(tmp_path / "proj")) as project:
        i = _rank(project, "m1")
        order = [i["e"], i["a"], i["b"], i["c"]]  # 1.7, 0.9, then the 0.5 tie by id; d (0) is left out
        assert QC_ABOVE == 0.0
        assert _walk(project, "m1", 1, above=QC_ABOVE) == order
        assert _walk(project, "m1", -1, above=QC_ABOVE) == order[::-1]
        assert [r.image_id for r in project.image_scores("qc", "m1", above=QC_ABOVE)] == order
        assert project.ranked_count("qc", "m1", above=QC_ABOVE) == 4
        assert [project.ranked_index("qc", "m1", x, above=QC_ABOVE) for x in order] == [0, 1, 2, 3]
        assert project.ranked_index("qc", "m1", i["d"], above=QC_ABOVE) is None
        # an image not in the list starts the walk at the top (Next) or the bottom (Prev)
        assert project.ranked_neighbour("qc", "m1", i["d"], 1, above=QC_ABOVE) == i["e"]
        assert project.ranked_neighbour("qc", "m1", i["d"], -1, above=QC_ABOVE) == i["c"]
        assert project.ranked_neighbour("qc", "m1", i["e"], 2, above=QC_ABOVE) == i["b"]
        assert _walk(project, "m1", 1) == [*order, i["d"]]  # without a threshold, 0 comes last
        ex = {i["a"]}
        assert _walk(project, "m1", 1, above=QC_ABOVE, exclude=ex) == [i["e"], i["b"], i["c"]]
        assert project.ranked_count("qc", "m1", above=QC_ABOVE, exclude=ex) == 3
        assert project.ranked_index("qc", "m1", i["b"], above=QC_ABOVE, exclude=ex) == 1
        assert project.ranked_count("qc", "other", above=QC_ABOVE) == 0
        assert project.ranked_neighbour("qc", "other", None, 1) is None

        walk = QCList(project, "m1")
        assert walk.ranked() and walk.count() == 4
        assert [walk.at(k).id for k in range(4)] == order and walk.at(4) is None
        assert walk.neighbour(i["e"], 1).id == i["a"] and walk.contains(i["c"]) and not walk.contains(i["d"])
        hidden = QCList(project, "m1", hidden=True)
        assert hidden.count() == 0 and hidden.neighbour(None, 1) is None and hidden.index_of(i["e"]) is None
        assert not QCList(project, "other").ranked()


def _panel(s, name: str):
    return next(p for p in s.panels if type(p).__name__ == name)


def _choose(c: RawClient, nav, label: str) -> None:
    """What picking ``label`` in the Filter dropdown runs on the server."""
    def pick() -> None:
        nav.filter.value = label
        nav._set_filter()
    c.run(pick)


def test_the_qc_filter_walks_the_ranking_and_says_when_there_is_none(app):
    project = app.app.project
    cookie, _ = login_cookie(app.app.port, "rex", password_of("rex"))
    c = RawClient(app.app, cookie)
    try:
        s = c.session
        nav = _panel(s, "NavigationPanel")
        model = app.app.model.name
        assert QC_LABEL in nav.filter.options
        # no ranking yet: the filter says so, and how to make one
        _choose(c, nav, QC_LABEL)
        assert s.filter == QC_FILTER and s.image is None and s.count == 0
        assert "No ranking yet" in nav.where.content and "Rank images" in nav.where.content
        _, text = numbers_and_text(c.frames)
        assert "No ranking yet" in text, "a notification says so too"
        c.run(lambda: s.step(1))
        assert s.image is None

        i = _rank(project, model)
        order = [i["e"], i["a"], i["b"], i["c"]]
        _choose(c, nav, "all")
        c.run(lambda: s.show(project.image(i["d"])))  # a label the model agrees with: not in the list
        _choose(c, nav, QC_LABEL)
        assert s.image.id == order[0] and (s.index, s.count) == (0, 4)
        assert "1 / 4" in nav.where.content
        seen = [s.image.id]
        for _ in range(3):
            c.run(lambda: s.step(1))
            seen.append(s.image.id)
        assert seen == order, "Next walks the most disagreement first"
        assert (s.index, s.count) == (3, 4) and "4 / 4" in nav.where.content
        c.run(lambda: s.step(1))  # the end: stays
        assert s.image.id == order[-1]
        c.run(lambda: s.step(-1))
        c.run(lambda: s.step(-1))
        assert s.image.id == order[1] and s.index == 1
        c.run(lambda: s.jump("#3"))
        assert s.image.id == order[2] and s.index == 2
        # switching filters keeps an image that is in the new list
        _choose(c, nav, "all")
        _choose(c, nav, QC_LABEL)
        assert s.image.id == order[2] and s.index == 2

        # the Q walk uses the same threshold: the label the model agrees with is never shown
        _choose(c, nav, "all")
        c.run(lambda: s.show(project.image(i["d"])))
        s.ranked_seen.clear()
        q = []
        for _ in range(5):
            c.run(lambda: s.next_ranked("qc"))
            q.append(s.image.id)
        assert q[:4] == order and i["d"] not in q

        # everything ranked agrees with the model: the filter says so
        project.put_image_scores("qc", model, [(x, 0.0, {}) for x in order], clear=True)
        _choose(c, nav, QC_LABEL)
        assert s.image is None and "agrees with every ranked label" in nav.where.content
        _rank(project, model)

        # a blind pass sees none of it
        rp = _panel(s, "ReviewPanel")
        _choose(c, nav, "all")
        c.run(lambda: rp.set_mode("blind"))
        _choose(c, nav, QC_LABEL)
        assert s.count == 0 and "blind second pass" in nav.where.content
        c.run(lambda: rp.set_mode("off"))
        c.run(lambda: s.set_filter(QC_FILTER))
        assert s.count == 4 - len(set(order) & s.blind_images)
    finally:
        c.close()


def test_an_annotator_is_refused_the_qc_filter_and_the_dropdown_says_so(app):
    cookie, _ = login_cookie(app.app.port, "ann", password_of("ann"))
    c = RawClient(app.app, cookie)
    try:
        s = c.session
        nav = _panel(s, "NavigationPanel")
        _choose(c, nav, QC_LABEL)
        assert s.filter == "all" and nav.filter.value == "all" and s.image is not None
        _, text = numbers_and_text(c.frames)
        assert "needs the reviewer role" in text
    finally:
        c.close()
