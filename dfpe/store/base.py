"""What every part of the Project API shares: the database, the root, the audit log, row mapping."""

from __future__ import annotations

import contextvars
import json
import os
import sqlite3
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from dfpe.errors import DfpeError
from dfpe.store.db import Database
from dfpe.store.models import ImageRow, Revision

IMAGE_COLS = "id, path, width, height, sha256, grp, state, integrity, second_pass"
REVISION_COLS = "id, image_id, annotator, created_at, provenance, payload, parent_id, comment, author, n_fruits"


class NotFoundError(DfpeError):
    """An image, revision or dispute id that the project does not have."""


def now() -> str:
    """UTC timestamp, ISO 8601 with microseconds (sorts as text)."""
    return datetime.now(timezone.utc).isoformat(timespec="microseconds")


@dataclass(frozen=True)
class Actor:
    """Who is acting, bound by the server (not typed by the client): audit rows record it."""

    user: str | None
    session: str | None = None
    peer: str | None = None


_ACTOR: contextvars.ContextVar[Actor | None] = contextvars.ContextVar("dfpe_actor", default=None)


@contextmanager
def acting_as(actor: Actor | None) -> Iterator[None]:
    """Audit rows written inside carry ``actor``'s user (when none is named), session and peer."""
    token = _ACTOR.set(actor)
    try:
        yield
    finally:
        _ACTOR.reset(token)


def current_actor() -> Actor | None:
    return _ACTOR.get()


AUDIT_INSERT = "INSERT INTO audit (at, actor, action, image_id, revision_id, detail, session, peer) "


def audit_row(
    action: str,
    *,
    actor: str | None = None,
    image_id: int | None = None,
    revision_id: int | None = None,
    detail: dict[str, Any] | None = None,
) -> tuple:
    """The values of one audit entry, in ``AUDIT_INSERT``'s column order (the actor bound by
    ``acting_as`` fills in who, from which session and address)."""
    who = _ACTOR.get()
    if who is not None and actor is None:
        actor = who.user
    return (now(), actor, action, image_id, revision_id, json.dumps(detail, default=str) if detail else None,
            None if who is None else who.session, None if who is None else who.peer)


def audit(
    conn: sqlite3.Connection,
    action: str,
    *,
    actor: str | None = None,
    image_id: int | None = None,
    revision_id: int | None = None,
    detail: dict[str, Any] | None = None,
) -> None:
    """Append one entry to the audit log (inside the caller's write transaction)."""
    conn.execute(AUDIT_INSERT + "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                 audit_row(action, actor=actor, image_id=image_id, revision_id=revision_id, detail=detail))


def on_postgres(conn: Any) -> bool:
    """Whether ``conn`` is a PostgreSQL connection (where a round trip costs far more than on SQLite)."""
    return getattr(conn, "dialect", "sqlite") == "postgres"


#: How many image sizes a project remembers (the most recently read).
KNOWN_SIZES = 4096


class StoreBase:
    """State shared by the mixins that make up :class:`dfpe.store.Project`."""

    db: Database
    root: Path
    #: Image sizes this process has read, by id: a save on PostgreSQL validates against them
    #: and has the server check they still hold (``revisions._save_guarded``).
    known_sizes: OrderedDict[int, tuple[int, int]]

    def remember_size(self, image_id: int, width: int, height: int) -> None:
        sizes = self.known_sizes
        sizes[image_id] = (width, height)
        if len(sizes) > KNOWN_SIZES:
            try:
                sizes.popitem(last=False)
            except KeyError:  # another thread emptied it meanwhile
                pass

    def _image_row(self, row: tuple) -> ImageRow:
        id_, path, w, h, sha, grp, state, integrity, second_pass = row
        self.remember_size(id_, w, h)
        return ImageRow(
            id=id_,
            path=path,
            abs_path=Path(os.path.normpath(self.root / path)),
            width=w,
            height=h,
            sha256=sha,
            group=grp,
            state=state,
            integrity=integrity,
            second_pass=bool(second_pass),
        )

    @staticmethod
    def _revision_row(row: tuple | None) -> Revision | None:
        return None if row is None else Revision(*row)

    def _require_image(self, conn: sqlite3.Connection, image_id: int) -> tuple[int, int]:
        row = conn.execute("SELECT width, height FROM images WHERE id = ?", (int(image_id),)).fetchone()
        if row is None:
            raise NotFoundError(f"{self.root}: no image with id {image_id}")
        return row

    def audit_log(self, image_id: int | None = None, limit: int = 1000, offset: int = 0) -> list[dict[str, Any]]:
        """Audit entries (oldest first), for one image or the whole project."""
        where, args = ("WHERE image_id = ?", [int(image_id)]) if image_id is not None else ("", [])
        rows = self.db.conn.execute(
            f"SELECT id, at, actor, action, image_id, revision_id, detail, session, peer FROM audit {where} "
            "ORDER BY id LIMIT ? OFFSET ?",
            (*args, int(limit), int(offset)),
        ).fetchall()
        keys = ("id", "at", "actor", "action", "image_id", "revision_id", "detail", "session", "peer")
        out = []
        for r in rows:
            entry = dict(zip(keys, r))
            entry["detail"] = json.loads(entry["detail"]) if entry["detail"] else {}
            out.append(entry)
        return out
