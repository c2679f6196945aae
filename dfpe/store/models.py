"""Plain, immutable rows the store hands out (no SQL, no connection behind them)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cache, cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pydantic is imported on first use: `dfpe status` never needs it
    from dfpe.schema import Fruit

#: Image states, in workflow order (see ``dfpe.store.state`` for the rule).
STATES = ("unlabelled", "labelled", "second_pass", "disputed", "done")

#: The annotator name consensus revisions are written under.
CONSENSUS = "consensus"

@cache
def _adapters():
    from pydantic import TypeAdapter

    from dfpe.schema import Fruit

    return TypeAdapter(list[Fruit]), TypeAdapter(Fruit)


def fruits_to_json(fruits: list[Fruit]) -> str:
    return _adapters()[0].dump_json(fruits, exclude_none=True).decode()


def fruits_from_json(text: str) -> list[Fruit]:
    return _adapters()[0].validate_json(text)


def fruit_to_json(fruit: Fruit | None) -> str | None:
    return None if fruit is None else _adapters()[1].dump_json(fruit, exclude_none=True).decode()


def fruit_from_json(text: str | None) -> Fruit | None:
    return None if text is None else _adapters()[1].validate_json(text)


@dataclass(frozen=True)
class ImageRow:
    """One registered image. ``path`` is POSIX, relative to the project root."""

    id: int
    path: str
    abs_path: Path
    width: int
    height: int
    sha256: str
    group: str | None
    state: str
    #: 'ok', 'missing' (file not where it was) or 'changed' (bytes differ from the hash).
    integrity: str = "ok"
    second_pass: bool = False

    @property
    def name(self) -> str:
        return self.path.rsplit("/", 1)[-1]


@dataclass(frozen=True)
class Revision:
    """One annotator's complete set of fruits for one image, as saved at one moment."""

    id: int
    image_id: int
    annotator: str
    created_at: str
    provenance: str
    payload: str = field(repr=False)
    parent_id: int | None
    comment: str | None
    #: Who wrote it; differs from ``annotator`` for consensus (who decided) and imports.
    author: str
    n_fruits: int

    @cached_property
    def fruits(self) -> list[Fruit]:
        return fruits_from_json(self.payload)


@dataclass(frozen=True)
class Proposal:
    """A model's predictions for an image, kept apart from any annotator's work."""

    id: int
    image_id: int
    model_name: str
    created_at: str
    payload: str = field(repr=False)

    @cached_property
    def fruits(self) -> list[Fruit]:
        return fruits_from_json(self.payload)


@dataclass(frozen=True)
class Verdict:
    id: int
    image_id: int
    reviewer: str
    revision_id: int
    fruit_index: int | None
    verdict: str
    proposal: Fruit | None
    comment: str | None
    created_at: str


@dataclass(frozen=True)
class Dispute:
    id: int
    image_id: int
    cause: str
    detail: dict[str, Any]
    a_revision_id: int | None
    b_revision_id: int | None
    priority: int
    status: str
    created_at: str
    created_by: str | None
    resolved_at: str | None
    resolved_by: str | None
    resolution_revision_id: int | None
    resolution_comment: str | None

    @classmethod
    def from_row(cls, row: tuple) -> "Dispute":
        values = list(row)
        values[3] = json.loads(values[3]) if values[3] else {}
        return cls(*values)


@dataclass(frozen=True)
class ModelRow:
    """A model registered in the project: its file lives under the project's ``models/``."""

    name: str
    kind: str  #: "dfpe", "yolo-onnx" or "yolo-pt"
    path: str  #: POSIX, relative to the project root
    abs_path: Path
    sha256: str
    source: str  #: "trained" (by ``dfpe train PROJECT``) or "added" (a file brought in)
    created_at: str
    created_by: str | None
    #: Training data, initial weights, command, held-out figures before and after.
    info: dict[str, Any]


#: Label QC lists a labelled image whose disagreement score is above this. Each disagreement
#: weighs at least 0.3 (dfpe.model.uncertainty: a confident model's score times its
#: confidence) and full agreement scores 0, so above 0 is "the model disagrees somewhere".
QC_ABOVE = 0.0


@dataclass(frozen=True)
class ImageScore:
    """One image's score from a model's background pass ("uncertainty" or "qc")."""

    image_id: int
    score: float
    detail: dict[str, Any]
