"""Where the camera goes: the whole image (initial view, ``V``, ``0``) or one fruit (``C``).

viser reports the canvas's *rendered* size, which its adaptive resolution lowers while the
browser is busy (a 1400×900 canvas reads 1225×787 after a few wheel steps); a fit computed
from that number zooms in a little more on every ``V``. :class:`CanvasSize` keeps the
full-resolution size (the largest seen at the current aspect ratio), so ``V`` frames exactly
like the first view.
"""

from __future__ import annotations

from typing import Any

from .view import fit_scale, top_down

#: Canvas size assumed before the browser has reported one.
DEFAULT_CANVAS = (1280, 800)
#: A framed fruit fills this share of the free canvas, at most this zoom (screen px per image px).
FRAME_FILL = 0.6
FRAME_MAX_SCALE = 6.0


class CanvasSize:
    def __init__(self) -> None:
        self.size: tuple[int, int] | None = None

    def update(self, width: int, height: int) -> tuple[int, int]:
        """The canvas's full size given one report of its rendered size."""
        if width <= 0 or height <= 0:
            return self.size or DEFAULT_CANVAS
        if self.size is None or abs(width / height - self.size[0] / self.size[1]) > 0.02 or width > self.size[0]:
            self.size = (width, height)
        return self.size


def canvas_size(camera: Any, canvas: CanvasSize) -> tuple[int, int]:
    """The canvas's full size (:class:`CanvasSize`), given the camera's latest report."""
    try:
        return canvas.update(int(camera.image_width), int(camera.image_height))
    except AssertionError:  # no camera report yet
        return canvas.size or DEFAULT_CANVAS


def place(camera: Any, centre_u: float, centre_v: float, scale: float, canvas_height: int, fov: float) -> None:
    """A top-down camera with image point (centre_u, centre_v) at the canvas centre."""
    td = top_down(centre_u, centre_v, scale, fov, canvas_height)
    camera.fov = fov
    camera.far = max(1e5, 20 * abs(td.position[2]))
    camera.near = 0.5
    camera.position = td.position
    camera.look_at = td.look_at
    camera.up_direction = td.up


def fit_image(camera: Any, canvas: CanvasSize, w: int, h: int, fov: float, panel_px: int,
              scale: float | None = None) -> float:
    """The whole image beside the control panel (or ``scale`` screen px per image px); returns the scale."""
    cw, ch = canvas_size(camera, canvas)
    s = scale if scale is not None else fit_scale(w, h, cw, ch, panel_px)
    cu = w / 2 + (panel_px / 2) / s if cw - panel_px > w * s else w / 2
    place(camera, cu, h / 2, s, ch, fov)
    return s


def frame_box(camera: Any, canvas: CanvasSize, box: tuple[float, float, float, float], fov: float,
              panel_px: int) -> float:
    """Centre ``box`` (x1, y1, x2, y2 in image px) in the canvas left of the panel, filling
    :data:`FRAME_FILL` of it; returns the scale."""
    x1, y1, x2, y2 = box
    cw, ch = canvas_size(camera, canvas)
    free_w = max(cw - panel_px, 64)
    s = min(FRAME_MAX_SCALE, FRAME_FILL * free_w / max(x2 - x1, 1.0), FRAME_FILL * ch / max(y2 - y1, 1.0))
    # the free area's centre lies panel_px / 2 screen px left of the canvas centre
    place(camera, (x1 + x2) / 2 + (panel_px / 2) / s, (y1 + y2) / 2, s, ch, fov)
    return s
