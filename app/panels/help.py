"""The help and shortcut sheet, loaded from static/help.md (and the app's CSS from static/app.css)."""

from __future__ import annotations

from app.panels.base import Panel
from app.static_files import read_static


class HelpPanel(Panel):
    title = "Help & shortcuts"
    order = 90
    expand = False

    def build(self) -> None:
        css = read_static("app.css")
        if css:
            self.gui.add_html(f"<style>{css}</style>")
        self.gui.add_markdown(read_static("help.md") or "_static/help.md is missing._")


PANEL = HelpPanel
