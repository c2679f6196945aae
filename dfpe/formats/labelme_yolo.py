"""One LabelMe file straight to its YOLO label, for the file that needs no judgement.

``dfpe convert --to yolo`` on a big folder spends its time per file; the general reader
(:func:`dfpe.formats.labelme.read_labelme` then :func:`dfpe.formats.yolo.prepare_label`)
pays for a stdlib JSON parse with a duplicate-key hook, Pillow's header reader and pydantic
models it only takes apart again. This path parses with msgspec into typed structs, reads
the JPEG header itself (:mod:`dfpe.jpeghead`) and does the same checks, assignment and
arithmetic on plain floats. It answers only for a file on which every check passes, with
no warning other than the keypoint assignment's: for anything else (an error to word, a
shape to ignore, a missing image, an odd header) it returns None and the general reader
runs, so every message is the general reader's own. Where it answers, the label, the
warnings and the split are the general reader's, byte for byte (tests/test_convert_fast.py).

Duplicate keys: msgspec keeps the last silently, where the general reader refuses the file.
Every ``:`` outside a string separates one key from its value, so a file whose parsed
objects hold as many keys as the file has colons has no key twice (a colon inside a string
only makes the count differ, and then the general reader decides).
"""

from __future__ import annotations

import math
import os
import stat
from typing import Annotated, Any

import msgspec

from dfpe.formats.assign_small import SMALL_PROBLEM, solve_small
from dfpe.formats.labelme_base import (FRUIT_LABEL, KEYPOINT_LABELS, MAX_COORD, MAX_JSON_BYTES, MAX_PATH_CHARS,
                                       MAX_SHAPES, ORIENTATION_FRONT, _realpath, _within, assignment_warnings)
from dfpe.formats.yolo_write import PreparedLabel, _all_valid, rows_and_proof, split_of
from dfpe.jpeghead import read_size

#: dfpe.schema's and dfpe.keypoints' numbers, not imported (that would load pydantic and
#: numpy, most of a small conversion's time); tests/test_convert_fast.py pins them equal.
EDGE_TOLERANCE_PX = 2.0
MAX_FRUITS_PER_IMAGE = 1000
FRACTION = 0.02
MIN_PX = 2.0

_UNSET = msgspec.UNSET
_Unset = msgspec.UnsetType
_ORIENT = ORIENTATION_FRONT
_READ = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)


#: A coordinate within the hostile-input bound, checked by msgspec as it parses (an
#: out-of-range number fails the decode, and the general reader words it).
_Coord = Annotated[float, msgspec.Meta(ge=-MAX_COORD, le=MAX_COORD)]


class _Shape(msgspec.Struct, forbid_unknown_fields=True, gc=False):  # no cycles: GC need not track them
    label: str
    points: list[tuple[_Coord, _Coord]]
    shape_type: str
    group_id: int | None | _Unset = _UNSET
    description: str | None | _Unset = _UNSET
    flags: dict[str, bool] | None | _Unset = _UNSET
    mask: None | _Unset = _UNSET


class _Doc(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    version: str
    shapes: list[_Shape]
    imagePath: str
    imageWidth: int
    imageHeight: int
    imageData: str | None | _Unset = _UNSET
    flags: dict[str, bool] | None | _Unset = _UNSET


_DECODE = msgspec.json.Decoder(_Doc).decode
_DOC_OPTIONAL = ("imageData", "flags")
_SHAPE_OPTIONAL = ("group_id", "description", "flags", "mask")


def _keys(obj: Any, optional: tuple[str, ...], required: int) -> int:
    """How many keys ``obj`` was given (its flags' own keys included)."""
    n = required
    for name in optional:
        v = getattr(obj, name)
        if v is not _UNSET:
            n += 1
            if name == "flags" and v:
                n += len(v)
    return n


class FastReader:
    """One worker's (or one serial run's) fast path, with the roots resolved once."""

    def __init__(self, roots: list[str], annotator: str, check_image: bool, single_class: bool,
                 val_fraction: float, cache: dict[str, str]) -> None:
        self.cache = cache
        self.roots = [_realpath(os.path.abspath(r), cache) for r in roots]
        self.annotator_ok = bool(annotator)
        self.check_image = check_image
        self.single_class = single_class
        self.val_fraction = val_fraction
        self.nc = 1 if single_class else 2

    def read(self, path: str) -> tuple[PreparedLabel, str, list[str]] | None:
        """(label, resolved image path, warnings) of the LabelMe file at ``path`` (absolute
        and normalised, as the folder walk gives it), or None: ask the general reader."""
        try:
            return self._read(path)
        except Exception:  # whatever went wrong, the general reader words it
            return None

    def _read(self, path: str) -> tuple[PreparedLabel, str, list[str]] | None:
        if not self.annotator_ok:
            return None
        fd = os.open(path, _READ)
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_JSON_BYTES:
                return None
            raw = os.read(fd, st.st_size + 1)
        finally:
            os.close(fd)
        if len(raw) != st.st_size:  # changed while read: the general reader reads it again
            return None
        try:
            doc = _DECODE(raw)
        except (msgspec.DecodeError, msgspec.ValidationError):
            return None
        shapes = doc.shapes
        keys = _keys(doc, _DOC_OPTIONAL, 5)
        u = _UNSET
        for s in shapes:  # _keys(s, _SHAPE_OPTIONAL, 3), inlined: a dozen shapes a file
            f = s.flags
            keys += (3 + (s.group_id is not u) + (s.description is not u) + (s.mask is not u)
                     + (0 if f is u else 1 + (len(f) if f else 0)))
        if keys != raw.count(b":") or not doc.version.startswith("5.") or len(shapes) > MAX_SHAPES:
            return None
        # imagePath, as resolve_image_path does it.
        ip = doc.imagePath
        if not ip.strip() or len(ip) > MAX_PATH_CHARS or "\x00" in ip:
            return None
        rel = ip.replace("\\", "/")
        # _realpath's folder part; the file itself is proved no symlink below, where it is
        # opened (O_NOFOLLOW) or lstat()ed, instead of by a separate lstat here.
        head, name = os.path.split(rel if os.path.isabs(rel) else os.path.join(os.path.dirname(path), rel))
        if name in ("", ".", ".."):
            return None
        real_head = self.cache.get(head)
        if real_head is None:
            real_head = self.cache[head] = os.path.realpath(head)
        resolved = os.path.join(real_head, name)
        root = _within(resolved, self.roots)
        if root is None:
            return None
        w, h = doc.imageWidth, doc.imageHeight
        if not (0 < w <= MAX_COORD and 0 < h <= MAX_COORD):
            return None
        if self.check_image:
            regular, real = read_size(resolved, follow_symlinks=False)
            if not regular:  # missing, no regular file, or a symlink
                return None
            if real is None:
                from dfpe.errors import ImageError
                from dfpe.imageio import image_size

                try:
                    real = image_size(resolved)
                except ImageError:
                    return None
            if real != (w, h):
                return None
        elif not stat.S_ISREG(os.lstat(resolved).st_mode):
            return None

        boxes: list[tuple[float, float, float, float]] = []
        fronts: list[bool] = []
        box_shape: list[int] = []
        kps: dict[str, list[tuple[float, float, bool, int]]] = {"stem": [], "navel": []}
        for k, s in enumerate(shapes):  # every coordinate is within ±MAX_COORD (_Coord)
            label, pts, gid = s.label, s.points, s.group_id
            if s.shape_type == "rectangle" and (label == FRUIT_LABEL or label in _ORIENT):
                if len(pts) == 2:
                    (ax, ay), (bx, by) = pts
                    x1, x2 = (ax, bx) if ax <= bx else (bx, ax)
                    y1, y2 = (ay, by) if ay <= by else (by, ay)
                elif len(pts) == 4:
                    xs, ys = [p[0] for p in pts], [p[1] for p in pts]
                    x1, x2, y1, y2 = min(xs), max(xs), min(ys), max(ys)
                else:
                    return None
                if not (x1 < x2 and y1 < y2):
                    return None
                if label in _ORIENT:
                    front = _ORIENT[label]
                elif gid == 0 or gid == 1:
                    front = gid == 0
                else:
                    return None
                boxes.append((x1, y1, x2, y2))
                fronts.append(front)
                box_shape.append(k)
            elif s.shape_type == "point" and label in KEYPOINT_LABELS:
                if len(pts) != 1 or not (gid == 0 or gid == 1):
                    return None
                x, y = pts[0]
                kps[label].append((x, y, gid == 0, k))
            else:
                return None
        if len(boxes) > MAX_FRUITS_PER_IMAGE:
            return None
        stems, navels = kps["stem"], kps["navel"]
        if len(boxes) * (len(stems) + len(navels)) > SMALL_PROBLEM:
            return None
        tol = [max(MIN_PX, FRACTION * math.hypot(x2 - x1, y2 - y1)) for x1, y1, x2, y2 in boxes]
        result = solve_small(boxes, [[x, y] for x, y, _, _ in stems], [[x, y] for x, y, _, _ in navels], tol)
        if result is None or any(note[2] == "outside" for note in result.notes):
            return None
        warnings: list[str] = []
        assignment_warnings(result, kps, box_shape, path, warnings)

        rp = root
        rel_path = resolved[len(rp):].lstrip(os.sep).replace(os.sep, "/") if resolved != rp \
            else os.path.basename(resolved)
        if not rel_path or rel_path.startswith("/") or "\\" in rel_path or ".." in rel_path.split("/"):
            return None
        # The schema's checks (inside the image) and the keypoint rule (inside the box).
        t = EDGE_TOLERANCE_PX
        fw, fh_ = float(w), float(h)
        fruit_kps: list[tuple[tuple[float, float, float] | None, tuple[float, float, float] | None]] = []
        stem_of, navel_of = result.stem_of_box, result.navel_of_box
        for b, (x1, y1, x2, y2) in enumerate(boxes):
            if x1 < -t or y1 < -t or x2 > fw + t or y2 > fh_ + t:
                return None
            pair = []
            for idx, pts_ in ((stem_of[b], stems), (navel_of[b], navels)):
                if idx < 0:
                    pair.append(None)
                    continue
                x, y, vis, _ = pts_[idx]
                if not (-t <= x <= fw + t and -t <= y <= fh_ + t):
                    return None
                tb = tol[b]
                if not (x1 - tb <= x <= x2 + tb and y1 - tb <= y <= y2 + tb):
                    return None
                pair.append((x, y, 2.0 if vis else 1.0))
            fruit_kps.append((pair[0], pair[1]))
        rows, proved = rows_and_proof(boxes, fronts, fruit_kps, w, h, self.single_class)
        unique = list(dict.fromkeys(rows))
        text = "\n".join(unique) + ("\n" if unique else "")
        if not proved and not _all_valid(text, self.nc):
            return None
        return (PreparedLabel(w, h, None, text, len(rows) - len(unique), (), split_of(rel_path, self.val_fraction),
                              len(unique), True), resolved, warnings)


__all__ = ["FastReader"]
