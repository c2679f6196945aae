"""The one mapping between image pixels, the 3D scene and the browser's screen.

**Scene frame = the photo's camera frame** (DESIGN §3, §4.5): scene ``x = u``, ``y = v``,
``z = 0`` on the image plane, ``z`` grows away from the viewer, 1 scene unit = 1 image pixel.
The image node sits at ``(W/2, H/2, 0)`` with render size ``W × H`` (viser's image plane
already has +x right and +y down). The viewer's camera sits at negative ``z`` looking along
``+z`` with up = ``−y``, so the image is seen upright and the library's 3D pose axis
(x right, y down, z forward, OpenCV) can be drawn in the scene without conversion: a front
fruit's stem→navel axis points toward the viewer (``z < 0``).

Screen positions are viser's normalised OpenCV coordinates: ``(0, 0)`` the top-left of the
canvas, ``(1, 1)`` its bottom-right. (The camera's ``image_width/height`` are the canvas's
*rendered* pixels, which viser's adaptive resolution scales; only their ratio is used here,
and "1:1" means one image pixel per rendered canvas pixel.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Scene ``z`` of overlays drawn "on" the image: a hair in front of it so they never z-fight.
OVERLAY_Z = -0.5


@dataclass(frozen=True)
class CameraState:
    """What the server knows of one browser's camera (viser keeps it in sync)."""

    position: np.ndarray  #: (3,) scene
    wxyz: np.ndarray  #: camera-to-scene rotation, OpenCV camera axes
    fov: float  #: vertical field of view, radians
    width: int  #: canvas size, CSS pixels
    height: int

    @classmethod
    def of(cls, camera) -> "CameraState":  # a viser CameraHandle
        return cls(
            position=np.asarray(camera.position, dtype=np.float64),
            wxyz=np.asarray(camera.wxyz, dtype=np.float64),
            fov=float(camera.fov),
            width=int(camera.image_width),
            height=int(camera.image_height),
        )

    def rotation(self) -> np.ndarray:
        w, x, y, z = self.wxyz / np.linalg.norm(self.wxyz)
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )


def image_to_scene(u: float, v: float, z: float = 0.0) -> tuple[float, float, float]:
    return (float(u), float(v), float(z))


def scene_to_image(p: tuple[float, float, float] | np.ndarray) -> tuple[float, float]:
    return (float(p[0]), float(p[1]))


def image_node_position(width: int, height: int) -> tuple[float, float, float]:
    """Where the image node goes so that its top-left corner is scene (0, 0, 0)."""
    return (width / 2.0, height / 2.0, 0.0)


def ray_to_image(origin: tuple[float, float, float], direction: tuple[float, float, float]) -> tuple[float, float] | None:
    """Where a viewing ray meets the image plane ``z = 0`` (None if it never does)."""
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    if not (np.isfinite(o).all() and np.isfinite(d).all()) or abs(d[2]) < 1e-12:
        return None
    t = -o[2] / d[2]
    if t <= 0:
        return None
    p = o + t * d
    return (float(p[0]), float(p[1]))


def screen_ray(screen: tuple[float, float], cam: CameraState) -> tuple[np.ndarray, np.ndarray]:
    """The scene ray through a normalised screen position."""
    t = math.tan(cam.fov / 2.0)
    aspect = cam.width / max(cam.height, 1)
    d_cam = np.array([(screen[0] - 0.5) * 2.0 * t * aspect, (screen[1] - 0.5) * 2.0 * t, 1.0])
    return cam.position, cam.rotation() @ d_cam


def screen_to_image(screen: tuple[float, float], cam: CameraState) -> tuple[float, float] | None:
    origin, direction = screen_ray(screen, cam)
    return ray_to_image(tuple(origin), tuple(direction))


def image_to_screen(u: float, v: float, cam: CameraState) -> tuple[float, float]:
    """Normalised screen position of image pixel (u, v) (for tests and benchmarks)."""
    p_cam = cam.rotation().T @ (np.array([u, v, 0.0]) - cam.position)
    t = math.tan(cam.fov / 2.0)
    aspect = cam.width / max(cam.height, 1)
    sx = p_cam[0] / p_cam[2] / (2.0 * t * aspect) + 0.5
    sy = p_cam[1] / p_cam[2] / (2.0 * t) + 0.5
    return (float(sx), float(sy))


def image_to_screen_px(u: float, v: float, cam: CameraState) -> tuple[float, float]:
    """Canvas pixel (in the camera's own pixel units) where image pixel (u, v) appears."""
    sx, sy = image_to_screen(u, v, cam)
    return (sx * cam.width, sy * cam.height)


def screen_scale(cam: CameraState) -> float:
    """Screen pixels per image pixel on the image plane, for a top-down camera."""
    dist = abs(float(cam.position[2]))
    return cam.height / (2.0 * dist * math.tan(cam.fov / 2.0)) if dist > 0 else 1.0


@dataclass(frozen=True)
class TopDown:
    """A top-down camera placement: scene position, look-at point and up vector."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, -1.0, 0.0)


def top_down(center_u: float, center_v: float, scale: float, fov: float, canvas_height: int) -> TopDown:
    """Camera looking straight at the image so that one image pixel covers ``scale`` screen pixels."""
    dist = canvas_height / (2.0 * max(scale, 1e-6) * math.tan(fov / 2.0))
    return TopDown(position=(center_u, center_v, -dist), look_at=(center_u, center_v, 0.0))


def fit_scale(img_w: int, img_h: int, canvas_w: int, canvas_h: int, panel_px: int = 0, margin: float = 0.95) -> float:
    """The largest zoom ≤ 1:1 at which the whole image is visible beside the control panel."""
    usable_w = max(canvas_w - panel_px, 64)
    return min(1.0, margin * usable_w / img_w, margin * canvas_h / img_h)
