"""Real pixels of a photo larger than the texture limit when zoomed in.

A photo over :data:`app.images.MAX_TEXTURE_SIDE` is shown downscaled (a 6000×4000 photo at
×0.68), so past 1.5:1 a texture pixel covers more than a screen pixel. Then a full-resolution
crop of the view (plus a margin, snapped to a grid so small pans reuse it) is laid just in
front of the photo and under the overlays; zooming back out removes it. The crop comes from
the same decoder as everything else (EXIF applied) and gets the display adjustments.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .images import MAX_TEXTURE_SIDE, display_factor
from .view import screen_to_image, screen_scale

if TYPE_CHECKING:
    from .session import Session

log = logging.getLogger("dfpe.app")

#: Scene z of the crop: in front of the photo (z 0), behind every overlay (z −0.5 and nearer).
DETAIL_Z = -0.05
#: Crop edges snap to this many image px; the crop reaches this share of the view beyond it.
GRID = 256
MARGIN = 0.25

_full_lock = threading.Lock()
_full: tuple[Path, np.ndarray] | None = None  # one full-resolution photo, shared by the tabs


def full_resolution(path: Path) -> np.ndarray:
    global _full
    with _full_lock:
        if _full is not None and _full[0] == path:
            return _full[1]
    from dfpe.imageio import read_image

    rgb = read_image(path)
    with _full_lock:
        _full = (path, rgb)
    return rgb


class DetailView:
    def __init__(self, session: "Session") -> None:
        self.s = session
        self.handle: Any = None
        self.rect: tuple[int, int, int, int] | None = None  #: the crop shown (x0, y0, x1, y1)

        async def _moved(_camera: Any) -> None:  # on the event loop: only queue the work
            if not session.closed:
                session.worker.post(session._guarded, lambda _e: self.update(), True, key="detail")

        session.client.camera.on_update(_moved)

    def wanted(self) -> tuple[int, int, int, int] | None:
        """The crop the current view needs, or None when the downscaled texture is enough."""
        s = self.s
        row = s.image
        if row is None or s.image_error:
            return None
        f = display_factor(row.width, row.height)
        if f >= 1.0:
            return None
        try:
            cam = s.camera()
        except (AssertionError, ValueError):
            return None
        if screen_scale(cam) <= f * 1.05:
            return None
        corners = [screen_to_image(c, cam) for c in ((0, 0), (1, 0), (1, 1), (0, 1))]
        if any(c is None for c in corners):
            return None
        us, vs = [c[0] for c in corners], [c[1] for c in corners]
        mu, mv = MARGIN * (max(us) - min(us)), MARGIN * (max(vs) - min(vs))
        x0 = int(np.clip(np.floor((min(us) - mu) / GRID) * GRID, 0, row.width))
        y0 = int(np.clip(np.floor((min(vs) - mv) / GRID) * GRID, 0, row.height))
        x1 = int(np.clip(np.ceil((max(us) + mu) / GRID) * GRID, 0, row.width))
        y1 = int(np.clip(np.ceil((max(vs) + mv) / GRID) * GRID, 0, row.height))
        if x1 - x0 < 2 or y1 - y0 < 2 or max(x1 - x0, y1 - y0) > MAX_TEXTURE_SIDE:
            return None
        return (x0, y0, x1, y1)

    def update(self, force: bool = False) -> None:
        rect = self.wanted()
        if rect is None:
            self.reset()
            return
        if rect == self.rect and not force:
            return
        s = self.s
        x0, y0, x1, y1 = rect
        crop = full_resolution(s.image.abs_path)[y0:y1, x0:x1]
        crop = s.view_adjust.apply(np.ascontiguousarray(crop))
        self.handle = s.client.scene.add_image(
            "/image_detail", crop, render_width=float(x1 - x0), render_height=float(y1 - y0),
            format="jpeg", jpeg_quality=92, position=((x0 + x1) / 2, (y0 + y1) / 2, DETAIL_Z),
            cast_shadow=False, receive_shadow=False,
        )
        self.rect = rect

    def reset(self) -> None:
        if self.handle is not None or self.rect is not None:
            self.s.client.scene.remove_by_name("/image_detail")
        self.handle, self.rect = None, None
