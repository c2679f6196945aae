"""The browser-side assets in the repository's ``static/`` folder (help sheet, CSS)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"


@lru_cache(maxsize=8)
def read_static(name: str) -> str:
    """A file's text, or "" if this installation lacks it (the app then says so, it does not fail)."""
    try:
        return (STATIC_DIR / name).read_text(encoding="utf-8")
    except OSError:
        return ""
