"""Model predictions, kept apart from every annotator's work until somebody accepts them.

An accepted proposal becomes part of the annotator's own revision (``save`` with provenance
``model``); the proposal rows themselves are never edited. ``put_proposals`` appends a new
set; ``proposals`` returns the newest set of each model.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING
from dfpe.store.base import StoreBase, audit, now
from dfpe.store.models import Proposal, fruits_to_json
from dfpe.store.revisions import validate_fruits

if TYPE_CHECKING:
    from dfpe.schema import Fruit

_COLS = "id, image_id, model_name, created_at, payload"


def _newest_sets(extra: str = "") -> str:
    return (f"SELECT {_COLS} FROM proposals WHERE id IN (SELECT max(id) FROM proposals WHERE image_id = ?{extra} "
            "GROUP BY model_name) ORDER BY model_name")


#: The newest proposal set of each model for one image (``?``: the image id).
NEWEST_PROPOSALS = _newest_sets()


class ProposalsMixin(StoreBase):
    def put_proposals(self, image_id: int, model_name: str, fruits: Sequence[Fruit | dict]) -> Proposal:
        """Store a model's predictions for an image (an empty list clears them)."""
        return self.put_proposals_many([(image_id, fruits)], model_name)[0]

    def put_proposals_many(self, items: Iterable[tuple[int, Sequence[Fruit | dict]]], model_name: str) -> list[Proposal]:
        """Many images' predictions in one transaction (pre-annotating a whole folder).

        The fruits are checked before the write lock is taken, so that the lock is held only
        for the inserts: a batch of a long pre-annotation run never holds up an annotator's save."""
        items = [(int(i), f) for i, f in items]
        with self.db.read() as conn:
            payloads = []
            for image_id, fruits in items:
                w, h = self._require_image(conn, image_id)
                payloads.append(fruits_to_json(validate_fruits(fruits, w, h, model_name)))
        out = []
        stamp = now()
        with self.db.write() as conn:
            for (image_id, _), payload in zip(items, payloads):
                self._require_image(conn, image_id)  # still there (a deletion in between)
                cur = conn.execute(
                    "INSERT INTO proposals (image_id, model_name, created_at, payload) VALUES (?, ?, ?, ?)",
                    (image_id, model_name, stamp, payload),
                )
                out.append(Proposal(cur.lastrowid, image_id, model_name, stamp, payload))
            audit(conn, "proposals", actor=model_name, image_id=out[0].image_id if len(out) == 1 else None,
                  detail={"model": model_name, "images": len(out)})
        return out

    def proposals(self, image_id: int, model_name: str | None = None) -> list[Proposal]:
        """The newest proposal set of each model for the image (or of one model)."""
        args: list = [int(image_id)]
        extra = ""
        if model_name is not None:
            extra = " AND model_name = ?"
            args.append(model_name)
        rows = self.db.conn.execute(_newest_sets(extra), args).fetchall()
        return [Proposal(*r) for r in rows]

    def images_with_proposals(self, model_name: str | None = None) -> int:
        """How many images have at least one proposal set."""
        if model_name is None:
            return self.db.conn.execute("SELECT count(DISTINCT image_id) FROM proposals").fetchone()[0]
        return self.db.conn.execute(
            "SELECT count(DISTINCT image_id) FROM proposals WHERE model_name = ?", (model_name,)
        ).fetchone()[0]

    def images_with_proposals_from(self, model_name: str) -> set[int]:
        """The ids of the images that have a proposal set from this model (a resumed
        pre-annotation run skips them)."""
        rows = self.db.conn.execute("SELECT DISTINCT image_id FROM proposals WHERE model_name = ?", (model_name,))
        return {r[0] for r in rows}
