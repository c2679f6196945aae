"""Drawing tools and edits of the selected fruit (each also on a hotkey, see app.actions)."""

from __future__ import annotations

from app.panels.base import Panel, set_options

TOOL_LABELS = {"box": "Box", "stem": "Stem", "navel": "Navel", "edit": "Select"}


class ToolsPanel(Panel):
    title = "Edit"
    order = 30

    def build(self) -> None:
        s = self.s
        self.tool = self.gui.add_button_group("Tool", tuple(TOOL_LABELS.values()))
        self.tool.on_click(s.handler(lambda e: s.interaction.set_tool(
            {v: k for k, v in TOOL_LABELS.items()}[self.tool.value]), user_only=False))
        self.tool_hint = self.gui.add_markdown("")
        self.fruit = self.gui.add_dropdown("Fruit", ("none",), initial_value="none")
        self.fruit.on_update(s.handler(self._pick))
        self.detail = self.gui.add_markdown("")
        for text, name in (("Front/back (F)", "flip"), ("Stem visible/occluded (1)", "stem_vis"),
                           ("Navel visible/occluded (2)", "navel_vis")):
            self.button(text, lambda n=name: s.run_action(n))
        self.group("Fruits", {"Delete (Del)": "delete", "Copy previous (R)": "copy_prev"})
        self.group("History", {"Undo (Ctrl+Z)": "undo", "Redo (Ctrl+Y)": "redo"})
        self.pose_all = self.gui.add_checkbox("Pose for all fruits (P)", initial_value=False)
        self.pose_all.on_update(s.handler(self._pose_all))
        self.visible = self.gui.add_checkbox("Show overlays (H)", initial_value=True)
        self.visible.on_update(s.handler(self._visible))
        self.group("View", {"Fit (V)": "fit", "1:1 (0)": "one_to_one", "Frame fruit (C)": "frame"})
        self.on_tool()

    def _pick(self, _e: object) -> None:
        v = self.fruit.value
        self.s.select(None if v == "none" else int(v.split()[0].lstrip("#")) - 1)

    def _pose_all(self, _e: object) -> None:
        self.s.pose_all = bool(self.pose_all.value)
        self.s.refresh_fruits()

    def _visible(self, _e: object) -> None:
        self.s.overlays_visible = bool(self.visible.value)
        self.s.refresh_fruits()

    def on_tool(self) -> None:
        hints = {
            "box": "Drag a rectangle around a fruit (right-drag pans, the wheel zooms toward the pointer).",
            "stem": "Click the **stem** of the selected fruit.",
            "navel": "Click the **navel** of the selected fruit.",
            "edit": "Click a fruit to select it; drag handles to move; drag elsewhere to orbit.",
        }
        self.tool_hint.content = f"Tool: **{TOOL_LABELS[self.s.tool]}** — {hints[self.s.tool]}"

    def on_fruits(self) -> None:
        s = self.s
        options = ["none"] + [f"#{i + 1} {f.orientation.value}" for i, f in enumerate(s.fruits)]
        set_options(self.fruit, options)
        self.fruit.value = options[s.selected + 1] if s.selected is not None else "none"
        if self.pose_all.value != s.pose_all:
            self.pose_all.value = s.pose_all
        if self.visible.value != s.overlays_visible:
            self.visible.value = s.overlays_visible
        if s.selected is None:
            self.detail.content = f"{len(s.fruits)} fruits. _None selected._"
            return
        f = s.fruits[s.selected]
        b = f.box

        def kp(name: str) -> str:
            k = getattr(f, name)
            return "—" if k is None else f"({k.x:.1f}, {k.y:.1f}) {'visible' if k.visible else 'occluded'}"

        self.detail.content = (f"**#{s.selected + 1}** {f.orientation.value} · box ({b.x1:.1f}, {b.y1:.1f})–"
                               f"({b.x2:.1f}, {b.y2:.1f})  \nstem {kp('stem')}  \nnavel {kp('navel')}  \n"
                               f"provenance {f.provenance.value}")

    on_image = on_fruits


PANEL = ToolsPanel
