"""What several commands share: the PROJECT argument, opening it, failing with a message."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, NoReturn

import typer

if TYPE_CHECKING:
    from dfpe.store import Project

ProjectArg = Annotated[Path, typer.Argument(help="Project folder (or a sample_data-like folder).")]


def open_project(path: Path, progress: bool = True) -> "Project":
    """Open (or on first use build) a project; a clear message and exit 2 when it cannot."""
    from dfpe.store import Project, StoreError

    try:
        return Project.open(path, progress=progress)
    except StoreError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise typer.Exit(code=2) from None


def fail(exc: Exception) -> NoReturn:
    print(f"error: {exc}", file=sys.stderr)
    raise typer.Exit(code=1)
