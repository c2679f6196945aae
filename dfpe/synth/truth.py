"""Ground truth of a rendered image: the true 3D pose of every fruit and the camera.

Angles follow DESIGN §4: ``direction_deg`` φ is the stem→navel direction as seen,
counter-clockwise from the image's horizontal axis, in (-180, 180]; ``roll_deg`` θ is that
line's inclination in (-90, 90]; ``yaw_deg`` ψ is signed, positive for a front fruit (the
navel toward the camera). Each is given twice: relative to the optical axis (the camera
frame) and relative to the viewing ray through the fruit's centre (``*_ray``), which is
what the geometry measures from one fruit's silhouette. For the orthographic camera the
two coincide.

Renderer v2 adds, per fruit, ``ripeness``, ``body_box``, ``label_box``, ``remnant`` and
``unlabelled_reason``, and per image ``renderer``, ``label_stages`` and ``effects``; these
keys are left out of files where unset, so v1 files are what they always were.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from ..errors import FormatError
from ..schema import CameraIntrinsics, Orientation

TRUTH_VERSION = 1


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class CameraTruth(_Model):
    model: Literal["ortho", "pinhole"]
    width: int
    height: int
    #: Pinhole intrinsics in pixels (None for the orthographic camera).
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    hfov_deg: float | None = None
    #: World units of centres and semi-axes: pixels (ortho) or metres (pinhole).
    units: Literal["px", "m"]

    def intrinsics(self) -> CameraIntrinsics | None:
        if self.model == "ortho":
            return None
        return CameraIntrinsics(fx=self.fx, fy=self.fy, cx=self.cx, cy=self.cy)


class KeypointTruth(_Model):
    x: float
    y: float
    visible: bool
    #: The pole lies on the far side of the fruit, hidden by the fruit's own body.
    self_hidden: bool
    #: What covers the keypoint's pixel, if anything: a front leaf or branch, another fruit.
    covered_by: Literal["leaf", "branch", "fruit"] | None = None


class FruitTruth(_Model):
    index: int
    #: Position in the label file's list of fruits; None where the fruit is not labelled.
    label_index: int | None
    ignored: bool
    ignored_reason: str | None = None
    orientation: Orientation
    m: float
    semi_axes: tuple[float, float]  #: (A, B): semi-major (along the axis) and semi-minor
    centre: tuple[float, float, float]  #: camera frame
    axis: tuple[float, float, float]  #: unit stem→navel direction, camera frame
    direction_deg: float
    roll_deg: float
    yaw_deg: float
    direction_ray_deg: float
    roll_ray_deg: float
    yaw_ray_deg: float
    box: tuple[float, float, float, float]  #: the label's box (x1, y1, x2, y2): v1 the exact silhouette extent, v2 the labeller's box; clipped to the frame
    stem: KeypointTruth
    navel: KeypointTruth
    #: The fruit's length 2A in pixels as sampled (side-on; for the pinhole camera at the
    #: fruit's distance on the optical axis): a size for binning.
    length_px: float
    occlusion: float = Field(ge=0.0, le=1.0)  #: fraction of the silhouette hidden
    # Renderer v2 only (absent from v1 files, which stay byte-identical):
    #: unripe | turning | ripe | yellow (the yellow variety, ripe)
    ripeness: Literal["unripe", "turning", "ripe", "yellow"] | None = None
    #: the spheroid's silhouette box, unclipped (what the pose geometry assumes)
    body_box: tuple[float, float, float, float] | None = None
    #: the labeller's box, bracts included, unclipped (``box`` is this clipped to the frame)
    label_box: tuple[float, float, float, float] | None = None
    #: why a fruit that is rendered and not hidden carries no label (its ripeness stage is
    #: not one of the label stages): it is background to a detector, not an ignored region
    unlabelled_reason: str | None = None
    #: a dried flower remnant hangs from its navel
    remnant: bool | None = None


class LightTruth(_Model):
    direction: Literal["front", "side", "back"]
    strength: Literal["weak", "moderate", "strong"]
    vector: tuple[float, float, float]


class ImageTruth(_Model):
    version: int = TRUTH_VERSION
    generator: str = "dfpe.synth"
    name: str
    seed: int
    index: int
    image: str  #: the image file, relative to the truth file
    camera: CameraTruth
    light: LightTruth
    background: str
    fruits: list[FruitTruth]
    # Renderer v2 only (absent from v1 files):
    renderer: str | None = None
    label_stages: list[str] | None = None
    effects: dict[str, float | int | list[float]] | None = None

    @property
    def labelled(self) -> list[FruitTruth]:
        return sorted((f for f in self.fruits if f.label_index is not None), key=lambda f: f.label_index)

    def dumps(self) -> str:
        doc = self.model_dump(mode="json")
        # v2-only fields are left out where unset, so v1 truth files stay byte-identical
        for k in V2_IMAGE_KEYS:
            if doc[k] is None:
                del doc[k]
        for f in doc["fruits"]:
            for k in V2_FRUIT_KEYS:
                if f[k] is None:
                    del f[k]
        return json.dumps(doc, indent=1, sort_keys=False) + "\n"


V2_IMAGE_KEYS = ("renderer", "label_stages", "effects")
V2_FRUIT_KEYS = ("ripeness", "body_box", "label_box", "unlabelled_reason", "remnant")


def read_truth(path: str | Path) -> ImageTruth:
    """One truth file, or a FormatError naming it."""
    from dfpe.formats.labelme import load_json_bytes

    p = Path(path)
    try:
        # Our JSON loader: a key given twice is refused, not silently the last one.
        return ImageTruth.model_validate(load_json_bytes(p.read_bytes(), p))
    except OSError as exc:
        raise FormatError(p, f"cannot read: {exc.strerror or exc}") from exc
    except ValueError as exc:
        raise FormatError(p, f"not a dfpe.synth ground-truth file: {exc}") from exc
