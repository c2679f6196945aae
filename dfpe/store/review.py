"""Tables of the review workflow: verdicts, disputes and their resolution into consensus.

Generic on purpose: the comparison logic (matching, thresholds, causes) lives in
``dfpe/review.py``; the store only keeps what was decided, keeps it consistent with image
state (``dfpe.store.state``), and logs every step. Dispute ``priority``: higher comes first
in the queue (the review logic gives occluded-keypoint disputes the highest), then image
order, then age.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from dfpe.errors import DfpeError
from dfpe.store.base import NotFoundError, StoreBase, audit, now
from dfpe.store.chained import insert_audited
from dfpe.store.models import CONSENSUS, Dispute, Revision, Verdict, fruit_from_json, fruit_to_json
from dfpe.store.revisions import _head_id, _save, validate_fruits
from dfpe.store.state import refresh

if TYPE_CHECKING:
    from dfpe.schema import Fruit

VERDICTS = ("agreed", "disputed")

_DISPUTE_COLS = (
    "id, image_id, cause, detail, a_revision_id, b_revision_id, priority, status, created_at, created_by, "
    "resolved_at, resolved_by, resolution_revision_id, resolution_comment"
)
_VERDICT_COLS = "id, image_id, reviewer, revision_id, fruit_index, verdict, proposal, comment, created_at"


def _verdict(row: tuple) -> Verdict:
    values = list(row)
    values[6] = fruit_from_json(values[6])
    return Verdict(*values)


class ReviewMixin(StoreBase):
    # -- verdicts ----------------------------------------------------------------------
    def add_verdict(
        self,
        image_id: int,
        reviewer: str,
        revision_id: int,
        fruit_index: int | None,
        verdict: str,
        proposal: Fruit | dict | None = None,
        comment: str | None = None,
    ) -> Verdict:
        """A reviewer's verdict on one fruit of a revision (``fruit_index`` None: the whole revision)."""
        if verdict not in VERDICTS:
            raise DfpeError(f"verdict = {verdict!r} is not one of {', '.join(VERDICTS)}")
        if not reviewer:
            raise DfpeError("add_verdict(): the reviewer name must not be empty")
        image_id = int(image_id)
        with self.db.write() as conn:
            w, h = self._require_image(conn, image_id)
            rev = conn.execute("SELECT image_id, n_fruits FROM revisions WHERE id = ?", (int(revision_id),)).fetchone()
            if rev is None or rev[0] != image_id:
                raise NotFoundError(f"{self.root}: revision {revision_id} is not a revision of image {image_id}")
            if fruit_index is not None and not 0 <= int(fruit_index) < rev[1]:
                raise DfpeError(f"fruit_index = {fruit_index} outside revision {revision_id}'s {rev[1]} fruits")
            prop = None if proposal is None else validate_fruits([proposal], w, h, reviewer)[0]
            stamp = now()
            cur = conn.execute(
                f"INSERT INTO verdicts ({_VERDICT_COLS.split(', ', 1)[1]}) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (image_id, reviewer, int(revision_id), None if fruit_index is None else int(fruit_index), verdict,
                 fruit_to_json(prop), comment, stamp),
            )
            audit(conn, "verdict", actor=reviewer, image_id=image_id, revision_id=int(revision_id),
                  detail={"fruit_index": fruit_index, "verdict": verdict, "comment": comment})
            refresh(conn, [image_id])
            return Verdict(cur.lastrowid, image_id, reviewer, int(revision_id), fruit_index, verdict, prop, comment, stamp)

    def verdicts(self, image_id: int, revision_id: int | None = None) -> list[Verdict]:
        """Verdicts on the image (or on one revision of it), oldest first."""
        if revision_id is None:
            rows = self.db.conn.execute(
                f"SELECT {_VERDICT_COLS} FROM verdicts WHERE image_id = ? ORDER BY id", (int(image_id),)
            ).fetchall()
        else:
            rows = self.db.conn.execute(
                f"SELECT {_VERDICT_COLS} FROM verdicts WHERE image_id = ? AND revision_id = ? ORDER BY id",
                (int(image_id), int(revision_id)),
            ).fetchall()
        return [_verdict(r) for r in rows]

    # -- disputes ----------------------------------------------------------------------
    def open_dispute(
        self,
        image_id: int,
        cause: str,
        detail: dict[str, Any] | None,
        a_revision_id: int | None,
        b_revision_id: int | None,
        priority: int = 0,
        created_by: str | None = None,
    ) -> int:
        """Record a dispute (the image becomes ``disputed``); returns its id."""
        image_id = int(image_id)
        refs = [None if r is None else int(r) for r in (a_revision_id, b_revision_id)]
        with self.db.write() as conn:
            found = conn.execute(  # one statement: on PostgreSQL it travels with BEGIN and the lock
                "SELECT (SELECT 1 FROM images WHERE id = ?), (SELECT image_id FROM revisions WHERE id = ?), "
                "(SELECT image_id FROM revisions WHERE id = ?)", (image_id, *refs)).fetchone()
            if found[0] is None:
                raise NotFoundError(f"{self.root}: no image with id {image_id}")
            for rid, of in zip(refs, found[1:]):
                if rid is not None and of != image_id:
                    raise NotFoundError(f"{self.root}: revision {rid} is not a revision of image {image_id}")
            new_id = insert_audited(
                conn,
                "INSERT INTO disputes (image_id, cause, detail, a_revision_id, b_revision_id, priority, created_at, created_by) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (image_id, cause, json.dumps(detail or {}, default=str), a_revision_id, b_revision_id, int(priority),
                 now(), created_by),
                "dispute_open", actor=created_by, image_id=image_id, id_key="dispute",
                detail={"cause": cause, "priority": priority, "a": a_revision_id, "b": b_revision_id})
            refresh(conn, [image_id])
        return new_id()  # after the commit: on PostgreSQL the new id travelled with it

    def dispute(self, dispute_id: int) -> Dispute:
        row = self.db.conn.execute(f"SELECT {_DISPUTE_COLS} FROM disputes WHERE id = ?", (int(dispute_id),)).fetchone()
        if row is None:
            raise NotFoundError(f"{self.root}: no dispute with id {dispute_id}")
        return Dispute.from_row(row)

    def disputes(
        self, status: str | None = "open", limit: int = 100, offset: int = 0, image_id: int | None = None
    ) -> list[Dispute]:
        """The dispute queue: highest priority first, then image order, then age. ``status`` None: all."""
        where, args = [], []
        if status is not None:
            where.append("status = ?")
            args.append(status)
        if image_id is not None:
            where.append("image_id = ?")
            args.append(int(image_id))
        sql = f"SELECT {_DISPUTE_COLS} FROM disputes"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY priority DESC, image_id, id LIMIT ? OFFSET ?"
        rows = self.db.conn.execute(sql, (*args, int(limit), int(offset))).fetchall()
        return [Dispute.from_row(r) for r in rows]

    def dispute_count(self, status: str | None = "open") -> int:
        """How many disputes have ``status`` (None: all); the open ones from the trigger-kept counts."""
        if status == "open":
            row = self.db.conn.execute("SELECT n FROM stats WHERE key = 'open_disputes'").fetchone()
            return 0 if row is None else row[0]
        if status is None:
            return self.db.conn.execute("SELECT count(*) FROM disputes").fetchone()[0]
        return self.db.conn.execute("SELECT count(*) FROM disputes WHERE status = ?", (status,)).fetchone()[0]

    def dispute_breakdown(self, status: str = "open", tier: int = 100) -> dict[str, int]:
        """Disputes of a status by primary cause, plus ``"_tier"``: how many have priority
        ``tier`` or more (those involving an occluded keypoint, whatever their cause)."""
        conn = self.db.conn
        out = {c: n for c, n in conn.execute(
            "SELECT cause, count(*) FROM disputes WHERE status = ? GROUP BY cause", (status,))}
        out["_tier"] = conn.execute("SELECT count(*) FROM disputes WHERE status = ? AND priority >= ?",
                                    (status, int(tier))).fetchone()[0]
        return out

    def resolve_dispute(
        self,
        dispute_id: int,
        decided_by: str,
        fruits: Sequence[Fruit | dict],
        comment: str | None = None,
        close_image_disputes: bool = False,
    ) -> Revision:
        """Settle a dispute: write the consensus revision and mark the dispute resolved, atomically.

        The consensus revision is written under annotator ``consensus``, provenance
        ``consensus``, author ``decided_by``, with ``comment`` as the reason. With
        ``close_image_disputes`` every other open dispute of the image is resolved by the
        same revision (one consensus settles the image). Refused if the dispute is not open.
        """
        if not decided_by:
            raise DfpeError("resolve_dispute(): decided_by must name who decided")
        with self.db.write() as conn:
            row = conn.execute("SELECT image_id, status FROM disputes WHERE id = ?", (int(dispute_id),)).fetchone()
            if row is None:
                raise NotFoundError(f"{self.root}: no dispute with id {dispute_id}")
            image_id, status = row
            if status != "open":
                raise DfpeError(f"dispute {dispute_id} is already {status}")
            base = _head_id(conn, image_id, CONSENSUS)
            rev = _save(conn, self, image_id, CONSENSUS, fruits, base, "consensus",
                        comment or f"dispute {dispute_id}", decided_by, action="consensus", refresh_state=False)
            ids = [int(dispute_id)]
            if close_image_disputes:
                ids = [r[0] for r in conn.execute(
                    "SELECT id FROM disputes WHERE image_id = ? AND status = 'open'", (image_id,)).fetchall()]
            stamp = now()
            for did in ids:
                conn.execute(
                    "UPDATE disputes SET status = 'resolved', resolved_at = ?, resolved_by = ?, "
                    "resolution_revision_id = ?, resolution_comment = ? WHERE id = ?",
                    (stamp, decided_by, rev.id, comment, did),
                )
                audit(conn, "dispute_resolve", actor=decided_by, image_id=image_id, revision_id=rev.id,
                      detail={"dispute": did, "comment": comment})
            refresh(conn, [image_id])
            return rev
