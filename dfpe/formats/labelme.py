"""LabelMe 5.2.1 JSON in the paper's convention (DESIGN §5).

One JSON per image. A fruit is a ``rectangle`` labelled ``dragon_fruit`` with ``group_id``
0 (front) or 1 (back); ``fruit_front`` / ``fruit_back`` rectangle labels are read too. Its
keypoints are ``point`` shapes labelled ``stem`` / ``navel`` with ``group_id`` 0 (visible) or
1 (occluded). Shapes are flat, so keypoints are assigned to boxes by containment and a
global assignment (:mod:`dfpe.formats.assign`); every ambiguity becomes a warning.

Trust nothing in the file: size, JSON syntax (NaN/Infinity refused), types, magnitudes and
counts are checked, and ``imagePath`` (relative to the JSON) must resolve — symlinks
followed — inside one of ``roots``. Default root: the JSON's own folder. Callers that keep
images elsewhere in a project (``labels/alice/x.json`` → ``../../images/x.jpg``) pass the
project folder; ``dfpe convert`` passes SRC. When the image exists its real size (after
EXIF orientation) must equal imageWidth × imageHeight; otherwise an embedded ``imageData``
gives the size; with neither, the JSON's size is used and a warning says so.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import os
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import ValidationError

from dfpe.errors import FormatError, ImageError
from dfpe.formats.assign import assign_keypoints
from dfpe.formats.labelme_base import (FRUIT_LABEL, KEYPOINT_LABELS, MAX_COORD, MAX_JSON_BYTES,  # noqa: F401
                                       MAX_PATH_CHARS, MAX_SHAPES, _fmt, _realpath, _within, assignment_warnings)
from dfpe.fsutil import atomic_write_text
from dfpe.imageio import image_size, image_size_from_bytes
from dfpe.schema import MAX_FRUITS_PER_IMAGE, Annotation, Box, Fruit, ImageRecord, Keypoint, Orientation

LABELME_VERSION = "5.2.1"
ORIENTATION_LABELS = {"fruit_front": Orientation.front, "fruit_back": Orientation.back}



@dataclass
class LabelmeResult:
    annotation: Annotation
    #: The image the JSON refers to, absolute and resolved (it may not exist: see ``image_exists``).
    image_path: Path
    image_exists: bool
    #: The embedded base64 image, if any (lets an export materialise a missing image file).
    image_data: str | None = None
    warnings: list[str] = field(default_factory=list)


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name} is not allowed")


def _load_json(path: Path) -> Any:
    return _load_json_limited(path, MAX_JSON_BYTES)


class _DuplicateKey(ValueError):
    pass


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """json's object_pairs_hook: a key given twice is refused (json would keep the last one
    silently, so a second ``"shapes": []`` would wipe the labels)."""
    d = dict(pairs)
    if len(d) != len(pairs):
        seen: set[str] = set()
        dup = next(k for k, _ in pairs if k in seen or seen.add(k))  # type: ignore[func-returns-value]
        raise _DuplicateKey(f"key {dup!r:.60} appears twice in one object")
    return d


def load_json_bytes(raw: bytes | str, path: Path,
                    object_hook: Callable[[list[tuple[str, Any]]], Any] = _unique_keys) -> Any:
    """Parse JSON that may be hostile: NaN/Infinity and duplicate keys refused, errors named.

    ``object_hook`` (json's ``object_pairs_hook``) must refuse duplicate keys as
    :func:`_unique_keys` does; COCO's compacts annotations as they are parsed.
    """
    try:
        return json.loads(raw, parse_constant=_reject_constant, object_pairs_hook=object_hook)
    except json.JSONDecodeError as exc:
        raise FormatError(path, f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    except UnicodeDecodeError as exc:
        raise FormatError(path, f"not UTF-8 text: {exc.reason} at byte {exc.start}") from None
    except RecursionError:
        raise FormatError(path, "JSON nested too deeply") from None
    except _DuplicateKey as exc:
        raise FormatError(path, f"invalid JSON: {exc}") from None
    except ValueError as exc:  # NaN/Infinity, or an integer literal too long to convert
        raise FormatError(path, f"invalid JSON value: {exc}") from None


def _load_json_limited(path: Path, limit: int,
                       object_hook: Callable[[list[tuple[str, Any]]], Any] = _unique_keys) -> Any:
    """Parse a JSON file that may be hostile: size-capped, NaN/Infinity and duplicate keys
    refused, errors named. The bytes are decoded to text first and dropped, so that a big
    file is not held twice (bytes and text) while its objects are built."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise FormatError(path, "file not found") from None
    except OSError as exc:
        raise FormatError(path, f"cannot stat file: {exc.strerror or exc}") from None
    if not path.is_file():
        raise FormatError(path, "not a regular file")
    if st.st_size > limit:
        raise FormatError(path, f"file is {st.st_size:,} bytes, more than the {limit:,} allowed")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise FormatError(path, f"cannot read file: {exc.strerror or exc}") from None
    try:
        text = raw.decode(json.detect_encoding(raw), "surrogatepass")  # what json.loads(bytes) does
    except UnicodeDecodeError as exc:
        raise FormatError(path, f"not UTF-8 text: {exc.reason} at byte {exc.start}") from None
    del raw
    return load_json_bytes(text, path, object_hook)


def _number(v: Any, path: Path, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise FormatError(path, f"{where} = {v!r:.60} is not a number")
    if isinstance(v, int):
        if abs(v) > MAX_COORD:
            raise FormatError(path, f"{where} = {v} is out of range (|value| > {MAX_COORD:g})")
        return float(v)
    if not math.isfinite(v) or abs(v) > MAX_COORD:
        raise FormatError(path, f"{where} = {v!r} is out of range or not finite")
    return v


def _points(v: Any, path: Path, where: str) -> list[tuple[float, float]]:
    if not isinstance(v, list):
        raise FormatError(path, f"{where}.points is {type(v).__name__}, not a list")
    out = []
    for i, p in enumerate(v):
        if type(p) is list and len(p) == 2:  # fast path: two in-range floats (NaN fails the test)
            x, y = p
            if type(x) is float and type(y) is float and -MAX_COORD <= x <= MAX_COORD and -MAX_COORD <= y <= MAX_COORD:
                out.append((x, y))
                continue
        if not isinstance(p, list) or len(p) != 2:
            raise FormatError(path, f"{where}.points[{i}] = {p!r:.60} is not an [x, y] pair")
        out.append((_number(p[0], path, f"{where}.points[{i}][0]"), _number(p[1], path, f"{where}.points[{i}][1]")))
    return out


def _size_field(doc: dict[str, Any], key: str, path: Path) -> int | None:
    v = doc.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int):
        if isinstance(v, float) and v.is_integer() and 0 < v <= MAX_COORD:
            return int(v)
        raise FormatError(path, f"{key} = {v!r:.60} is not a positive integer")
    if not 0 < v <= MAX_COORD:
        raise FormatError(path, f"{key} = {v} is out of range")
    return v


def resolve_image_path(json_path: Path, image_path: str, roots: Sequence[str | Path],
                       cache: dict[str, str] | None = None) -> tuple[Path, Path]:
    """(resolved image path, the root containing it); FormatError when it escapes every root.

    ``roots`` must be resolved already. ``cache`` (optional, per batch) memoises folder
    resolution; the file itself is always checked for being a symlink.
    """
    if not isinstance(image_path, str) or not image_path.strip():
        raise FormatError(json_path, f"imagePath = {image_path!r:.60} is not a non-empty string")
    if len(image_path) > MAX_PATH_CHARS or "\x00" in image_path:
        raise FormatError(json_path, "imagePath is too long or contains a NUL byte")
    rel = image_path.replace("\\", "/")  # LabelMe on Windows writes backslashes
    candidate = rel if os.path.isabs(rel) else os.path.join(json_path.parent, rel)
    try:
        # Follows symlinks: a link pointing out of the roots is an escape too.
        resolved = _realpath(candidate, cache)
    except (OSError, RuntimeError, ValueError) as exc:
        raise FormatError(json_path, f"imagePath {image_path!r} cannot be resolved: {exc}") from None
    root = _within(resolved, [str(r) for r in roots])
    if root is None:
        shown = ", ".join(str(r) for r in roots)
        raise FormatError(json_path, f"imagePath {image_path!r} resolves to {resolved}, outside the allowed folder(s) {shown}")
    return Path(resolved), Path(root)


def _validation_message(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors()[:5]:
        loc = ".".join(str(x) for x in err.get("loc", ()))
        parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
    more = len(exc.errors()) - 5
    return "; ".join(parts) + (f" (and {more} more)" if more > 0 else "")


def _outside_points(result: Any, boxes: np.ndarray, points: dict[str, np.ndarray],
                    kps: dict[str, list[tuple[float, float, bool, int]]], box_shape: list[int], path: Path,
                    outside_box: str, warnings: list[str]) -> None:
    """Keypoints in no box, by the keypoint rule (:mod:`dfpe.keypoints`): refused, or with
    ``outside_box="nearest"`` (``dfpe pose``, which then reports ``keypoint_outside_box``)
    given to the nearest box that lacks one."""
    from dfpe.keypoints import MIN_PX, FRACTION, overshoot_px, tolerance_px

    if not any(note[2] == "outside" for note in result.notes):
        return
    tol = tolerance_px(boxes)
    for kind, p, reason, _, _ in result.notes:
        if reason != "outside":
            continue
        x, y, _, k = kps[kind][p]
        pt = f"shapes[{k}] {kind} at {_fmt(x, y)}"
        if len(boxes) == 0:
            if outside_box == "nearest":
                warnings.append(f"{path}: {pt} ignored: there is no dragon_fruit box")
                continue
            raise FormatError(path, f"{pt} belongs to no fruit: there is no dragon_fruit box")
        over = overshoot_px(points[kind][p], boxes)[0]
        b = int(np.argmin(over))
        if outside_box != "nearest":
            raise FormatError(path, f"{pt} lies outside every dragon_fruit box: {over[b]:.3g} px outside the nearest, "
                                    f"shapes[{box_shape[b]}], where at most {tol[b]:.3g} px is allowed ({FRACTION:.0%} "
                                    f"of the box diagonal, at least {MIN_PX:g} px); move it onto its fruit or "
                                    f"delete it")
        of_box = result.stem_of_box if kind == "stem" else result.navel_of_box
        if of_box[b] >= 0:
            warnings.append(f"{path}: {pt} lies in no dragon_fruit box and the nearest, shapes[{box_shape[b]}], "
                            f"has a {kind} already; ignored")
        else:
            of_box[b] = p


def read_labelme(path: str | Path, roots: Sequence[Path] | None = None, annotator: str = "imported",
                 check_image: bool = True, *, path_cache: dict[str, str] | None = None,
                 outside_box: Literal["refuse", "nearest"] = "refuse", roots_resolved: bool = False) -> LabelmeResult:
    """Read one LabelMe JSON into an :class:`Annotation` (see the module docstring).

    ``check_image=False`` trusts imageWidth/imageHeight and never opens the image (faster on
    huge folders whose images were checked already); the default verifies them.

    ``outside_box``: a keypoint beyond the keypoint rule's tolerance of every box
    (:mod:`dfpe.keypoints`) refuses the file ("refuse"), or goes to the nearest box
    ("nearest": for inspecting the pose, which then says ``keypoint_outside_box``).

    ``path_cache``: pass one dict to a batch of calls to memoise folder resolution.
    ``roots_resolved``: the caller resolved ``roots`` (absolute, symlinks followed) once for
    the batch, so they are not resolved again for each file.
    """
    path = Path(path).absolute()
    if roots and roots_resolved:
        root_list = [str(r) for r in roots]
    else:
        root_list = [_realpath(os.path.abspath(r), path_cache) for r in roots] if roots \
            else [_realpath(str(path.parent), path_cache)]
    doc = _load_json(path)
    if not isinstance(doc, dict):
        raise FormatError(path, f"top level is a JSON {type(doc).__name__}, not an object")
    warnings: list[str] = []
    version = doc.get("version")
    if not isinstance(version, str) or not version.startswith("5."):
        warnings.append(f"{path}: LabelMe version {version!r} is not 5.x; read as {LABELME_VERSION}")
    if "shapes" not in doc:
        raise FormatError(path, "missing key 'shapes'")
    shapes = doc["shapes"]
    if not isinstance(shapes, list):
        raise FormatError(path, f"shapes is a {type(shapes).__name__}, not a list")
    if len(shapes) > MAX_SHAPES:
        raise FormatError(path, f"{len(shapes):,} shapes, more than the {MAX_SHAPES:,} allowed")
    if "imagePath" not in doc:
        raise FormatError(path, "missing key 'imagePath'")
    image_path, root = resolve_image_path(path, doc["imagePath"], root_list, path_cache)
    width_j = _size_field(doc, "imageWidth", path)
    height_j = _size_field(doc, "imageHeight", path)
    image_data = doc.get("imageData")
    if image_data is not None and not isinstance(image_data, str):
        raise FormatError(path, f"imageData is a {type(image_data).__name__}, not a base64 string or null")

    exists = os.path.isfile(image_path)
    real: tuple[int, int] | None = None
    source = ""
    if exists and (check_image or width_j is None or height_j is None):
        try:
            real = image_size(image_path)
        except ImageError as exc:
            raise ImageError(image_path, f"{exc.reason} (the imagePath of {path})") from None
        source = f"the image {image_path}"
    elif not exists and image_data:
        try:
            blob = base64.b64decode(image_data, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise FormatError(path, f"imageData is not valid base64: {exc}") from None
        try:
            real = image_size_from_bytes(blob, path)
        except ImageError as exc:
            raise ImageError(path, f"embedded imageData: {exc.reason}") from None
        source = "the embedded imageData"
    elif not exists:
        warnings.append(f"{path}: image {image_path} not found and no imageData; size taken from imageWidth/imageHeight")
    if real is not None and width_j is not None and height_j is not None and real != (width_j, height_j):
        hint = (" — it matches the image before EXIF rotation: the labels were drawn on an unrotated view"
                if real == (height_j, width_j) else "")
        raise FormatError(path, f"imageWidth x imageHeight = {width_j}x{height_j} but {source} is "
                                f"{real[0]}x{real[1]} (after EXIF orientation){hint}")
    if real is not None:
        width, height = real
    elif width_j is not None and height_j is not None:
        width, height = width_j, height_j
    else:
        raise FormatError(path, "missing imageWidth/imageHeight and no image or imageData to take the size from")

    boxes: list[tuple[float, float, float, float]] = []
    box_orient: list[Orientation] = []
    box_shape: list[int] = []
    kps: dict[str, list[tuple[float, float, bool, int]]] = {"stem": [], "navel": []}
    ignored: Counter[tuple[str, str]] = Counter()
    for k, shape in enumerate(shapes):
        where = f"shapes[{k}]"
        if not isinstance(shape, dict):
            raise FormatError(path, f"{where} is a {type(shape).__name__}, not an object")
        label = shape.get("label")
        stype = shape.get("shape_type", "polygon")
        if not isinstance(label, str):
            raise FormatError(path, f"{where}.label = {label!r:.60} is not a string")
        if not isinstance(stype, str):
            raise FormatError(path, f"{where}.shape_type = {stype!r:.60} is not a string")
        gid = shape.get("group_id")
        if gid is not None and (isinstance(gid, bool) or not isinstance(gid, int)):
            raise FormatError(path, f"{where}.group_id = {gid!r:.60} is not an integer or null")
        is_fruit = label == FRUIT_LABEL or label in ORIENTATION_LABELS
        if is_fruit and stype == "rectangle":
            pts = _points(shape.get("points"), path, where)
            if len(pts) not in (2, 4):
                raise FormatError(path, f"{where}: a rectangle needs 2 (or 4) corner points, got {len(pts)}")
            xs = [p[0] for p in pts]
            ys = [p[1] for p in pts]
            x1, x2, y1, y2 = min(xs), max(xs), min(ys), max(ys)
            if not (x1 < x2 and y1 < y2):
                raise FormatError(path, f"{where}: empty rectangle {pts}")
            if label in ORIENTATION_LABELS:
                orient = ORIENTATION_LABELS[label]
            elif gid == 0:
                orient = Orientation.front
            elif gid == 1:
                orient = Orientation.back
            else:
                # Dropping the box would teach a detector that this fruit is background.
                raise FormatError(path, f"{where}: dragon_fruit rectangle has group_id {gid!r}; the convention "
                                        "needs 0 (fruit_front) or 1 (fruit_back)")
            boxes.append((x1, y1, x2, y2))
            box_orient.append(orient)
            box_shape.append(k)
        elif label in KEYPOINT_LABELS and stype == "point":
            pts = _points(shape.get("points"), path, where)
            if len(pts) != 1:
                raise FormatError(path, f"{where}: a {label} point needs exactly 1 point, got {len(pts)}")
            if gid is None:
                warnings.append(f"{path}: {where} {label} at {_fmt(*pts[0])} has no group_id; taken as visible")
                visible = True
            elif gid in (0, 1):
                visible = gid == 0
            else:
                raise FormatError(path, f"{where}: {label} has group_id {gid}; the convention needs 0 (visible) or 1 (occluded)")
            kps[label].append((pts[0][0], pts[0][1], visible, k))
        else:
            ignored[(label, stype)] += 1
    for (label, stype), n in sorted(ignored.items()):
        warnings.append(f"{path}: {n} shape(s) labelled {label!r} of type {stype!r} ignored (not part of the convention)")

    if len(boxes) > MAX_FRUITS_PER_IMAGE:
        raise FormatError(path, f"{len(boxes):,} dragon_fruit boxes, more than the {MAX_FRUITS_PER_IMAGE:,} allowed "
                                "per image")
    stems = np.array([(x, y) for x, y, _, _ in kps["stem"]], dtype=np.float64).reshape(-1, 2)
    navels = np.array([(x, y) for x, y, _, _ in kps["navel"]], dtype=np.float64).reshape(-1, 2)
    box_arr = np.array(boxes, dtype=np.float64).reshape(-1, 4)
    result = assign_keypoints(box_arr, stems, navels)
    _outside_points(result, box_arr, {"stem": stems, "navel": navels}, kps, box_shape, path, outside_box, warnings)
    assignment_warnings(result, kps, box_shape, path, warnings)

    ip, rp = str(image_path), str(root)
    rel = ip[len(rp):].lstrip(os.sep).replace(os.sep, "/") if ip != rp else image_path.name
    try:
        fruits = []
        for b, (x1, y1, x2, y2) in enumerate(boxes):
            stem = navel = None
            if (s := result.stem_of_box[b]) >= 0:
                x, y, vis, _ = kps["stem"][s]
                stem = Keypoint(x=x, y=y, visible=vis)
            if (n := result.navel_of_box[b]) >= 0:
                x, y, vis, _ = kps["navel"][n]
                navel = Keypoint(x=x, y=y, visible=vis)
            fruits.append(Fruit(box=Box(x1=x1, y1=y1, x2=x2, y2=y2), orientation=box_orient[b], stem=stem,
                                navel=navel, annotator=annotator))
        annotation = Annotation(image=ImageRecord(path=rel, width=width, height=height), annotator=annotator,
                                fruits=fruits)
    except ValidationError as exc:
        raise FormatError(path, _validation_message(exc)) from None
    return LabelmeResult(annotation=annotation, image_path=image_path, image_exists=exists,
                         image_data=image_data if image_data else None, warnings=warnings)


def _shape(label: str, points: list[list[float]], group_id: int, shape_type: str) -> dict[str, Any]:
    return {"label": label, "points": points, "group_id": group_id, "description": "",
            "shape_type": shape_type, "flags": {}, "mask": None}


def to_labelme_dict(annotation: Annotation, image_path: str, image_data: str | None = None) -> dict[str, Any]:
    """The LabelMe 5.2.1 document for ``annotation`` (floats kept as floats, never rounded)."""
    shapes: list[dict[str, Any]] = []
    for f in annotation.fruits:
        b = f.box
        shapes.append(_shape(FRUIT_LABEL, [[b.x1, b.y1], [b.x2, b.y2]],
                             0 if f.orientation == Orientation.front else 1, "rectangle"))
        for name in KEYPOINT_LABELS:
            kp: Keypoint | None = getattr(f, name)
            if kp is not None:
                shapes.append(_shape(name, [[kp.x, kp.y]], 0 if kp.visible else 1, "point"))
    return {
        "version": LABELME_VERSION,
        "flags": {},
        "shapes": shapes,
        "imagePath": image_path,
        "imageData": image_data,
        "imageHeight": annotation.image.height,
        "imageWidth": annotation.image.width,
    }


def write_labelme(path: str | Path, annotation: Annotation, image_path: str, embed_image: bool = False) -> None:
    """Write ``annotation`` as LabelMe JSON atomically; ``image_path`` is relative to the JSON.

    ``embed_image`` stores the image file's bytes as base64 ``imageData`` (LabelMe's default,
    but it makes folders slow to browse; off by default).
    """
    path = Path(path)
    data = None
    if embed_image:
        src = Path(image_path)
        src = src if src.is_absolute() else path.parent / src
        try:
            data = base64.b64encode(src.read_bytes()).decode("ascii")
        except OSError as exc:
            raise ImageError(src, f"cannot embed image: {exc.strerror or exc}") from None
    text = json.dumps(to_labelme_dict(annotation, image_path, data), indent=2, ensure_ascii=False, allow_nan=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, text + "\n")


__all__ = ["LabelmeResult", "read_labelme", "to_labelme_dict", "write_labelme", "resolve_image_path",
           "LABELME_VERSION", "FRUIT_LABEL", "MAX_JSON_BYTES", "MAX_SHAPES"]
