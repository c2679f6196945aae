"""COCO keypoints (DESIGN §5), in the form pycocotools evaluates.

Two categories by default, ``fruit_front`` (id 1) and ``fruit_back`` (id 2), each with
keypoints ``["stem", "navel"]`` and skeleton ``[[1, 2]]``; or one category ``dragon_fruit``
with the orientation in the annotation's ``attributes`` (CVAT's convention). Every
annotation carries ``attributes.orientation`` either way, so a reader never guesses.
``bbox`` is ``[x, y, w, h]`` in pixels (floats kept), ``area`` the box area, ``v`` 2 visible,
1 occluded, 0 absent (then x = y = 0).
"""

from __future__ import annotations

import json
import math
from array import array
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from dfpe.errors import FormatError
from dfpe.formats.labelme import _load_json_limited, _unique_keys
from dfpe.fsutil import atomic_write_text
from dfpe.keypoints import describe, keeps
from dfpe.schema import MAX_FRUITS_PER_IMAGE, Annotation, Box, Fruit, ImageRecord, Keypoint, Orientation

KEYPOINTS = ["stem", "navel"]
SKELETON = [[1, 2]]
MAX_COCO_BYTES = 1024 * 1024 * 1024
MAX_COORD = 1e6
_ORIENTATION_BY_NAME = {"fruit_front": Orientation.front, "fruit_back": Orientation.back}


def _category(cid: int, name: str) -> dict[str, Any]:
    return {"id": cid, "name": name, "supercategory": "dragon_fruit", "keypoints": list(KEYPOINTS),
            "skeleton": [list(s) for s in SKELETON]}


def _kp(k: Keypoint | None) -> list[float]:
    if k is None:
        return [0.0, 0.0, 0]
    return [k.x, k.y, 2 if k.visible else 1]


def to_coco(items: Iterable[tuple[Annotation, str | Path] | Annotation], single_category: bool = False) -> dict[str, Any]:
    """A COCO keypoints document; ``items`` are annotations or (annotation, file_name)."""
    if single_category:
        categories = [_category(1, "dragon_fruit")]
    else:
        categories = [_category(1, "fruit_front"), _category(2, "fruit_back")]
    images: list[dict[str, Any]] = []
    anns: list[dict[str, Any]] = []
    for image_id, item in enumerate(items, 1):
        ann, name = (item, item.image.path) if isinstance(item, Annotation) else (item[0], item[1])
        file_name = name.as_posix() if isinstance(name, Path) else str(name)
        images.append({"id": image_id, "file_name": file_name, "width": ann.image.width, "height": ann.image.height})
        for f in ann.fruits:
            b = f.box
            kps = _kp(f.stem) + _kp(f.navel)
            anns.append({
                "id": len(anns) + 1,
                "image_id": image_id,
                "category_id": 1 if single_category or f.orientation is Orientation.front else 2,
                "bbox": [b.x1, b.y1, b.width, b.height],
                "area": b.area,
                "iscrowd": 0,
                "keypoints": kps,
                "num_keypoints": int(kps[2] > 0) + int(kps[5] > 0),
                "attributes": {"orientation": f.orientation.value},
            })
    return {
        "info": {"description": "DFPE Studio export (dragon-fruit pose keypoints)", "version": "1.0"},
        "licenses": [],
        "images": images,
        "annotations": anns,
        "categories": categories,
    }


def write_coco(path: str | Path, items: Iterable[tuple[Annotation, str | Path] | Annotation],
               single_category: bool = False) -> None:
    """Write :func:`to_coco` atomically."""
    doc = to_coco(items, single_category)
    atomic_write_text(Path(path), json.dumps(doc, ensure_ascii=False, allow_nan=False) + "\n")


def _num(v: Any, path: Path, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise FormatError(path, f"{where} = {v!r:.60} is not a number")
    f = float(v) if abs(v) <= MAX_COORD else math.inf
    if not math.isfinite(f):
        raise FormatError(path, f"{where} = {v!r:.60} is out of range or not finite")
    return f


def _int(v: Any, path: Path, where: str, lo: int = 0) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo or v > 2**53:
        raise FormatError(path, f"{where} = {v!r:.60} is not an integer ≥ {lo}")
    return v


def _list(doc: dict[str, Any], key: str, path: Path) -> list[Any]:
    v = doc.get(key)
    if not isinstance(v, list):
        raise FormatError(path, f"'{key}' is missing or not a list")
    return v


def _categories(doc: dict[str, Any], path: Path) -> dict[int, tuple[Orientation | None, int, int]]:
    """category id → (fixed orientation or None = from attributes, stem index, navel index)."""
    out: dict[int, tuple[Orientation | None, int, int]] = {}
    for i, c in enumerate(_list(doc, "categories", path)):
        where = f"categories[{i}]"
        if not isinstance(c, dict):
            raise FormatError(path, f"{where} is not an object")
        cid = _int(c.get("id"), path, f"{where}.id")
        names = c.get("keypoints")
        if not isinstance(names, list) or "stem" not in names or "navel" not in names:
            raise FormatError(path, f"{where}.keypoints = {names!r:.80} must list 'stem' and 'navel'")
        name = c.get("name")
        out[cid] = (_ORIENTATION_BY_NAME.get(name) if isinstance(name, str) else None,
                    names.index("stem"), names.index("navel"))
        if len(names) > 100:
            raise FormatError(path, f"{where}: {len(names)} keypoints; at most 100")
    if not out:
        raise FormatError(path, "no categories")
    return out


class _Ann:
    """One annotation, compacted as it is parsed: a 200 MB file of a million annotations
    would be ~4 GB as dicts of lists of floats. Numbers that are all plain go into
    ``array('d')``; anything else stays as parsed, for the checks to word the error."""

    __slots__ = ("id", "image_id", "category_id", "iscrowd", "orientation", "bbox", "keypoints")

    def __init__(self, d: dict[str, Any]) -> None:
        self.id = d.get("id")
        self.image_id = d.get("image_id")
        self.category_id = d.get("category_id")
        self.iscrowd = d.get("iscrowd", 0)
        attrs = d.get("attributes")
        self.orientation = attrs.get("orientation") if isinstance(attrs, dict) else None
        bbox = d.get("bbox")
        self.bbox = _pack(bbox) if type(bbox) is list and len(bbox) == 4 else bbox
        self.keypoints = _pack(d.get("keypoints", []))


def _pack(v: Any) -> Any:
    if type(v) is list and all(type(x) is float or type(x) is int for x in v):
        try:
            return array("d", v)
        except OverflowError:  # an integer too big for a double: the range check words it
            return v
    return v


def _coco_object(pairs: list[tuple[str, Any]]) -> Any:
    """json's object_pairs_hook for COCO: duplicate keys refused, annotations compacted."""
    d = _unique_keys(pairs)
    if "bbox" in d and "image_id" in d:
        return _Ann(d)
    return d


def _fruit(a: _Ann, cats: dict[int, tuple[Orientation | None, int, int]], path: Path, where: str,
           annotator: str) -> Fruit:
    cid = _int(a.category_id, path, f"{where}.category_id")
    if cid not in cats:
        raise FormatError(path, f"{where}.category_id {cid} is not a declared category")
    fixed, si, ni = cats[cid]
    orient = a.orientation
    if fixed is None:
        if orient not in ("front", "back"):
            raise FormatError(path, f"{where}: category {cid} needs attributes.orientation 'front' or 'back', "
                                    f"got {orient!r:.40}")
        fixed = Orientation(orient)
    elif orient is not None and orient != fixed.value:
        raise FormatError(path, f"{where}: attributes.orientation {orient!r:.40} contradicts its category ({fixed.value})")
    bbox = a.bbox
    if type(bbox) is array and all(-MAX_COORD <= v <= MAX_COORD for v in bbox):  # packed, in range, not NaN
        x, y, w, h = bbox
    else:
        if not isinstance(bbox, (list, array)) or len(bbox) != 4:
            raise FormatError(path, f"{where}.bbox = {_shown(bbox)} is not [x, y, w, h]")
        x, y, w, h = (_num(v, path, f"{where}.bbox[{i}]") for i, v in enumerate(bbox))
    if not (w > 0 and h > 0):
        raise FormatError(path, f"{where}.bbox has width/height {w:g} x {h:g}; both must be > 0")
    kps = a.keypoints
    if not isinstance(kps, (list, array)) or len(kps) % 3 or len(kps) // 3 <= max(si, ni):
        raise FormatError(path, f"{where}.keypoints has {len(kps) if isinstance(kps, (list, array)) else '?'} values; "
                                "expected 3 per declared keypoint")
    try:
        box = Box(x1=x, y1=y, x2=x + w, y2=y + h)
        points: list[Keypoint | None] = []
        for name, k in (("stem", si), ("navel", ni)):
            kx, ky = kps[3 * k], kps[3 * k + 1]
            if not (type(kps) is array and -MAX_COORD <= kx <= MAX_COORD and -MAX_COORD <= ky <= MAX_COORD):
                kx = _num(kx, path, f"{where}.keypoints[{3 * k}]")
                ky = _num(ky, path, f"{where}.keypoints[{3 * k + 1}]")
            v = kps[3 * k + 2]
            if v not in (0, 1, 2) or isinstance(v, bool):
                raise FormatError(path, f"{where}: {name} visibility {v!r:.20} must be 0, 1 or 2")
            if v == 0:
                points.append(None)
                continue
            kp = Keypoint(x=kx, y=ky, visible=v == 2)
            if not keeps(box, kp):
                raise FormatError(path, f"{where}: {describe(name, kp, box)}")
            points.append(kp)
        return Fruit(box=box, orientation=fixed, stem=points[0], navel=points[1], annotator=annotator)
    except ValidationError as exc:
        raise FormatError(path, f"{where}: {exc.errors()[0].get('msg')}") from None


def _shown(v: Any) -> str:
    return f"{(list(v) if isinstance(v, array) else v)!r:.80}"


def iter_coco(path: str | Path, errors: list[tuple[str, str]] | None = None, warnings: list[str] | None = None,
              annotator: str = "imported") -> Iterator[tuple[Annotation, str]]:
    """(annotation, image file_name) per image of a COCO keypoints file, one image at a time.

    The file is checked whole before the first image is yielded: a structural problem (not
    JSON, a key given twice, no categories, an image or annotation id used twice…) raises
    FormatError. A problem confined to one image (a bad annotation, more than
    ``MAX_FRUITS_PER_IMAGE`` fruits) raises too, unless ``errors`` is given: then that
    image is left out whole and (``path#file_name``, reason) appended. Crowd annotations
    are not fruits: skipped, with a warning. Memory: the file's text plus a compact record
    per annotation (about 3× the file at a million annotations; BENCHMARKS.md, "coco_memory").
    """
    path = Path(path)
    doc = _load_json_limited(path, MAX_COCO_BYTES, _coco_object)
    if not isinstance(doc, dict):
        raise FormatError(path, f"top level is a JSON {'object with bbox' if isinstance(doc, _Ann) else type(doc).__name__}, "
                                "not the COCO object")
    cats = _categories(doc, path)
    images: dict[int, dict[str, Any]] = {}
    for i, im in enumerate(_list(doc, "images", path)):
        if not isinstance(im, dict):
            raise FormatError(path, f"images[{i}] is not an object")
        iid = _int(im.get("id"), path, f"images[{i}].id")
        if iid in images:
            raise FormatError(path, f"images[{i}].id {iid} is used twice")
        if not isinstance(im.get("file_name"), str):
            raise FormatError(path, f"images[{i}].file_name is missing or not a string")
        _int(im.get("width"), path, f"images[{i}].width", 1)
        _int(im.get("height"), path, f"images[{i}].height", 1)
        images[iid] = im
    anns = _list(doc, "annotations", path)
    del doc
    per_image: dict[int, list[int]] = {iid: [] for iid in images}
    ids: dict[Any, int] = {}
    for j, a in enumerate(anns):
        if isinstance(a, dict):  # an annotation without bbox or image_id: the checks word it
            a = anns[j] = _Ann(a)
        elif not isinstance(a, _Ann):
            raise FormatError(path, f"annotations[{j}] is not an object")
        if a.id is not None:
            aid = _int(a.id, path, f"annotations[{j}].id")
            first = ids.setdefault(aid, j)
            if first != j:
                raise FormatError(path, f"annotations[{j}].id {aid} is used twice (first by annotations[{first}])")
        iid = a.image_id
        if isinstance(iid, bool) or iid not in per_image:
            raise FormatError(path, f"annotations[{j}].image_id {iid!r:.40} is not an image id")
        if a.iscrowd:
            if warnings is not None:
                warnings.append(f"{path}: annotations[{j}] is a crowd region, not a fruit; skipped")
            continue
        per_image[iid].append(j)
    del ids
    return _images(path, images, per_image, anns, cats, errors, annotator)


def _images(path: Path, images: dict[int, dict[str, Any]], per_image: dict[int, list[int]], anns: list[Any],
            cats: dict[int, tuple[Orientation | None, int, int]], errors: list[tuple[str, str]] | None,
            annotator: str) -> Iterator[tuple[Annotation, str]]:
    for iid, im in images.items():
        try:
            js = per_image.pop(iid)
            if len(js) > MAX_FRUITS_PER_IMAGE:
                raise FormatError(path, f"image {im['file_name']!r:.80} has {len(js):,} fruits, more than the "
                                        f"{MAX_FRUITS_PER_IMAGE:,} allowed per image")
            fruits = [_fruit(anns[j], cats, path, f"annotations[{j}]", annotator) for j in js]
            try:
                ann = Annotation(image=ImageRecord(path=im["file_name"], width=im["width"], height=im["height"]),
                                 annotator=annotator, fruits=fruits)
            except ValidationError as exc:
                err = exc.errors()[0]
                loc = ".".join(str(x) for x in err.get("loc", ()))
                raise FormatError(path, f"image {im['file_name']!r:.80}: {loc + ': ' if loc else ''}{err.get('msg')}") from None
        except FormatError as exc:
            if errors is None:
                raise
            errors.append((f"{path}#{im['file_name']}", exc.reason))
            continue
        finally:
            for j in js:
                anns[j] = None  # each record freed once its image is built
        yield ann, im["file_name"]


def read_coco(path: str | Path, errors: list[tuple[str, str]] | None = None, warnings: list[str] | None = None,
              annotator: str = "imported") -> list[tuple[Annotation, str]]:
    """:func:`iter_coco` as a list (every image's fruits in memory at once: fine for
    thousands of images; stream the big ones)."""
    return list(iter_coco(path, errors, warnings, annotator))
