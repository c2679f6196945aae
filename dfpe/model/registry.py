"""One model reference everywhere (``dfpe predict``, ``dfpe eval``, ``dfpe annotate --model``,
the app's model picker).

A reference is ``default`` (the shipped weights), the name of a model registered in the
project, a DFPE checkpoint (``.pt``), or an Ultralytics YOLO-pose model: ``.onnx`` exported
with ``yolo export format=onnx`` (onnxruntime, no ultralytics needed) or a ``.pt`` when the
``ultralytics`` extra is installed. Whatever it is, it comes back as a :class:`Detector`
that yields :class:`~dfpe.model.decode.Detections` in each image's own pixels.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from dfpe.errors import DfpeError, FormatError

if TYPE_CHECKING:
    from dfpe.schema import Fruit
    from dfpe.store import Project

    from .decode import Detections

KINDS = ("dfpe", "yolo-onnx", "yolo-pt")
#: Boxes thinner than this (pixels, either side) after clipping to the image are dropped.
MIN_BOX_PX = 2.0


class Detector(Protocol):
    """What every model backend offers (``Predictor`` and ``YoloPose`` both do)."""

    precision: str
    score_threshold: float

    def predict(self, images: Sequence[NDArray[np.uint8]]) -> list[Detections]: ...

    def predict_paths(self, paths: Iterable[Path], batch: int = 4,
                      on_error: Callable[[Path, DfpeError], None] | None = None) -> Iterator[tuple[Path, tuple[int, int], Detections]]: ...


@dataclass(frozen=True)
class ModelRef:
    """A reference resolved to a file: ``name`` is what proposals record."""

    ref: str
    name: str
    path: Path
    kind: str


def kind_of_file(path: Path) -> str:
    """'dfpe', 'yolo-onnx' or 'yolo-pt', by the file's own content where the suffix is shared."""
    if not path.is_file():
        raise FormatError(path, "model file not found")
    suffix = path.suffix.lower()
    if suffix == ".onnx":
        return "yolo-onnx"
    if suffix in (".pt", ".pth"):
        from .io import load_checkpoint

        try:
            load_checkpoint(path)
            return "dfpe"
        except FormatError as exc:
            from .yolo import is_ultralytics_checkpoint

            if is_ultralytics_checkpoint(path):
                return "yolo-pt"
            raise FormatError(path, "neither a DFPE checkpoint nor an Ultralytics YOLO model "
                              f"(as a DFPE checkpoint: {exc.reason})") from None
    raise FormatError(
        path, "not a model file: expected a DFPE checkpoint (.pt) or an Ultralytics YOLO-pose model (.onnx, or .pt "
        "with the ultralytics extra)")


def resolve_ref(ref: str | Path, project: Project | None = None) -> ModelRef:
    """A shipped name (``default``, ``default-v1``, ``orchard``), a registered name (when a
    project is given) or a file."""
    text = str(ref)
    from .io import BUILTIN_WEIGHTS, builtin_names, resolve

    if text in BUILTIN_WEIGHTS:
        return ModelRef(text, text, resolve(text), "dfpe")
    if project is not None and (row := project.model(text)) is not None:
        return ModelRef(text, row.name, row.abs_path, row.kind)
    path = Path(text)
    if not path.exists():
        where = f" nor a model registered in {project.root} (dfpe models {project.root})" if project is not None else ""
        raise FormatError(path, f"no such model: not {builtin_names()} (the shipped weights), not a file{where}")
    return ModelRef(text, path.stem, path, kind_of_file(path))


def open_detector(
    ref: ModelRef,
    *,
    device: str | None = None,
    score_threshold: float = 0.3,
    size: int | None = None,
    refine: bool = True,
    precision: str = "auto",
    condition: bool = True,
    mirror: bool = True,
    verify: bool = True,
) -> Detector:
    """The backend for a resolved reference. ``refine``, ``precision``, ``condition`` (noisy
    images smoothed first), ``mirror`` (front/back also read from the mirror image) and
    ``verify`` (the fruit verifier, where the weights have one) apply to DFPE weights; a YOLO model runs as Ultralytics runs it (float32)."""
    if ref.kind == "dfpe":
        from .condition import ConditionSettings
        from .predict import Predictor

        return Predictor(ref.path, size=size, device=device, score_threshold=score_threshold, refine=refine,
                         precision=precision, condition=ConditionSettings() if condition else None,  # type: ignore[arg-type]
                         flip_orientation=mirror, verify=verify)
    from .yolo import YoloPose

    return YoloPose(ref.path, device=device, score_threshold=score_threshold, size=size)


@dataclass
class LoadedModel:
    """A resolved reference with its backend: what the app and the CLI hold."""

    ref: ModelRef
    detector: Detector

    @property
    def name(self) -> str:
        return self.ref.name

    def describe(self) -> str:
        kind = {"dfpe": "DFPE", "yolo-onnx": "YOLO-pose ONNX", "yolo-pt": "YOLO-pose"}[self.ref.kind]
        device = getattr(self.detector, "device", "cpu")
        judged = ", fruit verifier" if getattr(self.detector, "verifier", None) is not None else ""
        return f"{self.name} ({kind}, {device}, {self.detector.precision}{judged})"

    def fruits(self, det: Detections, size: tuple[int, int]) -> list[Fruit]:
        """Detections as proposals: clipped to the image, slivers dropped, provenance ``model``."""
        from .decode import clip_to_image, to_fruits

        det = clip_to_image(det, size)
        b = det.boxes
        keep = ((b[:, 2] - b[:, 0]) >= MIN_BOX_PX) & ((b[:, 3] - b[:, 1]) >= MIN_BOX_PX)
        return to_fruits(det.select(keep), annotator=self.name)

    def predict_fruits(self, rgb: NDArray[np.uint8]) -> list[Fruit]:
        return self.fruits(self.detector.predict([rgb])[0], rgb.shape[:2])


def load(
    ref: str | Path,
    project: Project | None = None,
    **options: object,
) -> LoadedModel:
    """Resolve and open in one step (``options`` go to :func:`open_detector`)."""
    resolved = resolve_ref(ref, project)
    return LoadedModel(resolved, open_detector(resolved, **options))  # type: ignore[arg-type]
