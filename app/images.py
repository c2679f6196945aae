"""Decoded images for display, shared by all clients: a small LRU plus a background prefetch.

Decoding goes through ``dfpe.imageio.read_image`` (EXIF applied, any bad file an
``ImageError`` naming it). Only a handful of images are held, so a 100,000-image project
costs nothing here. Textures larger than WebGL's safe size are downscaled for display only:
the scene still spans the full pixel size, so the pixel ↔ scene mapping is unchanged.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np

from dfpe.errors import ImageError

log = logging.getLogger("dfpe.app")

#: Longest texture side sent to the browser (WebGL guarantees 4096 on every GPU we care about).
MAX_TEXTURE_SIDE = 4096
#: A next photo goes first at this long side (and JPEG quality), its full texture right after:
#: the fitted view of a 1920-px photo beside the panel shows about 970 screen px of it, so
#: the preview shows what the labeller sees there, at a quarter of the decode and upload.
PREVIEW_SIDE = 960
PREVIEW_QUALITY = 80
#: Photos whose long side is at most this many times PREVIEW_SIDE get no preview.
PREVIEW_ABOVE = 1.25


def display_factor(width: int, height: int) -> float:
    """Texture pixels per image pixel of the shown photo (1.0 unless it is over the limit)."""
    side = max(width, height)
    return 1.0 if side <= MAX_TEXTURE_SIDE else MAX_TEXTURE_SIDE / side


def display_note(width: int, height: int) -> str:
    """What the canvas shows of a photo over the texture limit ("" when it is shown whole)."""
    f = display_factor(width, height)
    if f >= 1.0:
        return ""
    return (f"shown downscaled to {max(1, round(width * f))}×{max(1, round(height * f))} (×{f:.2f}); "
            f"zoomed in past {1 / f:.1f}:1 the full-resolution pixels of the view are shown")


def preview_of(rgb: np.ndarray) -> np.ndarray | None:
    """The photo at :data:`PREVIEW_SIDE` (area-averaged), or None when it is not much larger."""
    h, w = rgb.shape[:2]
    side = max(h, w)
    if side <= PREVIEW_ABOVE * PREVIEW_SIDE:
        return None
    import cv2

    f = PREVIEW_SIDE / side
    return cv2.resize(rgb, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)


def _decode(path: Path) -> np.ndarray:
    from dfpe.imageio import read_image

    rgb = read_image(path)
    h, w = rgb.shape[:2]
    side = max(h, w)
    if side > MAX_TEXTURE_SIDE:
        import cv2

        f = MAX_TEXTURE_SIDE / side
        rgb = cv2.resize(rgb, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)
    return rgb


class ImageCache:
    def __init__(self, capacity: int = 6) -> None:
        self.capacity = capacity
        self._items: OrderedDict[Path, Future[np.ndarray]] = OrderedDict()
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="dfpe-decode")

    def _future(self, path: Path) -> Future[np.ndarray]:
        with self._lock:
            fut = self._items.get(path)
            if fut is not None:
                self._items.move_to_end(path)
                return fut
            fut = self._pool.submit(_decode, path)
            self._items[path] = fut
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)
            return fut

    def get(self, path: Path, timeout: float = 30.0) -> np.ndarray:
        """The display RGB of ``path``; raises ImageError (naming the file) when it cannot be shown."""
        fut = self._future(Path(path))
        try:
            return fut.result(timeout=timeout)
        except ImageError:
            self.forget(path)  # the file may be fixed later
            raise
        except Exception as exc:  # noqa: BLE001 - anything else is reported the same way
            self.forget(path)
            raise ImageError(path, f"cannot be shown ({type(exc).__name__}: {exc})") from exc

    def prefetch(self, path: Path | None) -> None:
        if path is not None:
            self._future(Path(path))

    def forget(self, path: Path) -> None:
        with self._lock:
            self._items.pop(Path(path), None)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
