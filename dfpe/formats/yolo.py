"""YOLO pseudo four-keypoint labels (paper Algorithm 1, DESIGN §5) and Ultralytics datasets.

One line per fruit, 17 numbers: ``class cx cy w h  k1x k1y k1v … k4x k4y k4v``, normalised
by the image size. Front: class 0, k1 = stem, k2 = navel, k3 = k4 = ``0 0 0``. Back: class
1, k3 = stem, k4 = navel, k1 = k2 = ``0 0 0``. v: 2 visible, 1 occluded, 0 absent. The
single-class variant writes class 0 always; the filled slot pair carries the orientation.

Numbers are written with 9 decimals (trailing zeros dropped): a 1e-6-of-image round trip
needs more than ``%.6f`` on large images. Boxes and keypoints are clipped to the image on
export (the schema allows them 2 px outside), so every label passes even the strictest
Ultralytics checker (all values in [0, 1]).

The export is a ready-to-train Ultralytics dataset, built in a temporary folder beside the
destination and renamed into place at the end, so a failed or interrupted export never
leaves a half-written dataset; an existing destination is replaced only if it is empty or
itself a YOLO export (it has a ``data.yaml``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import ValidationError

from dfpe.errors import FormatError, ImageError
from dfpe.formats.yolo_write import (COLUMNS, IMG_FORMATS, MAX_LABEL_BYTES, MAX_LABEL_LINES,  # noqa: F401
                                     MIN_IMAGE_SIDE, NAMES_SINGLE_CLASS, NAMES_TWO_CLASS, NUM_KEYPOINTS, TOLERANCE,
                                     PreparedLabel, YoloExportSummary, _all_valid, _check_replaceable, _INT_COLUMNS,
                                     _place_image, _swap_into_place, _write_new, data_yaml, export_yolo_dataset,
                                     plain_rows, split_of)
from dfpe.imageio import image_size
from dfpe.keypoints import clamp_xy, describe, fruits_problem, keeps
from dfpe.schema import Annotation, Box, Fruit, ImageRecord, Keypoint, Orientation

_V = {2: True, 1: False}
# Column layout of one row.
_FRONT_SLOTS = (5, 8)  # k1 (stem), k2 (navel) start columns
_BACK_SLOTS = (11, 14)  # k3 (stem), k4 (navel)


def fruits_to_array(fruits: Iterable[Fruit], width: int, height: int, single_class: bool = False) -> np.ndarray:
    """N×17 float array of normalised labels (clipped to the image)."""
    fruits = list(fruits)
    n = len(fruits)
    out = np.zeros((n, COLUMNS), dtype=np.float64)
    if n == 0:
        return out
    box = np.array([f.box.as_tuple() for f in fruits], dtype=np.float64)
    kp = np.full((n, 2, 3), 0.0)  # stem, navel × (x, y, v)
    front = np.array([f.orientation is Orientation.front for f in fruits])
    for i, f in enumerate(fruits):  # unpacking the models; the arithmetic below is vectorised
        for j, k in enumerate((f.stem, f.navel)):
            if k is not None:
                # The keypoint rule (dfpe.keypoints): a point kept within the tolerance outside
                # its box goes onto the box edge, so the label says what the convention means.
                kp[i, j] = (*clamp_xy(k.x, k.y, f.box), 2.0 if k.visible else 1.0)
    scale = np.array([width, height, width, height], dtype=np.float64)
    b = np.clip(box, 0.0, scale) / scale
    out[:, 0] = np.where(front | single_class, 0.0, 1.0)
    out[:, 1] = (b[:, 0] + b[:, 2]) / 2.0
    out[:, 2] = (b[:, 1] + b[:, 3]) / 2.0
    out[:, 3] = b[:, 2] - b[:, 0]
    out[:, 4] = b[:, 3] - b[:, 1]
    present = kp[:, :, 2] > 0
    xy = np.clip(kp[:, :, :2] / np.array([width, height], dtype=np.float64), 0.0, 1.0)
    triple = np.where(present[:, :, None], np.concatenate([xy, kp[:, :, 2:]], axis=2), 0.0).reshape(n, 6)
    out[front, 5:11] = triple[front]
    out[~front, 11:17] = triple[~front]
    return out


_ROW_FORMAT = " ".join("%d" if i in _INT_COLUMNS else "%.9f" for i in range(COLUMNS))
# Zeros ending a token after its decimal point (every float token has one; integer tokens
# are 0, 1 or 2 and are never touched), then a point left bare.
_TRAILING_ZEROS = re.compile(r"(?:(?<=\.)|(?<=[1-9]))0+(?= |$)")
_BARE_POINT = re.compile(r"\.(?= |$)")


def _row_text(row: np.ndarray) -> str:
    """One label line: 9 decimals, trailing zeros dropped (``0.500000000`` → ``0.5``, ``0 0 0``)."""
    text = _ROW_FORMAT % tuple(row.tolist())
    return _BARE_POINT.sub("", _TRAILING_ZEROS.sub("", text))


def fruits_to_yolo_lines(fruits: Iterable[Fruit], width: int, height: int, single_class: bool = False) -> list[str]:
    """One 17-number line per fruit (Algorithm 1)."""
    return [_row_text(r) for r in fruits_to_array(fruits, width, height, single_class)]


def validate_yolo_labels(text: str, nc: int, path: str | Path = "<labels>") -> list[str]:
    """Problems Ultralytics' label checker would refuse (plus NaN/inf, box sanity, v ∈ {0,1,2}).

    Empty list = valid. Each problem names the file and the line.
    """
    return [] if _all_valid(text, nc) else _problems(text, nc, path)


def _problems(text: str, nc: int, path: str | Path) -> list[str]:
    """The line-by-line validator that words every problem (the slow path)."""
    problems: list[str] = []
    if len(text) > MAX_LABEL_BYTES:
        return [f"{path}: label file is {len(text):,} characters, more than {MAX_LABEL_BYTES:,}"]
    seen: dict[tuple[float, ...], int] = {}
    lines = text.splitlines()
    if len(lines) > MAX_LABEL_LINES:
        return [f"{path}: {len(lines):,} lines, more than {MAX_LABEL_LINES:,}"]
    for ln, line in enumerate(lines, 1):
        if len(problems) >= 50:
            problems.append(f"{path}: … further problems not listed")
            break
        parts = line.split()
        if not parts:
            continue
        where = f"{path}:{ln}"
        if len(parts) != COLUMNS:
            problems.append(f"{where}: {len(parts)} values, expected {COLUMNS} (class, box, 4 keypoints × 3)")
            continue
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            bad = next(p for p in parts if not _is_float(p))
            problems.append(f"{where}: {bad[:40]!r} is not a number")
            continue
        if not all(math.isfinite(v) for v in vals):
            problems.append(f"{where}: non-finite value (NaN or inf)")
            continue
        cls, cx, cy, w, h = vals[:5]
        if cls != int(cls) or not 0 <= cls < nc:
            problems.append(f"{where}: class {parts[0]} is not an integer in [0, {nc - 1}] (nc = {nc})")
        if min(vals) < -TOLERANCE:
            problems.append(f"{where}: negative value {min(vals):g} (below -{TOLERANCE})")
        kxy = [vals[5 + 3 * k + j] for k in range(NUM_KEYPOINTS) for j in (0, 1)]
        if max(kxy) > 1 + TOLERANCE:
            problems.append(f"{where}: keypoint coordinate {max(kxy):g} > {1 + TOLERANCE} (not normalised?)")
        if not (w > 0 and h > 0):
            problems.append(f"{where}: box width/height {w:g} x {h:g} must be > 0")
        elif (cx - w / 2 < -TOLERANCE or cy - h / 2 < -TOLERANCE or cx + w / 2 > 1 + TOLERANCE
              or cy + h / 2 > 1 + TOLERANCE):
            problems.append(f"{where}: box ({cx:g}, {cy:g}, {w:g}, {h:g}) extends outside the image")
        vis = [vals[7 + 3 * k] for k in range(NUM_KEYPOINTS)]
        if any(v not in (0.0, 1.0, 2.0) for v in vis):
            problems.append(f"{where}: keypoint visibility {vis} must each be 0, 1 or 2")
        key = tuple(np.float32(vals).tolist())  # Ultralytics compares float32 rows
        if key in seen:
            problems.append(f"{where}: duplicates line {seen[key]}")
        else:
            seen[key] = ln
    return problems


def _as_line(problem: str, path: str | Path) -> str:
    """'path:3: msg' → 'line 3: msg' (the error already names the file)."""
    rest = problem.removeprefix(f"{path}:")
    head, sep, tail = rest.partition(": ")
    return f"line {head}: {tail}" if sep and head.isdigit() else rest.strip()


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def parse_yolo_labels(text: str, width: int, height: int, path: str | Path = "<labels>", nc: int = 2) -> list[Fruit]:
    """Decode label lines back into fruits; FormatError naming file and line on anything wrong.

    nc = 2: the class gives the orientation and must agree with the filled slot pair.
    nc = 1: the filled slot pair gives it; a line with no keypoints at all is taken as front.
    """
    problems = validate_yolo_labels(text, nc, path)
    if problems:
        raise FormatError(path, "; ".join(_as_line(p, path) for p in problems[:5])
                          + (f" (and {len(problems) - 5} more)" if len(problems) > 5 else ""))
    fruits: list[Fruit] = []
    size = np.array([width, height], dtype=np.float64)
    for ln, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        v = np.array([float(p) for p in parts])
        where = f"line {ln}"
        front_filled = v[7] > 0 or v[10] > 0
        back_filled = v[13] > 0 or v[16] > 0
        if front_filled and back_filled:
            raise FormatError(path, f"{where}: both slot pairs (k1/k2 front, k3/k4 back) hold keypoints")
        if nc >= 2:
            front = int(v[0]) == 0
            if front and back_filled:
                raise FormatError(path, f"{where}: class 0 (fruit_front) but keypoints in the back slots k3/k4")
            if not front and front_filled:
                raise FormatError(path, f"{where}: class 1 (fruit_back) but keypoints in the front slots k1/k2")
        else:
            front = not back_filled
        cx, cy, w, h = v[1:5]
        x1, x2 = np.clip([(cx - w / 2) * width, (cx + w / 2) * width], 0, width)
        y1, y2 = np.clip([(cy - h / 2) * height, (cy + h / 2) * height], 0, height)
        base = _FRONT_SLOTS if front else _BACK_SLOTS
        kps: list[Keypoint | None] = []
        try:
            box = Box(x1=float(x1), y1=float(y1), x2=float(x2), y2=float(y2))
            for name, c in zip(("stem", "navel"), base):
                if v[c + 2] == 0:
                    kps.append(None)
                    continue
                x, y = (v[c:c + 2] * size).tolist()
                kp = Keypoint(x=x, y=y, visible=_V[int(v[c + 2])])
                if not keeps(box, kp):
                    raise FormatError(path, f"{where}: {describe(name, kp, box)}")
                kps.append(kp)
            fruits.append(Fruit(box=box, orientation=Orientation.front if front else Orientation.back,
                                stem=kps[0], navel=kps[1]))
        except ValidationError as exc:
            raise FormatError(path, f"{where}: {exc.errors()[0].get('msg')}") from None
    return fruits


def split_key(image: ImageRecord) -> str:
    """The leakage-safe grouping key: the image's group when set, else its project path."""
    return image.group or image.path


def prepare_label(ann: Annotation, src_id: str, single_class: bool, val_fraction: float) -> PreparedLabel:
    """Everything :func:`export_yolo_dataset` decides about one image that does not depend on
    the other images (the keypoint rule, Algorithm 1's lines, the validator, the split)."""
    w, h = ann.image.width, ann.image.height
    refused = fruits_problem(ann.fruits)
    if refused is not None:
        return PreparedLabel(w, h, refused)
    rows = [_row_text(r) for r in fruits_to_array(ann.fruits, w, h, single_class)]
    unique = list(dict.fromkeys(rows))
    text = "\n".join(unique) + ("\n" if unique else "")
    problems = tuple(validate_yolo_labels(text, 1 if single_class else 2, src_id))
    return PreparedLabel(w, h, None, text, len(rows) - len(unique), problems,
                         split_of(split_key(ann.image), val_fraction), len(unique))


def _inside(root: Path, rel: Any, what: str, yaml_path: Path, base: Path | None = None) -> Path:
    if not isinstance(rel, str) or not rel:
        raise FormatError(yaml_path, f"{what} = {rel!r:.60} is not a relative folder path")
    p = ((base or root) / rel).resolve()
    if not (p == root or p.is_relative_to(root)):
        raise FormatError(yaml_path, f"{what} = {rel!r} resolves to {p}, outside the dataset folder {root}")
    return p


def read_data_yaml(dataset: str | Path) -> tuple[Path, dict[str, Any], int]:
    """(data.yaml path, its mapping, nc), with the keys this format needs checked."""
    dataset = Path(dataset)
    yml = dataset / "data.yaml" if dataset.is_dir() else dataset
    try:
        if yml.stat().st_size > 1024 * 1024:
            raise FormatError(yml, "data.yaml is larger than 1 MiB")
        data = yaml.safe_load(yml.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FormatError(yml, "file not found") from None
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise FormatError(yml, f"not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise FormatError(yml, "top level is not a mapping")
    if data.get("kpt_shape") != [NUM_KEYPOINTS, 3]:
        raise FormatError(yml, f"kpt_shape = {data.get('kpt_shape')!r}; the pseudo four-keypoint format needs [4, 3]")
    names = data.get("names")
    if isinstance(names, dict):
        nc = len(names)
    elif isinstance(names, list):
        nc = len(names)
    elif isinstance(data.get("nc"), int):
        nc = data["nc"]
    else:
        raise FormatError(yml, "no 'names' (or 'nc') to tell how many classes there are")
    if nc not in (1, 2):
        raise FormatError(yml, f"{nc} classes; the format has 2 (fruit_front, fruit_back) or 1 (dragon_fruit)")
    return yml, data, nc


def read_yolo_dataset(dataset: str | Path, errors: list[tuple[str, str]] | None = None,
                      annotator: str = "imported") -> Iterator[tuple[Annotation, Path]]:
    """Yield (annotation, image path) for every image of an Ultralytics pose dataset.

    Image folders come from data.yaml's ``train``/``val``, relative to its ``path`` (default,
    and relative to, the folder that holds data.yaml), and must lie inside that folder: a
    ``path`` elsewhere is an error (Ultralytics would train on those other images; a moved
    export says so here instead). Labels are found the
    Ultralytics way (``…/images/…`` → ``…/labels/…``, suffix ``.txt``); a missing label
    file is an image with no fruit. With ``errors`` given, a bad image or label is appended
    there as (file, reason) and skipped; without, the FormatError is raised.
    """
    yml, data, nc = read_data_yaml(dataset)
    root = yml.parent.resolve()
    base = root
    if data.get("path") is not None:
        given = data["path"]
        if not isinstance(given, str) or not given:
            raise FormatError(yml, f"path = {given!r:.60} is not a folder path")
        base = (root / given).resolve()
        if not (base == root or base.is_relative_to(root)):
            raise FormatError(yml, f"path = {given!r} lies outside the dataset folder {root} (was the dataset moved?); "
                                   f"set it to that folder or remove it")
    seen: set[Path] = set()
    for key in ("train", "val"):
        if key not in data:
            continue
        folder = _inside(root, data[key], key, yml, base)
        if folder in seen:
            continue
        seen.add(folder)
        if not folder.is_dir():
            raise FormatError(yml, f"{key} folder {folder} does not exist")
        # Regular files only (is_file follows links): a FIFO named x.jpg would block the reader.
        for img in sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMG_FORMATS and p.is_file()):
            rel_img = img.relative_to(root).as_posix()
            parts = rel_img.rsplit("images/", 1)
            label = root / ("labels/".join(parts) if len(parts) == 2 else rel_img)
            label = label.with_suffix(".txt")
            try:
                w, h = image_size(img)
                text = ""
                if label.is_file():
                    if label.stat().st_size > MAX_LABEL_BYTES:
                        raise FormatError(label, f"label file larger than {MAX_LABEL_BYTES:,} bytes")
                    try:
                        text = label.read_text(encoding="utf-8")
                    except UnicodeDecodeError as exc:
                        raise FormatError(label, f"not UTF-8 text: {exc.reason}") from None
                fruits = parse_yolo_labels(text, w, h, label, nc=nc)
                fruits = [f.model_copy(update={"annotator": annotator}) for f in fruits]
                ann = Annotation(image=ImageRecord(path=rel_img, width=w, height=h), annotator=annotator, fruits=fruits)
            except (FormatError, ImageError) as exc:
                if errors is None:
                    raise
                errors.append((exc.path, exc.reason))
                continue
            except ValidationError as exc:
                if errors is None:
                    raise FormatError(label, str(exc.errors()[0].get("msg"))) from None
                errors.append((str(label), str(exc.errors()[0].get("msg"))))
                continue
            yield ann, img
