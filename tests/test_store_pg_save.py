"""A save on PostgreSQL in one round trip: the writes queued behind a guard that the server
checks (the head is the caller's base, the image has the size the fruits were validated
against, the save changes something). When the guard fails nothing is written and the
careful path gives the answer it always gave: ConflictError, the head unchanged, or the
fruits checked against the image's real size. Two Project objects on one schema stand for
two app processes."""

from __future__ import annotations

from pathlib import Path

import pytest

from dfpe.errors import ConflictError
from dfpe.store import AnnotationError, Project

from .store_fixtures import fruit, write_image


@pytest.fixture()
def two(tmp_path: Path, pg_cluster):
    write_image(tmp_path / "p" / "images" / "img_0.jpg", 320, 240, seed=0)
    dsn = pg_cluster.new_schema()
    a = Project.init(tmp_path / "p", [tmp_path / "p" / "images"], progress=False, db=dsn)
    b = Project.open(tmp_path / "p")
    try:
        yield a, b, a.page()[0].id  # page() reads the image row: its size is known to ``a``
    finally:
        a.close()
        b.close()


@pytest.fixture()
def waits(monkeypatch) -> list[int]:
    """Each time a save waited for a result before its commit (psycopg's pipeline sync)."""
    import psycopg  # here: without it the pg_cluster fixture skips (or, under DFPE_REQUIRE_PG, fails)

    out: list[int] = []
    real = psycopg.Pipeline.sync

    def counted(self) -> None:
        out.append(1)
        real(self)

    monkeypatch.setattr(psycopg.Pipeline, "sync", counted)
    return out


def test_a_save_of_a_known_image_waits_for_nothing_before_its_commit(two, waits) -> None:
    a, _, img = two
    first = a.save(img, "alice", [fruit(10)], base_revision_id=None)
    second = a.save(img, "alice", [fruit(20)], base_revision_id=first.id)
    assert waits == []
    assert a.head(img, "alice") == second and second.parent_id == first.id and second.fruits[0].box.x1 == 20
    assert [e["action"] for e in a.audit_log(limit=10) if e["revision_id"] in (first.id, second.id)] == ["save"] * 2


def test_a_save_of_an_image_never_read_reads_it_first(two, waits) -> None:
    _, b, img = two  # b has not read the image: the careful path, one wait, then b knows its size
    rev = b.save(img, "bob", [fruit(10)], base_revision_id=None)
    assert len(waits) == 1 and b.known_sizes[img] == (320, 240)
    b.save(img, "bob", [fruit(11)], base_revision_id=rev.id)
    assert len(waits) == 1


def test_a_stale_base_from_another_process_is_refused_and_writes_nothing(two, waits) -> None:
    a, b, img = two
    mine = a.save(img, "alice", [fruit(10)], base_revision_id=None)
    theirs = b.save(img, "alice", [fruit(30)], base_revision_id=mine.id)  # the other process saved first
    n = len(a.history(img, "alice"))
    with pytest.raises(ConflictError) as info:
        a.save(img, "alice", [fruit(20)], base_revision_id=mine.id)
    assert info.value.head_revision_id == theirs.id and info.value.base_revision_id == mine.id
    assert len(a.history(img, "alice")) == n and a.head(img, "alice") == theirs


def test_a_save_that_changes_nothing_writes_nothing(two) -> None:
    a, _, img = two
    rev = a.save(img, "alice", [fruit(10)], base_revision_id=None)
    assert a.save(img, "alice", [fruit(10)], base_revision_id=rev.id) == rev
    assert len(a.history(img, "alice")) == 1
    changed = a.save(img, "alice", [fruit(10)], base_revision_id=rev.id, comment="checked twice")
    assert changed.id != rev.id and changed.comment == "checked twice"


def test_fruits_are_checked_against_the_image_s_real_size(two) -> None:
    a, _, img = two
    a.known_sizes[img] = (3200, 2400)  # a stale size: the image has changed since it was read
    with pytest.raises(AnnotationError):
        a.save(img, "alice", [fruit(1000)], base_revision_id=None)  # inside 3200 wide, outside the real 320
    assert a.head(img, "alice") is None and a.known_sizes[img] == (320, 240)
    a.known_sizes[img] = (300, 200)  # too small a size: refused on it, then saved on the real one
    rev = a.save(img, "alice", [fruit(280, 180)], base_revision_id=None)
    assert a.head(img, "alice") == rev
