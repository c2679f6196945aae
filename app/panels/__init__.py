"""The GUI panels, one module each; a module exposes ``PANEL``, a :class:`~app.panels.base.Panel` subclass.

To add a panel (e.g. review / disputes), write ``app/panels/<name>.py`` and append its module
name to ``PANEL_MODULES``; panels are built in ``order`` for every client that connects.
"""

from __future__ import annotations

import importlib
import logging
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from app.panels.base import Panel
    from app.session import Session

log = logging.getLogger("dfpe.app")

PANEL_MODULES: list[str] = [
    "app.panels.identity",
    "app.panels.navigation",
    "app.panels.others",
    "app.panels.image_state",
    "app.panels.gallery",
    "app.panels.tools",
    "app.panels.display",
    "app.panels.pose",
    "app.panels.preannotate",
    "app.panels.train",
    "app.panels.export",
    "app.panels.review",
    "app.panels.disputes",
    "app.panels.agreement",
    "app.panels.help",
]


def build_panels(session: "Session") -> list["Panel"]:
    classes = []
    for name in PANEL_MODULES:
        try:
            classes.append(importlib.import_module(name).PANEL)
        except Exception:  # noqa: BLE001 - a broken optional panel must not stop the app
            log.exception("panel module %s could not be loaded", name)
    panels = []
    for cls in sorted(classes, key=lambda c: c.order):
        try:
            panels.append(cls(session))
        except Exception:  # noqa: BLE001
            log.exception("panel %s could not be built", cls.__name__)
    return panels
