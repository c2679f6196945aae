"""Import annotations into the store and export them out, through the format modules.

Imports are atomic per batch: every file is read and validated first, then all accepted
files land in ONE transaction (each as a new revision of that annotator on top of their
current head, so nothing earlier is lost) or, if anything fails while writing, none do.
Rejected files are listed with reasons; ``strict`` imports nothing when any file is bad.

Exports stream images in batches (constant memory in the number of images). Which
revision is exported per image (``which``):

- ``"consensus"`` (default): the consensus head where it exists, otherwise the latest
  human head (the head whose revision was written last) — so an export before any review
  still has every labelled image;
- ``"latest"``: the latest human head, consensus ignored;
- an annotator's name: that annotator's head.

Images without a revision for the chosen rule are not exported (counted as unlabelled):
an empty label file would teach a detector that the image holds no fruit.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dfpe.errors import DfpeError, FormatError
from dfpe.store.base import StoreBase, audit, now
from dfpe.store.bulk import write_first_revisions
from dfpe.store.models import CONSENSUS, fruits_from_json, fruits_to_json
from dfpe.store.revisions import insert_revision
from dfpe.store.state import refresh


@dataclass
class ImportReport:
    source: str
    annotator: str
    imported: int = 0
    #: Files whose fruits equal the annotator's current head (no new revision).
    unchanged: int = 0
    rejected: list[tuple[str, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    strict: bool = False
    #: False when ``strict`` refused the batch.
    applied: bool = True

    def __str__(self) -> str:
        head = f"{self.source} → {self.annotator}: "
        if not self.applied:
            return head + f"nothing imported (strict: {len(self.rejected)} bad file(s))"
        return head + f"{self.imported} imported, {self.unchanged} unchanged, {len(self.rejected)} rejected"


@dataclass
class ExportReport:
    out: str
    to: str
    which: str
    exported: int = 0
    fruits: int = 0
    unlabelled: int = 0
    from_consensus: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    def __str__(self) -> str:
        s = (f"{self.exported} images ({self.fruits} fruits) exported as {self.to} to {self.out} "
             f"[{self.which}]; {self.unlabelled} unlabelled not exported")
        if self.which == "consensus":
            s += f"; {self.from_consensus} from consensus"
        if self.skipped:
            s += f"; {len(self.skipped)} skipped"
        return s


@dataclass
class _Accepted:
    image_id: int
    payload: str
    n_fruits: int
    source: str


@dataclass
class ExportItem:
    """One image to export: its record, absolute file path, and the chosen fruits."""

    image_id: int
    path: str
    abs_path: Path
    width: int
    height: int
    sha256: str
    group: str | None
    annotator: str
    provenance: str
    payload: str

    @property
    def fruits(self):
        return fruits_from_json(self.payload)

    def annotation(self):
        """The export's Annotation, validated again (pydantic's checked constructor measured
        faster than ``model_construct`` here, so there is nothing to gain by skipping it)."""
        from dfpe.schema import Annotation, ImageRecord

        image = ImageRecord(path=safe_relpath(self.path), width=self.width, height=self.height,
                            sha256=self.sha256, group=self.group)
        return Annotation(image=image, annotator=self.annotator, fruits=self.fruits, provenance=self.provenance)


def safe_relpath(path: str) -> str:
    """A project path without ``..`` parts (images outside the project keep their tail)."""
    parts = [p for p in path.split("/") if p not in ("..", ".", "")]
    return "/".join(parts) or "image"


class ImportExportMixin(StoreBase):
    # -- import ------------------------------------------------------------------------
    def _apply_import(self, report: ImportReport, accepted: list[_Accepted], action: str) -> ImportReport:
        if report.strict and report.rejected:
            report.applied = False
            return report
        # Two files for one image in a batch: ambiguous, keep the first, reject the rest.
        seen: dict[int, str] = {}
        unique = []
        for a in accepted:
            if a.image_id in seen:
                report.rejected.append((a.source, f"second file for the same image (first: {seen[a.image_id]})"))
                continue
            seen[a.image_id] = a.source
            unique.append(a)
        if report.strict and report.rejected:
            report.applied = False
            return report
        with self.db.write() as conn:
            heads = _heads_of(conn, [a.image_id for a in unique], report.annotator)
            first = [a for a in unique if a.image_id not in heads]  # no head row yet (not even an undone one)
            for k in range(0, len(first), _BATCH):  # first revisions: set-wise (one round trip a batch)
                report.imported += write_first_revisions(
                    conn, [(a.image_id, report.annotator, a.payload, a.n_fruits) for a in first[k:k + _BATCH]],
                    now(), action)
            for a in unique:
                if a.image_id not in heads:
                    continue
                head = heads[a.image_id]
                rid = insert_revision(conn, a.image_id, report.annotator, a.payload, a.n_fruits, head, "manual",
                                      None, report.annotator, action)
                if rid == head:
                    report.unchanged += 1
                else:
                    report.imported += 1
            refresh(conn, seen)
            audit(conn, f"{action}_batch", actor=report.annotator,
                  detail={"source": report.source, "imported": report.imported, "unchanged": report.unchanged,
                          "rejected": len(report.rejected)})
        return report

    def _image_dirs(self) -> list[Path]:
        """The folders holding registered images: where a label file's imagePath may point."""
        rows = self.db.conn.execute("SELECT DISTINCT rtrim(path, replace(path, '/', '')) FROM images").fetchall()
        return sorted({Path(os.path.normpath(self.root / (r[0] or "."))) for r in rows})

    def _match_image(self, image_path: Path, size: tuple[int, int, Path] | None = None) -> int:
        """The registered image a label file refers to: by path, else by content hash; with
        ``size`` (width, height, label file) checked against the registration, in the same query."""
        rel = Path(os.path.relpath(image_path, self.root)).as_posix()
        row = self.db.conn.execute("SELECT id, width, height FROM images WHERE path = ?", (rel,)).fetchone()
        if row is not None:
            if size is not None and (row[1], row[2]) != size[:2]:
                raise FormatError(size[2], f"labelled for a {size[0]}x{size[1]} image, but the registered image "
                                           f"is {row[1]}x{row[2]}")
            return row[0]
        if image_path.is_file():
            from dfpe.imageio import sha256_of

            row = self.db.conn.execute(
                "SELECT id FROM images WHERE sha256 = ? ORDER BY id LIMIT 1", (sha256_of(image_path),)
            ).fetchone()
            if row is not None:
                if size is not None:
                    self._check_size(row[0], size[0], size[1], size[2])
                return row[0]
        raise FormatError(image_path, "image is not registered in the project (run `dfpe add-images` first)")

    def _check_size(self, image_id: int, width: int, height: int, source: Path) -> None:
        w, h = self.db.conn.execute("SELECT width, height FROM images WHERE id = ?", (image_id,)).fetchone()
        if (w, h) != (width, height):
            raise FormatError(source, f"labelled for a {width}x{height} image, but the registered image is {w}x{h}")

    def import_labelme(self, dir: str | Path, annotator: str, strict: bool = False, progress: bool = True) -> ImportReport:
        """Import every LabelMe JSON under ``dir`` as ``annotator``'s revisions (one transaction)."""
        from dfpe.formats.labelme import read_labelme

        folder = Path(dir)
        if not folder.is_dir():
            raise DfpeError(f"{dir}: not a folder")
        report = ImportReport(str(folder), annotator, strict=strict)
        files = sorted(p for p in folder.rglob("*.json") if not any(part.startswith(".") for part in p.relative_to(folder).parts))
        from dfpe.formats.convert import project_root

        # As dfpe convert: the labels' own folder, the project it lies in (labels/alice/ →
        # the folder holding images/ and labels/), this project and its image folders.
        around = project_root(folder.resolve())
        roots = _outermost([self.root, folder.resolve(), *([around] if around is not None else []), *self._image_dirs()])
        cache: dict[str, str] = {}  # folder resolution, once per folder for the batch
        accepted: list[_Accepted] = []
        with self.db.read():  # one connection and snapshot for the look-ups (no pool round trip each)
            for f in _progress(files, progress, f"reading {folder.name}"):
                try:
                    res = read_labelme(f, roots=roots, annotator=annotator, path_cache=cache, roots_resolved=True)
                    image_id = self._match_image(res.image_path, (res.annotation.image.width,
                                                                  res.annotation.image.height, f))
                except FormatError as exc:
                    report.rejected.append((str(f), exc.reason))
                    continue
                report.warnings.extend(res.warnings)
                fruits = res.annotation.fruits
                accepted.append(_Accepted(image_id, fruits_to_json(fruits), len(fruits), str(f)))
        return self._apply_import(report, accepted, "import_labelme")

    def import_yolo(self, dir: str | Path, annotator: str, strict: bool = False, progress: bool = True) -> ImportReport:
        """Import a YOLO pseudo-four-keypoint dataset (``data.yaml`` layout) as ``annotator``'s revisions."""
        from dfpe.formats import yolo

        folder = Path(dir)
        report = ImportReport(str(folder), annotator, strict=strict)
        accepted: list[_Accepted] = []
        for item in _progress(_yolo_items(yolo, folder, annotator, report), progress, f"reading {folder.name}"):
            path, image_path, annotation = item
            try:
                image_id = self._match_image(Path(image_path))
                self._check_size(image_id, annotation.image.width, annotation.image.height, Path(path))
            except FormatError as exc:
                report.rejected.append((str(path), exc.reason))
                continue
            fruits = [f.model_copy(update={"annotator": annotator}) for f in annotation.fruits]
            accepted.append(_Accepted(image_id, fruits_to_json(fruits), len(fruits), str(path)))
        return self._apply_import(report, accepted, "import_yolo")

    def import_coco(self, path: str | Path, annotator: str, strict: bool = False, progress: bool = True,
                    images_dir: str | Path | None = None) -> ImportReport:
        """Import a COCO keypoints JSON as ``annotator``'s revisions; image file names are
        resolved against ``images_dir`` (default: the JSON's folder, then the project root,
        where our own COCO export points), then matched by path or hash."""
        from dfpe.formats import coco

        src = Path(path)
        report = ImportReport(str(src), annotator, strict=strict)
        bases = [Path(images_dir)] if images_dir is not None else [src.parent, self.root]
        accepted: list[_Accepted] = []
        for item in _progress(_coco_items(coco, src, annotator, report), progress, f"reading {src.name}"):
            name, annotation = item
            image_path = next((b / name for b in bases if (b / name).is_file()), bases[0] / name)
            try:
                image_id = self._match_image(Path(image_path))
                self._check_size(image_id, annotation.image.width, annotation.image.height, Path(image_path))
            except FormatError as exc:
                report.rejected.append((f"{src}:{name}", exc.reason))
                continue
            fruits = [f.model_copy(update={"annotator": annotator}) for f in annotation.fruits]
            accepted.append(_Accepted(image_id, fruits_to_json(fruits), len(fruits), f"{src}:{name}"))
        return self._apply_import(report, accepted, "import_coco")

    # -- export ------------------------------------------------------------------------
    def export_items(self, which: str = "consensus", report: ExportReport | None = None,
                     batch: int = 2000) -> Iterator[ExportItem]:
        """Each labelled image with the revision ``which`` chooses, in project order, streamed."""
        if which == "consensus":
            pick = (f"COALESCE((SELECT revision_id FROM heads WHERE image_id = i.id AND annotator = '{CONSENSUS}'), "
                    f"(SELECT max(revision_id) FROM heads WHERE image_id = i.id AND annotator != '{CONSENSUS}'))")
            args: list[Any] = []
        elif which == "latest":
            pick = f"(SELECT max(revision_id) FROM heads WHERE image_id = i.id AND annotator != '{CONSENSUS}')"
            args = []
        else:
            pick = "(SELECT revision_id FROM heads WHERE image_id = i.id AND annotator = ?)"
            args = [which]
        last = 0
        conn = self.db.conn
        while True:
            rows = conn.execute(
                f"SELECT i.id, i.path, i.width, i.height, i.sha256, i.grp, {pick} AS rid FROM images i "
                f"WHERE i.id > ? ORDER BY i.id LIMIT ?",
                (*args, last, batch),
            ).fetchall()
            if not rows:
                return
            last = rows[-1][0]
            rids = [r[6] for r in rows if r[6] is not None]
            revs = {}
            for k in range(0, len(rids), 900):
                chunk = rids[k:k + 900]
                q = ",".join("?" * len(chunk))
                for rid, ann, prov, payload, n in conn.execute(
                    f"SELECT id, annotator, provenance, payload, n_fruits FROM revisions WHERE id IN ({q})", chunk
                ):
                    revs[rid] = (ann, prov, payload, n)
            for id_, path, w, h, sha, grp, rid in rows:
                if rid is None:
                    if report is not None:
                        report.unlabelled += 1
                    continue
                ann, prov, payload, n = revs[rid]
                if report is not None:
                    report.fruits += n
                    report.from_consensus += ann == CONSENSUS
                yield ExportItem(id_, path, Path(os.path.normpath(self.root / path)), w, h, sha, grp, ann, prov, payload)

    def export(self, to: str, out: str | Path, which: str = "consensus", progress: bool = True,
               on_progress: Callable[[int, int], None] | None = None, **options: Any) -> ExportReport:
        """Write the project's annotations as ``to`` = "yolo" | "labelme" | "coco" under ``out``.

        ``on_progress(done, total)`` is called as images are read for writing (``total``:
        the project's images), and once more with ``done == total`` at the end: a GUI's bar.

        Options: yolo — ``val_fraction`` (0.2), ``single_class`` (False), ``images``
        ("link" | "copy"); labelme — ``embed_image`` (False), one JSON per image mirroring
        the image's project path; coco — ``file_name`` ("annotations.json"),
        ``single_category`` (False), image file names relative to the project root.
        """
        if to not in ("yolo", "labelme", "coco"):
            raise DfpeError(f"export: unknown format {to!r}; expected yolo, labelme or coco")
        if which not in ("consensus", "latest"):
            known = self.db.conn.execute("SELECT 1 FROM heads WHERE annotator = ? LIMIT 1", (which,)).fetchone()
            if known is None:
                raise DfpeError(f"export: no annotator {which!r} in {self.root} (known: {', '.join(self.annotators())})")
        allowed = {"yolo": {"val_fraction", "single_class", "images"}, "labelme": {"embed_image"},
                   "coco": {"file_name", "single_category"}}[to]
        if set(options) - allowed:
            raise DfpeError(f"export to {to}: unknown option(s) {', '.join(sorted(set(options) - allowed))}")
        out = Path(out)
        report = ExportReport(str(out), to, which)
        total = self.image_count()
        items = self.export_items(which, report)
        if on_progress is not None:
            items = _reporting(items, on_progress, total)
        if to == "yolo":  # the YOLO writer shows its own progress
            _export_yolo(items, out, report, options, progress)
        else:
            items = _progress_iter(items, progress, total, f"exporting {to}")
            if to == "labelme":
                _export_labelme(items, out, report, bool(options.pop("embed_image", False)))
            else:
                _export_coco(items, out, report, options)
        with self.db.write() as conn:
            audit(conn, "export", detail={"to": to, "out": str(out), "which": which, "exported": report.exported})
        if on_progress is not None:
            on_progress(total, total)
        return report


_BATCH = 5000


def _heads_of(conn, image_ids: list[int], annotator: str) -> dict[int, int | None]:
    """The annotator's head revision on each of these images (absent: no head row)."""
    out: dict[int, int | None] = {}
    for k in range(0, len(image_ids), 900):
        chunk = image_ids[k:k + 900]
        q = ",".join("?" * len(chunk))
        out.update(conn.execute(f"SELECT image_id, revision_id FROM heads WHERE annotator = ? AND image_id IN ({q})",
                                (annotator, *chunk)).fetchall())
    return out


# -- format adapters -------------------------------------------------------------------
def _export_labelme(items, out: Path, report: ExportReport, embed: bool) -> None:
    from dfpe.errors import ImageError
    from dfpe.formats.labelme import write_labelme

    for it in items:
        json_path = out / (os.path.splitext(safe_relpath(it.path))[0] + ".json")
        annotation = _within_rule(it, report)
        if annotation is None:
            continue
        json_path.parent.mkdir(parents=True, exist_ok=True)
        rel_image = os.path.relpath(it.abs_path, json_path.parent).replace(os.sep, "/")
        try:
            write_labelme(json_path, annotation, rel_image, embed_image=embed)
        except ImageError as exc:
            report.skipped.append((it.path, exc.reason))
            continue
        report.exported += 1


def _outermost(roots: Sequence[Path]) -> list[Path]:
    """The resolved roots that lie inside no other: a path inside a nested root is inside its
    parent too. A label file was resolved and checked against each image folder of the project
    (500 at 500,000 images: the import slowed with the project's size)."""
    real = sorted({Path(os.path.realpath(r)) for r in roots}, key=lambda p: (len(p.parts), str(p)))
    out: list[Path] = []
    for r in real:
        if not any(r == o or o in r.parents for o in out):
            out.append(r)
    return out


def _within_rule(it: ExportItem, report: ExportReport):
    """The item's Annotation, or None (and the reason in ``report``) when the keypoint rule
    refuses one of its fruits (:mod:`dfpe.keypoints`; the YOLO writer applies it itself)."""
    from dfpe.keypoints import fruits_problem

    annotation = it.annotation()
    why = fruits_problem(annotation.fruits)
    if why is not None:
        report.skipped.append((it.path, why))
        return None
    return annotation


def _export_yolo(items, out: Path, report: ExportReport, options: dict[str, Any], progress: bool) -> None:
    from dfpe.formats.yolo import export_yolo_dataset

    result = export_yolo_dataset(
        ((it.annotation(), it.abs_path) for it in items),
        out,
        val_fraction=float(options.pop("val_fraction", 0.2)),
        single_class=bool(options.pop("single_class", False)),
        images=options.pop("images", "link"),
        progress=progress,
    )
    report.exported = result.exported
    report.skipped.extend(result.skipped)
    report.extra.update({"train": result.train, "val": result.val, "warnings": result.warnings})


def _export_coco(items, out: Path, report: ExportReport, options: dict[str, Any]) -> None:
    """``annotations.json`` in ``out``; each file_name is the image's path relative to the
    project root (``..`` parts dropped), the usual COCO "relative to the image root"."""
    from dfpe.formats.coco import write_coco

    out.mkdir(parents=True, exist_ok=True)
    name = options.pop("file_name", "annotations.json")
    pairs = [(a, safe_relpath(it.path)) for it in items if (a := _within_rule(it, report)) is not None]
    write_coco(out / name, pairs, single_category=bool(options.pop("single_category", False)))
    report.exported = len(pairs)


def _yolo_items(yolo, folder: Path, annotator: str, report: ImportReport):
    """(label file, image path, Annotation) from the YOLO reader; bad files land in ``report``."""
    errors: list[tuple[str, str]] = []
    try:
        for ann, img in yolo.read_yolo_dataset(folder, errors=errors, annotator=annotator):
            label = img
            yield str(label), img, ann
    finally:
        report.rejected.extend((str(p), r) for p, r in errors)


def _coco_items(coco, src: Path, annotator: str, report: ImportReport):
    # Streamed: one image's fruits at a time (a million-fruit file never sits in memory as models).
    for annotation, file_name in coco.iter_coco(src, errors=report.rejected, warnings=report.warnings,
                                                annotator=annotator):
        yield file_name, annotation


def _progress(items, enabled: bool, desc: str):
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="file")


def _reporting(items, on_progress: Callable[[int, int], None], total: int):
    """``items`` passed through, telling ``on_progress`` how many have gone (each 1 % or so)."""
    step = max(total // 100, 1)
    for done, it in enumerate(items, 1):
        yield it
        if done % step == 0:
            on_progress(min(done, total), total)


def _progress_iter(items, enabled: bool, total: int, desc: str):
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="image", total=total)
