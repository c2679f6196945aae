"""Orthographic and pinhole cameras: rays per pixel, projection, ellipsoid silhouettes.

Camera frame as in DESIGN §4.5: x right, y down, z forward (OpenCV). Pixel ``(u, v)``
covers ``[u, u+1) × [v, v+1)``; rays are cast through pixel centres. The orthographic
camera measures x and y in pixels (``u = x``, ``v = y``) and looks along +z; the pinhole
camera sits at the origin with focal length ``f`` pixels and principal point at the image
centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..schema import CameraIntrinsics

F64 = NDArray[np.float64]

CAMERA_KINDS = ("ortho", "pinhole")


@dataclass(frozen=True)
class Camera:
    kind: str
    width: int
    height: int
    f: float = 0.0  #: pinhole focal length in pixels (0 for ortho)
    hfov_deg: float = 0.0

    @classmethod
    def make(cls, kind: str, width: int, height: int, fov_deg: float = 60.0) -> "Camera":
        if kind not in CAMERA_KINDS:
            raise ValueError(f"camera = {kind!r} is not one of {CAMERA_KINDS}")
        if kind == "ortho":
            return cls("ortho", width, height)
        if not 1.0 <= fov_deg <= 170.0:
            raise ValueError(f"fov = {fov_deg!r}° must lie in [1, 170]")
        f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
        return cls("pinhole", width, height, f, float(fov_deg))

    @property
    def cx(self) -> float:
        return self.width / 2.0

    @property
    def cy(self) -> float:
        return self.height / 2.0

    @property
    def ortho(self) -> bool:
        return self.kind == "ortho"

    def intrinsics(self) -> CameraIntrinsics | None:
        if self.ortho:
            return None
        return CameraIntrinsics(fx=self.f, fy=self.f, cx=self.cx, cy=self.cy)

    def ray(self, u: float, v: float) -> F64:
        """Unit viewing direction through pixel coordinate (u, v)."""
        if self.ortho:
            return np.array([0.0, 0.0, 1.0])
        r = np.array([(u - self.cx) / self.f, (v - self.cy) / self.f, 1.0])
        return r / np.linalg.norm(r)

    def project(self, points: F64) -> F64:
        """N×3 camera-frame points → N×2 pixel coordinates."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self.ortho:
            return p[:, :2].copy()
        return np.stack([self.cx + self.f * p[:, 0] / p[:, 2], self.cy + self.f * p[:, 1] / p[:, 2]], axis=1)

    def unproject_centre(self, u: float, v: float, depth: float) -> F64:
        """The point at camera depth z = ``depth`` seen at pixel (u, v)."""
        if self.ortho:
            return np.array([u, v, depth])
        return np.array([(u - self.cx) / self.f * depth, (v - self.cy) / self.f * depth, depth])

    def ray_grid(self, u: F64, v: F64) -> tuple[tuple, tuple]:
        """Origins and directions, per component, for pixel-centre columns ``u`` (1×w)
        and rows ``v`` (h×1), broadcastable to h×w (scalars where constant)."""
        if self.ortho:
            return (u, v, 0.0), (0.0, 0.0, 1.0)
        return (0.0, 0.0, 0.0), ((u - self.cx) / self.f, (v - self.cy) / self.f, 1.0)

    def ellipsoid_bbox(self, centre: F64, shape: F64) -> tuple[float, float, float, float]:
        """Exact bounding box of the silhouette of the ellipsoid {X : (X−C)ᵀ M⁻¹ (X−C) ≤ 1}.

        Orthographic: the support function, ``√M_xx`` about C. Pinhole: the planes through the
        camera centre tangent to the ellipsoid (``(nᵀC)² = nᵀMn`` with n = (1, 0, −s)).
        """
        c = np.asarray(centre, dtype=np.float64)
        M = np.asarray(shape, dtype=np.float64)
        if self.ortho:
            hx, hy = math.sqrt(M[0, 0]), math.sqrt(M[1, 1])
            return (c[0] - hx, c[1] - hy, c[0] + hx, c[1] + hy)
        out = []
        for k, pc in ((0, self.cx), (1, self.cy)):
            qa = c[2] ** 2 - M[2, 2]
            qb = -2.0 * (c[k] * c[2] - M[k, 2])
            qc = c[k] ** 2 - M[k, k]
            disc = max(qb * qb - 4 * qa * qc, 0.0)
            s1 = (-qb - math.sqrt(disc)) / (2 * qa)
            s2 = (-qb + math.sqrt(disc)) / (2 * qa)
            out.append((pc + self.f * min(s1, s2), pc + self.f * max(s1, s2)))
        return (out[0][0], out[1][0], out[0][1], out[1][1])
