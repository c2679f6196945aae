"""Fruits as plain arrays, so comparisons run over every fruit of a project at once.

Keypoint visibility is coded as in YOLO/COCO: 0 absent, 1 occluded (labelled, not visible),
2 visible. Keypoint 0 is the stem, 1 the navel.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dfpe.schema import Fruit, Orientation

F64 = NDArray[np.float64]
KEYPOINTS: tuple[str, str] = ("stem", "navel")
ABSENT, OCCLUDED, VISIBLE = 0, 1, 2
VISIBILITY_NAMES: tuple[str, str, str] = ("absent", "occluded", "visible")


@dataclass(frozen=True)
class FruitArrays:
    """N fruits: ``boxes`` N×4, ``kps`` N×2×2 (NaN where absent), ``vis`` N×2, ``front`` N."""

    boxes: F64
    kps: F64
    vis: NDArray[np.int8]
    front: NDArray[np.bool_]

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def take(self, index: NDArray[np.intp]) -> "FruitArrays":
        return FruitArrays(self.boxes[index], self.kps[index], self.vis[index], self.front[index])

    @property
    def diagonal(self) -> F64:
        return np.hypot(self.boxes[:, 2] - self.boxes[:, 0], self.boxes[:, 3] - self.boxes[:, 1])

    @property
    def area(self) -> F64:
        return (self.boxes[:, 2] - self.boxes[:, 0]) * (self.boxes[:, 3] - self.boxes[:, 1])

    @classmethod
    def empty(cls) -> "FruitArrays":
        return cls(np.empty((0, 4)), np.empty((0, 2, 2)), np.empty((0, 2), np.int8), np.empty(0, bool))

    @classmethod
    def concat(cls, parts: Sequence["FruitArrays"]) -> "FruitArrays":
        if not parts:
            return cls.empty()
        return cls(
            np.concatenate([p.boxes for p in parts]),
            np.concatenate([p.kps for p in parts]),
            np.concatenate([p.vis for p in parts]),
            np.concatenate([p.front for p in parts]),
        )

    @classmethod
    def from_fruits(cls, fruits: Sequence[Fruit]) -> "FruitArrays":
        return cls.from_dicts([f.model_dump(mode="json") for f in fruits])

    @classmethod
    def from_dicts(cls, fruits: Sequence[Mapping[str, Any]]) -> "FruitArrays":
        """From ``Fruit.model_dump(mode="json")`` dicts (the store's payload), without
        re-validating: the store validated them on write, and the report reads 10⁵ of them."""
        n = len(fruits)
        boxes = np.empty((n, 4))
        kps = np.full((n, 2, 2), np.nan)
        vis = np.zeros((n, 2), np.int8)
        front = np.empty(n, bool)
        for i, f in enumerate(fruits):  # unpacking only; the maths is vectorised elsewhere
            b = f["box"]
            boxes[i] = (b["x1"], b["y1"], b["x2"], b["y2"])
            front[i] = f["orientation"] == Orientation.front.value
            for k, name in enumerate(KEYPOINTS):
                kp = f.get(name)
                if kp is not None:
                    kps[i, k] = (kp["x"], kp["y"])
                    vis[i, k] = VISIBLE if kp.get("visible", True) else OCCLUDED
        return cls(boxes, kps, vis, front)

    @classmethod
    def from_table(cls, t: Mapping[str, NDArray[Any]], index: NDArray[np.intp] | None = None) -> "FruitArrays":
        """From fruit columns (``dfpe.store.review_queries.FRUIT_COLUMNS``), rows ``index``."""
        ix = slice(None) if index is None else index
        boxes = np.stack([t["x1"][ix], t["y1"][ix], t["x2"][ix], t["y2"][ix]], axis=1)
        kps = np.stack(
            [np.stack([t["stem_x"][ix], t["stem_y"][ix]], axis=1), np.stack([t["navel_x"][ix], t["navel_y"][ix]], axis=1)],
            axis=1,
        )
        vis = np.zeros((len(boxes), 2), np.int8)
        for k, name in enumerate(KEYPOINTS):
            present = np.isfinite(kps[:, k]).all(axis=1)
            visible = np.nan_to_num(t[f"{name}_visible"][ix], nan=1.0) != 0  # absent flag = default True
            vis[:, k] = np.where(present, np.where(visible, VISIBLE, OCCLUDED), ABSENT)
        return cls(boxes, kps, vis, np.asarray(t["front"][ix], bool))

