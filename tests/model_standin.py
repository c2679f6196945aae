"""A tiny stand-in renderer for the model tests: shaded spheroid silhouettes with marked ends.

Exact labels (box = the projected spheroid's extent, stem/navel = projected poles) and
cheap enough to make a few images per test. The navel end is drawn yellow, the stem end
green; whichever end is nearer the camera is drawn larger, so orientation is learnable.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dfpe.model.data import Sample


def render_image(rng: np.random.Generator, size: int = 256, count: int = 3) -> tuple[np.ndarray, Sample]:
    img = np.zeros((size, size, 3), np.uint8)
    img[:] = rng.integers(40, 110, 3)
    boxes, kps, back, rolls, yaws = [], [], [], [], []
    for _ in range(count):
        length = rng.uniform(0.18, 0.4) * size
        m = rng.uniform(1.3, 1.6)
        big_a, big_b = length / 2, length / 2 / m
        phi = rng.uniform(-np.pi, np.pi)
        psi = np.radians(rng.uniform(-80, 80))
        d = np.array([np.cos(psi) * np.cos(phi), np.cos(psi) * np.sin(phi), -np.sin(psi)])
        q = big_b**2 * np.eye(3) + (big_a**2 - big_b**2) * np.outer(d, d)
        hw, hh = np.sqrt(q[0, 0]), np.sqrt(q[1, 1])
        c = rng.uniform(hw + 2, size - hw - 2), rng.uniform(hh + 2, size - hh - 2)
        # Projected silhouette: the 2×2 top-left block of Q is the image ellipse's matrix.
        evals, evecs = np.linalg.eigh(q[:2, :2])
        ang = np.degrees(np.arctan2(evecs[1, 1], evecs[0, 1]))
        axes = (int(round(np.sqrt(evals[1]))), int(round(np.sqrt(evals[0]))))
        colour = tuple(int(v) for v in rng.integers(150, 240, 3) * np.array([1.0, 0.4, 0.7]))
        cv2.ellipse(img, (int(round(c[0] * 16)), int(round(c[1] * 16))), (axes[0] * 16, axes[1] * 16), ang, 0, 360, colour, -1, cv2.LINE_AA, 4)
        stem = np.array(c) - big_a * d[:2]
        navel = np.array(c) + big_a * d[:2]
        front = psi > 0
        r_n, r_s = (6, 3) if front else (3, 6)
        cv2.circle(img, (int(navel[0]), int(navel[1])), r_n, (240, 230, 40), -1)
        cv2.circle(img, (int(stem[0]), int(stem[1])), r_s, (40, 200, 60), -1)
        boxes.append([c[0] - hw, c[1] - hh, c[0] + hw, c[1] + hh])
        kps.append([stem, navel])
        back.append(not front)
        roll = np.degrees(np.arctan2(-d[1], d[0]))
        rolls.append(float(np.mod(roll + 90, 180) - 90))
        yaws.append(float(np.degrees(psi)))
    n = len(boxes)
    s = Sample(
        image=Path(),
        boxes=np.asarray(boxes, float).reshape(n, 4),
        kps=np.asarray(kps, float).reshape(n, 2, 2),
        kp_state=np.full((n, 2), 2, np.int64),
        back=np.asarray(back, bool),
        truth={"roll_deg": np.asarray(rolls), "yaw_deg": np.asarray(yaws)},
    )
    return img, s


def write_standin(out: Path, count: int, seed: int = 0, size: int = 256) -> list[Sample]:
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    samples = []
    for i in range(count):
        img, s = render_image(rng, size, int(rng.integers(1, 4)))
        p = out / f"img_{i:04d}.png"
        cv2.imwrite(str(p), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        s.image = p
        samples.append(s)
    return samples


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """One torch thread for a test module that imports this: on a busy 2-core machine two
    threads wait on each other (3x slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
