"""``image_count`` reads the trigger-kept counts where they hold a filter: it must still say
what the list holds, for every filter, after every kind of change, on both backends. The
open disputes are kept the same way (schema version 8) and must agree with a scan."""

from __future__ import annotations

from pathlib import Path

import pytest

from dfpe.store import NewImage, Project
from dfpe.store.images import FILTERS

from .store_fixtures import fruit, write_image


def _agree(p: Project) -> None:
    for flt in FILTERS:
        for who in (None, "alice", "bob", "carol", "consensus"):
            if flt == "mine" and who is None:
                continue
            listed = len(p.page(flt, who, limit=10_000))
            assert p.image_count(flt, who) == listed, (flt, who)


def test_image_count_agrees_with_the_list_for_every_filter(tmp_path: Path, new_project) -> None:
    imgs = tmp_path / "imgs"
    for i in range(6):
        write_image(imgs / f"a{i}.jpg", 320, 240, seed=i)
    p = new_project(tmp_path / "proj", [imgs], progress=False)
    ids = [r.id for r in p.page()]
    _agree(p)
    a = p.save(ids[0], "alice", [fruit(10)], None)
    p.save(ids[1], "alice", [fruit(10)], None)
    b = p.save(ids[1], "bob", [fruit(12)], None)
    p.save(ids[2], "bob", [fruit(12)], None)
    _agree(p)
    p.undo(ids[2], "bob")  # back to nothing: no longer bob's
    d = p.open_dispute(ids[1], "iou", {}, p.head(ids[1], "alice").id, b.id, 5)
    _agree(p)
    p.resolve_dispute(d, "carol", [fruit(11)], "settled")  # a consensus head: done
    p.update_settings(second_pass_fraction=1.0)  # every labelled-once image asks for a second pass
    _agree(p)
    (imgs / "a5.jpg").unlink()
    p.check_integrity(progress=False)  # a missing file: problems
    p.save(ids[0], "alice", [fruit(20)], a.id)
    _agree(p)
    assert p.image_count("problems") == 1 and p.image_count("done") == 1
    assert p.image_count("mine", "consensus") == 1  # consensus has a head, though the counts leave it out


def _open_disputes_agree(p: Project, expected: int) -> None:
    """The kept count, a scan of the table and the queue itself all say ``expected``."""
    kept = p.status_counts()
    assert kept["open_disputes"] == expected
    assert kept == p.status_counts(exact=True)
    assert p.dispute_count("open") == expected == len(p.disputes("open", limit=10_000))


def test_open_disputes_count_follows_open_resolve_reopen_delete(tmp_path: Path, new_project) -> None:
    p = new_project(tmp_path / "p", progress=False)
    p.register_images([NewImage(f"i/{k}.jpg", 200, 200, f"{k:064x}") for k in range(3)])
    ids = [r.id for r in p.page()]
    revs = [p.save(i, "alice", [fruit(10)], None).id for i in ids]
    _open_disputes_agree(p, 0)
    d = [p.open_dispute(ids[0], "iou", {}, revs[0], None, 1), p.open_dispute(ids[0], "orientation", {}, revs[0], None),
         p.open_dispute(ids[1], "iou", {}, revs[1], None), p.open_dispute(ids[2], "iou", {}, revs[2], None)]
    _open_disputes_agree(p, 4)
    p.resolve_dispute(d[2], "carol", [fruit(11)], "settled")
    _open_disputes_agree(p, 3)
    p.resolve_dispute(d[0], "carol", [fruit(12)], "both", close_image_disputes=True)  # closes d[1] too
    _open_disputes_agree(p, 1)
    with pytest.raises(RuntimeError):  # a rolled-back transaction leaves the count as it was
        with p.db.write():
            p.open_dispute(ids[1], "iou", {}, revs[1], None)
            raise RuntimeError("abandoned")
    _open_disputes_agree(p, 1)
    with p.db.write() as conn:  # reopened (no API does it; a maintenance script could)
        conn.execute("UPDATE disputes SET status = 'open', resolved_at = NULL WHERE id IN (?, ?)", (d[0], d[2]))
        conn.execute("UPDATE disputes SET priority = 9 WHERE id = ?", (d[3],))  # not a status change
        conn.execute("UPDATE disputes SET status = 'open' WHERE id = ?", (d[3],))  # open already
    _open_disputes_agree(p, 3)
    with p.db.write() as conn:
        conn.execute("DELETE FROM disputes WHERE id IN (?, ?)", (d[3], d[1]))  # one open, one resolved
    _open_disputes_agree(p, 2)


def _v7_project(root: Path, dsn: str | None) -> tuple[int, int]:
    """A project made by the store at schema version 7, before the open disputes were kept
    (the real migrations up to 7, then work through the API); returns (open, resolved)."""
    from dfpe.store import db as dbmod
    from dfpe.store import pg as pgmod

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(dbmod, "SCHEMA_VERSION", 7)
        mp.setattr(pgmod, "SCHEMA_VERSION", 7)
        p = Project.init(root, [], progress=False, db=dsn)
        p.register_images([NewImage(f"i/{k}.jpg", 200, 200, f"{k:064x}") for k in range(4)])
        ids = [r.id for r in p.page()]
        for k, iid in enumerate(ids):
            rev = p.save(iid, "alice", [fruit(10)], None).id
            for cause in ("iou", "orientation")[: 1 + k % 2]:
                p.open_dispute(iid, cause, {}, rev, None)
        p.resolve_dispute(p.disputes(image_id=ids[1])[0].id, "carol", [fruit(11)], "settled", close_image_disputes=True)
        p.resolve_dispute(p.disputes(image_id=ids[2])[0].id, "carol", [fruit(12)], "settled")
        conn = p.db.conn
        version = (conn.execute("PRAGMA user_version") if dsn is None
                   else conn.execute(f"SELECT version FROM {pgmod.VERSION_TABLE}")).fetchone()[0]
        assert version == 7
        assert conn.execute("SELECT count(*) FROM stats WHERE key = 'open_disputes'").fetchone()[0] == 0
        p.close()
    return 3, 3  # 6 opened on images 0-3 (1, 2, 1, 2); image 1's two and one of image 2's resolved


def test_opening_a_v7_project_counts_its_open_disputes(tmp_path: Path, backend: str, pg_dsn: str | None) -> None:
    from dfpe.store.db import SCHEMA_VERSION

    assert SCHEMA_VERSION == 8
    n_open, n_resolved = _v7_project(tmp_path / "p", pg_dsn)
    with Project.open(tmp_path / "p") as p:  # migrates to the current version
        assert p.integrity_check() == "ok"
        assert p.db.conn.execute("SELECT n FROM stats WHERE key = 'open_disputes'").fetchone()[0] == n_open
        _open_disputes_agree(p, n_open)
        assert p.dispute_count("resolved") == n_resolved
        last = p.disputes("open")[-1]
        p.resolve_dispute(last.id, "carol", [fruit(13)], "settled")  # the new triggers keep it from here
        _open_disputes_agree(p, n_open - 1)
        iid = p.page()[1].id
        p.open_dispute(iid, "iou", {}, p.head(iid, "alice").id, None)
        _open_disputes_agree(p, n_open)


def test_status_scans_no_table_that_grows_with_the_project(tmp_path: Path) -> None:
    """What ``dfpe status`` asks the store (``status_counts``, ``flag_counts``) is two statements
    that SQLite plans as index searches and a walk of the small ``stats`` table: never a scan of
    images, heads, disputes or notes. (Before: "done with no fruit" walked every head, 4 MB
    read at 200,000 images; the open disputes were counted on every call.)"""
    p = Project.init(tmp_path / "p", [], progress=False)
    p.register_images([NewImage(f"i/{k}.jpg", 200, 200, f"{k:064x}") for k in range(4)])
    ids = [r.id for r in p.page()]
    rev = p.save(ids[0], "alice", [fruit(10)], None)
    p.open_dispute(ids[0], "iou", {}, rev.id, None)
    p.mark_no_fruit(ids[1], "alice", base_revision_id=None)
    p.mark_no_fruit(ids[1], "bob", base_revision_id=None)  # one image, however many say so
    p.flag_image(ids[2], "blurry", "bob")
    p.skip_image(ids[3], "alice", "too dark")
    p.add_comment(ids[3], "bob", "ask carol")
    conn = p.db.conn
    asked: list[str] = []
    conn.set_trace_callback(asked.append)
    counts = {**p.status_counts(), **p.flag_counts()}
    conn.set_trace_callback(None)
    assert len(asked) == 2, asked
    assert {k: counts[k] for k in ("open_disputes", "no_fruit", "flagged", "skipped", "comments")} == \
        {"open_disputes": 1, "no_fruit": 1, "flagged": 1, "skipped": 1, "comments": 1}
    scans = [(sql, row[3]) for sql in asked for row in conn.execute("EXPLAIN QUERY PLAN " + sql)
             if row[3].startswith("SCAN") and row[3] not in ("SCAN stats", "SCAN CONSTANT ROW")]
    assert scans == []
    p.close()
