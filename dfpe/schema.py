"""Pydantic models at the library's boundaries (DESIGN §3).

Coordinates are floats in pixels of the *displayed* image (EXIF orientation applied),
origin top-left, u right, v down. Everything inside the library converts these models to
plain numpy arrays (``dfpe.geometry.fruits_to_arrays``) and back.
"""

from __future__ import annotations

import math
from datetime import datetime, timezone
from enum import Enum
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

#: How far (pixels) a box or keypoint may stray outside the image or its box before it is
#: rejected: rounding in other tools routinely puts a corner half a pixel outside.
EDGE_TOLERANCE_PX = 2.0
#: At most this many fruits in one image's annotation: far beyond any orchard photo, and a
#: hostile file's million "fruits" stop at the reader instead of becoming one revision.
MAX_FRUITS_PER_IMAGE = 1000

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


class Orientation(str, Enum):
    """Front: the navel is nearer the camera. Back: the stem is nearer."""

    front = "front"
    back = "back"


class Provenance(str, Enum):
    manual = "manual"
    model = "model"
    consensus = "consensus"


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Keypoint(_Frozen):
    x: FiniteFloat
    y: FiniteFloat
    visible: bool = True
    #: Model confidence of the point itself (None for manual labels).
    confidence: FiniteFloat | None = Field(default=None, ge=0.0, le=1.0)


class Box(_Frozen):
    x1: FiniteFloat
    y1: FiniteFloat
    x2: FiniteFloat
    y2: FiniteFloat

    @model_validator(mode="after")
    def _ordered(self) -> "Box":
        if not self.x1 < self.x2:
            raise ValueError(f"box x1 = {self.x1!r} must be < x2 = {self.x2!r} (inverted or empty box)")
        if not self.y1 < self.y2:
            raise ValueError(f"box y1 = {self.y1!r} must be < y2 = {self.y2!r} (inverted or empty box)")
        return self

    @classmethod
    def from_corners(cls, p: tuple[float, float], q: tuple[float, float]) -> "Box":
        """A box from two opposite corners in any order (LabelMe stores them so)."""
        return cls(x1=min(p[0], q[0]), y1=min(p[1], q[1]), x2=max(p[0], q[0]), y2=max(p[1], q[1]))

    @property
    def width(self) -> float:
        return self.x2 - self.x1

    @property
    def height(self) -> float:
        return self.y2 - self.y1

    @property
    def area(self) -> float:
        return self.width * self.height

    def contains(self, kp: Keypoint, tol: float = EDGE_TOLERANCE_PX) -> bool:
        return self.x1 - tol <= kp.x <= self.x2 + tol and self.y1 - tol <= kp.y <= self.y2 + tol

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.x1, self.y1, self.x2, self.y2)


class Fruit(_Frozen):
    box: Box
    orientation: Orientation
    stem: Keypoint | None = None
    navel: Keypoint | None = None
    provenance: Provenance = Provenance.manual
    #: Who drew it (an annotation has one author, but consensus may mix sources).
    annotator: str | None = None
    #: Detector confidence for the whole fruit (None for manual labels).
    confidence: FiniteFloat | None = Field(default=None, ge=0.0, le=1.0)

    @field_validator("orientation", mode="before")
    @classmethod
    def _orientation(cls, v: Any) -> Any:
        if isinstance(v, Orientation):
            return v
        if isinstance(v, str) and v in Orientation.__members__:
            return v
        raise ValueError(f"orientation = {v!r} is not one of 'front', 'back'")


class ImageRecord(_Frozen):
    #: POSIX path relative to the project (or to the folder the file came from).
    path: str
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    sha256: str | None = None
    #: Leakage-safe split key: images of one group always land in the same split.
    group: str | None = None

    @field_validator("path")
    @classmethod
    def _relative(cls, v: str) -> str:
        if not v or v.startswith("/") or "\\" in v or any(part == ".." for part in v.split("/")):
            raise ValueError(f"path = {v!r} must be a relative POSIX path inside the project")
        return v


def _check_inside(fruit: Fruit, i: int, width: int, height: int, tol: float) -> None:
    b = fruit.box
    if b.x1 < -tol or b.y1 < -tol or b.x2 > width + tol or b.y2 > height + tol:
        raise ValueError(
            f"fruits[{i}].box = ({b.x1:g}, {b.y1:g}, {b.x2:g}, {b.y2:g}) lies outside the "
            f"{width}x{height} image"
        )
    for name in ("stem", "navel"):
        kp: Keypoint | None = getattr(fruit, name)
        if kp is not None and not (-tol <= kp.x <= width + tol and -tol <= kp.y <= height + tol):
            raise ValueError(
                f"fruits[{i}].{name} = ({kp.x:g}, {kp.y:g}) lies outside the {width}x{height} image"
            )


class Annotation(_Frozen):
    """One annotator's complete set of fruits for one image at one revision."""

    image: ImageRecord
    annotator: str = Field(min_length=1)
    fruits: list[Fruit] = Field(default_factory=list)
    provenance: Provenance = Provenance.manual
    created_at: datetime = Field(default_factory=lambda: datetime.now(timezone.utc))

    @model_validator(mode="after")
    def _inside_image(self) -> "Annotation":
        if len(self.fruits) > MAX_FRUITS_PER_IMAGE:
            raise ValueError(f"{len(self.fruits):,} fruits in one image, more than the {MAX_FRUITS_PER_IMAGE:,} allowed")
        for i, fruit in enumerate(self.fruits):
            _check_inside(fruit, i, self.image.width, self.image.height, EDGE_TOLERANCE_PX)
        return self


class ProjectSettings(_Frozen):
    """Per-project settings; they live in the project database."""

    #: 3D major/minor axis ratio of the variety (DESIGN §4).
    m: FiniteFloat = Field(default=1.4, gt=1.0, le=3.0)
    #: Pixel uncertainty of a manual label, propagated into the yaw interval.
    pixel_sigma: FiniteFloat = Field(default=1.0, ge=0.0, le=50.0)
    label_front: str = "fruit_front"
    label_back: str = "fruit_back"
    # Review (DESIGN §7).
    second_pass_fraction: FiniteFloat = Field(default=1.0, ge=0.0, le=1.0)
    second_pass_seed: int = 0
    reviewers: list[str] = Field(default_factory=list)
    dispute_iou: FiniteFloat = Field(default=0.7, ge=0.0, le=1.0)
    dispute_kp_fraction: FiniteFloat = Field(default=0.05, gt=0.0, le=1.0)
    dispute_droll_deg: FiniteFloat = Field(default=10.0, gt=0.0, le=180.0)
    #: A yaw difference is a dispute only if the two propagated |yaw| intervals are disjoint
    #: *and* it exceeds this (DESIGN §4.7: 6° is noise at yaw 5°, a dispute at 60°).
    dispute_dyaw_deg: FiniteFloat = Field(default=5.0, gt=0.0, le=180.0)
    #: Two annotators' boxes below this IoU are different fruits (each a missed_fruit dispute).
    dispute_match_iou: FiniteFloat = Field(default=0.3, gt=0.0, le=1.0)


def is_finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class CameraIntrinsics(_Frozen):
    """Pinhole intrinsics in pixels; with them the pose axis is perspective-corrected."""

    fx: FiniteFloat = Field(gt=0)
    fy: FiniteFloat = Field(gt=0)
    cx: FiniteFloat
    cy: FiniteFloat

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> "CameraIntrinsics":
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(fx=f, fy=f, cx=width / 2.0, cy=height / 2.0)
