"""Small JPEG thumbnails for the image list, as data URIs, kept in a bounded LRU.

Made from the decoded image (``dfpe.imageio.read_image``: EXIF applied, like the canvas)
the first time a page shows them; a page is a handful, so a 100,000-image project never
holds more than ``capacity`` of them.
"""

from __future__ import annotations

import base64
import threading
from collections import OrderedDict
from pathlib import Path

SIDE = 112
#: A grey tile for a file that cannot be read (the list still shows its row).
UNREADABLE = ("data:image/svg+xml;base64," + base64.b64encode(
    f"<svg xmlns='http://www.w3.org/2000/svg' width='{SIDE}' height='{SIDE * 3 // 4}'>"
    "<rect width='100%' height='100%' fill='#ccc'/><text x='50%' y='55%' font-size='12' "
    "text-anchor='middle' fill='#700'>unreadable</text></svg>".encode()).decode())


def make_thumbnail(path: Path, side: int = SIDE) -> str:
    """A data URI of the image scaled to ``side`` px on its longer side (UNREADABLE on failure)."""
    import cv2

    from dfpe.errors import ImageError
    from dfpe.imageio import read_image

    try:
        rgb = read_image(path)
    except (ImageError, OSError):
        return UNREADABLE
    h, w = rgb.shape[:2]
    f = side / max(h, w, 1)
    small = cv2.resize(rgb, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 75])
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode() if ok else UNREADABLE


class Thumbnails:
    def __init__(self, capacity: int = 512) -> None:
        self.capacity = capacity
        self._items: OrderedDict[tuple[Path, str], str] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, path: Path, sha256: str) -> str:
        key = (Path(path), sha256)
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        uri = make_thumbnail(Path(path))
        with self._lock:
            self._items[key] = uri
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)
        return uri


#: Shared by every client of the process (thumbnails are the same for everyone).
THUMBNAILS = Thumbnails()
