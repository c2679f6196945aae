"""``Project.image_snapshot``: what an image switch shows, read together, on SQLite and on
PostgreSQL. It must say exactly what the one-by-one reads say, and on PostgreSQL wait for the
server once for all of them (the statements pipelined), not once per statement."""

from __future__ import annotations

from pathlib import Path

import pytest

from dfpe.review.workflow import annotators_in_order
from dfpe.store import CONSENSUS, Project
from dfpe.store import review_queries as rq
from dfpe.store.snapshot import ImageSnapshot

from .store_fixtures import fruit, write_image


@pytest.fixture()
def proj(tmp_path: Path, new_project) -> Project:
    for i in range(3):
        write_image(tmp_path / "p" / "images" / f"img_{i}.jpg", 320, 240, seed=i)
    return new_project(tmp_path / "p", [tmp_path / "p" / "images"], progress=False)


def _busy_image(p: Project) -> int:
    """An image with something of every kind the snapshot reads."""
    img = p.page()[0].id
    p.save(img, "zed", [fruit(10), fruit(60)], base_revision_id=None)  # zed first, though amy sorts first
    p.save(img, "amy", [fruit(12)], base_revision_id=None)
    p.save(img, "zed", [fruit(10)], base_revision_id=p.head(img, "zed").id)
    p.save(img, CONSENSUS, [fruit(11)], base_revision_id=None)
    p.mark_no_fruit(img, "bob", base_revision_id=None)
    p.put_proposals(img, "m1", [fruit(100)])
    p.put_proposals(img, "m2", [fruit(120), fruit(150)])
    p.put_proposals(img, "m1", [fruit(101)])  # m1's newest set replaces its first
    p.flag_image(img, "blurry", "amy")
    p.skip_image(img, "bob", "too dark")
    p.add_comment(img, "amy", "two hide behind the leaf")
    p.add_comment(img, "zed", "agreed")
    return img


def test_the_snapshot_says_what_the_reads_one_by_one_say(proj: Project) -> None:
    img = _busy_image(proj)
    snap = proj.image_snapshot(img)
    assert isinstance(snap, ImageSnapshot) and snap.image_id == img
    assert snap.heads == proj.heads(img) and set(snap.heads) == {"amy", "bob", "zed", CONSENSUS}
    assert snap.first_revision_ids == rq.first_revision_ids(proj, img)
    assert snap.proposals == proj.proposals(img)
    assert [(q.model_name, len(q.fruits)) for q in snap.proposals] == [("m1", 1), ("m2", 2)]
    assert snap.proposals[0].fruits[0].box.x1 == 101
    assert snap.no_fruit == proj.no_fruit_annotators(img) == ["bob"]
    assert snap.flags == proj.image_flags(img) and [f.kind for f in snap.flags] == ["flag", "skip"]
    assert snap.comments == proj.image_notes(img, "comment") and [c.text for c in snap.comments] == \
        ["two hide behind the leaf", "agreed"]
    assert snap.head("zed") == proj.head(img, "zed") and snap.head("nobody") is None and snap.head(None) is None
    assert annotators_in_order(proj, img, snap) == annotators_in_order(proj, img) == ["zed", "amy", "bob"]


def test_an_untouched_image_has_an_empty_snapshot(proj: Project) -> None:
    img = proj.page()[2].id
    snap = proj.image_snapshot(img)
    assert (snap.heads, snap.first_revision_ids, snap.proposals, snap.no_fruit, snap.flags, snap.comments) == \
        ({}, {}, [], [], [], [])


def test_on_postgresql_the_snapshot_waits_for_the_server_once(tmp_path: Path, pg_cluster, monkeypatch) -> None:
    """(PostgreSQL only: SQLite runs in this process, there is no round trip to count.)"""
    import psycopg

    write_image(tmp_path / "p" / "images" / "img_0.jpg", 320, 240, seed=0)
    proj = Project.init(tmp_path / "p", [tmp_path / "p" / "images"], progress=False, db=pg_cluster.new_schema())
    try:
        img = _busy_image(proj)
        syncs = []
        real = psycopg.Pipeline.sync

        def counted(self) -> None:
            syncs.append(1)
            real(self)

        monkeypatch.setattr(psycopg.Pipeline, "sync", counted)
        snap = proj.image_snapshot(img)
        assert len(syncs) == 1, f"{len(syncs)} waits for the server, not one"
        assert len(snap.heads) == 4 and len(snap.comments) == 2
        syncs.clear()
        with proj.db.read():  # the same six reads one by one in a read transaction: six waits
            proj.heads(img), proj.proposals(img), proj.no_fruit_annotators(img)
            proj.image_flags(img), proj.image_notes(img, "comment"), rq.first_revision_ids(proj, img)
        assert len(syncs) == 6
    finally:
        proj.close()
