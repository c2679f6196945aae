"""What only the PostgreSQL backend has: its migrations, its write lock, its settings file.

(Everything else runs on both backends through the ``backend`` parameter of the store tests.)
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest

from dfpe.store import NewImage, Project, StoreError

from .store_fixtures import fruit


def test_migration_from_v1(pg_cluster) -> None:
    """A database left at version 1 is brought to the current version by the translated scripts."""
    import psycopg

    from dfpe.store import db as dbmod
    from dfpe.store.dialect import script_to_pg
    from dfpe.store.pg import VERSION_TABLE, PgDatabase

    dsn = pg_cluster.new_schema()
    with psycopg.connect(dsn, autocommit=True) as c:
        for stmt in script_to_pg(dbmod.MIGRATIONS[0]):
            c.execute(stmt)
        c.execute(f"CREATE TABLE {VERSION_TABLE} (version INTEGER NOT NULL)")
        c.execute(f"INSERT INTO {VERSION_TABLE} VALUES (1)")
        c.execute("INSERT INTO images (path, sha256, width, height, added_at, n_labelled, state) "
                  "VALUES ('a.jpg', 'x', 10, 10, 'now', 1, 'second_pass')")
        c.execute("INSERT INTO revisions (image_id, annotator, author, created_at, provenance, n_fruits, payload) "
                  "VALUES (1, 'alice', 'alice', 'now', 'manual', 0, '[]')")
        c.execute("INSERT INTO heads VALUES (1, 'alice', 1)")
    d = PgDatabase(dsn)
    assert d.schema_version() == dbmod.SCHEMA_VERSION
    assert d.conn.execute("SELECT sole_annotator, state FROM images").fetchone() == ("alice", "labelled")
    assert d.integrity_check() == "ok"
    d.close()
    with psycopg.connect(dsn, autocommit=True) as c:
        c.execute(f"UPDATE {VERSION_TABLE} SET version = {dbmod.SCHEMA_VERSION + 1}")
    with pytest.raises(StoreError, match="newer"):
        PgDatabase(dsn)


def test_writers_wait_for_the_lock_then_fail_clearly(tmp_path: Path, pg_cluster, monkeypatch) -> None:
    import psycopg

    from dfpe.store import db as dbmod

    p = Project.init(tmp_path / "p", [], progress=False, db=pg_cluster.new_schema())
    p.register_images([NewImage("a.jpg", 100, 100, "0" * 64)])
    iid = p.page()[0].id
    other = psycopg.connect(p.db.dsn)  # another process mid-write holds the project's write lock
    other.execute("SELECT pg_advisory_xact_lock(%s)", [p.db._lock_key])
    threading.Timer(0.5, other.commit).start()
    t = time.monotonic()
    p.save(iid, "alice", [fruit(10)], None)  # waits for the lock instead of failing
    assert time.monotonic() - t >= 0.4
    monkeypatch.setattr(dbmod, "BUSY_TIMEOUT_MS", 200)
    other.execute("SELECT pg_advisory_xact_lock(%s)", [p.db._lock_key])
    with pytest.raises(StoreError, match="write lock"):
        p.save(iid, "alice", [fruit(20)], p.head(iid, "alice").id)
    other.rollback()
    other.close()
    assert [f.box.x1 for f in p.head(iid, "alice").fruits] == [10]
    p.save(iid, "alice", [fruit(30)], p.head(iid, "alice").id)  # and writable again
    p.close()


def test_folder_records_the_dsn_and_open_errors_are_clear(tmp_path: Path, pg_cluster) -> None:
    dsn = pg_cluster.new_schema()
    p = Project.init(tmp_path / "p", [], progress=False, db=dsn)
    p.close()
    store = tmp_path / "p" / ".dfpe" / "store.json"
    assert json.loads(store.read_text()) == {"backend": "postgres", "dsn": dsn}
    assert not (tmp_path / "p" / ".dfpe" / "project.sqlite").exists()
    with pytest.raises(StoreError, match="already a DFPE project"):
        Project.init(tmp_path / "p", [], progress=False, db=dsn)
    with pytest.raises(StoreError, match="already holds a DFPE project"):
        Project.init(tmp_path / "q", [], progress=False, db=dsn)  # a second folder on the same database
    with pytest.raises(StoreError, match="postgresql://"):
        Project.init(tmp_path / "r", [], progress=False, db="mysql://x")
    store.write_text("{not json")
    with pytest.raises(StoreError, match="store.json: not a readable store settings file"):
        Project.open(tmp_path / "p")
    dead = dsn.replace(f":{pg_cluster.port}/", ":1/")
    store.write_text(json.dumps({"dsn": dead}))
    with pytest.raises(StoreError, match="cannot connect to PostgreSQL"):
        Project.open(tmp_path / "p")
    store.write_text(json.dumps({"dsn": pg_cluster.new_schema()}))  # reachable, but no project there
    with pytest.raises(StoreError, match="not a DFPE project"):
        Project.open(tmp_path / "p")


def test_password_is_not_shown_in_messages() -> None:
    from dfpe.store.pg import redact

    assert redact("postgresql://dfpe:s3cret@db.example:5432/lab") == "postgresql://dfpe:***@db.example:5432/lab"
    assert redact("postgresql://dfpe@db/lab") == "postgresql://dfpe@db/lab"


def test_missing_postgres_fails_where_it_is_required(monkeypatch) -> None:
    """CI sets DFPE_REQUIRE_PG=1: there a missing server or driver is a failure, not a skip."""
    from . import pg

    monkeypatch.setattr(pg, "REQUIRE", True)
    with pytest.raises(pytest.fail.Exception, match="DFPE_REQUIRE_PG=1"):
        pg.unavailable("initdb/pg_ctl not found")
    monkeypatch.setattr(pg, "REQUIRE", False)
    with pytest.raises(pytest.skip.Exception):
        pg.unavailable("initdb/pg_ctl not found")


_LATER = """
CREATE TABLE later_flags (
    id         INTEGER PRIMARY KEY,
    image_id   INTEGER NOT NULL REFERENCES images(id),
    flag       TEXT NOT NULL CHECK (flag IN ('blurry', 'occluded')),  -- what is wrong
    created_at TEXT NOT NULL,
    weight     REAL
);
CREATE UNIQUE INDEX later_flags_one ON later_flags(image_id, flag);
CREATE TABLE later_totals (flag TEXT PRIMARY KEY, n INTEGER NOT NULL) WITHOUT ROWID;
CREATE TRIGGER later_flags_no_update BEFORE UPDATE ON later_flags
    BEGIN SELECT RAISE(ABORT, 'flags are append-only'); END;
CREATE TRIGGER later_flags_count AFTER INSERT ON later_flags WHEN NEW.flag IS NOT 'x' BEGIN
    INSERT INTO later_totals (flag, n) VALUES (NEW.flag, 1) ON CONFLICT (flag) DO UPDATE SET n = n + excluded.n;
END;
"""


def test_a_later_sqlite_migration_translates_as_written(tmp_path: Path, pg_cluster) -> None:
    """A schema version written for SQLite only (tables, an identity id, triggers, upserts)
    runs on PostgreSQL through the dialect, and its queries as the store would write them."""
    import psycopg

    from dfpe.store.dialect import Schema, script_to_pg, split_sql, to_pg

    dsn = pg_cluster.new_schema()
    Project.init(tmp_path / "p", [], progress=False, db=dsn).close()
    with psycopg.connect(dsn, autocommit=True) as c:
        for stmt in script_to_pg(_LATER):
            c.execute(stmt)
        c.execute("INSERT INTO images (path, sha256, width, height, added_at) VALUES ('a.jpg', 'x', 1, 1, 'now')")
        schema = Schema()
        for stmt in split_sql(_LATER):
            schema.learn(stmt)
        assert "later_flags" in schema.identity and schema.primary_keys["later_totals"] == ["flag"]
        sql, wants_id = to_pg("INSERT INTO later_flags (image_id, flag, created_at) VALUES (?, ?, ?)")
        assert sql.endswith("VALUES (%s, %s, %s)") and not wants_id  # not a table of the shipped schema
        for flag in ("blurry", "blurry", "occluded"):
            c.execute(to_pg("INSERT OR IGNORE INTO later_flags (image_id, flag, created_at) VALUES (?, ?, ?)")[0],
                      [1, flag, "now"])
        assert c.execute("SELECT flag, n FROM later_totals ORDER BY flag").fetchall() == [("blurry", 1), ("occluded", 1)]
        with pytest.raises(psycopg.errors.RaiseException, match="append-only"):
            c.execute("UPDATE later_flags SET flag = 'occluded'")
        row = c.execute(to_pg("SELECT count(*) FROM later_flags WHERE flag LIKE ? AND weight IS NOT ?")[0],
                        ["BLUR%", 1.0]).fetchone()
        assert row == (1,)  # LIKE ignores case and IS NOT is null-safe (NULL differs from 1.0), as in SQLite


_INSERT_IMAGE = ("INSERT INTO images (path, sha256, width, height, grp, file_size, file_mtime, added_at, second_pass) "
                 "VALUES (?, ?, ?, ?, ?, NULL, NULL, 'now', 0)")


def test_a_trigger_toggle_then_prepared_batches_in_one_pipelined_transaction(tmp_path: Path, pg_cluster) -> None:
    """psycopg drops its prepared-statement cache when an ``ALTER``'s result comes in and then
    sends ``DEALLOCATE ALL``; in pipeline mode that result is read late, after the next
    ``executemany`` prepared its INSERT, so the server forgot a statement the cache still
    named and the next batch failed (``prepared statement "_pg3_4" does not exist``, a bulk
    load of 45,000 images). The batches must run and run prepared (the fast path)."""
    p = Project.init(tmp_path / "p", [], progress=False, db=pg_cluster.new_schema())
    n, batch = 3000, 1000
    with p.db.write() as conn:
        conn.execute("ALTER TABLE images DISABLE TRIGGER images_stats_insert")
        for k in range(0, n, batch):
            conn.executemany(_INSERT_IMAGE, [(f"{i}.jpg", f"{i:064d}", 200, 100, "g") for i in range(k, k + batch)])
        prepared = conn.execute("SELECT count(*) FROM pg_prepared_statements "
                                "WHERE statement LIKE 'INSERT INTO images%'").fetchone()[0]
        conn.execute("ALTER TABLE images ENABLE TRIGGER images_stats_insert")
        conn.executemany(_INSERT_IMAGE, [(f"{i}.jpg", f"{i:064d}", 200, 100, "g") for i in range(n, n + batch)])
    assert prepared >= 1
    assert p.db.conn.execute("SELECT count(*) FROM images").fetchone()[0] == n + batch
    assert p.db.conn.execute("SELECT n FROM stats WHERE key = 'images'").fetchone()[0] == batch  # trigger off, then on
    p.close()


def test_bulk_load_leaves_planner_statistics_and_a_vacuumed_heap(tmp_path: Path, pg_cluster) -> None:
    """Right after a bulk load the next-image and page queries are index-only scans that do
    not visit the table (the visibility map is set) and the planner knows the row counts."""
    p = Project.init(tmp_path / "p", [], progress=False, db=pg_cluster.new_schema())
    p.bulk_load([NewImage(f"{i}.jpg", 200, 100, f"{i:064d}") for i in range(500)],
                [(i, "alice", [fruit(5)]) for i in range(0, 500, 2)])
    conn = p.db.conn
    for table in ("images", "revisions", "heads", "audit", "stats"):
        vac, ana = conn.execute("SELECT last_vacuum IS NOT NULL, last_analyze IS NOT NULL FROM pg_stat_user_tables "
                                "WHERE relname = ? AND schemaname = current_schema()", (table,)).fetchone()
        assert vac and ana, table
    assert conn.execute("SELECT reltuples FROM pg_class WHERE oid = 'images'::regclass").fetchone()[0] == 500
    p.close()
