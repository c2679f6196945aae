"""Copying a project's database between backends (SQLite ⇄ PostgreSQL), losing nothing.

Every table is copied row for row with its ids (revisions, audit, verdicts, disputes,
proposals, settings, users, models, scores, the kept counts), in foreign-key order, into an
empty destination at the same schema version, inside ONE write transaction of the
destination. Triggers are held off while the rows go in (dropped and re-created on SQLite,
disabled and re-enabled on PostgreSQL, both inside that transaction), so the counts table
and the cached image states arrive as they were instead of being bumped a second time.
Before committing, a checksum of every table's rows in key order is computed on both sides;
if they differ the copy is rolled back. Tables a later schema version adds are found in the
database's catalogue, not listed here.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dfpe.store.db import SCHEMA_VERSION, StoreError
from dfpe.store.dialect import schema_of_migrations

BATCH = 5000


@dataclass
class Checksum:
    digest: str
    rows: dict[str, int] = field(default_factory=dict)

    @property
    def total_rows(self) -> int:
        return sum(self.rows.values())

    def __str__(self) -> str:
        return f"sha256:{self.digest} ({self.total_rows} rows in {len(self.rows)} tables)"


@dataclass
class MigrateReport:
    source: str
    dest: str
    source_sum: Checksum
    dest_sum: Checksum

    @property
    def identical(self) -> bool:
        return self.source_sum.digest == self.dest_sum.digest


def tables(db) -> list[str]:
    """The project's tables, parents before the tables that reference them."""
    if db.dialect == "postgres":
        from dfpe.store.pg import VERSION_TABLE

        names = [r[0] for r in db.conn.execute(
            "SELECT table_name FROM information_schema.tables WHERE table_schema = current_schema() "
            "AND table_type = 'BASE TABLE' AND table_name != ? ORDER BY table_name", (VERSION_TABLE,))]
    else:
        names = [r[0] for r in db.conn.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite^_%' ESCAPE '^' ORDER BY name")]
    refs = schema_of_migrations().references
    ordered: list[str] = []

    def visit(t: str, seen: tuple[str, ...] = ()) -> None:
        if t in ordered or t in seen or t not in names:
            return
        for parent in sorted(refs.get(t, ())):
            visit(parent, (*seen, t))
        ordered.append(t)

    for t in names:
        visit(t)
    return ordered


def columns(db, table: str) -> list[str]:
    if db.dialect == "postgres":
        return [r[0] for r in db.conn.execute(
            "SELECT column_name FROM information_schema.columns WHERE table_schema = current_schema() "
            "AND table_name = ? ORDER BY ordinal_position", (table,))]
    return [r[1] for r in db.conn.execute(f"PRAGMA table_info({table})")]


def _order(db, table: str, cols: list[str]) -> str:
    pk = schema_of_migrations().primary_keys.get(table) or cols
    return ", ".join(pk)


def _rows(db, table: str, cols: list[str]):
    """Every row of ``table`` in key order, in batches (inside the caller's read transaction)."""
    sel = f"SELECT {', '.join(cols)} FROM {table} ORDER BY {_order(db, table, cols)} LIMIT ? OFFSET ?"
    offset = 0
    while True:
        batch = db.conn.execute(sel, (BATCH, offset)).fetchall()
        if not batch:
            return
        yield batch
        offset += len(batch)


def _canon(value: Any) -> Any:
    if isinstance(value, float):
        return ["f", value.hex()]
    if isinstance(value, (bytes, memoryview)):
        return ["b", bytes(value).hex()]
    return value


def checksum(db) -> Checksum:
    """A digest of every table's rows in key order (the same for the same data on either backend)."""
    whole = hashlib.sha256()
    out = Checksum("")
    with db.read():
        for table in sorted(tables(db)):
            cols = columns(db, table)
            h = hashlib.sha256()
            h.update(json.dumps([table, cols]).encode())
            n = 0
            for batch in _rows(db, table, cols):
                for row in batch:
                    h.update(json.dumps([_canon(v) for v in row], ensure_ascii=False, separators=(",", ":")).encode())
                    h.update(b"\n")
                n += len(batch)
            out.rows[table] = n
            whole.update(f"{table}:{h.hexdigest()}\n".encode())
    out.digest = whole.hexdigest()
    return out


def _hold_triggers(conn, db) -> list[str]:
    """Triggers off for the copy; returns what puts them back (inside the same transaction)."""
    if db.dialect == "postgres":
        names = tables(db)
        for t in names:
            conn.execute(f"ALTER TABLE {t} DISABLE TRIGGER USER")
        return [f"ALTER TABLE {t} ENABLE TRIGGER USER" for t in names]
    rows = conn.execute("SELECT name, sql FROM sqlite_master WHERE type = 'trigger' ORDER BY name").fetchall()
    for name, _ in rows:
        conn.execute(f"DROP TRIGGER {name}")
    return [sql for _, sql in rows]


def open_store(spec: str | Path, create: bool = False):
    """A database from a project folder, a ``.sqlite`` file or a ``postgresql://`` DSN."""
    from dfpe.store.project import DB_NAME, db_path_of, is_dsn, open_database, read_store_file, store_file_of

    if is_dsn(spec):
        return open_database(str(spec), create=create)
    p = Path(spec)
    if create:
        if p.suffix != ".sqlite":
            raise StoreError(f"{p}: the destination is a postgresql:// DSN or a new .sqlite file")
        if p.exists():
            raise StoreError(f"{p}: exists already; the destination must be new")
        p.parent.mkdir(parents=True, exist_ok=True)
        return open_database(p, create=True)
    if p.is_dir():
        if db_path_of(p).exists():
            return open_database(db_path_of(p))
        if store_file_of(p).exists():
            return open_database(read_store_file(p))
        raise StoreError(f"{p}: not a DFPE project folder (no .dfpe/{DB_NAME} or .dfpe/store.json)")
    if p.is_file():
        return open_database(p)
    raise StoreError(f"{p}: no such project, database file or postgresql:// DSN")


def migrate_store(src_spec: str | Path, dst_spec: str | Path) -> MigrateReport:
    """Copy the project database at ``src_spec`` into the new, empty ``dst_spec``.

    The source is read in one snapshot (a writer elsewhere waits for nothing, and what it
    writes meanwhile is not half copied); the destination is written in one transaction.
    """
    src = open_store(src_spec)
    new_file = None if str(dst_spec).startswith(("postgresql://", "postgres://")) else Path(dst_spec)
    try:
        dst = open_store(dst_spec, create=True)
    except BaseException:
        src.close()
        raise
    ok = False
    try:
        if dst.dialect == src.dialect and str(dst.path) == str(src.path):
            raise StoreError(f"{dst.path}: the source and the destination are the same database")
        for t in tables(dst):  # a new database's counts table holds zero rows (migration 4)
            empty = "WHERE n != 0" if t == "stats" else ""
            if dst.conn.execute(f"SELECT 1 FROM {t} {empty} LIMIT 1").fetchone() is not None:
                raise StoreError(f"{dst.path}: table {t} is not empty; the destination must hold no project")
        with src.read():
            names = tables(src)
            missing = set(names) - set(tables(dst))
            if missing:
                raise StoreError(f"{dst.path}: has no table(s) {', '.join(sorted(missing))} (schema {SCHEMA_VERSION})")
            source_sum = checksum(src)
            with dst.write() as conn:
                restore = _hold_triggers(conn, dst)
                conn.execute("DELETE FROM stats")  # its zero rows; the source's rows come next
                for t in names:
                    cols = columns(src, t)
                    ins = f"INSERT INTO {t} ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})"
                    for batch in _rows(src, t, cols):
                        conn.executemany(ins, batch)
                for stmt in restore:
                    conn.execute(stmt)
                if dst.dialect == "postgres":  # identity columns continue after the copied ids
                    for t in sorted(schema_of_migrations().identity & set(names)):
                        conn.execute(f"SELECT setval(pg_get_serial_sequence('{t}', 'id'), coalesce(max(id), 1), "
                                     f"max(id) IS NOT NULL) FROM {t}")
                dest_sum = checksum(dst)
                if dest_sum.digest != source_sum.digest:
                    diff = [t for t in names if source_sum.rows.get(t) != dest_sum.rows.get(t)]
                    raise StoreError(f"{dst.path}: the copy's checksum differs from the source's "
                                     f"({source_sum} vs {dest_sum}; row counts differ in: {', '.join(diff) or 'none'}); "
                                     "nothing was written")
        committed = checksum(dst)  # read back after the commit, as another process would see it
        ok = True
        return MigrateReport(str(src.path), str(dst.path), source_sum, committed)
    finally:
        src.close()
        dst.close()
        if not ok and new_file is not None:  # never leave half a result behind
            for suffix in ("", "-wal", "-shm"):
                Path(str(new_file) + suffix).unlink(missing_ok=True)
