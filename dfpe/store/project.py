"""The Project: one folder, one SQLite database, the only door to annotations.

Layout: ``PROJECT/.dfpe/project.sqlite`` (plus its ``-wal``/``-shm`` files) and
``PROJECT/.dfpe/.gitignore`` so the database never lands in git. Images are referenced
relative to ``PROJECT``. A plain folder laid out like ``sample_data/`` (``images/``,
``labels/<annotator>/*.json``) becomes a project on first open (``dfpe.store.folder``).

Thread-safe: each thread gets its own connection; several processes may open the same
project (writes queue on SQLite's lock for up to ``db.BUSY_TIMEOUT_MS``).

A project on PostgreSQL (``Project.init(path, db="postgresql://…")``) keeps no database in
the folder: ``PROJECT/.dfpe/store.json`` names the DSN instead, and the folder stays the
root that image paths are relative to (:mod:`dfpe.store.pg`).
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any
from dfpe.store.base import StoreBase, audit, now
from dfpe.store.bulk import BulkMixin
from dfpe.store.db import Database, StoreError
from dfpe.store.flags import FlagsMixin
from dfpe.store.listing import ListingMixin
from dfpe.store.images import AddSummary, ImagesMixin
from dfpe.store.importexport import ImportExportMixin
from dfpe.store.modelstore import ModelsMixin
from dfpe.store.proposals import ProposalsMixin
from dfpe.store.review import ReviewMixin
from dfpe.store.revisions import RevisionsMixin
from dfpe.store.snapshot import SnapshotMixin
from dfpe.store.state import refresh_all_states, second_pass_selected
from dfpe.store.users import UsersMixin

if TYPE_CHECKING:
    from dfpe.schema import ProjectSettings

DB_DIR = ".dfpe"
DB_NAME = "project.sqlite"
#: Where a PostgreSQL project's folder records its DSN (instead of holding ``DB_NAME``).
STORE_FILE = "store.json"


def store_file_of(root: Path) -> Path:
    return Path(root) / DB_DIR / STORE_FILE


def is_dsn(text: str | Path) -> bool:
    return str(text).startswith(("postgresql://", "postgres://"))


def read_store_file(root: Path) -> str:
    """The DSN a PostgreSQL project's folder names (a clear error for a broken file)."""
    path = store_file_of(root)
    try:
        data = json.loads(path.read_text())
        dsn = data["dsn"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise StoreError(f"{path}: not a readable store settings file ({exc}); expected {{\"dsn\": \"postgresql://…\"}}") from exc
    if data.get("backend", "postgres") != "postgres" or not is_dsn(dsn):
        raise StoreError(f"{path}: 'dsn' must be a postgresql:// address (got {dsn!r})")
    return dsn


def write_store_file(root: Path, dsn: str) -> None:
    path = store_file_of(root)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"backend": "postgres", "dsn": dsn}, indent=1) + "\n")
    os.replace(tmp, path)


def open_database(dsn_or_path: str | Path, create: bool = False):
    """A :class:`Database` (SQLite file) or :class:`dfpe.store.pg.PgDatabase` (a DSN)."""
    if is_dsn(dsn_or_path):
        from dfpe.store.pg import PgDatabase

        return PgDatabase(str(dsn_or_path), create=create)
    return Database(Path(dsn_or_path), create=create)


def db_path_of(root: Path) -> Path:
    return Path(root) / DB_DIR / DB_NAME


class Project(RevisionsMixin, ImagesMixin, ProposalsMixin, ReviewMixin, ImportExportMixin, ModelsMixin, UsersMixin,
              FlagsMixin, ListingMixin, BulkMixin, SnapshotMixin, StoreBase):
    """An open project. Use :meth:`open` or :meth:`init`; close with :meth:`close` or ``with``."""

    def __init__(self, root: Path, db: Database) -> None:
        self.root = Path(root).resolve()
        self.db = db
        self.known_sizes = OrderedDict()

    # -- opening -----------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | Path, create_if_folder: bool = True, progress: bool = False) -> "Project":
        """Open a project folder (or its ``.sqlite`` file).

        A folder without a database but with an ``images/`` sub-folder is built into a
        project first (images registered, ``labels/<annotator>/`` imported) when
        ``create_if_folder``; after that the database is the source of truth.
        """
        p = Path(path)
        if p.is_file() and p.suffix == ".sqlite":
            root = p.parent.parent if p.parent.name == DB_DIR else p.parent
            return cls(root, Database(p))
        if not p.is_dir():
            raise StoreError(f"{p}: no such project folder")
        dbp = db_path_of(p)
        if dbp.exists():
            return cls(p, Database(dbp))
        if store_file_of(p).exists():
            return cls(p, open_database(read_store_file(p)))
        from dfpe.store.folder import build_from_folder, is_plain_folder

        if create_if_folder and is_plain_folder(p):
            build_from_folder(p, progress=progress)
            return cls(p, Database(dbp))
        raise StoreError(
            f"{p}: not a DFPE project (no {DB_DIR}/{DB_NAME}, and no images/ folder to build one from); "
            f"create one with: dfpe init {p} --images DIR"
        )

    @classmethod
    def init(
        cls,
        path: str | Path,
        image_dirs: Sequence[str | Path] = (),
        settings: ProjectSettings | None = None,
        progress: bool = True,
        db_file: Path | None = None,
        db: str | None = None,
    ) -> "Project":
        """Create a new project at ``path`` and register the images under ``image_dirs``.

        ``db``: a ``postgresql://`` DSN to keep the project in PostgreSQL (an empty database,
        or an empty schema named by the DSN's ``options=-csearch_path=…``); the folder then
        records the DSN in ``.dfpe/store.json``. Default: SQLite in ``.dfpe/project.sqlite``.
        """
        from dfpe.schema import ProjectSettings

        root = Path(path)
        root.mkdir(parents=True, exist_ok=True)
        dbp = db_file or db_path_of(root)
        if db_path_of(root).exists():
            raise StoreError(f"{root}: already a DFPE project ({DB_DIR}/{DB_NAME} exists)")
        if store_file_of(root).exists():
            raise StoreError(f"{root}: already a DFPE project ({DB_DIR}/{STORE_FILE} exists)")
        if db is not None and not is_dsn(db):
            raise StoreError(f"--db {db!r}: expected a postgresql:// address")
        dbp.parent.mkdir(parents=True, exist_ok=True)
        gi = root / DB_DIR / ".gitignore"
        if not gi.exists():
            gi.write_text("# the project database: rebuilt from files or shared by copying, never committed\n*\n")
        if db is not None:
            from dfpe.store.pg import PgDatabase, redact

            database = PgDatabase(db, create=True)
            if database.conn.execute("SELECT 1 FROM meta WHERE key = 'created_at'").fetchone() is not None:
                database.close()
                raise StoreError(f"{redact(db)}: already holds a DFPE project (use an empty database or schema)")
            project = cls(root, database)
        else:
            project = cls(root, Database(dbp, create=True))
        with project.db.write() as conn:
            conn.execute(
                "INSERT OR REPLACE INTO meta (key, value) VALUES ('settings', ?)",
                ((settings or ProjectSettings()).model_dump_json(),),
            )
            conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('created_at', ?)", (now(),))
            audit(conn, "init", detail={"root": str(root)})
        if db is not None:
            write_store_file(root, db)
        #: What registering ``image_dirs`` did (None without them).
        project.last_add: AddSummary | None = None
        if image_dirs:
            project.last_add = project.add_images(image_dirs, progress=progress)
        return project

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> "Project":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Project({str(self.root)!r})"

    @property
    def db_path(self) -> Path:
        return self.db.path

    @property
    def backend(self) -> str:
        """'sqlite' or 'postgres'."""
        return self.db.dialect

    # -- settings ----------------------------------------------------------------------
    @property
    def settings(self) -> ProjectSettings:
        """The project's settings, read fresh (another process may have changed them)."""
        from dfpe.schema import ProjectSettings

        row = self.db.conn.execute("SELECT value FROM meta WHERE key = 'settings'").fetchone()
        return ProjectSettings() if row is None else ProjectSettings.model_validate_json(row[0])

    def update_settings(self, actor: str | None = None, **changes: Any) -> ProjectSettings:
        """Validate and store changed settings; re-selects the second-pass sample when asked."""
        from dfpe.schema import ProjectSettings

        with self.db.write() as conn:
            old = self.settings
            new = ProjectSettings.model_validate({**old.model_dump(), **changes})
            conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('settings', ?)", (new.model_dump_json(),))
            diff = {k: [getattr(old, k), getattr(new, k)] for k in changes if getattr(old, k) != getattr(new, k)}
            audit(conn, "settings", actor=actor, detail=json.loads(json.dumps(diff, default=str)))
            if "second_pass_fraction" in diff or "second_pass_seed" in diff:
                frac, seed = new.second_pass_fraction, new.second_pass_seed
                rows = conn.execute("SELECT id, sha256, second_pass FROM images").fetchall()
                upd = [(int(sel), i) for i, sha, cur in rows if (sel := second_pass_selected(sha, frac, seed)) != bool(cur)]
                conn.executemany("UPDATE images SET second_pass = ? WHERE id = ?", upd)
                refresh_all_states(conn)
        return new

    def set_second_pass(self, image_ids: Sequence[int], selected: bool = True, actor: str | None = None) -> None:
        """Select (or deselect) images for a second pass by hand, overriding the sample."""
        from dfpe.store.state import refresh

        with self.db.write() as conn:
            conn.executemany("UPDATE images SET second_pass = ? WHERE id = ?", [(int(selected), int(i)) for i in image_ids])
            refresh(conn, image_ids)
            audit(conn, "second_pass", actor=actor, detail={"images": len(image_ids), "selected": selected})

    def integrity_check(self) -> str:
        """SQLite's own consistency check of the database file ('ok' when sound)."""
        return self.db.integrity_check()


__all__ = ["Project", "StoreError", "AddSummary", "db_path_of", "open_database", "is_dsn", "store_file_of"]
