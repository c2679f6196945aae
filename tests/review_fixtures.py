"""Fruits with a known pose for the review tests: exact orthographic spheroid silhouettes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image

from dfpe.schema import Box, Fruit, Keypoint, Orientation, ProjectSettings
from dfpe.store import Project

W, H = 960, 640


def noise_project(root: Path, images: int, seed: int, db: str | None = None) -> Project:
    """A real project of ``images`` noise PNGs (W×H), every image selected for a second pass
    (``db``: in that PostgreSQL schema instead of SQLite)."""
    img_dir = root / "images"
    img_dir.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for i in range(images):
        Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(img_dir / f"img_{i}.png")
    return Project.init(root, [img_dir], settings=ProjectSettings(second_pass_fraction=1.0), progress=False,
                        db=db)


def spheroid_fruit(
    cx: float = 400.0,
    cy: float = 300.0,
    length: float = 200.0,
    yaw_deg: float = 40.0,
    direction_deg: float = 90.0,
    m: float = 1.4,
    *,
    stem_visible: bool = True,
    navel_visible: bool = True,
    annotator: str | None = None,
) -> Fruit:
    """A fruit of 3D length ``length`` px seen at signed ``yaw_deg`` (front if > 0) whose
    stem→navel line points ``direction_deg`` counter-clockwise from the u axis as seen."""
    big_a, big_b = length / 2, length / (2 * m)
    psi, phi = math.radians(yaw_deg), -math.radians(direction_deg)  # image v points down
    d = np.array([math.cos(psi) * math.cos(phi), math.cos(psi) * math.sin(phi), -math.sin(psi)])
    q = big_b**2 * np.eye(3) + (big_a**2 - big_b**2) * np.outer(d, d)
    hw, hh = math.sqrt(q[0, 0]), math.sqrt(q[1, 1])
    return Fruit(
        box=Box(x1=cx - hw, y1=cy - hh, x2=cx + hw, y2=cy + hh),
        orientation=Orientation.front if yaw_deg > 0 else Orientation.back,
        stem=Keypoint(x=cx - big_a * d[0], y=cy - big_a * d[1], visible=stem_visible),
        navel=Keypoint(x=cx + big_a * d[0], y=cy + big_a * d[1], visible=navel_visible),
        annotator=annotator,
    )


def moved(fruit: Fruit, name: str, du: float, dv: float, visible: bool | None = None) -> Fruit:
    """``fruit`` with keypoint ``name`` shifted by (du, dv) px."""
    kp: Keypoint = getattr(fruit, name)
    vis = kp.visible if visible is None else visible
    return fruit.model_copy(update={name: Keypoint(x=kp.x + du, y=kp.y + dv, visible=vis)})
