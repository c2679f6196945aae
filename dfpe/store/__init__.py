"""The SQLite project store: the only place that reads or writes annotations (no SQL elsewhere).

``Project.open(path)`` / ``Project.init(path, image_dirs)``; see :mod:`dfpe.store.project`
for the layout, :mod:`dfpe.store.revisions` for the revision model (undo/redo, optimistic
concurrency), :mod:`dfpe.store.state` for the image-state rule, :mod:`dfpe.store.db` for the
durability decision.
"""

from dfpe.errors import ConflictError
from dfpe.store.base import NotFoundError
from dfpe.store.db import StoreError
from dfpe.store.images import FILTERS, AddSummary, IntegrityReport, NewImage
from dfpe.store.importexport import ExportItem, ExportReport, ImportReport
from dfpe.store.models import CONSENSUS, STATES, Dispute, ImageRow, ImageScore, ModelRow, Proposal, Revision, Verdict
from dfpe.store.modelstore import ModelNameError
from dfpe.store.project import Project, db_path_of
from dfpe.store.revisions import AnnotationError
from dfpe.store.snapshot import ImageSnapshot

__all__ = [
    "Project", "ImageRow", "Revision", "Proposal", "Verdict", "Dispute", "ConflictError", "NotFoundError",
    "StoreError", "AddSummary", "IntegrityReport", "NewImage", "ImportReport", "ExportReport", "ExportItem",
    "FILTERS", "STATES", "CONSENSUS", "db_path_of", "AnnotationError", "ModelRow", "ImageScore", "ModelNameError",
    "ImageSnapshot",
]
