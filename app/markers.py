"""Keypoint marker shapes shared by the editor's and the review's overlays.

A *visible* keypoint is a filled marker; an *occluded* one is a hollow, dashed ring (with a
faint fill only so it can still be grabbed), so the two never look alike whatever the colour
or the zoom. Stem and navel differ in shape as well as colour where colours are per
annotator (review): the stem is a square, the navel a disc.
"""

from __future__ import annotations

import numpy as np

#: Dashes in an occluded keypoint's ring (on/off alternating), and its radius per marker radius.
RING_DASHES = 6
RING_SCALE = 1.5


def ring_segments(x: float, y: float, r: float, z: float, dashed: bool = True, n: int = 2 * RING_DASHES) -> np.ndarray:
    """A circle of radius ``r`` round (x, y) as line segments at depth ``z`` (every other one
    dropped when ``dashed``), shape (k, 2, 3), float32."""
    t = np.linspace(0.0, 2.0 * np.pi, n + 1)
    p = np.stack([x + r * np.cos(t), y + r * np.sin(t), np.full_like(t, z)], axis=1)
    seg = np.stack([p[:-1], p[1:]], axis=1)
    return (seg[::2] if dashed else seg).astype(np.float32)


def square_segments(x: float, y: float, r: float, z: float) -> np.ndarray:
    """A square outline of half-side ``r`` round (x, y), shape (4, 2, 3)."""
    c = np.array([[x - r, y - r], [x + r, y - r], [x + r, y + r], [x - r, y + r]], dtype=np.float64)
    seg = np.stack([c, np.roll(c, -1, axis=0)], axis=1)
    return np.concatenate([seg, np.full((4, 2, 1), z)], axis=2).astype(np.float32)


def mix(a: tuple[int, int, int], b: tuple[int, int, int], t: float) -> tuple[int, int, int]:
    """``a`` moved a fraction ``t`` toward ``b``."""
    return tuple(int(round((1 - t) * x + t * y)) for x, y in zip(a, b))  # type: ignore[return-value]
