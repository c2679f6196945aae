"""What a labeller says about an image rather than its fruits: "done, no fruit", a flag or a
skip with a reason, comments.

Everything is appended to ``image_notes`` (never updated or deleted, like revisions) and to
the audit log; ``image_flags`` holds the flags in force. A flag is shared ("this image needs
someone's attention": blurry, wrong field, not a dragon fruit); a skip is one annotator's
("not for me, and why"). Neither is offered by next-unlabelled (``next_to_label``) to the
people it concerns: a flag to nobody, a skip to its annotator.

"Done, no fruit" is an empty revision (so it is labelled, undoable, exported as an image
with no objects) plus a note naming that revision: an empty list left by deleting every box
is the same training data, but only the note says someone looked and found nothing.

Plain SQL that PostgreSQL accepts too (no SQLite-only functions).
"""

from __future__ import annotations

from dataclasses import dataclass

from dfpe.errors import DfpeError
from dfpe.store.base import IMAGE_COLS, StoreBase, audit, now
from dfpe.store.models import CONSENSUS, ImageRow, Revision
from dfpe.store.revisions import _UNSET, _check_base, _fetch, _head_id, insert_revision
from dfpe.store.state import refresh

NOTE_KINDS = ("flag", "unflag", "skip", "unskip", "comment", "no_fruit")
FLAG_KINDS = ("flag", "skip")
#: The revision comment of a "done, no fruit" revision (the note is what counts; this reads well in history).
NO_FRUIT_COMMENT = "done: no fruit"
MAX_TEXT = 2000

_NOTE_COLS = "id, image_id, kind, author, owner, created_at, text, revision_id"


# One image's notes (``?``: the image id), shared with :mod:`dfpe.store.snapshot`.
#: Annotators whose head on the image is a "done, no fruit" revision.
NO_FRUIT_HEADS = ("SELECT DISTINCT h.annotator FROM heads h JOIN image_notes n ON n.revision_id = h.revision_id "
                  "WHERE h.image_id = ? AND n.kind = 'no_fruit' ORDER BY h.annotator")
#: The flag and skips in force, rows of :class:`ImageFlag`.
FLAGS_IN_FORCE = ("SELECT f.image_id, f.kind, f.owner, n.text, n.author, n.created_at FROM image_flags f "
                  "JOIN image_notes n ON n.id = f.note_id WHERE f.image_id = ? ORDER BY f.kind, f.owner")
#: The comments, oldest first, rows of :class:`ImageNote`.
COMMENTS = f"SELECT {_NOTE_COLS} FROM image_notes WHERE image_id = ? AND kind = 'comment' ORDER BY id"


@dataclass(frozen=True)
class ImageNote:
    """One entry of an image's note history (oldest first)."""

    id: int
    image_id: int
    kind: str
    author: str
    #: The annotator a skip belongs to ('' for shared flags and comments).
    owner: str
    created_at: str
    text: str | None
    #: "done, no fruit": the empty revision it vouches for.
    revision_id: int | None


@dataclass(frozen=True)
class ImageFlag:
    """A flag or skip in force on an image, with the note that raised it."""

    image_id: int
    kind: str
    owner: str
    reason: str
    author: str
    created_at: str


def _text(text: str | None, what: str) -> str:
    t = (text or "").strip()
    if not t:
        raise DfpeError(f"{what} needs a reason (an empty text was given)")
    if len(t) > MAX_TEXT:
        raise DfpeError(f"{what}: the text is {len(t)} characters, more than {MAX_TEXT}")
    return t


class FlagsMixin(StoreBase):
    # -- done, no fruit ----------------------------------------------------------------
    def mark_no_fruit(self, image_id: int, annotator: str, base_revision_id: int | None = _UNSET,
                      author: str | None = None) -> Revision:
        """Say "I looked, there is no fruit": an empty revision as ``annotator``'s head, vouched
        for by a note. Refused while the head still has fruits (delete them first)."""
        if not annotator:
            raise DfpeError("mark_no_fruit(): the annotator name must not be empty")
        image_id = int(image_id)
        with self.db.write() as conn:
            self._require_image(conn, image_id)
            head_id = _head_id(conn, image_id, annotator)
            _check_base(image_id, annotator, base_revision_id, head_id)
            if head_id is not None:
                n = conn.execute("SELECT n_fruits FROM revisions WHERE id = ?", (head_id,)).fetchone()[0]
                vouched = conn.execute("SELECT 1 FROM image_notes WHERE revision_id = ? AND kind = 'no_fruit'",
                                       (head_id,)).fetchone()
                if vouched:  # said already: nothing new to write
                    return Revision(*_fetch(conn, head_id))
                if n:
                    raise DfpeError(f"image {image_id}: {annotator} has {n} fruit(s) on it; delete them before "
                                    "marking it done with no fruit")
            rid = insert_revision(conn, image_id, annotator, "[]", 0, head_id, "manual", NO_FRUIT_COMMENT,
                                  author, "no_fruit")
            conn.execute(
                "INSERT INTO image_notes (image_id, kind, author, owner, created_at, revision_id) "
                "VALUES (?, 'no_fruit', ?, ?, ?, ?)",
                (image_id, author or annotator, annotator, now(), rid),
            )
            refresh(conn, [image_id])
            return Revision(*_fetch(conn, rid))

    def no_fruit_annotators(self, image_id: int) -> list[str]:
        """Annotators whose current head on the image is a "done, no fruit" revision."""
        rows = self.db.conn.execute(NO_FRUIT_HEADS, (int(image_id),)).fetchall()
        return [r[0] for r in rows]

    def is_no_fruit(self, image_id: int, annotator: str) -> bool:
        return annotator in self.no_fruit_annotators(image_id)

    # -- flags and skips ---------------------------------------------------------------
    def flag_image(self, image_id: int, reason: str, author: str) -> ImageFlag:
        """Flag the image for everyone's attention (replaces a flag in force; both stay in history)."""
        return self._raise_flag(int(image_id), "flag", "", _text(reason, "a flag"), author)

    def unflag_image(self, image_id: int, author: str, comment: str | None = None) -> bool:
        """Clear the image's flag; False when it had none."""
        return self._clear_flag(int(image_id), "flag", "", author, comment)

    def skip_image(self, image_id: int, annotator: str, reason: str, author: str | None = None) -> ImageFlag:
        """``annotator`` leaves this image to others (next-unlabelled stops offering it to them)."""
        if not annotator:
            raise DfpeError("skip_image(): the annotator name must not be empty")
        return self._raise_flag(int(image_id), "skip", annotator, _text(reason, "a skip"), author or annotator)

    def unskip_image(self, image_id: int, annotator: str, author: str | None = None) -> bool:
        return self._clear_flag(int(image_id), "skip", annotator, author or annotator, None)

    def _raise_flag(self, image_id: int, kind: str, owner: str, reason: str, author: str) -> ImageFlag:
        if not author:
            raise DfpeError(f"{kind}: the author name must not be empty")
        stamp = now()
        with self.db.write() as conn:
            self._require_image(conn, image_id)
            cur = conn.execute(
                "INSERT INTO image_notes (image_id, kind, author, owner, created_at, text) VALUES (?, ?, ?, ?, ?, ?)",
                (image_id, kind, author, owner, stamp, reason),
            )
            note_id = cur.lastrowid
            conn.execute(
                "INSERT INTO image_flags (image_id, kind, owner, note_id) VALUES (?, ?, ?, ?) "
                "ON CONFLICT (image_id, kind, owner) DO UPDATE SET note_id = excluded.note_id",
                (image_id, kind, owner, note_id),
            )
            audit(conn, kind, actor=author, image_id=image_id, detail={"reason": reason, "owner": owner or None})
        return ImageFlag(image_id, kind, owner, reason, author, stamp)

    def _clear_flag(self, image_id: int, kind: str, owner: str, author: str, comment: str | None) -> bool:
        with self.db.write() as conn:
            self._require_image(conn, image_id)
            row = conn.execute("SELECT note_id FROM image_flags WHERE image_id = ? AND kind = ? AND owner = ?",
                               (image_id, kind, owner)).fetchone()
            if row is None:
                return False
            conn.execute(
                "INSERT INTO image_notes (image_id, kind, author, owner, created_at, text) VALUES (?, ?, ?, ?, ?, ?)",
                (image_id, f"un{kind}", author, owner, now(), (comment or "").strip() or None),
            )
            conn.execute("DELETE FROM image_flags WHERE image_id = ? AND kind = ? AND owner = ?", (image_id, kind, owner))
            audit(conn, f"un{kind}", actor=author, image_id=image_id, detail={"owner": owner or None, "note": row[0]})
        return True

    def image_flags(self, image_id: int) -> list[ImageFlag]:
        """The flag and skips in force on the image."""
        return [ImageFlag(*r) for r in self.db.conn.execute(FLAGS_IN_FORCE, (int(image_id),)).fetchall()]

    # -- comments ----------------------------------------------------------------------
    def add_comment(self, image_id: int, author: str, text: str) -> ImageNote:
        """A comment on the image (kept forever, shown to everyone who opens it)."""
        if not author:
            raise DfpeError("add_comment(): the author name must not be empty")
        body = _text(text, "a comment")
        stamp = now()
        with self.db.write() as conn:
            self._require_image(conn, int(image_id))
            cur = conn.execute(
                "INSERT INTO image_notes (image_id, kind, author, owner, created_at, text) "
                "VALUES (?, 'comment', ?, '', ?, ?)",
                (int(image_id), author, stamp, body),
            )
            audit(conn, "comment", actor=author, image_id=int(image_id), detail={"note": cur.lastrowid})
        return ImageNote(cur.lastrowid, int(image_id), "comment", author, "", stamp, body, None)

    def image_notes(self, image_id: int, kind: str | None = None) -> list[ImageNote]:
        """The image's note history (or one kind of it), oldest first."""
        if kind is not None and kind not in NOTE_KINDS:
            raise DfpeError(f"note kind {kind!r} is not one of {', '.join(NOTE_KINDS)}")
        sql = f"SELECT {_NOTE_COLS} FROM image_notes WHERE image_id = ?"
        args: list = [int(image_id)]
        if kind is not None:
            sql, args = sql + " AND kind = ?", [*args, kind]
        return [ImageNote(*r) for r in self.db.conn.execute(sql + " ORDER BY id", args).fetchall()]

    # -- counts and the labeller's next image ------------------------------------------
    def flag_counts(self) -> dict[str, int]:
        """Images flagged, images somebody skipped, images a human head calls "no fruit",
        and comments (``dfpe status``).

        Each walks only the rows of its kind (``image_flags_kind``, ``image_notes_kind``): "no
        fruit" goes from the no-fruit notes to their image's heads, never over every head of
        the project (``tests/test_store_counts.py`` checks the plans)."""
        row = self.db.conn.execute(  # one statement: one snapshot, one round trip on PostgreSQL
            "SELECT (SELECT count(*) FROM image_flags WHERE kind = 'flag'), "
            "(SELECT count(DISTINCT image_id) FROM image_flags WHERE kind = 'skip'), "
            "(SELECT count(DISTINCT n.image_id) FROM image_notes n JOIN heads h ON h.image_id = n.image_id "
            f"AND h.revision_id = n.revision_id WHERE n.kind = 'no_fruit' AND h.annotator != '{CONSENSUS}'), "
            "(SELECT count(*) FROM image_notes WHERE kind = 'comment')").fetchone()
        return dict(zip(("flagged", "skipped", "no_fruit", "comments"), row))

    def flagged_images(self, kind: str = "flag", limit: int = 100) -> list[tuple[ImageRow, ImageFlag]]:
        """Images with a flag (or skip) in force, in project order, with it."""
        if kind not in FLAG_KINDS:
            raise DfpeError(f"kind {kind!r} is not one of {', '.join(FLAG_KINDS)}")
        cols = ", ".join(f"i.{c.strip()}" for c in IMAGE_COLS.split(","))
        rows = self.db.conn.execute(
            f"SELECT {cols}, f.kind, f.owner, n.text, n.author, n.created_at FROM image_flags f "
            "JOIN images i ON i.id = f.image_id JOIN image_notes n ON n.id = f.note_id "
            "WHERE f.kind = ? ORDER BY i.id, f.owner LIMIT ?",
            (kind, int(limit)),
        ).fetchall()
        return [(self._image_row(r[:9]), ImageFlag(r[0], *r[9:])) for r in rows]

    def next_to_label(self, after_id: int | None, annotator: str | None) -> ImageRow | None:
        """The next unlabelled image after ``after_id`` (None: from the start) that is not
        flagged and that ``annotator`` has not skipped; None past the end."""
        sql = (f"SELECT {IMAGE_COLS} FROM images i WHERE i.state = 'unlabelled' AND i.id > ? "
               "AND NOT EXISTS (SELECT 1 FROM image_flags f WHERE f.image_id = i.id "
               "AND (f.kind = 'flag' OR (f.kind = 'skip' AND f.owner = ?))) ORDER BY i.id LIMIT 1")
        row = self.db.conn.execute(sql, (int(after_id or 0), annotator or "")).fetchone()
        return None if row is None else self._image_row(row)
