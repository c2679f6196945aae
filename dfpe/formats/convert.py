"""Folder-to-folder conversion between LabelMe, YOLO pseudo four-keypoint and COCO.

Sources are read one file at a time (a huge folder never sits in memory as JSON) and every
file that cannot be read is listed with its reason. Everything is written aside (a hidden
``.dfpe-partial-*`` folder in the destination's folder) and moved into place only when the
conversion succeeds: a bad file (unless ``skip_invalid``) or nothing to convert leaves
nothing at the destination, not even the folders made for it.

Where images live:

* LabelMe → anything: ``imagePath`` (relative to the JSON, LabelMe's convention) must
  resolve inside SRC, the project SRC lies in (the nearest folder at or up to three levels
  above SRC that holds ``.dfpe/``, or both ``images/`` and ``labels/`` as ``sample_data/``
  does), or an extra ``roots`` folder.
* COCO: ``file_name`` is relative to the image folder (``images_root``, default the COCO
  file's folder), and written relative to SRC's root — the usual COCO split of an
  annotation file and an image folder.
* YOLO: the dataset's own ``images/`` folders.
"""

from __future__ import annotations

import base64
import binascii
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from dfpe.errors import DfpeError, FormatError
from dfpe.fsutil import _MODE

if TYPE_CHECKING:  # pydantic's import is a tenth of a second that the YOLO fast path does without
    from dfpe.schema import Annotation

Format = Literal["labelme", "yolo", "coco"]


@dataclass
class Source:
    """One readable input image: its annotation and where its pixels are."""

    origin: str  # the file it came from (for messages)
    #: A PreparedLabel instead when the LabelMe reader was asked for YOLO labels.
    annotation: Annotation
    image_path: Path  # absolute
    image_bytes: bytes | None = None  # embedded pixels when there is no file


@dataclass
class ConvertSummary:
    converted: int = 0
    fruits: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    outputs: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    #: False when nothing was written (a bad file without ``skip_invalid``, or nothing to convert).
    written: bool = True
    #: Why nothing was written (when ``written`` is False).
    failure: str = ""


_ROOT_HINT = "; pass the folder that holds the images with --root to allow it"


def _reason(exc: DfpeError) -> str:
    """The error's reason, with the fix named when an image path left the allowed folders."""
    reason = getattr(exc, "reason", str(exc))
    return reason + _ROOT_HINT if "outside the allowed folder" in reason else reason


def project_root(src: Path, levels: int = 3) -> Path | None:
    """The project SRC lies in: the nearest folder at or above SRC (at most ``levels`` up)
    holding ``.dfpe/`` or both ``images/`` and ``labels/``; None if there is none."""
    folder = src if src.is_dir() else src.parent
    for cand in [folder, *folder.parents][: levels + 1]:
        if (cand / ".dfpe").is_dir() or ((cand / "images").is_dir() and (cand / "labels").is_dir()):
            return cand
    return None


def _make_dirs(folder: Path) -> list[Path]:
    """mkdir -p, returning the folders it made (outermost first) so a failure can remove them."""
    missing = [p for p in [folder, *folder.parents] if not p.exists()][::-1]
    folder.mkdir(parents=True, exist_ok=True)
    return missing


def _remove_made(made: list[Path]) -> None:
    for d in reversed(made):
        try:
            d.rmdir()
        except OSError:
            pass


class _Staged:
    """Files written under a hidden folder in ``target`` and moved into ``target`` only on
    :meth:`commit`; :meth:`abort` leaves nothing, not even the folders made for them."""

    def __init__(self, target: Path) -> None:
        self.target = target
        self.made = _make_dirs(target)
        self.tmp = Path(tempfile.mkdtemp(prefix=".dfpe-partial-", dir=target))

    def path(self, final: Path) -> Path:
        """Where to write the file that will end up at ``final`` (inside ``target``)."""
        return self.tmp / final.relative_to(self.target)

    def commit(self) -> None:
        for folder, _, files in os.walk(self.tmp):
            rel = Path(folder).relative_to(self.tmp)
            for f in files:
                dst = self.target / rel / f
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(os.path.join(folder, f), dst)
        shutil.rmtree(self.tmp, ignore_errors=True)

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)
        _remove_made(self.made)


def detect_format(src: Path) -> Format:
    """yolo: a folder with data.yaml (or the yaml itself); coco: a JSON file whose first
    64 KiB name images, annotations or categories but no shapes; labelme: any other JSON
    file or folder."""
    if src.is_dir():
        return "yolo" if (src / "data.yaml").is_file() else "labelme"
    if src.suffix.lower() in (".yaml", ".yml"):
        return "yolo"
    if src.suffix.lower() == ".json":
        try:
            with open(src, "rb") as fh:
                head = fh.read(1 << 16)
        except OSError as exc:
            raise FormatError(src, f"cannot read: {exc.strerror or exc}") from None
        # LabelMe names its shapes early; a big COCO file may have only "images" in its head
        # (our own writer puts categories last, after a million annotations).
        if b'"shapes"' not in head and any(k in head for k in (b'"categories"', b'"images"', b'"annotations"')):
            return "coco"
        return "labelme"
    raise FormatError(src, "cannot tell the format (expected a folder, a .json or a data.yaml)")


class _Sized:
    """An iterator with a length, so that tqdm can show a total; :meth:`close` stops what
    feeds it (a worker pool) when the consumer gives up early."""

    def __init__(self, it: Iterator[Source], n: int, stop: Callable[[], None] | None = None) -> None:
        self._it, self._n, self._stop = it, n, stop

    def __iter__(self) -> Iterator[Source]:
        return self._it

    def __len__(self) -> int:
        return self._n

    def close(self) -> None:
        close = getattr(self._it, "close", None)
        if close is not None:
            close()
        if self._stop is not None:
            self._stop()


def _labelme_files(src: Path) -> list[str]:
    """Every *.json under src (hidden folders and files skipped), sorted; os.walk on strings
    because pathlib's rglob + sort costs more than reading on 10k-file folders (and strings
    cross to a reader process cheaper than paths)."""
    if src.is_file():
        return [str(src)]
    found: list[str] = []
    for folder, dirs, files in os.walk(src):
        dirs[:] = [d for d in dirs if not d.startswith(".")]
        found.extend(os.path.join(folder, f) for f in files if f.endswith(".json") and not f.startswith("."))
    return sorted(found)


#: Below this many files a worker pool's start-up costs more than it saves.
PARALLEL_MIN_FILES = 256


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        return os.cpu_count() or 1


def worker_count(n_files: int, workers: int | None = None) -> int:
    """Reader processes for ``n_files`` LabelMe files: ``workers`` when given, else one per
    usable CPU on folders of at least :data:`PARALLEL_MIN_FILES` files, else 1 (in-process)."""
    if workers is not None:
        return max(1, workers)
    cpus = usable_cpus()
    return cpus if cpus > 1 and n_files >= PARALLEL_MIN_FILES else 1


@dataclass(frozen=True)
class _ReadJob:
    """What every reader needs, sent once to each worker process."""

    allowed: list[Path]
    annotator: str
    check_image: bool
    #: (single_class, val_fraction): send a YOLO :class:`PreparedLabel` instead of the
    #: annotation (plain values cross the process boundary far cheaper than pydantic models).
    yolo: tuple[bool, float] | None = None


#: One file read: (file, annotation or prepared label, image path, embedded image, warnings, refusal).
_Read = tuple[str, object, "Path | str | None", "bytes | None", list[str], "str | None"]
_JOB: _ReadJob | None = None
_CACHE: dict[str, str] = {}
_FAST: Any = None


def _fast_reader(job: _ReadJob, cache: dict[str, str]) -> Any:
    """The YOLO fast path (:mod:`dfpe.formats.labelme_yolo`) for this job, or None."""
    if job.yolo is None:
        return None
    from dfpe.formats.labelme_yolo import FastReader

    return FastReader([str(r) for r in job.allowed], job.annotator, job.check_image, *job.yolo, cache)


def _read_one(f: str, job: _ReadJob, cache: dict[str, str], fast: Any = None) -> _Read:
    """Read and check one LabelMe file; a bad file comes back as its refusal, not raised.
    ``fast``: a :class:`~dfpe.formats.labelme_yolo.FastReader` tried first."""
    if fast is not None:
        got = fast.read(f)
        if got is not None:
            return f, got[0], got[1], None, got[2], None
    from dfpe.formats.labelme import read_labelme

    try:
        r = read_labelme(f, roots=job.allowed, annotator=job.annotator, check_image=job.check_image, path_cache=cache)
        blob = None
        if not r.image_exists and r.image_data:
            try:
                blob = base64.b64decode(r.image_data, validate=True)
            except (binascii.Error, ValueError):
                blob = None
    except DfpeError as exc:
        return f, None, None, None, [], _reason(exc)
    payload: object = r.annotation
    if job.yolo is not None:
        from dfpe.formats.yolo import prepare_label

        payload = prepare_label(r.annotation, os.path.abspath(r.image_path), *job.yolo)
    return f, payload, r.image_path, blob, r.warnings, None


def _init_worker(job: _ReadJob) -> None:
    global _JOB, _FAST
    _JOB = job
    _CACHE.clear()
    _FAST = _fast_reader(job, _CACHE)


def _read_chunk(files: list[str]) -> list[_Read]:
    assert _JOB is not None
    return [_read_one(f, _JOB, _CACHE, _FAST) for f in files]


class _ParallelReads:
    """The reads of ``files`` in their order, by ``workers`` processes working on chunks.
    The pool starts at once (before any progress-bar thread exists) and ends when the reads
    are exhausted or :meth:`close` is called, whether or not iteration began."""

    def __init__(self, files: list[str], job: _ReadJob, workers: int) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
        self._chunk = max(8, min(64, len(files) // (workers * 8) or 1))
        #: Chunks in flight at most: the workers never run far ahead of the writer, so a
        #: folder of embedded images is not held in memory whole.
        self._window = 4 * workers
        self._files = files
        self._pool = ctx.Pool(workers, initializer=_init_worker, initargs=(job,))

    def __iter__(self) -> Iterator[_Read]:
        from collections import deque

        try:
            files, c = self._files, self._chunk
            pending: deque[Any] = deque()
            for i in range(0, len(files), c):
                pending.append(self._pool.apply_async(_read_chunk, (files[i:i + c],)))
                if len(pending) >= self._window:
                    yield from pending.popleft().get()
            while pending:
                yield from pending.popleft().get()
        finally:
            self.close()

    def close(self) -> None:
        self._pool.terminate()
        self._pool.join()


def iter_labelme(src: Path, summary: ConvertSummary, roots: Sequence[Path] = (), annotator: str = "imported",
                 check_image: bool = True, *, workers: int | None = 1,
                 yolo: tuple[bool, float] | None = None) -> _Sized:
    """The readable files of a LabelMe folder, in sorted order, refusals into ``summary``.

    ``workers``: reader processes (None: :func:`worker_count`'s choice); the results, their
    order and every message are the same whatever the number. ``yolo`` = (single_class,
    val_fraction): each Source carries a :class:`~dfpe.formats.yolo.PreparedLabel` instead of
    its annotation (for :func:`~dfpe.formats.yolo.export_yolo_dataset` only).
    """
    files = _labelme_files(src)
    base = src if src.is_dir() else src.parent
    project = project_root(src)
    job = _ReadJob([base, *([project] if project is not None else []), *roots], annotator, check_image, yolo)
    n_workers = min(worker_count(len(files), workers), max(1, len(files)))
    if n_workers > 1:
        pool: _ParallelReads | None = _ParallelReads(files, job, n_workers)
        reads: Iterable[_Read] = pool  # type: ignore[assignment]
    else:
        cache: dict[str, str] = {}
        fast = _fast_reader(job, cache)
        pool, reads = None, (_read_one(f, job, cache, fast) for f in files)

    def gen() -> Iterator[Source]:
        for f, payload, image_path, blob, warnings, refusal in reads:
            if refusal is not None:
                summary.skipped.append((f, refusal))
                continue
            summary.warnings.extend(warnings)
            yield Source(f, payload, image_path, blob)  # type: ignore[arg-type]

    return _Sized(gen(), len(files), pool.close if pool is not None else None)


def iter_yolo(src: Path, summary: ConvertSummary, annotator: str = "imported") -> Iterator[Source]:
    from dfpe.formats.yolo import read_yolo_dataset

    errors: list[tuple[str, str]] = []
    for ann, img in read_yolo_dataset(src, errors=errors, annotator=annotator):
        summary.skipped.extend(errors)
        errors.clear()
        yield Source(str(img), ann, img)
    summary.skipped.extend(errors)


def iter_coco(src: Path, summary: ConvertSummary, images_root: Path | None = None, roots: Sequence[Path] = (),
              annotator: str = "imported") -> Iterator[Source]:
    from dfpe.formats.coco import iter_coco as coco_images
    from dfpe.formats.labelme import resolve_image_path
    from dfpe.imageio import image_size

    base = (images_root or src.parent).absolute()
    # One image at a time (a bad image lands in skipped as it is met).
    items = coco_images(src, errors=summary.skipped, warnings=summary.warnings, annotator=annotator)
    allowed = [base.resolve(), *(Path(r).resolve() for r in roots)]
    for ann, name in items:
        origin = f"{src}#{name}"
        try:
            img, _ = resolve_image_path(base / "_", name, allowed)
            if not img.is_file():
                # Converting on would write labels for an image that is not there (a dangling
                # imagePath, a YOLO dataset that cannot load).
                raise FormatError(origin, f"image {img} not found: file_name is relative to the image folder "
                                          f"{base}; pass the right one with --images")
            real = image_size(img)
            if real != (ann.image.width, ann.image.height):
                raise FormatError(origin, f"width x height = {ann.image.width}x{ann.image.height} but the image "
                                          f"{img} is {real[0]}x{real[1]} (after EXIF orientation)")
        except DfpeError as exc:
            summary.skipped.append((origin, _reason(exc)))
            continue
        yield Source(origin, ann, img)


def _copy_atomic(src: Path | bytes, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=dst.parent, prefix=f".{dst.name}.", suffix=".tmp")
    os.close(fd)
    try:
        if isinstance(src, bytes):
            Path(tmp).write_bytes(src)
        else:
            shutil.copyfile(src, tmp)
        os.chmod(tmp, _MODE)  # mkstemp's 0o600 would outlive the rename
        os.replace(tmp, dst)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _fails(summary: ConvertSummary, skip_invalid: bool) -> str:
    """Why the conversion must write nothing ('' when it may be written)."""
    if summary.skipped and not skip_invalid:
        return (f"{len(summary.skipped)} file(s) refused, so nothing was written (fix them, or pass "
                f"--skip-invalid to convert the rest)")
    if summary.converted == 0:
        return "nothing to convert" + (f": all {len(summary.skipped)} file(s) refused" if summary.skipped else
                                       " (no annotation files found)")
    return ""


def _finish(stage: _Staged, summary: ConvertSummary, skip_invalid: bool) -> None:
    summary.failure = _fails(summary, skip_invalid)
    if summary.failure:
        summary.written = False
        stage.abort()
    else:
        stage.commit()


def write_labelme_folder(sources: _Sized | Iterator[Source], dst: Path, summary: ConvertSummary,
                         copy_images: bool, progress: bool, skip_invalid: bool = False) -> None:
    from tqdm import tqdm

    from dfpe.formats.labelme import write_labelme

    total = len(sources) if isinstance(sources, _Sized) else None
    done: dict[Path, str] = {}
    stage = _Staged(dst)
    try:
        for s in tqdm(sources, total=total, disable=not progress, unit="file", desc="labelme"):
            out = (dst / s.annotation.image.path).with_suffix(".json")
            if out in done:
                summary.skipped.append((s.origin, f"{out} already written from {done[out]} (the same image "
                                                  f"path): convert one annotator's folder at a time"))
                continue
            try:
                if copy_images or (s.image_bytes is not None):
                    img = out.with_name(Path(s.annotation.image.path).name)
                    if s.image_bytes is None and not s.image_path.is_file():
                        raise FormatError(s.origin, f"image {s.image_path} not found, nothing to copy")
                    if s.image_bytes is not None or img.resolve() != s.image_path.resolve():
                        _copy_atomic(s.image_bytes if s.image_bytes is not None else s.image_path, stage.path(img))
                    rel = img.name
                else:
                    rel = Path(os.path.relpath(s.image_path, out.parent)).as_posix()
                write_labelme(stage.path(out), s.annotation, rel)
            except (DfpeError, OSError) as exc:
                summary.skipped.append((s.origin, getattr(exc, "reason", None) or str(exc)))
                continue
            done[out] = s.origin
            summary.converted += 1
            summary.fruits += len(s.annotation.fruits)
    except BaseException:
        stage.abort()
        raise
    _finish(stage, summary, skip_invalid)
    summary.outputs.append(str(dst))


def write_coco_file(sources: _Sized | Iterator[Source], dst: Path, summary: ConvertSummary, copy_images: bool,
                    single_category: bool, progress: bool, skip_invalid: bool = False) -> None:
    from tqdm import tqdm

    from dfpe.formats.coco import write_coco

    out = dst if dst.suffix.lower() == ".json" else dst / "annotations.json"
    total = len(sources) if isinstance(sources, _Sized) else None
    items: list[tuple[Annotation, str]] = []
    names: dict[str, str] = {}
    stage = _Staged(out.parent)
    try:
        for s in tqdm(sources, total=total, disable=not progress, unit="file", desc="coco"):
            name = s.annotation.image.path
            if name in names:
                summary.skipped.append((s.origin, f"image {name} already exported from {names[name]}: convert one "
                                                  f"annotator's folder at a time"))
                continue
            try:
                if copy_images or s.image_bytes is not None:
                    if s.image_bytes is None and not s.image_path.is_file():
                        raise FormatError(s.origin, f"image {s.image_path} not found, nothing to copy")
                    target = out.parent / name
                    if s.image_bytes is not None or target.resolve() != s.image_path.resolve():
                        _copy_atomic(s.image_bytes if s.image_bytes is not None else s.image_path, stage.path(target))
            except (DfpeError, OSError) as exc:
                summary.skipped.append((s.origin, getattr(exc, "reason", None) or str(exc)))
                continue
            names[name] = s.origin
            items.append((s.annotation, name))
            summary.fruits += len(s.annotation.fruits)
        summary.converted = len(items)
        if not _fails(summary, skip_invalid):
            write_coco(stage.path(out), items, single_category=single_category)
    except BaseException:
        stage.abort()
        raise
    _finish(stage, summary, skip_invalid)
    summary.outputs.append(str(out))
    if summary.written and not copy_images:
        summary.notes.append(f"file_name values are relative to the source image root; pass it as the image "
                             f"folder when reading {out.name} (--images)")


def convert(src: str | Path, dst: str | Path, to: Format, source_format: Format | None = None, *,
            val_fraction: float = 0.2, single_class: bool = False, copy_images: bool = False,
            roots: Sequence[Path] = (), images_root: Path | None = None, annotator: str = "imported",
            progress: bool = True, trust_sizes: bool = False, skip_invalid: bool = False,
            workers: int | None = None) -> ConvertSummary:
    """Convert SRC (folder or file) into DST in format ``to``; never raises for a bad file.

    A bad file fails the whole conversion (nothing written, ``summary.written`` False)
    unless ``skip_invalid``: then it is left out and the rest written. Nothing to convert
    writes nothing either.

    ``trust_sizes``: take LabelMe's imageWidth/imageHeight as they are instead of opening
    every image header to check them (about a quarter faster on big folders).

    ``workers``: LabelMe reader processes (default: one per usable CPU on folders of
    :data:`PARALLEL_MIN_FILES` files or more); the output is byte-for-byte the same.
    """
    src, dst = Path(src).absolute(), Path(dst).absolute()
    if not src.exists():
        raise FormatError(src, "does not exist")
    fmt = source_format or detect_format(src)
    if to == "yolo":
        from dfpe.formats.yolo_write import split_of

        split_of("", val_fraction)  # a bad fraction fails before any worker starts
    summary = ConvertSummary()
    sources: _Sized | Iterator[Source]
    if fmt == "labelme":
        sources = iter_labelme(src, summary, roots, annotator, check_image=not trust_sizes, workers=workers,
                               yolo=(single_class, val_fraction) if to == "yolo" else None)
    elif fmt == "yolo":
        sources = iter_yolo(src, summary, annotator)
    elif fmt == "coco":
        if src.is_dir():
            raise FormatError(src, "a COCO source is one JSON file, not a folder")
        sources = iter_coco(src, summary, images_root, roots, annotator)
    else:
        raise ValueError(f"unknown source format {fmt!r}")

    try:
        if to == "yolo":
            from dfpe.formats.yolo_write import export_yolo_dataset

            items = ((s.annotation, s.image_path, s.image_bytes) for s in sources)
            total = len(sources) if isinstance(sources, _Sized) else None
            sized = _Sized(items, total) if total is not None else items  # type: ignore[arg-type]

            def commit_if(res: object) -> bool:
                summary.converted = res.exported  # type: ignore[attr-defined]
                summary.failure = _fails(_merged(summary, res), skip_invalid)
                return not summary.failure

            made = _make_dirs(dst.parent)
            try:
                res = export_yolo_dataset(sized, dst, val_fraction=val_fraction, single_class=single_class,
                                          images="copy" if copy_images else "link", progress=progress,
                                          commit_if=commit_if)
            except BaseException:
                _remove_made(made)
                raise
            summary.converted = res.exported
            summary.fruits = res.fruits
            summary.skipped.extend(res.skipped)
            summary.warnings.extend(res.warnings)
            summary.outputs.append(str(dst))
            if res.written:
                summary.notes.append(f"train {res.train} / val {res.val} images; train with "
                                     f"`yolo pose train data={dst / 'data.yaml'} model=yolo11n-pose.yaml`")
            else:
                summary.written = False
                _remove_made(made)
        elif to == "coco":
            write_coco_file(sources, dst, summary, copy_images, single_class, progress, skip_invalid)
        elif to == "labelme":
            write_labelme_folder(sources, dst, summary, copy_images, progress, skip_invalid)
        else:
            raise ValueError(f"unknown target format {to!r}")
    finally:
        if isinstance(sources, _Sized):
            sources.close()  # ends a reader pool however the writing ended
    return summary


def _merged(summary: ConvertSummary, res: object) -> ConvertSummary:
    """The summary as it will read once the YOLO writer's own skips are added."""
    return ConvertSummary(converted=summary.converted,
                          skipped=[*summary.skipped, *res.skipped])  # type: ignore[attr-defined]


def summary_json(s: ConvertSummary) -> str:
    return json.dumps({"converted": s.converted, "fruits": s.fruits, "skipped": [list(x) for x in s.skipped],
                       "warnings": s.warnings, "outputs": s.outputs, "written": s.written,
                       "failure": s.failure}, indent=1)
