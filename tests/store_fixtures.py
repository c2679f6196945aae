"""Helpers for the store tests: real image files (cv2), real LabelMe files, fruits."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dfpe.schema import Annotation, Box, Fruit, ImageRecord, Keypoint, Orientation


def fruit(x: float, y: float = 10.0, w: float = 30.0, h: float = 40.0, orientation: str = "front",
          occluded_navel: bool = False) -> Fruit:
    return Fruit(
        box=Box(x1=x, y1=y, x2=x + w, y2=y + h),
        orientation=Orientation(orientation),
        stem=Keypoint(x=x + w / 2, y=y + 2),
        navel=Keypoint(x=x + w / 2, y=y + h - 2, visible=not occluded_navel),
    )


def write_image(path: Path, width: int = 320, height: int = 240, seed: int = 0) -> Path:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), img)
    return path


def write_labelme_for(json_path: Path, image_path: Path, width: int, height: int, fruits: list[Fruit],
                      annotator: str = "x") -> Path:
    import os

    from dfpe.formats.labelme import write_labelme

    json_path.parent.mkdir(parents=True, exist_ok=True)
    ann = Annotation(image=ImageRecord(path=image_path.name, width=width, height=height), annotator=annotator,
                     fruits=fruits)
    write_labelme(json_path, ann, os.path.relpath(image_path, json_path.parent))
    return json_path


def make_folder(root: Path, n: int = 6, annotators: tuple[str, ...] = ("alice", "bob"), nested: bool = True) -> Path:
    """A sample_data-like folder: images/ (one sub-folder when nested), labels/<annotator>/."""
    root.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        sub = "orchard_b/" if nested and i >= n // 2 else ""
        img = write_image(root / "images" / f"{sub}img_{i:03d}.jpg", 320 + 8 * i, 240, seed=i)
        for k, who in enumerate(annotators):
            if k == 1 and i % 2:  # bob labels every other image only
                continue
            fr = [fruit(10 + 5 * k, 20), fruit(150, 60, orientation="back", occluded_navel=True)]
            write_labelme_for(root / "labels" / who / f"{sub}img_{i:03d}.json", img, 320 + 8 * i, 240, fr, who)
    return root
