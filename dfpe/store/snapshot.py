"""One image as a labeller's switch to it shows it, read together.

An image switch shows every annotator's head, who labelled first, the newest proposals, and
the image's notes (done-no-fruit, flags and skips, comments). Read one by one that is six
statements; on PostgreSQL each is a round trip. :meth:`SnapshotMixin.image_snapshot` sends
them in one read transaction whose statements are pipelined (:mod:`dfpe.store.pg`): one
round trip for the six and the ``BEGIN``, one for the ``COMMIT``. On SQLite it is the same
six statements, in one snapshot.
"""

from __future__ import annotations

from dataclasses import dataclass

from dfpe.store.base import StoreBase
from dfpe.store.flags import COMMENTS, FLAGS_IN_FORCE, NO_FRUIT_HEADS, ImageFlag, ImageNote
from dfpe.store.models import Proposal, Revision
from dfpe.store.proposals import NEWEST_PROPOSALS
from dfpe.store.revisions import FIRST_REVISIONS, HEADS_OF_IMAGE, heads_of


@dataclass(frozen=True)
class ImageSnapshot:
    """What the store holds for one image at one moment (consensus among the heads)."""

    image_id: int
    heads: dict[str, Revision]
    #: Each human annotator's first revision id on the image (who labelled it first).
    first_revision_ids: dict[str, int]
    #: The newest proposal set of each model.
    proposals: list[Proposal]
    #: Annotators whose head is a "done, no fruit" revision.
    no_fruit: list[str]
    flags: list[ImageFlag]
    #: Comments, oldest first.
    comments: list[ImageNote]

    def head(self, annotator: str | None) -> Revision | None:
        return self.heads.get(annotator) if annotator else None


class SnapshotMixin(StoreBase):
    def image_snapshot(self, image_id: int) -> ImageSnapshot:
        """The image's heads, first labellers, proposals and notes in one consistent read."""
        args = (int(image_id),)
        queries = (HEADS_OF_IMAGE, FIRST_REVISIONS, NEWEST_PROPOSALS, NO_FRUIT_HEADS, FLAGS_IN_FORCE, COMMENTS)
        with self.db.read() as conn:
            cursors = [conn.execute(q, args) for q in queries]  # all sent before any is waited for
            heads, firsts, props, empty, flags, notes = [c.fetchall() for c in cursors]
        return ImageSnapshot(
            image_id=args[0],
            heads=heads_of(heads),
            first_revision_ids={str(a): int(i) for a, i in firsts},
            proposals=[Proposal(*r) for r in props],
            no_fruit=[r[0] for r in empty],
            flags=[ImageFlag(*r) for r in flags],
            comments=[ImageNote(*r) for r in notes],
        )
