"""Edits to one image's fruit list: pure functions, every result re-validated by pydantic.

Anything a browser sends (a rectangle, a click, a drag position) passes through here before
it can reach the store, so impossible values (NaN, inverted boxes, points far outside the
image) become a ``ValueError`` here, never a bad revision. Positions are clamped to the
image: dragging a point past the edge pins it to the edge.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

from dfpe.schema import Box, Fruit, Keypoint, Orientation, Provenance

KeypointName = Literal["stem", "navel"]

#: Boxes smaller than this (pixels, either side) are taken for a mis-click, not a fruit.
MIN_BOX_PX = 3.0


def confidence(fruit: Fruit) -> float:
    """A proposal's confidence; 1 for one that carries none (it passes any threshold)."""
    return fruit.confidence if fruit.confidence is not None else 1.0


def _finite(*values: float) -> None:
    for v in values:
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"coordinate {v!r} is not a finite number")


def clamp_point(u: float, v: float, width: int, height: int) -> tuple[float, float]:
    _finite(u, v)
    return (min(max(float(u), 0.0), float(width)), min(max(float(v), 0.0), float(height)))


def _rebuild(fruit: Fruit, **changes: Any) -> Fruit:
    data = fruit.model_dump()
    data.update(changes)
    return Fruit.model_validate(data)


def replace(fruits: Sequence[Fruit], i: int, fruit: Fruit) -> list[Fruit]:
    """The list with fruit i swapped for ``fruit``."""
    _check_index(fruits, i)
    out = list(fruits)
    out[i] = fruit
    return out


def _check_index(fruits: Sequence[Fruit], i: int) -> None:
    if not isinstance(i, int) or not 0 <= i < len(fruits):
        raise ValueError(f"no fruit #{i} on this image ({len(fruits)} fruits)")


def box_from_corners(p: tuple[float, float], q: tuple[float, float], width: int, height: int) -> Box | None:
    """A box from two corners (any order), clamped to the image; None if too small to mean a fruit."""
    (x1, y1), (x2, y2) = clamp_point(*p, width, height), clamp_point(*q, width, height)
    box = (min(x1, x2), min(y1, y2), max(x1, x2), max(y1, y2))
    if box[2] - box[0] < MIN_BOX_PX or box[3] - box[1] < MIN_BOX_PX:
        return None
    return Box(x1=box[0], y1=box[1], x2=box[2], y2=box[3])


def add_fruit(fruits: Sequence[Fruit], box: Box, annotator: str, orientation: Orientation = Orientation.front) -> list[Fruit]:
    return [*fruits, Fruit(box=box, orientation=orientation, annotator=annotator, provenance=Provenance.manual)]


def set_box(fruits: Sequence[Fruit], i: int, box: Box) -> list[Fruit]:
    _check_index(fruits, i)
    return replace(fruits, i, _rebuild(fruits[i], box=box.model_dump()))


def move_fruit(fruits: Sequence[Fruit], i: int, du: float, dv: float, width: int, height: int) -> list[Fruit]:
    """Translate a box with its keypoints, stopping at the image border."""
    _check_index(fruits, i)
    _finite(du, dv)
    f = fruits[i]
    b = f.box
    du = min(max(du, -b.x1), width - b.x2)
    dv = min(max(dv, -b.y1), height - b.y2)
    changes: dict[str, Any] = {"box": {"x1": b.x1 + du, "y1": b.y1 + dv, "x2": b.x2 + du, "y2": b.y2 + dv}}
    for name in ("stem", "navel"):
        kp: Keypoint | None = getattr(f, name)
        if kp is not None:
            x, y = clamp_point(kp.x + du, kp.y + dv, width, height)
            changes[name] = {**kp.model_dump(), "x": x, "y": y}
    return replace(fruits, i, _rebuild(f, **changes))


def set_keypoint(fruits: Sequence[Fruit], i: int, which: KeypointName, u: float, v: float, width: int, height: int) -> list[Fruit]:
    _check_index(fruits, i)
    if which not in ("stem", "navel"):
        raise ValueError(f"unknown keypoint {which!r}")
    x, y = clamp_point(u, v, width, height)
    old: Keypoint | None = getattr(fruits[i], which)
    visible = True if old is None else old.visible
    return replace(fruits, i, _rebuild(fruits[i], **{which: {"x": x, "y": y, "visible": visible}}))


def toggle_visible(fruits: Sequence[Fruit], i: int, which: KeypointName) -> list[Fruit]:
    _check_index(fruits, i)
    kp: Keypoint | None = getattr(fruits[i], which)
    if kp is None:
        raise ValueError(f"fruit #{i + 1} has no {which} yet")
    return replace(fruits, i, _rebuild(fruits[i], **{which: {**kp.model_dump(), "visible": not kp.visible}}))


def toggle_orientation(fruits: Sequence[Fruit], i: int) -> list[Fruit]:
    _check_index(fruits, i)
    new = Orientation.back if fruits[i].orientation is Orientation.front else Orientation.front
    return replace(fruits, i, _rebuild(fruits[i], orientation=new))


def delete(fruits: Sequence[Fruit], i: int) -> list[Fruit]:
    _check_index(fruits, i)
    return [f for j, f in enumerate(fruits) if j != i]


def fruit_at(fruits: Sequence[Fruit], u: float, v: float, tol: float = 2.0) -> int | None:
    """The smallest box containing (u, v): nested fruits pick the inner one."""
    hits = [
        (f.box.area, i)
        for i, f in enumerate(fruits)
        if f.box.x1 - tol <= u <= f.box.x2 + tol and f.box.y1 - tol <= v <= f.box.y2 + tol
    ]
    return min(hits)[1] if hits else None


def adopt(fruit: Fruit, annotator: str) -> Fruit:
    """A model proposal accepted by an annotator: theirs now, provenance ``model``."""
    return _rebuild(fruit, annotator=annotator, provenance=Provenance.model)


def copy_from(previous: Sequence[Fruit], annotator: str, width: int, height: int) -> list[Fruit]:
    """Another image's fruits for this one (labelme's keep_prev); those that do not fit are dropped."""
    out: list[Fruit] = []
    for f in previous:
        try:
            box = box_from_corners((f.box.x1, f.box.y1), (f.box.x2, f.box.y2), width, height)
            if box is None:
                continue
            changes: dict[str, Any] = {"box": box.model_dump(), "annotator": annotator}
            for name in ("stem", "navel"):
                kp = getattr(f, name)
                if kp is not None:
                    x, y = clamp_point(kp.x, kp.y, width, height)
                    changes[name] = {**kp.model_dump(), "x": x, "y": y}
            out.append(_rebuild(f, **changes))
        except ValueError:
            continue
    return out
