"""``dfpe migrate-store``: a project's database copied between SQLite and PostgreSQL."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from dfpe.commands.common import fail


def migrate_store(
    src: Annotated[str, typer.Argument(help="Project folder, .sqlite file or postgresql:// DSN to copy from.")],
    dst: Annotated[str, typer.Argument(help="postgresql:// DSN (an empty database or schema) or a new .sqlite file.")],
    use: Annotated[bool, typer.Option("--use", help="SRC is a project folder: switch it to the copy afterwards "
                                                    "(the old database is kept beside it, renamed).")] = False,
) -> None:
    """Copy every table (revisions, audit, review, proposals, settings, users, models) with its ids;
    prints a checksum of both sides, and writes nothing unless they agree."""
    from dfpe.errors import DfpeError
    from dfpe.store.migrate import migrate_store as run
    from dfpe.store.project import is_dsn

    folder = Path(src) if not is_dsn(src) and Path(src).is_dir() else None
    if use and folder is None:
        raise typer.BadParameter("--use needs SRC to be a project folder")
    try:
        report = run(src, dst)
    except DfpeError as exc:
        fail(exc)
    print(f"source {report.source}: {report.source_sum}")
    for table, n in report.source_sum.rows.items():
        print(f"  {table}: {n}")
    print(f"copy   {report.dest}: {report.dest_sum}")
    if not report.identical:  # pragma: no cover - migrate_store rolls such a copy back
        fail(RuntimeError("checksums differ"))
    print("checksums identical")
    if use and folder is not None:
        print(_switch(folder, dst))


def _switch(folder: Path, dst: str) -> str:
    """Point ``folder`` at its new database; the old one stays, renamed ``*.migrated``."""
    from dfpe.store.project import DB_DIR, db_path_of, is_dsn, store_file_of, write_store_file

    old_sqlite, old_store = db_path_of(folder), store_file_of(folder)
    if is_dsn(dst):
        write_store_file(folder, dst)
        if old_sqlite.exists():
            for suffix in ("", "-wal", "-shm"):
                f = Path(str(old_sqlite) + suffix)
                if f.exists():
                    os.replace(f, Path(str(f) + ".migrated"))
        return f"{folder}: now uses PostgreSQL (old database kept as {DB_DIR}/{old_sqlite.name}.migrated)"
    target = Path(dst).resolve()
    if target != old_sqlite.resolve():
        if old_sqlite.exists():
            os.replace(old_sqlite, Path(str(old_sqlite) + ".migrated"))
        os.replace(target, old_sqlite)
    if old_store.exists():
        os.replace(old_store, Path(str(old_store) + ".migrated"))
    return f"{folder}: now uses SQLite ({DB_DIR}/{old_sqlite.name}; the DSN kept in {DB_DIR}/{old_store.name}.migrated)"


def register(app: typer.Typer) -> None:
    app.command("migrate-store")(migrate_store)
