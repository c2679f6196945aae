"""Who has labelled this image: on first open a labelled image says "alice labelled this
image (7 fruits)" instead of a bare "0 fruits", and offers to view those labels (read-only,
drawn over the photo) or to cross-verify them. A blind pass sees only how many others there
are; viewing needs the reviewer role where the app has roles."""

from __future__ import annotations

import html

from app.panels.base import Panel
from app.panels.review_overlay import COLOUR_A, LEGEND, clear, draw_versions
from dfpe.review.workflow import annotators_in_order
from dfpe.store import CONSENSUS

ROOT = "/review/peek"


def _blind_here(s) -> bool:  # noqa: ANN001 - app.session.Session
    """A blind pass of this image is under way in this tab: others' work stays hidden."""
    return s.image is not None and s.blind_pending(s.image.id)


def _may_review(s) -> bool:  # noqa: ANN001
    may = getattr(s, "may", None)  # roles, where the app has them
    return True if may is None else bool(may("reviewer"))


class OthersPanel(Panel):
    title = "Labelled by"
    order = 21

    def build(self) -> None:
        self.others: list[tuple[str, int]] = []  # (annotator, fruits), first labeller first
        self.viewing: str | None = None
        self._base = ""
        self.text = self.gui.add_markdown("")
        self.view_b = self.button("View their labels", self.toggle_view, visible=False)
        self.cross_b = self.button("Cross-verify", self.cross_verify, visible=False)

    def on_image(self) -> None:
        s = self.s
        self._stop_view()
        if s.image is None:
            self.others = []
            self.text.content = ""
            self.view_b.visible = self.cross_b.visible = False
            return
        snap = s.image_snapshot()
        heads = snap.heads
        order = annotators_in_order(s.project, s.image.id, snap)
        self.others = [(a, heads[a].n_fruits) for a in order if a != s.annotator]
        if self.others and _blind_here(s):
            n = len(self.others)
            self.text.content = f"{n} other annotator{'s' if n != 1 else ''} labelled this image (hidden: blind pass)"
            self.others = []
            self.view_b.visible = self.cross_b.visible = False
            return
        lines = [f"**{html.escape(a)}** labelled this image ({n} fruit{'s' if n != 1 else ''})" for a, n in self.others]
        if CONSENSUS in heads:
            lines.append(f"consensus: {heads[CONSENSUS].n_fruits} fruits")
        mine = heads.get(s.annotator) if s.annotator else None
        if mine is not None:
            lines.append(f"you: {mine.n_fruits} fruits")
        elif lines:
            lines.append("_you have not labelled it yet_")
        self._base = "  \n".join(lines) if lines else "_Nobody has labelled this image yet._"
        may = _may_review(s)
        if self.others and not may:
            self._base += "  \n_viewing or cross-verifying their labels needs the reviewer role_"
        self.text.content = self._base
        self.view_b.visible = self.cross_b.visible = bool(self.others) and may
        if self.others:
            self.view_b.label = f"View {self.others[0][0]}'s labels"
            self.cross_b.label = f"Cross-verify {self.others[0][0]}"

    on_identity = on_image
    on_review_mode = on_image

    def toggle_view(self) -> None:
        if self.viewing is not None:
            self._stop_view()
            return
        s = self.s
        if s.image is None or not self.others or _blind_here(s) or not _may_review(s):
            return
        name = self.others[0][0]
        rev = s.project.head(s.image.id, name)
        if rev is None:
            return
        draw_versions(s, ROOT, [(f"{name} #{j + 1}", f, COLOUR_A) for j, f in enumerate(rev.fruits)], stack_labels=False)
        self.viewing = name
        self.view_b.label = f"Hide {name}'s labels"
        self.text.content = self._base + f"  \n_showing {html.escape(name)}'s labels (read-only)_ — {LEGEND}"

    def _stop_view(self) -> None:
        if self.viewing is not None:
            clear(self.s, ROOT)
            self.viewing = None
            self.text.content = self._base
            if self.others:
                self.view_b.label = f"View {self.others[0][0]}'s labels"

    def cross_verify(self) -> None:
        if not self.others:
            return
        self._stop_view()
        name = self.others[0][0]
        self.s.request_review("cross-verify", name)
        self.s.notify("Cross-verifying", f"{name}'s fruits, one at a time: see the Second pass panel below.")


PANEL = OthersPanel
