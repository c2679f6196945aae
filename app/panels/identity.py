"""Who is annotating in this browser (remembered in the browser's localStorage)."""

from __future__ import annotations

from app.panels.base import Panel


class IdentityPanel(Panel):
    title = "Annotator"
    order = 10

    def build(self) -> None:
        self.name = self.gui.add_text("Your name", initial_value="", hint="edits are saved under this name")
        self.button("Use this name", lambda: self.s.set_annotator(self.name.value))
        self.status = self.gui.add_markdown("_Type your name to start editing._")

    def on_identity(self) -> None:
        if self.s.annotator and self.name.value != self.s.annotator:
            self.name.value = self.s.annotator
        self.status.content = f"Editing as **{self.s.annotator}**." if self.s.annotator else "_Type your name to start editing._"


PANEL = IdentityPanel
