"""Pointer gestures → edits: drag a rectangle for a box, click for stem/navel, drag handles.

Tools: ``box`` (plain left-drag draws a box; Shift+drag draws one in any tool), ``stem`` and
``navel`` (a click places that keypoint on the selected fruit, or on the fruit under the
pointer), ``edit`` (a click selects; left-drag on empty space orbits the 3D view). After a
box the tool moves on to stem, then navel, then back to box, so a fruit is drag–click–click.
Dragging a keypoint or a box handle works in every tool. A drag shows live feedback and is
saved once, on release; a client that vanishes mid-drag saves nothing.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from dfpe.schema import Fruit

from . import edits
from .view import ray_to_image, screen_to_image

if TYPE_CHECKING:
    from .session import Session

log = logging.getLogger("dfpe.app")

TOOLS = ("edit", "box", "stem", "navel")
#: A rectangle gesture this soon after a handle drag is that drag, not a new box.
DRAG_SUPPRESS_S = 0.6


@dataclass
class DragState:
    target: tuple[str, int, Any]
    fruit: Fruit  #: the fruit as it was when the drag started
    grab: tuple[float, float]  #: image pixel under the pointer at the start
    current: Fruit | None = None


class Interaction:
    def __init__(self, session: "Session") -> None:
        self.s = session
        self.drag: DragState | None = None
        self.last_drag_t = 0.0
        scene = session.client.scene
        self._rect_cb = session.handler(self.on_rect)
        scene.on_click()(session.handler(self.on_click))
        scene.on_rect_select(modifier="shift")(session.handler(self.on_rect))
        self._box_rect_on = False
        self.set_tool("box", announce=False)

    # -- tools ------------------------------------------------------------------------------
    def set_tool(self, tool: str, announce: bool = True) -> None:
        if tool not in TOOLS:
            raise ValueError(f"unknown tool {tool!r}")
        self.s.tool = tool
        scene = self.s.client.scene
        want = tool == "box"
        if want and not self._box_rect_on:
            scene.on_rect_select()(self._rect_cb)
        elif not want and self._box_rect_on:
            scene.remove_rect_select_callback(self._rect_cb)
        self._box_rect_on = want
        if announce:
            self.s.emit("on_tool")

    # -- gestures ---------------------------------------------------------------------------
    def on_rect(self, event: Any) -> None:
        s = self.s
        if time.monotonic() - self.last_drag_t < DRAG_SUPPRESS_S or self.drag is not None:
            return
        if s.image is None or not s.require_annotator():
            return
        cam = s.camera()
        p = screen_to_image(tuple(event.screen_min), cam)
        q = screen_to_image(tuple(event.screen_max), cam)
        if p is None or q is None:
            return
        box = edits.box_from_corners(p, q, s.image.width, s.image.height)
        if box is None:
            return
        if s.edit(lambda fr: edits.add_fruit(fr, box, s.annotator), select=len(s.fruits)):
            self.set_tool("stem")

    def on_click(self, event: Any) -> None:
        s = self.s
        if s.image is None or time.monotonic() - self.last_drag_t < 0.2:
            return
        uv = ray_to_image(tuple(event.ray_origin), tuple(event.ray_direction))
        if uv is None:
            return
        u, v = uv
        log.debug("client %s: click at image (%.1f, %.1f), tool %s", s.client.client_id, u, v, s.tool)
        if s.tool in ("stem", "navel"):
            self._place(s.tool, u, v)
            return
        hit = edits.fruit_at(s.fruits, u, v)
        if hit is None:
            for j in s.visible_proposals():
                b = s.proposals[j].box
                if b.x1 <= u <= b.x2 and b.y1 <= v <= b.y2:
                    s.selected_proposal = j
                    s.selected = None
                    s.refresh_fruits()
                    return
        s.selected_proposal = None
        s.select(hit)

    def _place(self, which: str, u: float, v: float) -> None:
        s = self.s
        if not s.require_annotator():
            return
        i = s.selected
        if i is None:
            i = edits.fruit_at(s.fruits, u, v)
        if i is None:
            s.notify("No fruit here", "Draw the fruit's box first (drag with the Box tool, or Shift+drag).")
            return
        if not s.commit(edits.set_keypoint(s.fruits, i, which, u, v, s.image.width, s.image.height), select=i):
            return
        if which == "stem":
            self.set_tool("navel" if s.fruits[i].navel is None else "edit")
        else:
            self.set_tool("box" if s.fruits[i].stem is not None else "stem")

    # -- handle drags -----------------------------------------------------------------------
    def on_drag(self, target: tuple[str, int, Any], event: Any) -> None:
        s = self.s
        self.last_drag_t = time.monotonic()
        kind, i, _ = target
        if s.image is None or not 0 <= i < len(s.fruits):
            self.drag = None
            return
        cam = s.camera()
        phase = event.phase
        if self.drag is None or self.drag.target != target:
            if phase == "end" and self.drag is None:
                return
            grab = screen_to_image(tuple(event.start_screen_pos), cam)
            if grab is None:
                return
            self.drag = DragState(target, s.fruits[i], grab)
            if s.selected != i and kind == "kp":
                s.selected = i
        if phase == "start":
            return
        t0 = time.perf_counter()
        p = screen_to_image(tuple(event.end_screen_pos), cam)
        if p is not None:
            moved = self._apply(self.drag, p)
            if moved is not None:
                self.drag.current = moved
                if phase == "update":
                    s.overlay.preview(i, moved, s.compute_pose([moved]), s.draw_options())
                    s.timings.setdefault("drag_update", []).append(time.perf_counter() - t0)
        if phase == "end":
            done, self.drag = self.drag, None
            if done.current is not None and not s.closed:
                s.commit(edits.replace(s.fruits, i, done.current), select=i)
            else:
                s.refresh_fruits()

    def _apply(self, d: DragState, p: tuple[float, float]) -> Fruit | None:
        """The dragged fruit with the pointer at image pixel ``p`` (None: not a valid shape)."""
        s = self.s
        w, h = s.image.width, s.image.height
        du, dv = p[0] - d.grab[0], p[1] - d.grab[1]
        kind, _, which = d.target
        f = d.fruit
        try:
            if kind == "kp":
                kp = getattr(f, which)
                if kp is None:
                    return None
                return edits.set_keypoint([f], 0, which, kp.x + du, kp.y + dv, w, h)[0]
            if kind == "centre":
                return edits.move_fruit([f], 0, du, dv, w, h)[0]
            if kind == "corner":
                b = f.box
                corners = [(b.x1, b.y1), (b.x2, b.y1), (b.x2, b.y2), (b.x1, b.y2)]
                cx, cy = corners[which]
                box = edits.box_from_corners(corners[(which + 2) % 4], (cx + du, cy + dv), w, h)
                return None if box is None else edits.set_box([f], 0, box)[0]
        except ValueError:
            return None
        return None
