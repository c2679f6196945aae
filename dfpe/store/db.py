"""The SQLite connection layer: WAL, durability, busy timeout, migrations, transactions.

Durability decision: WAL with ``synchronous=FULL``. With ``NORMAL`` a committed transaction
survives a killed *process* (the WAL frames are already in the OS page cache) but the last
commits may be lost on power failure or a kernel crash. An annotation edit is acknowledged
only after its commit returns, and we promise that an acknowledged edit is never lost, so
every commit fsyncs the WAL (about a millisecond on an SSD, negligible next to a human edit).
Bulk work (imports, registering images) is one transaction, so it pays one fsync.

Threads: one connection per thread (``threading.local``); the viser app serves many
clients from many threads. A thread's connection is closed when the thread asks
(:meth:`Database.release_thread`, which the app's per-client workers do on exit) or, at the
latest, when the next connection is made after that thread has died: a server that sees
thousands of short-lived clients keeps as many connections as it has live threads. Writes use ``BEGIN IMMEDIATE`` so that two writers queue on
SQLite's lock (``busy_timeout``) instead of failing on a read-to-write upgrade.
"""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from dfpe.errors import DfpeError

from .dialect import split_sql

#: How long (ms) a connection waits for another writer before giving up.
BUSY_TIMEOUT_MS = 60_000

SCHEMA_VERSION = 8

# Version 1. Revisions and the audit log are append-only (triggers refuse UPDATE/DELETE).
_V1 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);

CREATE TABLE images (
    id          INTEGER PRIMARY KEY,
    path        TEXT NOT NULL UNIQUE,      -- POSIX, relative to the project root (may start ../)
    sha256      TEXT NOT NULL,
    width       INTEGER NOT NULL,          -- after EXIF orientation
    height      INTEGER NOT NULL,
    grp         TEXT,                      -- split group: source sub-folder, NULL = the image itself
    file_size   INTEGER,
    file_mtime  INTEGER,                   -- ns; a cheap "maybe changed" signal before re-hashing
    added_at    TEXT NOT NULL,
    integrity   TEXT NOT NULL DEFAULT 'ok' CHECK (integrity IN ('ok', 'missing', 'changed')),
    second_pass INTEGER NOT NULL DEFAULT 0, -- selected for a second pass
    n_labelled  INTEGER NOT NULL DEFAULT 0, -- human annotators whose head holds a revision
    consensus   INTEGER NOT NULL DEFAULT 0, -- a consensus head exists
    reviewed    INTEGER NOT NULL DEFAULT 0, -- verdicts cover a labelled head
    n_open      INTEGER NOT NULL DEFAULT 0, -- open disputes
    state       TEXT NOT NULL DEFAULT 'unlabelled'
);
CREATE INDEX images_sha ON images(sha256);
CREATE INDEX images_state ON images(state, id);
CREATE INDEX images_integrity ON images(integrity, id);

CREATE TABLE revisions (
    id          INTEGER PRIMARY KEY,
    image_id    INTEGER NOT NULL REFERENCES images(id),
    annotator   TEXT NOT NULL,
    author      TEXT NOT NULL,             -- who wrote it (for consensus: who decided)
    created_at  TEXT NOT NULL,
    provenance  TEXT NOT NULL CHECK (provenance IN ('manual', 'model', 'consensus')),
    parent_id   INTEGER REFERENCES revisions(id),
    n_fruits    INTEGER NOT NULL,
    payload     TEXT NOT NULL,             -- JSON list of dfpe.schema.Fruit
    comment     TEXT
);
CREATE INDEX revisions_image ON revisions(image_id, annotator, id);
CREATE INDEX revisions_parent ON revisions(parent_id);
CREATE TRIGGER revisions_no_update BEFORE UPDATE ON revisions
    BEGIN SELECT RAISE(ABORT, 'revisions are append-only'); END;
CREATE TRIGGER revisions_no_delete BEFORE DELETE ON revisions
    BEGIN SELECT RAISE(ABORT, 'revisions are append-only'); END;

-- The revision an annotator currently sees for an image; NULL = undone back to nothing.
CREATE TABLE heads (
    image_id    INTEGER NOT NULL REFERENCES images(id),
    annotator   TEXT NOT NULL,
    revision_id INTEGER REFERENCES revisions(id),
    PRIMARY KEY (image_id, annotator)
) WITHOUT ROWID;
CREATE INDEX heads_annotator ON heads(annotator, image_id, revision_id);  -- covering: 'mine', counts

CREATE TABLE proposals (
    id          INTEGER PRIMARY KEY,
    image_id    INTEGER NOT NULL REFERENCES images(id),
    model_name  TEXT NOT NULL,
    created_at  TEXT NOT NULL,
    payload     TEXT NOT NULL
);
CREATE INDEX proposals_image ON proposals(image_id, model_name, id);

CREATE TABLE verdicts (
    id          INTEGER PRIMARY KEY,
    image_id    INTEGER NOT NULL REFERENCES images(id),
    reviewer    TEXT NOT NULL,
    revision_id INTEGER NOT NULL REFERENCES revisions(id),
    fruit_index INTEGER,                   -- NULL: a verdict on the whole revision
    verdict     TEXT NOT NULL CHECK (verdict IN ('agreed', 'disputed')),
    proposal    TEXT,                      -- JSON Fruit, the reviewer's edit
    comment     TEXT,
    created_at  TEXT NOT NULL
);
CREATE INDEX verdicts_image ON verdicts(image_id, id);
CREATE INDEX verdicts_revision ON verdicts(revision_id);

CREATE TABLE disputes (
    id            INTEGER PRIMARY KEY,
    image_id      INTEGER NOT NULL REFERENCES images(id),
    cause         TEXT NOT NULL,
    detail        TEXT NOT NULL,           -- JSON object
    a_revision_id INTEGER REFERENCES revisions(id),
    b_revision_id INTEGER REFERENCES revisions(id),
    priority      INTEGER NOT NULL DEFAULT 0,  -- higher first
    status        TEXT NOT NULL DEFAULT 'open' CHECK (status IN ('open', 'resolved')),
    created_at    TEXT NOT NULL,
    created_by    TEXT,
    resolved_at   TEXT,
    resolved_by   TEXT,
    resolution_revision_id INTEGER REFERENCES revisions(id),
    resolution_comment TEXT
);
CREATE INDEX disputes_queue ON disputes(status, priority DESC, image_id, id);
CREATE INDEX disputes_image ON disputes(image_id, status);

CREATE TABLE audit (
    id          INTEGER PRIMARY KEY,
    at          TEXT NOT NULL,
    actor       TEXT,
    action      TEXT NOT NULL,
    image_id    INTEGER,
    revision_id INTEGER,
    detail      TEXT                       -- JSON
);
CREATE INDEX audit_image ON audit(image_id, id);
CREATE TRIGGER audit_no_update BEFORE UPDATE ON audit
    BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
CREATE TRIGGER audit_no_delete BEFORE DELETE ON audit
    BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
"""

# Version 2: the sole labeller of a once-labelled image, so that "waiting for MY second
# pass" is a covering-index scan instead of a per-row lookup in heads.
_V2 = """
ALTER TABLE images ADD COLUMN sole_annotator TEXT;
DROP INDEX images_state;
CREATE INDEX images_state ON images(state, id, sole_annotator);
UPDATE images SET sole_annotator = (
    SELECT h.annotator FROM heads h WHERE h.image_id = images.id AND h.annotator != 'consensus'
    AND h.revision_id IS NOT NULL LIMIT 1) WHERE n_labelled = 1;
"""


def _v3() -> str:
    """Version 3: two annotators' work counts as a finished second pass only once compared;
    a trigger keeps the cached state right when the comparison is logged. (Re-derives every
    image's state under the new rule.)"""
    from dfpe.store.state import _REFRESH, _STATE, compare_trigger_sql

    return compare_trigger_sql() + "\n" + _REFRESH.replace("WHERE id = ?", "") .strip() + ";\n" + \
        _STATE.replace("WHERE id = ?", "").strip() + ";\n"


def _bump(key: str, delta: str, cond: str = "1 = 1") -> str:
    return (f"INSERT INTO stats (key, n) SELECT {key}, {delta} WHERE {cond} "
            "ON CONFLICT (key) DO UPDATE SET n = n + excluded.n;")


def _flag_change(name: str, expr: str) -> str:
    new, old = expr.format(r="NEW"), expr.format(r="OLD")
    return _bump(f"'{name}'", f"(CASE WHEN {new} THEN 1 ELSE 0 END) - (CASE WHEN {old} THEN 1 ELSE 0 END)",
                 f"({new}) IS NOT ({old})")


# Version 4: project counts kept by triggers (``dfpe status`` reads a handful of rows
# whatever the project's size), and a narrow index on id so that "all" pages by an
# index-only walk instead of stepping over whole table rows.
_V4 = "\n".join([
    "CREATE TABLE stats (key TEXT PRIMARY KEY, n INTEGER NOT NULL) WITHOUT ROWID;",
    "CREATE INDEX images_order ON images(id);",
    "CREATE TRIGGER images_stats_insert AFTER INSERT ON images BEGIN",
    _bump("'images'", "1"),
    _bump("'state:' || NEW.state", "1"),
    _bump("'integrity:' || NEW.integrity", "1"),
    _bump("'double'", "1", "NEW.n_labelled >= 2"),
    _bump("'consensus'", "1", "NEW.consensus != 0"),
    _bump("'second_pass'", "1", "NEW.second_pass != 0"),
    "END;",
    "CREATE TRIGGER images_stats_update AFTER UPDATE OF state, n_labelled, consensus, second_pass, integrity "
    "ON images BEGIN",
    _bump("'state:' || OLD.state", "-1", "OLD.state IS NOT NEW.state"),
    _bump("'state:' || NEW.state", "1", "OLD.state IS NOT NEW.state"),
    _bump("'integrity:' || OLD.integrity", "-1", "OLD.integrity IS NOT NEW.integrity"),
    _bump("'integrity:' || NEW.integrity", "1", "OLD.integrity IS NOT NEW.integrity"),
    _flag_change("double", "{r}.n_labelled >= 2"),
    _flag_change("consensus", "{r}.consensus != 0"),
    _flag_change("second_pass", "{r}.second_pass != 0"),
    "END;",
    "CREATE TRIGGER heads_stats_insert AFTER INSERT ON heads "
    "WHEN NEW.annotator != 'consensus' AND NEW.revision_id IS NOT NULL BEGIN",
    _bump("'labelled_by:' || NEW.annotator", "1"),
    "END;",
    "CREATE TRIGGER heads_stats_update AFTER UPDATE OF revision_id ON heads "
    "WHEN NEW.annotator != 'consensus' AND (OLD.revision_id IS NULL) != (NEW.revision_id IS NULL) BEGIN",
    _bump("'labelled_by:' || NEW.annotator", "CASE WHEN NEW.revision_id IS NULL THEN -1 ELSE 1 END"),
    "END;",
    "INSERT INTO stats (key, n) SELECT 'images', count(*) FROM images;",
    "INSERT INTO stats (key, n) SELECT 'state:' || state, count(*) FROM images GROUP BY state;",
    "INSERT INTO stats (key, n) SELECT 'integrity:' || integrity, count(*) FROM images GROUP BY integrity;",
    "INSERT INTO stats (key, n) SELECT 'double', count(*) FROM images WHERE n_labelled >= 2;",
    "INSERT INTO stats (key, n) SELECT 'consensus', count(*) FROM images WHERE consensus != 0;",
    "INSERT INTO stats (key, n) SELECT 'second_pass', count(*) FROM images WHERE second_pass != 0;",
    "INSERT INTO stats (key, n) SELECT 'labelled_by:' || annotator, count(*) FROM heads "
    "WHERE annotator != 'consensus' AND revision_id IS NOT NULL GROUP BY annotator;",
])

# Version 5: the project's models (registered by name, their files kept in the project) and
# the per-image scores a model's background pass leaves behind (its doubt on unlabelled
# images, its disagreement with the saved labels), so that "most uncertain next" and label QC
# are an index walk.
_V5 = """
CREATE TABLE models (
    name TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    path TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    source TEXT NOT NULL,
    created_at TEXT NOT NULL,
    created_by TEXT,
    info TEXT
);
CREATE TABLE image_scores (
    kind TEXT NOT NULL,
    model_name TEXT NOT NULL,
    image_id INTEGER NOT NULL REFERENCES images(id),
    score REAL NOT NULL,
    detail TEXT,
    computed_at TEXT NOT NULL,
    PRIMARY KEY (kind, model_name, image_id)
) WITHOUT ROWID;
CREATE INDEX image_scores_rank ON image_scores(kind, model_name, score DESC, image_id);
"""

# Version 6: accounts for the app (``dfpe users``: argon2id hashes, a role each), and who,
# from which session and address, wrote each audit row. ``pw_changed_at`` (epoch seconds)
# revokes every session cookie issued before a password change.
_V6 = """
CREATE TABLE users (
    name          TEXT PRIMARY KEY,
    role          TEXT NOT NULL CHECK (role IN ('annotator', 'reviewer', 'admin')),
    pw_hash       TEXT NOT NULL,
    created_at    TEXT NOT NULL,
    pw_changed_at REAL NOT NULL
);
ALTER TABLE audit ADD COLUMN session TEXT;
ALTER TABLE audit ADD COLUMN peer TEXT;
"""

# Version 7: what a labeller says about an image rather than its fruits (``dfpe.store.flags``).
# ``image_notes`` is the append-only history, like revisions and the audit log: a flag or a
# skip with its reason, clearing one, a comment, and "done, no fruit" (which names the empty
# revision it vouches for, so undo and redo carry it). ``image_flags`` holds the flags in
# force, as ``heads`` holds the current revisions: one shared flag per image (owner ''),
# one skip per image and annotator (owner = the annotator).
_V7 = """
CREATE TABLE image_notes (
    id          INTEGER PRIMARY KEY,
    image_id    INTEGER NOT NULL REFERENCES images(id),
    kind        TEXT NOT NULL CHECK (kind IN ('flag', 'unflag', 'skip', 'unskip', 'comment', 'no_fruit')),
    author      TEXT NOT NULL,
    owner       TEXT NOT NULL DEFAULT '',
    created_at  TEXT NOT NULL,
    text        TEXT,
    revision_id INTEGER REFERENCES revisions(id)
);
CREATE INDEX image_notes_image ON image_notes(image_id, id);
CREATE INDEX image_notes_revision ON image_notes(revision_id, kind);
CREATE TRIGGER image_notes_no_update BEFORE UPDATE ON image_notes
    BEGIN SELECT RAISE(ABORT, 'image notes are append-only'); END;
CREATE TRIGGER image_notes_no_delete BEFORE DELETE ON image_notes
    BEGIN SELECT RAISE(ABORT, 'image notes are append-only'); END;

CREATE TABLE image_flags (
    image_id    INTEGER NOT NULL REFERENCES images(id),
    kind        TEXT NOT NULL CHECK (kind IN ('flag', 'skip')),
    owner       TEXT NOT NULL,
    note_id     INTEGER NOT NULL REFERENCES image_notes(id),
    PRIMARY KEY (image_id, kind, owner)
);
CREATE INDEX image_flags_kind ON image_flags(kind, owner, image_id);
"""

# Version 8: the open disputes counted by triggers too (``status_counts``, which ``dfpe status``
# and the app read, counted them on every call: an index walk that grew with the queue),
# initialised from the disputes already there. The store never deletes a dispute; the delete
# trigger keeps the count right should a maintenance script do so. And an index of the notes by
# kind, so that the note counts of ``dfpe status`` ("done with no fruit", comments) walk the
# notes of that kind instead of every head of the project (4 MB read at 200,000 images).
_V8 = "\n".join([
    "CREATE INDEX image_notes_kind ON image_notes(kind, image_id, revision_id);",
    "CREATE TRIGGER disputes_stats_insert AFTER INSERT ON disputes WHEN NEW.status = 'open' BEGIN",
    _bump("'open_disputes'", "1"),
    "END;",
    "CREATE TRIGGER disputes_stats_update AFTER UPDATE OF status ON disputes "
    "WHEN OLD.status IS NOT NEW.status BEGIN",
    _flag_change("open_disputes", "{r}.status = 'open'"),
    "END;",
    "CREATE TRIGGER disputes_stats_delete AFTER DELETE ON disputes WHEN OLD.status = 'open' BEGIN",
    _bump("'open_disputes'", "-1"),
    "END;",
    "INSERT INTO stats (key, n) SELECT 'open_disputes', count(*) FROM disputes WHERE status = 'open';",
])

#: MIGRATIONS[v] takes a database from version v to v + 1 (a callable builds its script).
MIGRATIONS: dict[int, Any] = {0: _V1, 1: _V2, 2: _v3, 3: _V4, 4: _V5, 5: _V6, 6: _V7, 7: _V8}


class StoreError(DfpeError):
    """The project database cannot be opened or is not a DFPE project."""


class Database:
    """A SQLite file shared by many threads (one connection each) and processes."""

    dialect = "sqlite"

    def __init__(self, path: Path, *, create: bool = False) -> None:
        self.path = Path(path)
        if not create and not self.path.exists():
            raise StoreError(f"{self.path}: no project database here")
        self._local = threading.local()
        self._all: list[tuple[threading.Thread, sqlite3.Connection]] = []
        self._lock = threading.Lock()
        self._closed = False
        self._migrate()

    # -- connections -------------------------------------------------------------------
    def _connect(self) -> sqlite3.Connection:
        try:
            conn = sqlite3.connect(
                self.path, timeout=BUSY_TIMEOUT_MS / 1000, isolation_level=None, check_same_thread=False
            )
            conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if mode.lower() != "wal":
                raise StoreError(f"{self.path}: cannot switch to WAL mode (got {mode!r})")
            conn.execute("PRAGMA synchronous = FULL")
            conn.execute("PRAGMA foreign_keys = ON")
            conn.execute("PRAGMA cache_size = -16000")  # 16 MB per connection
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: not a usable SQLite database ({exc})") from exc
        return conn

    @property
    def conn(self) -> sqlite3.Connection:
        """This thread's connection (created on first use)."""
        if self._closed:
            raise StoreError(f"{self.path}: the project is closed")
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = self._connect()
            self._local.conn = conn
            with self._lock:
                dead = [c for t, c in self._all if not t.is_alive()]
                self._all = [(t, c) for t, c in self._all if t.is_alive()]
                self._all.append((threading.current_thread(), conn))
            _close_all(dead)
        return conn

    def release_thread(self) -> None:
        """Close this thread's connection (a thread that is about to end; a later use reopens)."""
        conn = getattr(self._local, "conn", None)
        if conn is None:
            return
        self._local.conn = None
        with self._lock:
            self._all = [(t, c) for t, c in self._all if c is not conn]
        _close_all([conn])

    @property
    def open_connections(self) -> int:
        with self._lock:
            return len(self._all)

    def close(self) -> None:
        """Close every thread's connection (checkpointing the WAL when we are the last)."""
        with self._lock:
            conns, self._all = [c for _, c in self._all], []
        self._closed = True
        _close_all(conns)

    # -- transactions ------------------------------------------------------------------
    @contextmanager
    def write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: everything inside commits together or not at all."""
        conn = self.conn
        if conn.in_transaction:  # nested: join the outer transaction
            yield conn
            return
        try:
            conn.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as exc:
            raise StoreError(
                f"{self.path}: could not start a write ({exc}); another process has held the project's "
                f"write lock for more than {BUSY_TIMEOUT_MS // 1000} s"
            ) from exc
        try:
            yield conn
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    @contextmanager
    def read(self) -> Iterator[sqlite3.Connection]:
        """A consistent snapshot across several SELECTs."""
        conn = self.conn
        if conn.in_transaction:
            yield conn
            return
        conn.execute("BEGIN")
        try:
            yield conn
        finally:
            conn.execute("COMMIT")

    # -- schema ------------------------------------------------------------------------
    def _migrate(self) -> None:
        conn = self.conn
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        if version == SCHEMA_VERSION:
            return
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{self.path}: database schema version {version} is newer than this dfpe ({SCHEMA_VERSION})"
            )
        with self.write() as c:
            version = c.execute("PRAGMA user_version").fetchone()[0]  # another process may have won
            if version == 0 and c.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]:
                raise StoreError(f"{self.path}: an SQLite file, but not a DFPE project")
            while version < SCHEMA_VERSION:
                script = MIGRATIONS[version]
                for stmt in split_sql(script() if callable(script) else script):  # executescript would commit our transaction
                    c.execute(stmt)
                version += 1
                c.execute(f"PRAGMA user_version = {version}")

    def integrity_check(self) -> str:
        return "; ".join(r[0] for r in self.conn.execute("PRAGMA integrity_check").fetchall())


def _close_all(conns: list[sqlite3.Connection]) -> None:
    for conn in conns:
        try:
            conn.close()
        except sqlite3.Error:
            pass
