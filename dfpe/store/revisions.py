"""Per-(image, annotator) revisions: save with optimistic concurrency, undo/redo, history.

Model: revisions form a tree per (image, annotator); every save appends a revision whose
parent is the head it was based on, and a head pointer says which revision the annotator
currently sees. Undo moves the head to the parent, redo to the newest child of the head
(the one undo came from, or the latest edit after it). Nothing is ever deleted or
rewritten: an undone revision stays in the history, and every head move is in the audit
log, so "what did the annotator see at time t" can always be reconstructed.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from dfpe.errors import ConflictError, DfpeError
from dfpe.store.base import REVISION_COLS, NotFoundError, StoreBase, audit, now, on_postgres
from dfpe.store.models import CONSENSUS, Revision, fruits_to_json
from dfpe.store.state import refresh

if TYPE_CHECKING:
    from dfpe.schema import Fruit, Provenance

PROVENANCES = ("manual", "model", "consensus")

#: Marker for "no base revision given" (distinct from None = "no revision yet").
_UNSET: Any = object()


class AnnotationError(DfpeError, ValueError):
    """Fruits that fail the schema (outside the image, inverted box, NaN…); nothing was written."""


def validate_fruits(fruits: Sequence[Fruit | dict], width: int, height: int, annotator: str) -> list[Fruit]:
    """Fruits as validated models, inside the image (the schema's own rules, with its errors);
    a fruit without an author gets ``annotator``. Raises :class:`AnnotationError`."""
    from pydantic import ValidationError

    from dfpe.schema import Annotation, ImageRecord

    try:
        ann = Annotation(
            image=ImageRecord(path="image", width=width, height=height), annotator=annotator, fruits=list(fruits)
        )
    except ValidationError as exc:
        errs = exc.errors()
        parts = [f"{'.'.join(str(x) for x in e.get('loc', ()))}: {e.get('msg')}" for e in errs[:3]]
        more = f" (and {len(errs) - 3} more)" if len(errs) > 3 else ""
        raise AnnotationError(f"{width}x{height} image: " + "; ".join(parts) + more) from None
    return [f if f.annotator else f.model_copy(update={"annotator": annotator}) for f in ann.fruits]


class RevisionsMixin(StoreBase):
    # -- reading -----------------------------------------------------------------------
    def head(self, image_id: int, annotator: str) -> Revision | None:
        """The revision this annotator currently sees for the image (None: nothing yet, or undone to nothing)."""
        row = self.db.conn.execute(
            f"SELECT {_prefixed('r')} FROM heads h JOIN revisions r ON r.id = h.revision_id "
            "WHERE h.image_id = ? AND h.annotator = ?",
            (int(image_id), annotator),
        ).fetchone()
        return self._revision_row(row)

    def heads(self, image_id: int) -> dict[str, Revision]:
        """Every annotator's current revision for the image (consensus included)."""
        return heads_of(self.db.conn.execute(HEADS_OF_IMAGE, (int(image_id),)).fetchall())

    def revision(self, revision_id: int) -> Revision:
        row = self.db.conn.execute(f"SELECT {REVISION_COLS} FROM revisions WHERE id = ?", (int(revision_id),)).fetchone()
        if row is None:
            raise NotFoundError(f"{self.root}: no revision with id {revision_id}")
        return Revision(*row)

    def history(self, image_id: int, annotator: str | None = None) -> list[Revision]:
        """Every revision of the image (or of one annotator's work on it), oldest first."""
        if annotator is None:
            rows = self.db.conn.execute(
                f"SELECT {REVISION_COLS} FROM revisions WHERE image_id = ? ORDER BY id", (int(image_id),)
            ).fetchall()
        else:
            rows = self.db.conn.execute(
                f"SELECT {REVISION_COLS} FROM revisions WHERE image_id = ? AND annotator = ? ORDER BY id",
                (int(image_id), annotator),
            ).fetchall()
        return [Revision(*r) for r in rows]

    def latest(self, image_id: int) -> Revision | None:
        """The most recently written head among human annotators (what "latest" exports use)."""
        row = self.db.conn.execute(
            f"SELECT {_prefixed('r')} FROM heads h JOIN revisions r ON r.id = h.revision_id "
            f"WHERE h.image_id = ? AND h.annotator != '{CONSENSUS}' ORDER BY r.id DESC LIMIT 1",
            (int(image_id),),
        ).fetchone()
        return self._revision_row(row)

    def annotators(self) -> list[str]:
        """Everyone who has a head on some image (``consensus`` included when present)."""
        rows = self.db.conn.execute("SELECT DISTINCT annotator FROM heads ORDER BY annotator").fetchall()
        return [r[0] for r in rows]

    def can_undo(self, image_id: int, annotator: str) -> bool:
        return self.head(image_id, annotator) is not None

    def can_redo(self, image_id: int, annotator: str) -> bool:
        conn = self.db.conn
        return _newest_child(conn, int(image_id), annotator, _head_id(conn, int(image_id), annotator)) is not None

    # -- writing -----------------------------------------------------------------------
    def save(
        self,
        image_id: int,
        annotator: str,
        fruits: Sequence[Fruit | dict],
        base_revision_id: int | None = _UNSET,
        provenance: str | Provenance = "manual",
        comment: str | None = None,
        author: str | None = None,
    ) -> Revision:
        """Append a revision and make it the annotator's head.

        ``base_revision_id`` is the head the caller's edit started from (None for the first
        revision). If another write moved the head since, :class:`dfpe.errors.ConflictError`
        is raised and nothing is written. Saving fruits identical to the head writes nothing
        and returns the head. Pass ``base_revision_id`` explicitly; omitting it is refused.
        """
        if base_revision_id is _UNSET:
            raise TypeError("save() needs base_revision_id (None for an annotator's first revision)")
        if not annotator:
            raise DfpeError("save(): the annotator name must not be empty")
        prov = getattr(provenance, "value", provenance)
        if prov not in PROVENANCES:
            raise DfpeError(f"provenance = {provenance!r} is not one of {', '.join(PROVENANCES)}")
        image_id = int(image_id)
        size = self.known_sizes.get(image_id) if on_postgres(self.db) else None
        if size is not None:  # PostgreSQL, and this process has read the image: one round trip
            try:
                valid = validate_fruits(fruits, *size, annotator)  # before anything is sent
            except AnnotationError:
                valid = None  # perhaps on a size that has changed: the careful path reads it
            if valid is not None:
                with self.db.write() as conn:
                    saved = _save_guarded(conn, image_id, annotator, valid, size, base_revision_id, prov, comment,
                                          author)
                rev = saved()
                if rev is not None:
                    return rev
                # the head moved, the image changed, or nothing did: the careful path says which
        with self.db.write() as conn:
            saved = _save_pending(conn, self, image_id, annotator, fruits, base_revision_id, prov, comment, author)
        return saved()  # after the commit: on PostgreSQL the new id travelled with it

    def undo(self, image_id: int, annotator: str, base_revision_id: int | None = _UNSET) -> Revision | None:
        """Move the head to its parent; returns the new head (None: back to nothing, or nothing to undo).

        With ``base_revision_id`` the undo is refused (ConflictError) unless the head is still that.
        """
        with self.db.write() as conn:
            image_id = int(image_id)
            row = conn.execute(  # the head and its parent's row in one statement (one round trip, with BEGIN)
                f"SELECT h.hid, {_prefixed('p')} FROM ({_HEAD_ID}) h "
                "LEFT JOIN revisions r ON r.id = h.hid LEFT JOIN revisions p ON p.id = r.parent_id",
                (image_id, annotator)).fetchone()
            head_id = row[0]
            _check_base(image_id, annotator, base_revision_id, head_id)
            if head_id is None:
                return None
            parent = self._revision_row(row[1:] if row[1] is not None else None)
            parent_id = None if parent is None else parent.id
            _set_head(conn, image_id, annotator, parent_id)
            audit(conn, "undo", actor=annotator, image_id=image_id, revision_id=parent_id, detail={"from": head_id})
            refresh(conn, [image_id])
            return parent

    def redo(self, image_id: int, annotator: str, base_revision_id: int | None = _UNSET) -> Revision | None:
        """Move the head to its newest child; returns the new head, or None when there is nothing to redo."""
        with self.db.write() as conn:
            image_id = int(image_id)
            row = conn.execute(  # the head and its newest child's row in one statement (as _newest_child)
                f"SELECT h.hid, {_prefixed('c')} FROM ({_HEAD_ID}) h LEFT JOIN revisions c ON c.id = CASE "
                "WHEN h.hid IS NULL THEN (SELECT max(id) FROM revisions WHERE image_id = ? AND annotator = ? "
                "AND parent_id IS NULL) ELSE (SELECT max(id) FROM revisions WHERE parent_id = h.hid) END",
                (image_id, annotator, image_id, annotator)).fetchone()
            head_id = row[0]
            _check_base(image_id, annotator, base_revision_id, head_id)
            child = self._revision_row(row[1:] if row[1] is not None else None)
            if child is None:
                return None
            _set_head(conn, image_id, annotator, child.id)
            audit(conn, "redo", actor=annotator, image_id=image_id, revision_id=child.id, detail={"from": head_id})
            refresh(conn, [image_id])
            return child


#: One row whatever the heads table holds: ``hid``, the annotator's head (NULL: none, or undone to nothing).
_HEAD_ID = "SELECT (SELECT revision_id FROM heads WHERE image_id = ? AND annotator = ?) AS hid"


def _prefixed(alias: str) -> str:
    return ", ".join(f"{alias}.{c.strip()}" for c in REVISION_COLS.split(","))


#: Every annotator's head revision on one image (``?``: the image id); rows for :func:`heads_of`.
HEADS_OF_IMAGE = (f"SELECT {_prefixed('r')} FROM heads h JOIN revisions r ON r.id = h.revision_id "
                  "WHERE h.image_id = ? ORDER BY h.annotator")


#: (annotator, first revision id) of each human on one image (``?``: the image id): who labelled it first.
FIRST_REVISIONS = (f"SELECT annotator, min(id) FROM revisions WHERE image_id = ? AND annotator != '{CONSENSUS}' "
                   "GROUP BY annotator")


def heads_of(rows: Sequence[tuple]) -> dict[str, Revision]:
    return {r[2]: Revision(*r) for r in rows}


def _fetch(conn: sqlite3.Connection, revision_id: int | None) -> tuple | None:
    if revision_id is None:
        return None
    return conn.execute(f"SELECT {REVISION_COLS} FROM revisions WHERE id = ?", (revision_id,)).fetchone()


def _head_id(conn: sqlite3.Connection, image_id: int, annotator: str) -> int | None:
    row = conn.execute(
        "SELECT revision_id FROM heads WHERE image_id = ? AND annotator = ?", (image_id, annotator)
    ).fetchone()
    return None if row is None else row[0]


def _check_base(image_id: int, annotator: str, base: Any, head_id: int | None) -> None:
    if base is not _UNSET and (None if base is None else int(base)) != head_id:
        raise ConflictError(image_id, annotator, base, head_id)


def _set_head(conn: sqlite3.Connection, image_id: int, annotator: str, revision_id: int | None) -> None:
    conn.execute(
        "INSERT INTO heads (image_id, annotator, revision_id) VALUES (?, ?, ?) "
        "ON CONFLICT (image_id, annotator) DO UPDATE SET revision_id = excluded.revision_id",
        (image_id, annotator, revision_id),
    )


def _newest_child(conn: sqlite3.Connection, image_id: int, annotator: str, head_id: int | None) -> int | None:
    if head_id is None:
        row = conn.execute(
            "SELECT max(id) FROM revisions WHERE image_id = ? AND annotator = ? AND parent_id IS NULL",
            (image_id, annotator),
        ).fetchone()
    else:
        row = conn.execute("SELECT max(id) FROM revisions WHERE parent_id = ?", (head_id,)).fetchone()
    return row[0]


def _save(
    conn: sqlite3.Connection,
    store: StoreBase,
    image_id: int,
    annotator: str,
    fruits: Sequence[Fruit | dict],
    base: int | None,
    provenance: str,
    comment: str | None,
    author: str | None,
    action: str = "save",
    refresh_state: bool = True,
) -> Revision:
    """One save inside the caller's write transaction (imports batch many of these)."""
    return _save_pending(conn, store, image_id, annotator, fruits, base, provenance, comment, author, action,
                         refresh_state)()


def _image_and_head_sql() -> str:
    return (f"SELECT i.width, i.height, {_prefixed('r')} FROM images i "
            "LEFT JOIN heads h ON h.image_id = i.id AND h.annotator = ? "
            "LEFT JOIN revisions r ON r.id = h.revision_id WHERE i.id = ?")


def _save_pending(
    conn: sqlite3.Connection,
    store: StoreBase,
    image_id: int,
    annotator: str,
    fruits: Sequence[Fruit | dict],
    base: int | None,
    provenance: str,
    comment: str | None,
    author: str | None,
    action: str = "save",
    refresh_state: bool = True,
) -> Callable[[], Revision]:
    """``_save``, whose revision is read when asked: called after the commit, a save on
    PostgreSQL is two round trips (the image and the head in one statement; then the writes
    with the commit), not one a statement."""
    row = conn.execute(_image_and_head_sql(), (annotator, image_id)).fetchone()
    if row is None:
        raise NotFoundError(f"{store.root}: no image with id {image_id}")
    width, height, head = row[0], row[1], None if row[2] is None else Revision(*row[2:])
    store.remember_size(image_id, width, height)
    valid = validate_fruits(fruits, width, height, annotator)
    head_id = None if head is None else head.id
    _check_base(image_id, annotator, base, head_id)
    payload = fruits_to_json(valid)
    if head is not None and _unchanged(head.payload, head.provenance, payload, provenance, comment):
        return lambda: head
    stamp = now()
    new_id = append_revision(conn, image_id, annotator, payload, len(valid), head_id, provenance, comment, author,
                             action, stamp)
    if refresh_state:
        refresh(conn, [image_id])
    return lambda: Revision(new_id(), image_id, annotator, stamp, provenance, payload, head_id, comment,
                            author or annotator, len(valid))


#: What a save on PostgreSQL takes for granted and the server checks, in the same round trip
#: as the writes: the head is the caller's base, the image still has the size the fruits were
#: validated against, and the save changes something (else the careful path says which).
_SAVE_HOLDS = (
    "(SELECT revision_id FROM heads WHERE image_id = ? AND annotator = ?) IS NOT DISTINCT FROM CAST(? AS INTEGER) "
    "AND EXISTS (SELECT 1 FROM images WHERE id = ? AND width = ? AND height = ?) "
    "AND NOT EXISTS (SELECT 1 FROM revisions WHERE id = CAST(? AS INTEGER) AND payload = ? AND provenance = ? "
    "AND CAST(? AS TEXT) IS NULL)"
)


def _save_guarded(
    conn: Any,
    image_id: int,
    annotator: str,
    valid: list[Fruit],
    size: tuple[int, int],
    base: int | None,
    provenance: str,
    comment: str | None,
    author: str | None,
) -> Callable[[], Revision | None]:
    """PostgreSQL: the save with nothing read first, one round trip with the commit. The
    revision, the head and the audit entry are written only where :data:`_SAVE_HOLDS` holds
    when the server runs them; the revision read after the commit is then None (nothing
    written: the state refresh alone ran, and it recomputes the same state)."""
    base_id = None if base is None else int(base)
    payload = fruits_to_json(valid)
    holds = (_SAVE_HOLDS, (image_id, annotator, base_id, image_id, *size, base_id, payload, provenance, comment))
    stamp = now()
    new_id = append_revision(conn, image_id, annotator, payload, len(valid), base_id, provenance, comment, author,
                             "save", stamp, condition=holds)
    refresh(conn, [image_id])

    def saved() -> Revision | None:
        rid = new_id()
        return None if rid is None else Revision(rid, image_id, annotator, stamp, provenance, payload, base_id,
                                                 comment, author or annotator, len(valid))

    return saved


def _unchanged(head_payload: str, head_provenance: str, payload: str, provenance: str, comment: str | None) -> bool:
    """A save identical to the head (same fruits, same provenance, no comment) writes nothing."""
    return head_payload == payload and head_provenance == provenance and comment is None


#: A revision row; ``append_revision`` passes its values in this order.
INSERT_REVISION = ("INSERT INTO revisions (image_id, annotator, author, created_at, provenance, parent_id, n_fruits, "
                   "payload, comment) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)")


def insert_revision(
    conn: sqlite3.Connection,
    image_id: int,
    annotator: str,
    payload: str,
    n_fruits: int,
    head_id: int | None,
    provenance: str,
    comment: str | None,
    author: str | None,
    action: str,
) -> int:
    """Append an already validated payload on top of ``head_id`` (checked by the caller) and
    move the head; returns the new revision id, or the head's when nothing changed."""
    if head_id is not None:
        head = conn.execute("SELECT payload, provenance FROM revisions WHERE id = ?", (head_id,)).fetchone()
        if _unchanged(head[0], head[1], payload, provenance, comment):
            return head_id
    return append_revision(conn, image_id, annotator, payload, n_fruits, head_id, provenance, comment, author,
                           action, now())()


def append_revision(
    conn: sqlite3.Connection,
    image_id: int,
    annotator: str,
    payload: str,
    n_fruits: int,
    head_id: int | None,
    provenance: str,
    comment: str | None,
    author: str | None,
    action: str,
    stamp: str,
    condition: tuple[str, Sequence[Any]] | None = None,
) -> Callable[[], int | None]:
    """The new revision, the head moved onto it and the audit entry; returns how to read its id
    (on PostgreSQL one statement, whose id is waited for only when asked). ``condition``
    (PostgreSQL only): all three written only where it holds, else the id read is None."""
    values = (image_id, annotator, author or annotator, stamp, provenance, head_id, n_fruits, payload, comment)
    detail = {"annotator": annotator, "parent": head_id, "provenance": provenance, "n_fruits": n_fruits}
    if on_postgres(conn):
        from dfpe.store.chained import append_revision_pg

        return append_revision_pg(conn, values, image_id, annotator, action, author or annotator, detail, condition)
    if condition is not None:
        raise DfpeError("append_revision(condition=…) is for PostgreSQL's one-round-trip save only")
    rev_id = conn.execute(INSERT_REVISION, values).lastrowid
    _set_head(conn, image_id, annotator, rev_id)
    audit(conn, action, actor=author or annotator, image_id=image_id, revision_id=rev_id, detail=detail)
    return lambda: rev_id
