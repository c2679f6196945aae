"""The image list's pages (``Project.list_images``): every sort and filter, real SQLite."""

from __future__ import annotations

from pathlib import Path

import pytest

from dfpe.errors import DfpeError
from dfpe.store import NewImage, Project

from .store_fixtures import fruit


@pytest.fixture()
def proj(tmp_path: Path) -> Project:
    p = Project.init(tmp_path / "p", progress=False)
    p.register_images(NewImage(f"images/{name}.jpg", 320, 240, f"{i:064x}") for i, name in
                      enumerate(["e", "c", "a", "d", "b", "f"]))
    yield p
    p.close()


def test_sorts_filters_and_rows(proj: Project) -> None:
    ids = [r.id for r in proj.page()]
    proj.save(ids[0], "alice", [fruit(10), fruit(60), fruit(110)], base_revision_id=None)
    proj.save(ids[1], "alice", [fruit(10)], base_revision_id=None)
    proj.save(ids[1], "bob", [fruit(10), fruit(60)], base_revision_id=None)  # bob's is the latest head
    proj.mark_no_fruit(ids[2], "bob", base_revision_id=None)
    proj.flag_image(ids[3], "lens fogged", "carol")

    def order(**kw):
        return [r.image.id for r in proj.list_images(limit=100, **kw)]

    assert order() == ids
    assert order(sort="name") == [ids[k] for k in (2, 4, 1, 3, 0, 5)]
    assert order(sort="fruits", descending=True)[:3] == [ids[0], ids[1], ids[2]]
    assert order(sort="labellers", descending=True)[0] == ids[1]
    assert set(order(sort="state")[:3]) == {ids[3], ids[4], ids[5]}
    assert order(filter="flagged") == [ids[3]] and proj.list_count("flagged") == 1
    assert order(filter="mine", annotator="bob") == [ids[1], ids[2]]
    assert order(filter="unlabelled") == ids[3:]
    rows = {r.image.id: r for r in proj.list_images(limit=100)}
    assert rows[ids[1]].labelled_by == ("alice", "bob") and rows[ids[1]].n_fruits == 2
    assert rows[ids[2]].no_fruit and rows[ids[2]].n_fruits == 0
    assert rows[ids[3]].flagged and rows[ids[3]].n_fruits is None and rows[ids[3]].labelled_by == ()
    # paging: pages are disjoint and cover the list
    pages = [proj.list_images(sort="name", offset=k, limit=4) for k in (0, 4)]
    assert [r.image.id for page in pages for r in page] == order(sort="name")
    with pytest.raises(DfpeError, match="unknown sort"):
        proj.list_images(sort="size")
    with pytest.raises(DfpeError, match="unknown filter"):
        proj.list_images(filter="nope")
