"""Editing one fruit as a proposal (cross-verification) or a consensus edit (disputes),
without touching the editor's own annotation: the draft lives here until it is submitted.

Placing a keypoint: press "Place stem/navel", then click the photo. A missed fruit: press
"Draw a missed fruit", then drag its box. Every edit goes through ``app.edits`` (validated).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from app import edits
from app.view import ray_to_image, screen_to_image
from dfpe.schema import Fruit


class ProposalEditor:
    """A draft fruit and the buttons that change it (built into the caller's GUI folder)."""

    def __init__(self, panel: Any, on_change: Callable[[], None], allow_new: bool = True) -> None:
        self.p = panel
        self.s = panel.s
        self.on_change = on_change
        self.base: Fruit | None = None
        self.fruit: Fruit | None = None
        self.removed = False
        self.armed: str | None = None
        gui = panel.gui
        self.hint = gui.add_markdown("")
        self.buttons = [
            panel.button("Flip front / back", self.flip),
            panel.button("Stem visible ⇄ occluded", lambda: self.toggle("stem")),
            panel.button("Navel visible ⇄ occluded", lambda: self.toggle("navel")),
            panel.button("Place stem (then click)", lambda: self.arm("stem")),
            panel.button("Place navel (then click)", lambda: self.arm("navel")),
            panel.button("Not a fruit (remove)", self.remove),
        ]
        if allow_new:
            self.buttons.append(panel.button("Draw a missed fruit (then drag)", lambda: self.arm("box")))
        self._rect_cb = self.s.handler(self._on_rect)
        self._rect_on = False
        self.s.client.scene.on_click()(self.s.handler(self._on_click))
        self.set_visible(False)

    # -- state -----------------------------------------------------------------------------
    def start(self, base: Fruit | None) -> None:
        self.base, self.fruit, self.removed = base, base, False
        self.disarm()
        self._changed()

    @property
    def changed(self) -> bool:
        return self.removed or self.fruit != self.base

    @property
    def proposal(self) -> Fruit | None:
        """The edited fruit, or None when the draft says "no fruit here"."""
        return None if self.removed else self.fruit

    def set_visible(self, visible: bool) -> None:
        for b in self.buttons:
            b.visible = visible
        self.hint.visible = visible
        if not visible:
            self.disarm()

    # -- edits -----------------------------------------------------------------------------
    def _need(self) -> Fruit:
        if self.fruit is None:
            raise ValueError("no fruit to edit: pick a fruit, or draw a missed one first")
        return self.fruit

    def flip(self) -> None:
        self.fruit = edits.toggle_orientation([self._need()], 0)[0]
        self.removed = False
        self._changed()

    def toggle(self, which: str) -> None:
        f = self._need()
        if getattr(f, which) is None:
            raise ValueError(f"this fruit has no {which}: place it first")
        self.fruit = edits.toggle_visible([f], 0, which)[0]  # type: ignore[arg-type]
        self.removed = False
        self._changed()

    def remove(self) -> None:
        self.removed = True
        self.disarm()
        self._changed()

    def arm(self, what: str) -> None:
        if what in ("stem", "navel"):
            self._need()
        self.armed = what
        scene = self.s.client.scene
        if what == "box" and not self._rect_on:
            scene.on_rect_select()(self._rect_cb)
            self._rect_on = True
        self.s.interaction.set_tool("edit")  # the click is for the draft, not the editor's own fruits
        self.hint.content = {"stem": "**Click the photo** where the stem is.",
                             "navel": "**Click the photo** where the navel is (occluded: where it must be).",
                             "box": "**Drag a box** around the missed fruit."}[what]

    def disarm(self) -> None:
        self.armed = None
        if self._rect_on:
            self.s.client.scene.remove_rect_select_callback(self._rect_cb)
            self._rect_on = False
        self.hint.content = ""

    def _on_click(self, event: Any) -> None:
        if self.armed not in ("stem", "navel") or self.s.image is None:
            return
        uv = ray_to_image(tuple(event.ray_origin), tuple(event.ray_direction))
        if uv is None:
            return
        w, h = self.s.image.width, self.s.image.height
        self.fruit = edits.set_keypoint([self._need()], 0, self.armed, uv[0], uv[1], w, h)[0]  # type: ignore[arg-type]
        self.removed = False
        self.disarm()
        self._changed()

    def _on_rect(self, event: Any) -> None:
        if self.armed != "box" or self.s.image is None:
            return
        cam = self.s.camera()
        p = screen_to_image(tuple(event.screen_min), cam)
        q = screen_to_image(tuple(event.screen_max), cam)
        if p is None or q is None:
            return
        box = edits.box_from_corners(p, q, self.s.image.width, self.s.image.height)
        if box is None:
            return
        self.base = None
        self.fruit = edits.add_fruit([], box, self.s.annotator or "reviewer")[0]
        self.removed = False
        self.disarm()
        self._changed()
        self.arm("stem")

    def _changed(self) -> None:
        self.on_change()

    def describe(self) -> str:
        if self.removed:
            return "draft: **no fruit here**"
        if self.fruit is None:
            return "draft: —"
        if not self.changed:
            return "draft: unchanged"
        f = self.fruit
        kp = ", ".join(f"{n} {'visible' if k.visible else 'occluded'}" for n in ("stem", "navel")
                       if (k := getattr(f, n)) is not None)
        return f"draft: **{f.orientation.value}**, {kp or 'no keypoints yet'}"
