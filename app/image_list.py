"""The list that Prev/Next, the position and "Jump to #k" walk: a store filter, or the
label-QC ranking ("QC: model disagrees": labelled images the model disagrees with, most first).

Both answer the same five questions, so the session walks either without knowing which.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any

from dfpe.store.models import QC_ABOVE

#: The navigation filter that walks the label-QC ranking.
QC_FILTER = "qc"


@dataclass(frozen=True)
class StoreList:
    """A filter of the store's (``all``, ``unlabelled``, …) in project order."""

    project: Any
    filter: str
    annotator: str | None

    def count(self) -> int:
        return self.project.image_count(self.filter, self.annotator)

    def contains(self, image_id: int) -> bool:
        return self.project.contains(image_id, self.filter, self.annotator)

    def index_of(self, image_id: int) -> int | None:
        return self.project.index_of(image_id, self.filter, self.annotator)

    def neighbour(self, image_id: int | None, step: int) -> Any:
        return self.project.neighbour(image_id, step, self.filter, self.annotator)

    def at(self, k: int) -> Any:
        rows = self.project.page(self.filter, self.annotator, offset=k, limit=1) if k >= 0 else []
        return rows[0] if rows else None


@dataclass(frozen=True)
class QCList:
    """The labelled images a model's QC pass scored above :data:`QC_ABOVE`, most disagreement
    first (the order of the ``Q`` walk). ``hidden`` (a blind pass is under way) empties it;
    ``exclude`` leaves out the images of blind passes not yet submitted."""

    project: Any
    model_name: str
    exclude: Collection[int] = field(default_factory=frozenset)
    hidden: bool = False

    def _kw(self) -> dict[str, Any]:
        return {"above": QC_ABOVE, "exclude": self.exclude}

    def ranked(self) -> bool:
        """Whether this model has ranked the project's labelled images at all."""
        return bool(self.project.image_scores("qc", self.model_name, limit=1))

    def count(self) -> int:
        return 0 if self.hidden else self.project.ranked_count("qc", self.model_name, **self._kw())

    def contains(self, image_id: int) -> bool:
        return self.index_of(image_id) is not None

    def index_of(self, image_id: int) -> int | None:
        return None if self.hidden else self.project.ranked_index("qc", self.model_name, image_id, **self._kw())

    def neighbour(self, image_id: int | None, step: int) -> Any:
        if self.hidden:
            return None
        i = self.project.ranked_neighbour("qc", self.model_name, image_id, step, **self._kw())
        return None if i is None else self.project.image(i)

    def at(self, k: int) -> Any:
        if self.hidden or k < 0:
            return None
        rows = self.project.image_scores("qc", self.model_name, limit=1, offset=k, **self._kw())
        return self.project.image(rows[0].image_id) if rows else None


def image_list(s: Any) -> StoreList | QCList:
    """The list session ``s`` walks now (its filter, its model, its blind passes)."""
    if s.filter == QC_FILTER:
        return QCList(s.project, s.app.model.name, frozenset(s.blind_images), hidden=s.review_mode == "blind")
    return StoreList(s.project, s.filter, s.annotator)
