"""Exact orthographic renders of prolate spheroids: ground truth for the geometry tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Spheroids:
    boxes: np.ndarray  # N×4 exact silhouette extents
    stems: np.ndarray  # N×2 projected stem pole
    navels: np.ndarray  # N×2 projected navel pole
    front: np.ndarray  # N bool
    m: np.ndarray  # N true axis ratios
    roll_deg: np.ndarray  # N true inclination of the projected axis, (-90, 90]
    yaw_deg: np.ndarray  # N true signed yaw
    axis: np.ndarray  # N×3 true unit stem→navel axis (camera frame)


def render(
    count: int,
    seed: int = 0,
    length_px: tuple[float, float] = (80.0, 400.0),
    max_yaw_deg: float = 85.0,
    m_range: tuple[float, float] = (1.2, 1.8),
) -> Spheroids:
    """Random spheroids; the box comes from the 3D quadric (not from the 2D ellipse formula)."""
    rng = np.random.default_rng(seed)
    m = rng.uniform(*m_range, count)
    big_a = rng.uniform(*length_px, count) / 2  # semi-major 3D axis
    big_b = big_a / m
    phi = rng.uniform(-np.pi, np.pi, count)  # image direction of the axis, (u, v) v down
    psi = np.radians(rng.uniform(-max_yaw_deg, max_yaw_deg, count))
    d = np.stack([np.cos(psi) * np.cos(phi), np.cos(psi) * np.sin(phi), -np.sin(psi)], axis=1)
    # Silhouette extent of the ellipsoid x^T Q^-1 x = 1 with Q = B²I + (A²−B²) d dᵀ.
    q = big_b[:, None, None] ** 2 * np.eye(3) + (big_a**2 - big_b**2)[:, None, None] * d[:, :, None] * d[:, None, :]
    hw, hh = np.sqrt(q[:, 0, 0]), np.sqrt(q[:, 1, 1])
    c = np.stack([rng.uniform(500, 1400, count), rng.uniform(400, 700, count)], axis=1)
    boxes = np.stack([c[:, 0] - hw, c[:, 1] - hh, c[:, 0] + hw, c[:, 1] + hh], axis=1)
    stems = c - big_a[:, None] * d[:, :2]
    navels = c + big_a[:, None] * d[:, :2]
    roll = np.degrees(np.arctan2(-d[:, 1], d[:, 0]))
    roll = np.mod(roll + 90, 180) - 90
    roll = np.where(roll <= -90, roll + 180, roll)
    return Spheroids(boxes, stems, navels, psi > 0, m, roll, np.degrees(psi), d)


def angle_diff_deg(a: np.ndarray, b: np.ndarray, period: float = 180.0) -> np.ndarray:
    """|a − b| on a circle of the given period."""
    d = np.mod(a - b + period / 2, period) - period / 2
    return np.abs(d)


def band_distance_deg(roll_deg: np.ndarray) -> np.ndarray:
    """Distance of θ from ±45° (mod 90°)."""
    return np.abs(np.mod(roll_deg, 90.0) - 45.0)
