"""Fruit-centred crops for the pole refiner: one geometry for training and prediction.

A fruit's crop is a square of ``CONTEXT`` times its box's longer side, centred on the box,
seen at ``SIZE``² pixels. It is made in two steps, the same at training and at prediction,
so the network never sees a resampling it was not taught on:

1. a *stored* crop, ``MARGIN`` times larger (room for the training jitter), cut from the
   image at whole pixels and resized with area averaging (no aliasing for large fruits)
   to ``STORED``² — :func:`stored_crops`;
2. the view: a bilinear resample of the stored crop by an affine map (centre, side,
   mirror) — :func:`views`. Prediction takes the centre window; training jitters it.

Points move between the frames with :func:`to_view` and :func:`from_view`. Coordinates are
continuous, pixel *i* spanning [i, i + 1), as in the labels.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor
from torch.nn import functional as F

from .data import PAD_VALUE

SIZE = 64  #: the refiner's input side (pixels)
CONTEXT = 1.25  #: crop side over the box's longer side
MARGIN = 1.5  #: stored crop side over the crop side
STORED = 96  #: stored crop side (pixels): SIZE · MARGIN
#: Prior keypoints are drawn as Gaussians of this standard deviation (fraction of SIZE).
PRIOR_SIGMA = 0.04


def crop_sides(boxes: NDArray[np.float64]) -> NDArray[np.float64]:
    """Each fruit's crop side in image pixels."""
    return CONTEXT * np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]).clip(1.0, None)


def stored_crops(img: NDArray[np.uint8], boxes: NDArray[np.float64]) -> tuple[NDArray[np.uint8], NDArray[np.float64], NDArray[np.float64]]:
    """N×STORED×STORED×3 crops around ``boxes`` (N×4, image pixels), padded with the
    letterbox grey, and each one's map from the image: ``stored = (p − origin) · scale``."""
    h, w = img.shape[:2]
    n = len(boxes)
    out = np.empty((n, STORED, STORED, 3), np.uint8)
    sides = np.maximum(np.ceil(crop_sides(boxes) * MARGIN), 2).astype(np.int64)
    cx = (boxes[:, 0] + boxes[:, 2]) / 2
    cy = (boxes[:, 1] + boxes[:, 3]) / 2
    x0 = np.round(cx - sides / 2).astype(np.int64)
    y0 = np.round(cy - sides / 2).astype(np.int64)
    for i in range(n):  # one resize per fruit (OpenCV releases the GIL; there are few fruits)
        s = int(sides[i])
        canvas = np.full((s, s, 3), PAD_VALUE, np.uint8)
        ax, ay = max(int(x0[i]), 0), max(int(y0[i]), 0)
        bx, by = min(int(x0[i]) + s, w), min(int(y0[i]) + s, h)
        if bx > ax and by > ay:
            canvas[ay - y0[i] : by - y0[i], ax - x0[i] : bx - x0[i]] = img[ay:by, ax:bx]
        out[i] = cv2.resize(canvas, (STORED, STORED), interpolation=cv2.INTER_AREA if s > STORED else cv2.INTER_LINEAR)
    return out, np.stack([x0, y0], axis=1).astype(np.float64), STORED / sides.astype(np.float64)


def centre_windows(boxes: NDArray[np.float64], origin: NDArray[np.float64], scale: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The un-jittered view of each box: its centre and side in stored-crop pixels."""
    c = np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2], axis=1)
    return (c - origin) * scale[:, None], crop_sides(boxes) * scale


def views(stored: Tensor, centre: Tensor, side: Tensor, flip: Tensor | None = None) -> Tensor:
    """Resample N stored crops (N×3×STORED×STORED, float) to N×3×SIZE×SIZE views: view
    pixel q comes from stored pixel ``centre + (q − SIZE/2) · side/SIZE`` (x mirrored where
    ``flip``)."""
    n = stored.shape[0]
    f = torch.ones(n, dtype=stored.dtype) if flip is None else 1.0 - 2.0 * flip.to(stored.dtype)
    k = side.to(stored.dtype) / STORED
    theta = torch.zeros(n, 2, 3, dtype=stored.dtype)
    theta[:, 0, 0] = f * k
    theta[:, 1, 1] = k
    theta[:, :, 2] = 2 * centre.to(stored.dtype) / STORED - 1
    grid = F.affine_grid(theta, [n, 3, SIZE, SIZE], align_corners=False)
    return F.grid_sample(stored, grid, mode="bilinear", padding_mode="border", align_corners=False)


def to_view(p: NDArray[np.float64], centre: NDArray[np.float64], side: NDArray[np.float64], flip: NDArray[np.bool_] | None = None) -> NDArray[np.float64]:
    """Stored-crop points (N×…×2) into their view's pixels."""
    shape = (-1,) + (1,) * (p.ndim - 2)
    q = (p - centre.reshape(shape + (2,))) * (SIZE / side).reshape(shape + (1,))
    if flip is not None:
        q[..., 0] *= np.where(flip, -1.0, 1.0).reshape(shape)
    return q + SIZE / 2


def from_view(q: NDArray[np.float64], centre: NDArray[np.float64], side: NDArray[np.float64]) -> NDArray[np.float64]:
    """View pixels (N×…×2, un-mirrored views) back to stored-crop points."""
    shape = (-1,) + (1,) * (q.ndim - 2)
    return centre.reshape(shape + (2,)) + (q - SIZE / 2) * (side / SIZE).reshape(shape + (1,))


def prior_maps(points: Tensor, box: Tensor) -> Tensor:
    """The detector's guess as input planes: stem and navel Gaussians and the box as a
    filled rectangle. ``points`` N×2×2 and ``box`` N×4 in view pixels → N×3×SIZE×SIZE."""
    g = torch.arange(SIZE, dtype=points.dtype) + 0.5
    sig2 = 2 * (PRIOR_SIGMA * SIZE) ** 2
    dx = (g[None, None, None, :] - points[:, :, 0, None, None]) ** 2
    dy = (g[None, None, :, None] - points[:, :, 1, None, None]) ** 2
    blobs = torch.exp(-(dx + dy) / sig2)
    inx = (g[None, :] >= box[:, 0:1]) & (g[None, :] <= box[:, 2:3])
    iny = (g[None, :] >= box[:, 1:2]) & (g[None, :] <= box[:, 3:4])
    rect = (iny[:, :, None] & inx[:, None, :]).to(points.dtype)
    return torch.cat([blobs, rect[:, None]], dim=1)
