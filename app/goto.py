"""Where "Jump to" and a reload take a labeller.

* Jump: ``#12`` or a plain ``12`` (no leading zero, within the filter) is a position in the
  filter; anything else, a file name or any part of one (``000025``, ``IMG_4031``), finds the
  image by name — an exact name first, else the first path containing the text.
* Reload: each tab remembers the image it shows in the browser's local storage (one key per
  project folder and user), and the next page load of that browser opens it again.
"""

from __future__ import annotations

import hashlib
import logging
from typing import Any

from .image_list import StoreList

log = logging.getLogger("dfpe.app")


def resolve_jump(project: Any, text: str, filter: str, annotator: str | None, walk: Any = None) -> Any:
    """The image a "Jump to" text means; ValueError saying what was looked for. ``walk``: the
    list positions count in (app.image_list; default the store's ``filter``)."""
    text = (text or "").strip()
    if not text:
        raise ValueError("type a position (12, #12) or part of a file name")
    if walk is None:
        walk = StoreList(project, filter, annotator)
    count = walk.count()
    as_index = text[1:] if text.startswith("#") else text
    if as_index.isdigit() and (text.startswith("#") or (not text.startswith("0") and 1 <= int(text) <= count)):
        k = int(as_index)
        row = walk.at(k - 1) if k >= 1 else None
        if row is None:
            raise ValueError(f"no image #{k} in filter '{filter}' ({count} images)")
        return row
    rows = project.find(text, limit=50)
    if not rows:
        raise ValueError(f"no image whose name contains {text!r}")
    low = text.lower()
    exact = [r for r in rows if r.name.lower() == low or r.path.lower() == low
             or r.name.rsplit(".", 1)[0].lower() == low]
    return (exact or rows)[0]


def storage_key(project: Any, annotator: str | None) -> str:
    """One key per project folder and user: two people sharing a browser each resume their own."""
    root = f"{getattr(project, 'root', 'project')}\n{annotator or ''}"
    return "dfpe.image." + hashlib.sha1(root.encode()).hexdigest()[:12]


def remember(client: Any, project: Any, annotator: str | None, row: Any) -> None:
    """Note the image this tab shows (a one-way message: no round trip)."""
    if row is None:
        return
    try:
        client.local_storage.set_item(storage_key(project, annotator), row.path)
    except Exception:  # noqa: BLE001 - a blocked storage only loses the resume
        log.debug("could not remember the image", exc_info=True)


def stored_path(client: Any, project: Any, annotator: str | None, timeout: float = 3.0) -> str | None:
    """The path of the image this browser showed last in this project (a round trip to the tab)."""
    try:
        return client.local_storage.get_item(storage_key(project, annotator), timeout=timeout) or None
    except Exception:  # noqa: BLE001 - a disconnect, a blocked storage or a silent tab
        return None


def row_of(project: Any, path: str | None) -> Any:
    """The image registered under ``path``, if it still exists."""
    if not path:
        return None
    try:
        return project.image_by_path(path)
    except Exception:  # noqa: BLE001 - a removed image: start from the first
        return None

