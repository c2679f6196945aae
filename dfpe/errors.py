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
