"""Project commands: ``dfpe init``, ``add-images``, ``status``, ``import``, ``export``.

PROJECT is a project folder, or a plain folder laid out like ``sample_data/`` (built into a
project on first use). Imports stay light here (the store is imported inside each command)
so that ``dfpe status`` starts fast.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from dfpe.commands.common import ProjectArg, fail, open_project


def init(
    project: ProjectArg,
    images: Annotated[list[Path], typer.Option("--images", help="Image folder(s) to register.")],
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
    db: Annotated[str | None, typer.Option("--db", help="Keep the project in PostgreSQL: a postgresql:// DSN "
                                                        "(an empty database or schema). Default: SQLite in the folder.")] = None,
) -> None:
    """Create a project and register the images (relative path, SHA-256, size after EXIF, group)."""
    from dfpe.errors import DfpeError
    from dfpe.store import Project

    try:
        p = Project.init(project, images, progress=not quiet, db=db)
    except DfpeError as exc:
        fail(exc)
    summary = p.last_add
    print(f"{project}: project created, {p.image_count()} images registered")
    if summary is not None:
        _print_add(summary)
    p.close()
    if summary is not None and summary.rejected:
        raise typer.Exit(code=1)


def add_images(
    project: ProjectArg,
    dirs: Annotated[list[Path], typer.Argument(help="Image folder(s).")],
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Register more images; moved files are recognised by hash, duplicates are not added twice."""
    from dfpe.errors import DfpeError

    p = open_project(project)
    try:
        summary = p.add_images(dirs, progress=not quiet)
    except DfpeError as exc:
        fail(exc)
    _print_add(summary)
    p.close()
    if summary.rejected:
        raise typer.Exit(code=1)


def _print_add(summary) -> None:
    print(summary)
    for old, new in summary.moved:
        print(f"  moved: {old} -> {new}")
    for path, existing in summary.duplicates:
        print(f"  duplicate: {path} (same bytes as {existing})")
    for path in summary.changed:
        print(f"  CHANGED on disk (hash mismatch): {path}")
    for path, reason in summary.rejected:
        print(f"  rejected: {path}: {reason}")
    for path, reason in summary.skipped:
        print(f"  warning: {path}: {reason}", file=sys.stderr)


def _n(k: int, word: str) -> str:
    return f"{k} {word}" + ("" if k == 1 else "s")


#: Flagged images ``dfpe status`` names (the rest are counted).
FLAGS_LISTED = 20


def status(
    project: ProjectArg,
    check: Annotated[bool, typer.Option("--check", help="Also stat every image file (moved, vanished, changed).")] = False,
    rehash: Annotated[bool, typer.Option("--rehash", help="With --check: re-hash every file, not only those whose size/mtime moved.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Machine-readable counts.")] = False,
) -> None:
    """Counts: images, labelled by whom, double-annotated, disputed, consensus (fast SQL counts)."""
    p = open_project(project, progress=False)
    # A bar only on a terminal: piped or logged, tqdm's carriage returns are noise.
    report = p.check_integrity(rehash=rehash, progress=not as_json and sys.stderr.isatty()) if check else None
    c = p.status_counts()
    c.update(p.flag_counts())
    flagged = p.flagged_images("flag", limit=FLAGS_LISTED + 1) if c["flagged"] and not as_json else []
    p.close()
    if as_json:
        import json

        if report is not None:
            c["check"] = {"checked": report.checked, "missing": report.missing, "changed": report.changed}
        print(json.dumps(c, indent=1))
        return
    s = c["states"]
    print(f"{project}: {c['images']} images, {c['labelled']} labelled, {c['revisions']} revisions")
    print("  states: " + ", ".join(f"{k} {v}" for k, v in s.items()))
    if c["labelled_by"]:
        print("  labelled by: " + ", ".join(f"{k} {v}" for k, v in c["labelled_by"].items()))
    print(f"  double-annotated {c['double_annotated']}, disputed {c['disputed']} "
          f"({c['open_disputes']} open disputes), consensus {c['consensus']}, "
          f"selected for second pass {c['second_pass_selected']}")
    print(f"  done with no fruit {c['no_fruit']}, flagged {c['flagged']}, skipped by someone {c['skipped']}, "
          f"comments {c['comments']}")
    for row, flag in flagged[:FLAGS_LISTED]:
        print(f"    flagged: {row.path}: {flag.reason} ({flag.author})")
    if len(flagged) > FLAGS_LISTED:
        print(f"    … {c['flagged'] - FLAGS_LISTED} more flagged")
    if (c["missing"] or c["changed"]) and report is None:  # --check lists them itself below
        print(f"  PROBLEMS: {_n(c['missing'], 'image')} missing, {c['changed']} changed on disk "
              "(see `dfpe status --check`)")
    if report is not None:
        print(f"  check: {report}")
        for path in report.missing[:50]:
            print(f"    missing: {path}")
        for path in report.changed[:50]:
            print(f"    changed: {path}")
        if not report.ok:
            raise typer.Exit(code=1)


def import_(
    project: ProjectArg,
    annotator: Annotated[str, typer.Option("--annotator", help="Whose revisions the files become.")],
    labelme: Annotated[Path | None, typer.Option("--labelme", help="Folder of LabelMe JSON files.")] = None,
    yolo: Annotated[Path | None, typer.Option("--yolo", help="YOLO dataset folder (data.yaml).")] = None,
    coco: Annotated[Path | None, typer.Option("--coco", help="COCO keypoints JSON file.")] = None,
    images: Annotated[Path | None, typer.Option("--images", help="COCO: the folder file_name is relative to "
                                                     "(default: the COCO file's folder, then the project).")] = None,
    strict: Annotated[bool, typer.Option("--strict", help="Import nothing if any file is bad.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Import annotations as one transaction: every accepted file lands, or (with --strict) none."""
    from dfpe.errors import DfpeError

    chosen = [x for x in (labelme, yolo, coco) if x is not None]
    if len(chosen) != 1:
        raise typer.BadParameter("give exactly one of --labelme, --yolo, --coco")
    if images is not None and coco is None:
        raise typer.BadParameter("--images goes with --coco")
    p = open_project(project)
    try:
        if labelme is not None:
            r = p.import_labelme(labelme, annotator, strict=strict, progress=not quiet)
        elif yolo is not None:
            r = p.import_yolo(yolo, annotator, strict=strict, progress=not quiet)
        else:
            r = p.import_coco(coco, annotator, strict=strict, progress=not quiet, images_dir=images)
    except DfpeError as exc:
        fail(exc)
    finally:
        p.close()
    print(r)
    for path, reason in r.rejected:
        print(f"  rejected: {path}: {reason}")
    for w in r.warnings[:50]:
        print(f"  warning: {w}")
    if r.rejected:
        raise typer.Exit(code=1)


def export(
    project: ProjectArg,
    out: Annotated[Path, typer.Argument(help="Output folder.")],
    to: Annotated[str, typer.Option("--to", help="yolo | labelme | coco")],
    which: Annotated[str, typer.Option("--which", help="consensus (falls back to latest) | latest | ANNOTATOR")] = "consensus",
    val_fraction: Annotated[float, typer.Option(help="YOLO: fraction of groups in val.")] = 0.2,
    single_class: Annotated[bool, typer.Option(help="YOLO: one class, orientation in the keypoint slots.")] = False,
    copy_images: Annotated[bool, typer.Option("--copy-images", help="YOLO: copy images instead of linking.")] = False,
    embed_image: Annotated[bool, typer.Option(help="LabelMe: embed imageData.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Export annotations (consensus where it exists, else the latest) to YOLO, LabelMe or COCO."""
    from dfpe.errors import DfpeError

    options: dict = {}
    if to == "yolo":
        options = {"val_fraction": val_fraction, "single_class": single_class, "images": "copy" if copy_images else "link"}
    elif to == "labelme":
        options = {"embed_image": embed_image}
    p = open_project(project)
    try:
        r = p.export(to, out, which=which, progress=not quiet, **options)
    except DfpeError as exc:
        fail(exc)
    finally:
        p.close()
    print(r)
    for path, reason in r.skipped[:50]:
        print(f"  skipped: {path}: {reason}")
    if r.skipped:
        raise typer.Exit(code=1)


def register(app: typer.Typer) -> None:
    app.command("init")(init)
    app.command("add-images")(add_images)
    app.command("status")(status)
    app.command("import")(import_)
    app.command("export")(export)
