"""The dispute queue (DESIGN §7): occluded-keypoint disputes first; both versions overlaid
in distinct colours with their pose, the differences listed; resolve by taking A, taking B
or editing, with a comment. Resolution writes the consensus through dfpe.review."""

from __future__ import annotations

import html

from app.panels.base import Panel, set_options
from app.panels.review_edit import ProposalEditor
from app.panels.review_overlay import COLOUR_A, COLOUR_B, COLOUR_EDIT, LEGEND, clear, draw_versions
from dfpe.review.causes import OCCLUDED_TIER
from dfpe.review.explain import difference_lines
from dfpe.review.workflow import resolve
from dfpe.schema import Fruit

ROOT = "/review/dispute"
QUEUE_LIMIT = 100


def _fruit(d: dict | None) -> Fruit | None:
    return None if d is None else Fruit.model_validate(d)


def summary_text(counts: dict[str, int]) -> str:
    """The queue's header: exact counts, the occluded-keypoint position ones named apart from
    the others that merely involve an occluded keypoint (both come first in the queue)."""
    by_cause = {k: v for k, v in counts.items() if not k.startswith("_")}
    n = sum(by_cause.values())
    if not n:
        return "_No open disputes._"
    occl_pos = by_cause.get("occluded_keypoint_position", 0)
    tier_other = max(counts.get("_tier", 0) - occl_pos, 0)
    parts = []
    if occl_pos:
        parts.append(f"{occl_pos} on an occluded keypoint's position")
    if tier_other:
        parts.append(f"{tier_other} more involving an occluded keypoint")
    head = f"**{n} open** dispute(s)" + (f": {', '.join(parts)} (these first)" if parts else "")
    rest = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in sorted(by_cause.items(), key=lambda kv: -kv[1]))
    return f"{head}  \nby cause: {rest}"


class DisputesPanel(Panel):
    title = "Disputes"
    order = 64
    expand = False

    def build(self) -> None:
        self.active = False
        self.current = None  # dfpe.store.Dispute
        self._names: dict[int, str] = {}
        self._rows: list = []
        self._saved_overlays: bool | None = None
        self.summary = self.gui.add_markdown("")
        self.queue = self.gui.add_dropdown("Queue", ("—",))
        self.button("Open", self.open_selected)
        self.button("Next dispute", self.open_next)
        self.button("Refresh queue", self.refresh_queue)
        self.detail = self.gui.add_markdown("")
        self.take_a = self.button("Take A", lambda: self.settle("a"), visible=False, color="cyan")
        self.take_b = self.button("Take B", lambda: self.settle("b"), visible=False, color="pink")
        self.edit_a = self.button("Edit, starting from A", lambda: self.start_edit("a"), visible=False)
        self.edit_b = self.button("Edit, starting from B", lambda: self.start_edit("b"), visible=False)
        self.editor = ProposalEditor(self, self._redraw, allow_new=False)
        self.resolve_edit = self.button("Resolve with the edit", lambda: self.settle("edit"), visible=False)
        self.comment = self.gui.add_text("Why (comment)", initial_value="", visible=False,
                                         hint="who decided is recorded; say why, for the audit log")
        self.frame_b = self.button("Frame the disputed fruit", self.frame, visible=False)
        self.close_b = self.button("Close dispute view", self.deactivate, visible=False)
        self.refresh_queue()

    # -- the queue -------------------------------------------------------------------------
    def _locked(self) -> str | None:
        """Why this client may not see the queue now (None: it may)."""
        if not self.s.may("reviewer"):
            return "_Disputes are settled by reviewers._"
        if self.s.review_mode == "blind":
            return "_Hidden during your blind second pass: submit it (or leave blind mode) first._"
        return None

    def refresh_queue(self, fresh: bool = True) -> None:
        """The queue and its summary; ``fresh`` False (an image switch): as the app read it for
        any tab in the last second."""
        locked = self._locked()
        if locked is not None:
            self._rows = []
            self.summary.content = locked
            set_options(self.queue, ("—",))
            self.queue.value = "—"
            return
        rows, breakdown = self.s.app.open_disputes(QUEUE_LIMIT, OCCLUDED_TIER, fresh=fresh)
        self._rows = rows
        self.summary.content = summary_text(breakdown)
        labels = tuple(self._label(d) for d in rows) or ("—",)
        set_options(self.queue, labels)
        self.queue.value = labels[0]

    def _label(self, d) -> str:
        det = d.detail
        who = f"{det.get('a_annotator', 'A')}/{det.get('b_annotator', 'B')}"
        name = self._names.get(d.image_id)
        if name is None:
            try:
                name = self._names[d.image_id] = self.s.project.image(d.image_id).name
            except Exception:  # noqa: BLE001 - a vanished image still gets a label
                name = f"image {d.image_id}"
        return f"#{d.id} {d.cause.replace('_', ' ')} · {name} · {who}"

    def open_selected(self) -> None:
        label = self.queue.value
        for d in getattr(self, "_rows", []):
            if self._label(d) == label:
                self.open(d.id)
                return
        self.s.notify("Nothing selected", "The queue is empty.")

    def open_next(self) -> None:
        self.refresh_queue()
        if not self._rows:
            self.s.notify("Queue empty", "No open disputes left.")
            self.deactivate()
            return
        self.open(self._rows[0].id)

    def open(self, dispute_id: int) -> None:
        s = self.s
        s.require_role("reviewer", "opening a dispute")
        if self._locked() is not None:
            raise PermissionError("the dispute queue is hidden during a blind second pass; submit it first")
        d = s.project.dispute(dispute_id)
        if s.blind_pending(d.image_id):
            raise PermissionError("submit your blind pass of this image before looking at its disputes")
        if d.status != "open":
            raise ValueError(f"dispute {dispute_id} is already {d.status}")
        s.claim_review_view(self)  # one review view at a time: cross-verification here stops
        self.current = d
        if not self.active:
            self.active = True
            self._saved_overlays = s.overlays_visible
        if s.image is None or s.image.id != d.image_id:
            s.show(s.project.image(d.image_id))
        s.overlays_visible = False  # only the two versions under dispute are drawn
        s.refresh_fruits()
        self.editor.start(None)
        for h in (self.take_a, self.take_b, self.edit_a, self.edit_b, self.comment, self.frame_b, self.close_b):
            h.visible = True
        self._redraw()
        self.frame()

    def frame(self) -> None:
        """Zoom onto both versions of the disputed fruit (the union of their boxes)."""
        if self.current is None:
            return
        boxes = [f.box for f in (_fruit(self.current.detail.get("a_fruit")), _fruit(self.current.detail.get("b_fruit")))
                 if f is not None]
        if boxes:
            self.s.frame_box((min(b.x1 for b in boxes), min(b.y1 for b in boxes),
                              max(b.x2 for b in boxes), max(b.y2 for b in boxes)))
            self._redraw()  # markers sized for the new zoom

    def start_edit(self, side: str) -> None:
        if self.current is None:
            return
        base = _fruit(self.current.detail.get(f"{side}_fruit"))
        if base is None:
            raise ValueError(f"version {side.upper()} has no fruit here to start from")
        self.editor.start(base)
        self.editor.set_visible(True)
        self.resolve_edit.visible = True
        self._redraw()

    def _redraw(self) -> None:
        s = self.s
        d = self.current
        if not self.active or d is None:
            return
        det = d.detail
        a_name, b_name = det.get("a_annotator", "A"), det.get("b_annotator", "B")
        edit = self.editor.proposal if (self.editor.changed or self.editor.base is not None) else None
        draw_versions(s, ROOT, [(f"A {a_name}", _fruit(det.get("a_fruit")), COLOUR_A),
                                (f"B {b_name}", _fruit(det.get("b_fruit")), COLOUR_B),
                                ("edit", edit, COLOUR_EDIT)])
        lines = "\n".join(f"- {html.escape(x)}" for x in difference_lines(det))
        self.detail.content = (
            f"**Dispute #{d.id}** — {html.escape(d.cause.replace('_', ' '))} ({det.get('mode', '?')}), "
            f"priority {d.priority}  \n"
            f"<span style='color:rgb{COLOUR_A}'>■ A {html.escape(a_name)}</span> · "
            f"<span style='color:rgb{COLOUR_B}'>■ B {html.escape(b_name)}</span>  \n{LEGEND}\n\n{lines}"
            + (f"\n\n{self.editor.describe()}" if self.editor.base is not None or self.editor.changed else "")
        )

    def settle(self, choice: str) -> None:
        s = self.s
        if not s.require_annotator() or self.current is None:
            return
        s.require_role("reviewer", "settling a dispute")
        det = self.current.detail
        if s.annotator in (det.get("a_annotator"), det.get("b_annotator")):
            raise PermissionError(f"dispute {self.current.id} is between {det.get('a_annotator')} and "
                                  f"{det.get('b_annotator')}: a party cannot settle its own dispute; another reviewer must")
        comment = (self.comment.value or "").strip()
        if not comment:
            raise ValueError("say why in the comment box: the reason goes into the audit log")
        edited = self.editor.proposal if choice == "edit" else None
        if choice == "edit" and not (self.editor.changed or self.editor.base is not None):
            raise ValueError("start an edit from A or B first")
        rev = resolve(s.project, self.current.id, s.annotator, choice, comment, edited=edited)  # type: ignore[arg-type]
        s.notify("Resolved", f"Dispute #{self.current.id}: consensus revision {rev.id} ({rev.n_fruits} fruits).")
        self.comment.value = ""
        s.image = s.project.image(s.image.id)
        s.emit("on_progress")
        self.editor.set_visible(False)
        self.resolve_edit.visible = False
        self.open_next()

    def release_review_view(self) -> None:
        """Cross-verification started in this tab: the dispute view closes."""
        if self.active:
            self.deactivate()

    def deactivate(self) -> None:
        s = self.s
        s.drop_review_view(self)
        self.active = False
        self.current = None
        clear(s, ROOT)
        self.editor.set_visible(False)
        for h in (self.take_a, self.take_b, self.edit_a, self.edit_b, self.comment, self.frame_b, self.close_b,
                  self.resolve_edit):
            h.visible = False
        self.detail.content = ""
        if self._saved_overlays is not None:
            s.overlays_visible = self._saved_overlays
            self._saved_overlays = None
            s.refresh_fruits()

    # -- hooks -----------------------------------------------------------------------------
    def on_image(self) -> None:
        if self.active and self.current is not None and (self.s.image is None or self.s.image.id != self.current.image_id):
            self.deactivate()  # the user navigated away
        if not self.active:
            self.refresh_queue(fresh=False)


PANEL = DisputesPanel
