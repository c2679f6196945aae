"""Scenes for the format tests: real image files (cv2) with several overlapping fruits."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dfpe.schema import Annotation, Box, Fruit, ImageRecord, Keypoint, Orientation


def write_image(path: Path, width: int, height: int, seed: int = 0) -> Path:
    """A real, small-ish image file of exactly width × height (JPEG or PNG by suffix)."""
    rng = np.random.default_rng(seed)
    img = np.full((height, width, 3), 90, np.uint8)
    img[: min(height, 32), : min(width, 32)] = rng.integers(0, 255, (min(height, 32), min(width, 32), 3), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)
    return path


def random_fruit(rng: np.random.Generator, width: int, height: int, orientation: Orientation | None = None,
                 occluded: bool | None = None, centre: tuple[float, float] | None = None) -> Fruit:
    """A geometrically consistent fruit: stem and navel symmetric about the box centre."""
    hw = rng.uniform(0.05, 0.12) * width
    hh = rng.uniform(0.05, 0.12) * height
    cx, cy = centre if centre is not None else (rng.uniform(hw + 1, width - hw - 1), rng.uniform(hh + 1, height - hh - 1))
    t = rng.uniform(0.3, 0.9)
    ang = rng.uniform(0, 2 * np.pi)
    dx, dy = t * hw * np.cos(ang), t * hh * np.sin(ang)
    orient = orientation or (Orientation.front if rng.random() < 0.5 else Orientation.back)
    occ = bool(rng.random() < 0.3) if occluded is None else occluded
    return Fruit(
        box=Box(x1=cx - hw, y1=cy - hh, x2=cx + hw, y2=cy + hh),
        orientation=orient,
        stem=Keypoint(x=cx + dx, y=cy + dy, visible=not occ),
        navel=Keypoint(x=cx - dx, y=cy - dy, visible=True),
    )


def scene(width: int = 640, height: int = 480, seed: int = 0, path: str = "images/scene.jpg") -> Annotation:
    """Several fruits: both orientations, occluded keypoints, two heavily overlapping pairs,
    one fruit with a missing navel, sub-pixel coordinates everywhere."""
    rng = np.random.default_rng(seed)
    fruits = []
    # Two overlapping pairs whose keypoints lie in both boxes (the hard case for assignment).
    for cx, cy in ((0.3 * width, 0.35 * height), (0.7 * width, 0.65 * height)):
        a = random_fruit(rng, width, height, Orientation.front, occluded=True, centre=(cx, cy))
        b = random_fruit(rng, width, height, Orientation.back, occluded=False,
                         centre=(cx + 0.03 * width, cy + 0.02 * height))
        fruits += [a, b]
    lone = random_fruit(rng, width, height, centre=(0.8 * width, 0.2 * height))
    fruits.append(lone.model_copy(update={"navel": None}))
    fruits.append(random_fruit(rng, width, height, Orientation.back, centre=(0.15 * width, 0.8 * height)))
    return Annotation(image=ImageRecord(path=path, width=width, height=height), annotator="tester", fruits=fruits)


def same_fruits(a: list[Fruit], b: list[Fruit], tol: float) -> None:
    """Assert two fruit lists match (as multisets, by box) within ``tol`` pixels."""
    assert len(a) == len(b)
    key = lambda f: (round(f.box.x1, 2), round(f.box.y1, 2))  # noqa: E731
    for fa, fb in zip(sorted(a, key=key), sorted(b, key=key)):
        assert fa.orientation == fb.orientation
        np.testing.assert_allclose(fa.box.as_tuple(), fb.box.as_tuple(), atol=tol, rtol=0)
        for name in ("stem", "navel"):
            ka, kb = getattr(fa, name), getattr(fb, name)
            assert (ka is None) == (kb is None), name
            if ka is not None:
                assert ka.visible == kb.visible, name
                np.testing.assert_allclose((ka.x, ka.y), (kb.x, kb.y), atol=tol, rtol=0)
