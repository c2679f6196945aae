"""Brightness, contrast and gamma of the photo as shown (view only: the file, the cache and
the labels are never touched); for a photo over the texture limit, what is shown and the
full-resolution crop when zoomed in (app.detail)."""

from __future__ import annotations

from app.adjust import ViewAdjust
from app.detail import DetailView
from app.images import display_note
from app.panels.base import Panel


class DisplayPanel(Panel):
    title = "Display"
    order = 34
    expand = False

    def build(self) -> None:
        s = self.s
        self.brightness = self.gui.add_slider("Brightness", min=-0.5, max=0.5, step=0.05, initial_value=0.0)
        self.contrast = self.gui.add_slider("Contrast", min=0.5, max=3.0, step=0.1, initial_value=1.0)
        self.gamma = self.gui.add_slider("Gamma", min=0.3, max=3.0, step=0.1, initial_value=1.0,
                                         hint="above 1 lifts the shadows")
        for h in (self.brightness, self.contrast, self.gamma):
            h.on_update(s.handler(self._changed, key="display"))
        self.button("Reset display", self.reset)
        self.note = self.gui.add_markdown("_View only: the image file is never changed._")
        self.texture = self.gui.add_markdown("")
        self.detail = DetailView(s)

    def on_image(self) -> None:
        self.detail.reset()
        row = self.s.image
        note = display_note(row.width, row.height) if row is not None else ""
        self.texture.content = f"_{note}_" if note else ""
        self.detail.update()

    def _changed(self, _e: object = None) -> None:
        self.s.set_view_adjust(ViewAdjust(float(self.brightness.value), float(self.contrast.value),
                                          float(self.gamma.value)))
        self.detail.update(force=True)

    def reset(self) -> None:
        self.brightness.value, self.contrast.value, self.gamma.value = 0.0, 1.0, 1.0
        self.s.set_view_adjust(ViewAdjust())
        self.detail.update(force=True)


PANEL = DisplayPanel
