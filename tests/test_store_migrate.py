"""`dfpe migrate-store`: SQLite → PostgreSQL → SQLite loses nothing, and refuses to half-copy."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from dfpe.store import Project, StoreError
from dfpe.store import review_queries as rq
from dfpe.store.migrate import checksum, migrate_store, open_store

from .store_fixtures import fruit, write_image


def _dfpe(*args: str) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).parent / "dfpe"
    return subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=300)


def _rich_project(root: Path) -> Project:
    """Every table holds rows: revisions (with an undo), audit, verdicts, disputes (one
    resolved into consensus), proposals, settings, users, a model and its scores."""
    imgs = root / "images"
    for i in range(5):
        write_image(imgs / f"im{i}.jpg", 320, 240, seed=i)
    p = Project.init(root, [imgs], progress=False)
    ids = [r.id for r in p.page()]
    p.update_settings(second_pass_fraction=1.0, m=1.5)
    a = p.save(ids[0], "alice", [fruit(10), fruit(100)], None)
    a2 = p.save(ids[0], "alice", [fruit(11), fruit(100)], a.id)
    p.undo(ids[0], "alice", base_revision_id=a2.id)
    b = p.save(ids[0], "bob", [fruit(12), fruit(101)], None)
    with p.db.write() as conn:
        rq.record_comparison(conn, ids[0], a.id, b.id, "carol", {"pairs": 2})
    c = p.save(ids[1], "alice", [fruit(20)], None)
    p.add_verdict(ids[1], "carol", c.id, 0, "disputed", proposal=fruit(21), comment="box too wide")
    d = p.open_dispute(ids[1], "iou", {"causes": ["iou", "orientation"], "mode": "cross"}, c.id, None, 5)
    p.resolve_dispute(d, "carol", [fruit(21)], "carol's box")
    p.open_dispute(ids[2], "orientation", {}, p.save(ids[2], "bob", [fruit(30)], None).id, None, 1)
    p.put_proposals(ids[3], "m1", [fruit(40).model_copy(update={"confidence": 0.75})])
    p.add_user("carol", "reviewer", "correct horse battery")
    weights = root / "w.onnx"
    weights.write_bytes(b"not really onnx, but bytes")
    p.register_model("m1", weights, "yolo-onnx", info={"epochs": 3})
    p.put_image_scores("uncertainty", "m1", [(ids[3], 0.125, {"n": 1}), (ids[4], 0.5, {})])
    return p


def test_sqlite_to_postgres_and_back_loses_nothing(tmp_path: Path, pg_cluster) -> None:
    proj = tmp_path / "proj"
    p = _rich_project(proj)
    before = (p.status_counts(), p.audit_log(), p.disputes(status=None), p.users(), p.models())
    assert before[0]["open_disputes"] == 1  # a kept count (schema 8), copied as it is
    p.close()
    dsn = pg_cluster.new_schema()
    r = _dfpe("migrate-store", str(proj), dsn)
    assert r.returncode == 0, r.stderr + r.stdout
    sums = [line.split("sha256:")[1].split()[0] for line in r.stdout.splitlines() if "sha256:" in line]
    assert len(sums) == 2 and sums[0] == sums[1] and "checksums identical" in r.stdout
    assert "  revisions: 6" in r.stdout and "  users: 1" in r.stdout and "  audit:" in r.stdout
    # and back into a new SQLite file: the same checksum a third time
    back = tmp_path / "back.sqlite"
    r2 = _dfpe("migrate-store", dsn, str(back))
    assert r2.returncode == 0, r2.stderr + r2.stdout
    assert sums[0] in r2.stdout and r2.stdout.count(sums[0]) == 2
    # the folder switched to PostgreSQL answers as before, and keeps working
    r3 = _dfpe("migrate-store", str(proj), pg_cluster.new_schema(), "--use")
    assert r3.returncode == 0 and "now uses PostgreSQL" in r3.stdout, r3.stderr
    assert (proj / ".dfpe" / "store.json").is_file() and (proj / ".dfpe" / "project.sqlite.migrated").is_file()
    with Project.open(proj) as q:
        assert q.backend == "postgres"
        assert (q.status_counts(), q.audit_log(), q.disputes(status=None), q.users(), q.models()) == before
        assert q.status_counts() == q.status_counts(exact=True)
        iid = q.page()[0].id
        head = q.head(iid, "alice")
        new = q.save(iid, "alice", [fruit(60)], head.id)
        assert new.id == before[0]["revisions"] + 1 and new.parent_id == head.id  # ids go on after the copied ones
        q.open_dispute(iid, "iou", {}, new.id, None)  # the copy's count triggers are on: it goes on from 1
        assert q.status_counts()["open_disputes"] == 2 and q.status_counts() == q.status_counts(exact=True)
        assert q.verify_password("carol", "correct horse battery") is not None
        assert q.settings.m == 1.5
    import psycopg

    with psycopg.connect(dsn, autocommit=True) as conn:  # the copy's triggers are back on
        with pytest.raises(psycopg.errors.RaiseException, match="append-only"):
            conn.execute("DELETE FROM audit")
    conn2 = sqlite3.connect(back)
    with pytest.raises(sqlite3.DatabaseError, match="append-only"):
        conn2.execute("UPDATE revisions SET payload = '[]'")
    conn2.close()


def test_refuses_a_destination_that_holds_a_project(tmp_path: Path, pg_cluster) -> None:
    p = _rich_project(tmp_path / "a")
    p.close()
    dsn = pg_cluster.new_schema()
    migrate_store(tmp_path / "a", dsn)
    with pytest.raises(StoreError, match="not empty"):
        migrate_store(tmp_path / "a", dsn)
    with pytest.raises(StoreError, match="exists already"):
        migrate_store(dsn, tmp_path / "a" / ".dfpe" / "project.sqlite")
    # a refused copy into a new file leaves no file behind
    other = Project.init(tmp_path / "b", [], progress=False, db=pg_cluster.new_schema())
    other.close()
    with pytest.raises(StoreError, match="not a DFPE project"):
        migrate_store(pg_cluster.new_schema(), tmp_path / "x.sqlite")
    assert not (tmp_path / "x.sqlite").exists()
    db = open_store(dsn)
    first = checksum(db)
    db.close()
    db = open_store(tmp_path / "a")
    assert checksum(db).digest == first.digest
    db.close()


def test_a_v7_project_is_upgraded_then_copied_with_its_open_disputes_count(tmp_path: Path, pg_cluster) -> None:
    """The copy reads the source at the current schema (opening it migrates it), so the kept
    open-disputes count the upgrade derived travels, and the checksums of both sides agree."""
    from .test_store_counts import _v7_project

    n_open, _ = _v7_project(tmp_path / "old", None)
    dsn = pg_cluster.new_schema()
    there = migrate_store(tmp_path / "old", dsn)
    back = migrate_store(dsn, tmp_path / "back.sqlite")
    assert there.identical and back.identical and back.dest_sum.digest == there.source_sum.digest
    for spec in (dsn, tmp_path / "back.sqlite"):
        db = open_store(spec)
        assert db.conn.execute("SELECT n FROM stats WHERE key = 'open_disputes'").fetchone()[0] == n_open
        db.close()
    with Project.open(tmp_path / "back.sqlite") as q:
        assert q.status_counts()["open_disputes"] == n_open and q.status_counts() == q.status_counts(exact=True)
