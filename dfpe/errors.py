"""Errors that name the file and the problem (DESIGN §8)."""

from __future__ import annotations

from pathlib import Path


class DfpeError(Exception):
    """Base of every error the library raises on purpose."""


class FormatError(DfpeError):
    """A file that cannot be read as what it claims to be."""

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class ImageError(FormatError):
    """A corrupt, truncated, hostile or unsupported image."""


class ConflictError(DfpeError):
    """A save based on a revision that is no longer the annotator's head (optimistic concurrency).

    Somebody (another browser tab, another process, an undo) wrote to the same image and
    annotator since ``base_revision_id`` was read; the write is refused, never applied
    silently. Reload ``head_revision_id``, merge, and save again with it as the base.
    """

    def __init__(self, image_id: int, annotator: str, base_revision_id: int | None, head_revision_id: int | None) -> None:
        self.image_id = image_id
        self.annotator = annotator
        self.base_revision_id = base_revision_id
        self.head_revision_id = head_revision_id
        super().__init__(
            f"image {image_id}, annotator {annotator!r}: edit based on revision {base_revision_id} "
            f"but the current revision is {head_revision_id} (somebody else saved first); reload and retry"
        )
