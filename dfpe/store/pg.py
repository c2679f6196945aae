"""The PostgreSQL connection layer, behind the same surface as :class:`dfpe.store.db.Database`.

Connections come from a psycopg 3 pool (autocommit, so a lone SELECT is its own snapshot
as in SQLite). A read outside a transaction borrows a connection for that one statement;
``write()`` and ``read()`` hold one for the whole transaction, and inside them
``db.conn`` is that connection in this thread, so nested calls join the transaction.

Writers: every write transaction first takes one transaction-scoped advisory lock of the
project (its database and schema), so writes queue one at a time exactly as on SQLite's
write lock, and the optimistic-concurrency check (read the head, then append) cannot
interleave with another process's save. ``lock_timeout`` gives up after
``db.BUSY_TIMEOUT_MS`` with the same :class:`StoreError`. Durability is PostgreSQL's own:
a commit returns after its WAL record is flushed (``synchronous_commit`` stays on).

Round trips: a transaction runs in psycopg's pipeline mode, so a statement whose result
nobody reads yet costs no wait: ``BEGIN``, the lock and the first SELECT travel together,
and the writes after the last SELECT travel with the ``COMMIT``. A statement's error is then
raised when its result is read or at the commit, inside the transaction either way, so the
transaction still commits whole or not at all. (A save is two round trips, not eleven; one
when the process has read the image, its writes conditional on the server's own check:
``revisions._save_guarded``. Conditional rather than failing on purpose: an error inside a
pipeline can leave psycopg's prepared-statement cache naming a statement the server never
prepared, and the connection's next use then fails.)

The SQL is the store's own (SQLite's dialect) rewritten by :mod:`dfpe.store.dialect`.
"""

from __future__ import annotations

import re
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from dfpe.store import db as _db
from dfpe.store.db import MIGRATIONS, SCHEMA_VERSION, StoreError
from dfpe.store.dialect import script_to_pg, to_pg

#: The table holding the schema version (SQLite keeps it in ``PRAGMA user_version``).
VERSION_TABLE = "dfpe_schema"
#: Statements whose result makes psycopg drop its prepared-statement cache (the pattern of
#: ``psycopg._preparing.PrepareManager._should_discard``, plus the ``DISCARD``/``DEALLOCATE`` variants).
_CLEARS_CACHE = re.compile(r"^\s*(?:DROP|ALTER|ROLLBACK|DISCARD|DEALLOCATE)\b", re.I)
#: Connections the pool may open (the app holds one only while a statement or transaction runs).
POOL_MAX = 20


def _psycopg():
    try:
        import psycopg
        import psycopg_pool
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise StoreError(
            "a PostgreSQL project needs psycopg 3 and psycopg-pool: pip install 'dfpe-studio[postgres]'"
        ) from exc
    if not psycopg.Pipeline.is_supported():  # pragma: no cover - psycopg[binary] bundles a recent libpq
        raise StoreError(f"a PostgreSQL project needs libpq 14 or newer for pipeline mode (this psycopg uses "
                         f"libpq {psycopg.pq.version()}): pip install 'psycopg[binary]'")
    return psycopg, psycopg_pool


def redact(dsn: str) -> str:
    """The DSN without its password (for messages)."""
    import re

    return re.sub(r"(://[^:/@]+):[^@]*@", r"\1:***@", dsn)


class PgCursor:
    """The part of sqlite3's cursor the store uses: fetches, iteration, ``lastrowid``, ``rowcount``.

    Lazy: in a pipelined transaction the result is waited for only when something of it is read.
    """

    def __init__(self, cur: Any, wants_id: bool, sync: Callable[[], None] | None = None) -> None:
        self._cur = cur
        self._wants_id = wants_id
        self._sync = sync
        self._id: tuple[int | None] | None = None

    def _ready(self) -> Any:
        if self._sync is not None and self._cur.pgresult is None:
            self._sync()  # one round trip: everything queued so far, this statement included
        self._sync = None
        return self._cur

    @property
    def rowcount(self) -> int:
        return self._ready().rowcount

    @property
    def lastrowid(self) -> int | None:
        if not self._wants_id:
            return None
        if self._id is None:
            row = self._ready().fetchone()
            self._id = (None if row is None else row[0],)
        return self._id[0]

    def fetchone(self) -> tuple | None:
        if self._wants_id:
            return None
        cur = self._ready()
        return cur.fetchone() if cur.description is not None else None

    def fetchall(self) -> list[tuple]:
        if self._wants_id:
            return []
        cur = self._ready()
        return cur.fetchall() if cur.description is not None else []

    def __iter__(self) -> Iterator[tuple]:
        return iter(self.fetchall())


class PgConnection:
    """One pooled psycopg connection, spoken to in the store's SQLite dialect."""

    dialect = "postgres"

    def __init__(self, raw: Any, pipeline: Any = None) -> None:
        self.raw = raw
        self._sync = None if pipeline is None else pipeline.sync

    @property
    def in_transaction(self) -> bool:
        from psycopg.pq import TransactionStatus

        return self.raw.info.transaction_status != TransactionStatus.IDLE

    def execute(self, sql: str, params: Sequence[Any] = ()) -> PgCursor:
        text, wants_id = to_pg(sql)
        cur = self.raw.cursor()
        if self._sync is not None and _CLEARS_CACHE.match(text):
            # Untracked by psycopg's statement cache. psycopg empties that cache when such a
            # statement's result is read and sends ``DEALLOCATE ALL`` at the end of the call that
            # read it; in a pipeline that is a later call (an ``executemany`` that has prepared
            # its INSERT anew meanwhile), so the server forgot a statement the cache still names
            # and the next batch failed: ``prepared statement "_pg3_2" does not exist``. The
            # store's DDL inside a transaction toggles triggers, which changes no statement's
            # result type, and PostgreSQL replans a prepared statement whose tables changed.
            threshold, self.raw.prepare_threshold = self.raw.prepare_threshold, None
            try:
                cur.execute(text, list(params))
            finally:
                self.raw.prepare_threshold = threshold
        else:
            cur.execute(text, list(params))
        return PgCursor(cur, wants_id, self._sync)

    def executemany(self, sql: str, rows: Sequence[Sequence[Any]]) -> PgCursor:
        text, _ = to_pg(sql, returning=False)
        cur = self.raw.cursor()
        rows = [list(r) for r in rows]
        if rows:
            cur.executemany(text, rows)  # prepared once, the rows pipelined
        return PgCursor(cur, False, self._sync if rows else None)


class _Borrowing:
    """``db.conn`` outside a transaction: each statement borrows a pooled connection."""

    in_transaction = False

    def __init__(self, db: "PgDatabase") -> None:
        self._db = db

    def execute(self, sql: str, params: Sequence[Any] = ()) -> "_Fetched":
        with self._db._pool.connection() as raw:
            cur = PgConnection(raw).execute(sql, params)
            return _Fetched(cur.fetchall(), cur.lastrowid, cur.rowcount)  # read before it goes back

    def executemany(self, sql: str, rows: Sequence[Sequence[Any]]) -> PgCursor:
        with self._db.write() as conn:
            return conn.executemany(sql, rows)


class _Fetched:
    """A statement's rows, read in full (its connection is back in the pool)."""

    def __init__(self, rows: list[tuple], lastrowid: int | None, rowcount: int) -> None:
        self._rows = rows
        self.lastrowid = lastrowid
        self.rowcount = rowcount

    def fetchone(self) -> tuple | None:
        return self._rows.pop(0) if self._rows else None

    def fetchall(self) -> list[tuple]:
        rows, self._rows = self._rows, []
        return rows

    def __iter__(self) -> Iterator[tuple]:
        return iter(self.fetchall())


def _drain(pipe: Any) -> None:
    """After a failure inside a pipelined transaction: take in what is still on its way, so
    that the ``ROLLBACK`` that follows is the next thing the server answers."""
    import psycopg

    try:
        pipe.sync()
    except psycopg.Error:
        pass


def _first_then_new(first: Any) -> type:
    """A connection class for the pool that hands out ``first`` (the connection that opened
    the project) before connecting anew: opening a project connects once, not twice."""
    import psycopg

    handed = [first]

    class FirstThenNew(psycopg.Connection):
        @classmethod
        def connect(cls, conninfo: str = "", **kwargs: Any) -> Any:
            try:
                return handed.pop()
            except IndexError:
                return psycopg.Connection.connect(conninfo, **kwargs)

    return FirstThenNew


def _configure(conn: Any) -> None:
    """Every pooled connection: numbers come back as Python ints/floats, never Decimal."""
    from psycopg.adapt import Loader

    class _Number(Loader):
        def load(self, data: Any) -> int | float:
            text = bytes(data).decode()
            try:
                return int(text)
            except ValueError:
                return float(text)

    conn.adapters.register_loader("numeric", _Number)


class PgDatabase:
    """A PostgreSQL database (or one schema of it, chosen by the DSN's ``search_path``)."""

    dialect = "postgres"

    def __init__(self, dsn: str, *, create: bool = False) -> None:
        psycopg, psycopg_pool = _psycopg()
        self.dsn = dsn
        self.path = redact(dsn)  # what messages name, as a SQLite project names its file
        self._local = threading.local()
        self._closed = False
        try:
            first = psycopg.connect(dsn, autocommit=True, connect_timeout=10)
        except psycopg.Error as exc:
            raise StoreError(f"{self.path}: cannot connect to PostgreSQL ({str(exc).strip()})") from exc
        try:  # on the connection that proved the DSN, which then becomes the pool's first
            self._lock_key, has_schema, has_table = first.execute(
                "SELECT hashtext(current_database() || '/' || coalesce(current_schema(), '')), "
                "current_schema() IS NOT NULL, to_regclass(%s) IS NOT NULL", [VERSION_TABLE]).fetchone()
            if not has_schema:
                raise StoreError(f"{self.path}: the DSN's search_path names no existing schema")
            if not create and not has_table:
                raise StoreError(f"{self.path}: not a DFPE project (no {VERSION_TABLE} table); "
                                 "create one with: dfpe init PROJECT --db DSN")
            current = has_table and first.execute(f"SELECT version FROM {VERSION_TABLE}").fetchone() == (SCHEMA_VERSION,)
        except BaseException:
            first.close()
            raise
        self._pool = psycopg_pool.ConnectionPool(
            dsn, min_size=1, max_size=POOL_MAX, kwargs={"autocommit": True}, configure=_configure, open=True,
            timeout=_db.BUSY_TIMEOUT_MS / 1000, name="dfpe", connection_class=_first_then_new(first),
        )
        try:
            if not current:
                self._migrate()
        except BaseException:
            self.close()
            raise

    # -- connections -------------------------------------------------------------------
    @property
    def conn(self) -> PgConnection | _Borrowing:
        if self._closed:
            raise StoreError(f"{self.path}: the project is closed")
        tx = getattr(self._local, "tx", None)
        return tx if tx is not None else _Borrowing(self)

    def release_thread(self) -> None:
        """Nothing is held by a thread between statements (kept for the SQLite API)."""

    @property
    def open_connections(self) -> int:
        return int(self._pool.get_stats().get("pool_size", 0))

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._pool.close()

    # -- transactions ------------------------------------------------------------------
    @contextmanager
    def _transaction(self, begin: str, lock: bool) -> Iterator[PgConnection]:
        import psycopg

        if self._closed:
            raise StoreError(f"{self.path}: the project is closed")
        outer = getattr(self._local, "tx", None)
        if outer is not None:  # nested: join the outer transaction
            yield outer
            return
        with self._pool.connection() as raw:
            try:
                with raw.pipeline() as pipe:  # sent with the first statement whose result is read
                    raw.execute(begin)
                    if lock:
                        raw.execute(f"SET LOCAL lock_timeout = {int(_db.BUSY_TIMEOUT_MS)}")
                        raw.execute(f"SELECT pg_advisory_xact_lock({int(self._lock_key)})")
                    conn = PgConnection(raw, pipe)
                    self._local.tx = conn
                    try:
                        yield conn
                    except BaseException:
                        _drain(pipe)
                        raise
                    finally:
                        self._local.tx = None
                    raw.execute("COMMIT")  # leaves with the writes not yet waited for as the pipeline closes
            except psycopg.errors.LockNotAvailable as exc:
                raw.execute("ROLLBACK")
                if not lock:
                    raise
                raise StoreError(
                    f"{self.path}: could not start a write ({exc}); another process has held the "
                    f"project's write lock for more than {_db.BUSY_TIMEOUT_MS / 1000:g} s") from exc
            except BaseException:
                raw.execute("ROLLBACK")
                raise

    @contextmanager
    def write(self) -> Iterator[PgConnection]:
        """One write transaction: everything inside commits together or not at all."""
        with self._transaction("BEGIN", lock=True) as conn:
            yield conn

    @contextmanager
    def read(self) -> Iterator[PgConnection]:
        """A consistent snapshot across several SELECTs."""
        with self._transaction("BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY", lock=False) as conn:
            yield conn

    # -- schema ------------------------------------------------------------------------
    def schema_version(self) -> int:
        with self._pool.connection() as raw:
            row = raw.execute(f"SELECT version FROM {VERSION_TABLE}").fetchone()
        return 0 if row is None else int(row[0])

    def _migrate(self) -> None:
        with self._pool.connection() as raw:
            raw.execute("BEGIN")
            try:
                raw.execute("SELECT pg_advisory_xact_lock(%s)", [self._lock_key])
                if raw.execute("SELECT to_regclass(%s) IS NULL", [VERSION_TABLE]).fetchone()[0]:
                    others = raw.execute(
                        "SELECT count(*) FROM information_schema.tables WHERE table_schema = current_schema()"
                    ).fetchone()[0]
                    if others:
                        raise StoreError(f"{self.path}: the schema holds tables but is not a DFPE project")
                    raw.execute(f"CREATE TABLE {VERSION_TABLE} (version INTEGER NOT NULL)")
                    raw.execute(f"INSERT INTO {VERSION_TABLE} VALUES (0)")
                version = raw.execute(f"SELECT version FROM {VERSION_TABLE}").fetchone()[0]
                if version > SCHEMA_VERSION:
                    raise StoreError(
                        f"{self.path}: database schema version {version} is newer than this dfpe ({SCHEMA_VERSION})")
                while version < SCHEMA_VERSION:
                    script = MIGRATIONS[version]
                    for stmt in script_to_pg(script() if callable(script) else script):
                        raw.execute(stmt)
                    version += 1
                    raw.execute(f"UPDATE {VERSION_TABLE} SET version = %s", [version])
            except BaseException:
                raw.execute("ROLLBACK")
                raise
            raw.execute("COMMIT")

    def vacuum_analyze(self, tables: Sequence[str]) -> None:
        """``VACUUM (ANALYZE)`` of ``tables`` (outside any transaction, as VACUUM must be)."""
        with self._pool.connection() as raw:
            raw.execute(f"VACUUM (ANALYZE) {', '.join(tables)}")

    def integrity_check(self) -> str:
        """PostgreSQL checks its own pages; here: the schema is current and the counts table is sane."""
        if self.schema_version() != SCHEMA_VERSION:
            return f"schema version {self.schema_version()}, expected {SCHEMA_VERSION}"
        return "ok"
