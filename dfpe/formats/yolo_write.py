"""Writing a YOLO pose dataset from label text: Algorithm 1's lines on plain floats, the
label validator's fast path, the split, and the Ultralytics folder built aside and renamed
into place (see :mod:`dfpe.formats.yolo`, which re-exports all of it).

No numpy, no pydantic: ``dfpe convert --to yolo`` on a folder its fast path answers for
(:mod:`dfpe.formats.labelme_yolo`) loads only this, which is most of its start-up saved.
An :class:`~dfpe.schema.Annotation` handed to :func:`export_yolo_dataset` loads
:func:`dfpe.formats.yolo.prepare_label` then.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import struct
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, NamedTuple

from dfpe.errors import DfpeError
from dfpe.fsutil import make_temp_dir

if TYPE_CHECKING:
    from dfpe.schema import Annotation

NUM_KEYPOINTS = 4
COLUMNS = 5 + NUM_KEYPOINTS * 3  # 17
NAMES_TWO_CLASS = {0: "fruit_front", 1: "fruit_back"}
NAMES_SINGLE_CLASS = {0: "dragon_fruit"}
#: What Ultralytics tolerates beyond [0, 1] (its label checker).
TOLERANCE = 0.01
#: Image suffixes Ultralytics loads (ultralytics.data.utils.IMG_FORMATS).
IMG_FORMATS = {".bmp", ".dng", ".jpeg", ".jpg", ".mpo", ".png", ".tif", ".tiff", ".webp", ".pfm", ".heic"}
#: Ultralytics rejects images smaller than this on either side.
MIN_IMAGE_SIDE = 10
MAX_LABEL_LINES = 100_000
MAX_LABEL_BYTES = 16 * 1024 * 1024
_INT_COLUMNS = frozenset({0, 7, 10, 13, 16})


def _f9(v: float) -> str:
    """``%.9f`` with its trailing zeros (and a bare point) dropped: ``0.500000000`` → ``0.5``."""
    return ("%.9f" % v).rstrip("0").rstrip(".")


_ZEROS3 = "0 0 0"
_ZEROS6 = "0 0 0 0 0 0"


def plain_rows(boxes: list[tuple[float, float, float, float]], fronts: list[bool],
               kps: list[tuple[tuple[float, float, float] | None, tuple[float, float, float] | None]],
               width: int, height: int, single_class: bool = False) -> list[str]:
    """:func:`dfpe.formats.yolo.fruits_to_array` then ``_row_text`` on plain floats, for the
    few fruits of one image where numpy's per-call cost is most of the work: the same
    operations in the same order, so the same bytes (tests/test_convert_fast.py). ``kps`` per
    fruit: (stem, navel), each (x, y, v) with v 2.0 visible / 1.0 occluded, or None."""
    return rows_and_proof(boxes, fronts, kps, width, height, single_class)[0]


#: A box side (normalised) at least this long is still above zero once written to 9 decimals.
_MIN_SIDE = 1e-9
#: Rows whose box centres differ by more than this stay apart once written and read back as
#: float32, which is how Ultralytics compares rows (9 decimals: ±5e-10; float32 on [0, 1]: ±3e-8).
_APART = 1e-6


def rows_and_proof(boxes: list[tuple[float, float, float, float]], fronts: list[bool],
                   kps: list[tuple[tuple[float, float, float] | None, tuple[float, float, float] | None]],
                   width: int, height: int, single_class: bool = False) -> tuple[list[str], bool]:
    """:func:`plain_rows`, and whether the rows are proved to pass the label validator.

    Every number is clipped into [0, 1] here, the class is 0 or 1 (0 when single-class) and
    v is 0, 1 or 2, so of the validator's rules only two can fail on these rows: a box side
    that rounds to zero, and two rows that read back as the same float32 row. Both are checked
    on the floats, with margins past the rounding; False means only "not proved" (the caller
    then runs the validator on the text). The inputs are finite and inside the image (the
    fast reader's checks), which the proof takes for granted."""
    w, h = float(width), float(height)
    out = []
    proved = True
    centres = []
    for (x1, y1, x2, y2), front, pair in zip(boxes, fronts, kps):
        # np.clip(x, lo, hi) keeps x when it equals a bound, as min(max(x, lo), hi) does.
        b0, b1 = min(max(x1, 0.0), w) / w, min(max(y1, 0.0), h) / h
        b2, b3 = min(max(x2, 0.0), w) / w, min(max(y2, 0.0), h) / h
        bw, bh = b2 - b0, b3 - b1
        if bw < _MIN_SIDE or bh < _MIN_SIDE:
            proved = False
        cx = (b0 + b2) / 2.0
        centres.append(cx)
        parts = ["%d" % (0.0 if front or single_class else 1.0), _f9(cx), _f9((b1 + b3) / 2.0), _f9(bw), _f9(bh)]
        if not front:
            parts.append(_ZEROS6)
        for k in pair:
            if k is None:
                parts.append(_ZEROS3)
                continue
            x, y, v = k
            kx, ky = min(max(x, x1), x2), min(max(y, y1), y2)  # clamp_xy
            parts += (_f9(min(max(kx / w, 0.0), 1.0)), _f9(min(max(ky / h, 0.0), 1.0)), "%d" % v)
        if front:
            parts.append(_ZEROS6)
        out.append(" ".join(parts))
    if proved and len(centres) > 1:
        centres.sort()
        proved = all(b - a > _APART for a, b in zip(centres, centres[1:]))
    return out, proved


#: Characters with which float() cannot spell NaN (the digits, signs, exponents, spaces):
#: on a text of these alone min() and max() bound a row, where NaN would slip past them.
_NO_NAN_CHARS = str.maketrans("", "", "0123456789.-+eE \n")


def _all_valid(text: str, nc: int) -> bool:
    """Fast path of the validator: True only when every rule holds (any doubt → False, and
    the line-by-line check words the problems). Plain Python: label files are a few lines."""
    if len(text) > MAX_LABEL_BYTES:
        return False
    no_nan = not text.translate(_NO_NAN_CHARS)
    hi = max(nc, 2)  # nothing valid exceeds the class count or v = 2; NaN and inf fail too
    lo = -TOLERANCE
    top = 1 + TOLERANCE
    seen: set[tuple[float, ...]] = set()
    n = 0
    for line in text.splitlines():
        parts = line.split()
        if not parts:
            continue
        n += 1
        if len(parts) != COLUMNS or n > MAX_LABEL_LINES:
            return False
        try:
            v = list(map(float, parts))
        except ValueError:
            return False
        if no_nan:
            if min(v) < lo or max(v) > hi:
                return False
        else:
            for x in v:
                if not lo <= x <= hi:
                    return False
        c, cx, cy, w, h = v[0], v[1], v[2], v[3], v[4]
        if not (c.is_integer() and c < nc and w > 0 and h > 0 and cx - w / 2 >= lo and cy - h / 2 >= lo
                and cx + w / 2 <= top and cy + h / 2 <= top):
            return False
        if max(v[5], v[6], v[8], v[9], v[11], v[12], v[14], v[15]) > top:
            return False
        if not (v[7] in _VIS and v[10] in _VIS and v[13] in _VIS and v[16] in _VIS):
            return False
        key = struct.unpack("17f", struct.pack("17f", *v))  # float32 rows, as Ultralytics compares (-0 == 0)
        if key in seen:
            return False
        seen.add(key)
    return True


_VIS = (0.0, 1.0, 2.0)


def split_of(key: str, val_fraction: float) -> Literal["train", "val"]:
    """Deterministic split from a hash of the key alone: the same image always lands in the
    same split, whatever else is exported with it (the paper's leakage rule)."""
    if not 0.0 <= val_fraction <= 1.0:
        raise ValueError(f"val_fraction = {val_fraction!r} must be in [0, 1]")
    u = int.from_bytes(hashlib.sha256(key.encode("utf-8")).digest()[:8], "big") / 2.0**64
    return "val" if u < val_fraction else "train"


@dataclass
class YoloExportSummary:
    out_dir: Path
    train: int = 0
    val: int = 0
    fruits: int = 0
    #: (source image, reason) for every item not exported.
    skipped: list[tuple[str, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    #: False when ``commit_if`` said no: nothing was written.
    written: bool = True

    @property
    def exported(self) -> int:
        return self.train + self.val


class PreparedLabel(NamedTuple):
    """One image's label file, worked out from its annotation alone (:func:`prepare_label`):
    plain values, so a worker process can make it and send it back cheaply."""

    width: int
    height: int
    #: Why the keypoint rule refuses the image (then nothing else is filled), or None.
    refused: str | None
    text: str = ""
    #: Duplicate fruits dropped from ``text``.
    dropped: int = 0
    #: The validator's problems with ``text`` (the image is skipped when any).
    problems: tuple[str, ...] = ()
    split: Literal["train", "val"] = "train"
    fruits: int = 0
    #: The reader opened the image as a regular file at this very path (resolved, no link in
    #: it), so the writer need not look again.
    verified: bool = False


def data_yaml(out_dir: Path, single_class: bool, train: str = "images/train", val: str = "images/val") -> dict[str, Any]:
    names = NAMES_SINGLE_CLASS if single_class else NAMES_TWO_CLASS
    return {
        "path": str(out_dir),
        "train": train,
        "val": val,
        "kpt_shape": [NUM_KEYPOINTS, 3],
        "flip_idx": list(range(NUM_KEYPOINTS)),
        "names": dict(names),
        "nc": len(names),
    }


def _place_image(src: str | bytes, dst: str, mode: str) -> None:
    if isinstance(src, bytes):
        with open(dst, "wb") as fh:
            fh.write(src)
    elif mode == "copy":
        shutil.copyfile(src, dst)
    else:
        try:
            os.symlink(src, dst)
        except OSError:  # no symlinks (some Windows set-ups, some filesystems): copy instead
            shutil.copyfile(src, dst)


_NEW_FILE = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0)


def _write_new(path: str, data: bytes) -> None:
    """open(path, "w").write(text) in fewer steps (no text layer): thousands of label files."""
    fd = os.open(path, _NEW_FILE, 0o666)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
    finally:
        os.close(fd)


def _check_replaceable(out_dir: Path) -> None:
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise DfpeError(f"{out_dir}: exists and is not a folder")
    entries = {p.name for p in out_dir.iterdir()}
    if entries and not ("data.yaml" in entries and entries <= {"data.yaml", "images", "labels"}):
        raise DfpeError(f"{out_dir}: not empty and not a YOLO export (refusing to replace it)")


def _swap_into_place(tmp: Path, out_dir: Path) -> None:
    if out_dir.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent))
        os.replace(out_dir, old / "d")
        os.replace(tmp, out_dir)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out_dir)


def export_yolo_dataset(items: Iterable[tuple[Annotation | PreparedLabel, Path]
                                       | tuple[Annotation | PreparedLabel, Path, bytes | None]],
                        out_dir: str | Path, val_fraction: float = 0.2, single_class: bool = False,
                        images: Literal["link", "copy"] = "link", progress: bool = True,
                        commit_if: Callable[[YoloExportSummary], bool] | None = None) -> YoloExportSummary:
    """Write a ready-to-train Ultralytics pose dataset (see :mod:`dfpe.formats.yolo`).

    ``items`` yields (annotation, absolute image path[, image bytes when there is no file]);
    a :class:`PreparedLabel` (made with the same ``single_class`` and ``val_fraction``) may
    stand for the annotation, as ``dfpe convert``'s worker processes send.
    Items that cannot be exported are skipped and listed in the summary with the reason.
    ``commit_if(summary)``, asked once everything is built: False discards it all (nothing
    at ``out_dir``, ``summary.written`` False).
    """
    if images not in ("link", "copy"):
        raise ValueError(f"images = {images!r} must be 'link' or 'copy'")
    split_of("", val_fraction)  # validates the fraction before any work
    out_dir = Path(out_dir).absolute()
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    _check_replaceable(out_dir)
    summary = YoloExportSummary(out_dir=out_dir)
    tmp = make_temp_dir(out_dir.parent, f".{out_dir.name}.partial-")
    try:
        for split in ("train", "val"):
            (tmp / "images" / split).mkdir(parents=True)
            (tmp / "labels" / split).mkdir(parents=True)
        names: dict[str, str] = {}  # output stem → source
        tmp_s = str(tmp)
        label_dir = {s: os.path.join(tmp_s, "labels", s, "") for s in ("train", "val")}
        image_dir = {s: os.path.join(tmp_s, "images", s, "") for s in ("train", "val")}
        if progress:
            from tqdm import tqdm

            total = len(items) if hasattr(items, "__len__") else None  # type: ignore[arg-type]
            items = tqdm(items, total=total, unit="image", desc="yolo export")
        for item in items:
            first, src_id = item[0], os.path.abspath(item[1])  # plain strings: pathlib costs per file add up
            blob = item[2] if len(item) > 2 else None  # type: ignore[misc]
            base, ext = os.path.splitext(os.path.basename(src_id))
            suffix = ext.lower()
            if suffix not in IMG_FORMATS:
                summary.skipped.append((src_id, f"image type {ext or '(none)'!r} is not one Ultralytics loads"))
                continue
            prep = first if isinstance(first, PreparedLabel) else None
            # A reader that opened the image as a regular file at this link-free path says so.
            verified = prep is not None and prep.verified and blob is None
            if blob is None and not verified and not os.path.isfile(src_id):
                summary.skipped.append((src_id, "image file not found"))
                continue
            w, h = (prep.width, prep.height) if prep is not None else (first.image.width, first.image.height)
            if w < MIN_IMAGE_SIDE or h < MIN_IMAGE_SIDE:
                summary.skipped.append((src_id, f"image is {w}x{h}; Ultralytics refuses images under {MIN_IMAGE_SIDE} px"))
                continue
            # Ultralytics pairs image and label by stem, so stems must be unique (x.jpg, x.png clash).
            stem = base
            if names.get(stem, src_id) != src_id:
                stem = f"{base}-{hashlib.sha1(src_id.encode()).hexdigest()[:10]}"
            if stem in names:
                summary.skipped.append((src_id, "image already exported from another annotation"))
                continue
            if prep is None:
                from dfpe.formats.yolo import prepare_label

                prep = prepare_label(first, src_id, single_class, val_fraction)  # type: ignore[arg-type]
            if prep.refused is not None:
                summary.skipped.append((src_id, prep.refused))
                continue
            if prep.dropped:
                summary.warnings.append(f"{src_id}: {prep.dropped} duplicate fruit(s) dropped")
            if prep.problems:
                summary.skipped.append((src_id, "; ".join(prep.problems[:3])))
                continue
            split, text = prep.split, prep.text
            names[stem] = src_id
            _write_new(label_dir[split] + stem + ".txt", text.encode("utf-8"))
            # Link to the final target, not to a link (a re-export may replace the folder holding it).
            target = os.path.realpath(src_id) if blob is None and not verified and os.path.islink(src_id) else src_id
            _place_image(blob if blob is not None else target, image_dir[split] + stem + suffix, images)
            setattr(summary, split, getattr(summary, split) + 1)
            summary.fruits += prep.fruits
        train, val = "images/train", "images/val"
        if summary.val == 0 and summary.train > 0:
            val = train
            summary.warnings.append("no image fell in the val split; data.yaml validates on images/train")
        elif summary.train == 0 and summary.val > 0:
            train = val
            summary.warnings.append("no image fell in the train split; data.yaml trains on images/val")
        import yaml

        (tmp / "data.yaml").write_text(yaml.safe_dump(data_yaml(out_dir, single_class, train, val), sort_keys=False))
        if commit_if is not None and not commit_if(summary):
            summary.written = False
            shutil.rmtree(tmp, ignore_errors=True)
            return summary
        _swap_into_place(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary
