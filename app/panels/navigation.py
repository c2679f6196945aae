"""Where am I: previous/next, jump, filter, the image's state and the project's progress."""

from __future__ import annotations

import html

from app.image_list import QC_FILTER
from app.images import display_note
from app.panels.base import Panel

#: The label QC list (the Q walk's order, most disagreement first) as a filter.
QC_LABEL = "QC: model disagrees"
FILTERS = ("all", "unlabelled", "mine", "needs_second_pass", "disputed", "done", QC_LABEL)
#: Dropdown text → the session's filter name (the others are their own name).
FILTER_NAMES = {QC_LABEL: QC_FILTER}


def _where(pos: str, row: object) -> str:
    note = display_note(row.width, row.height)  # type: ignore[attr-defined]
    return (f"**{pos}** · `{row.name}` · {row.width}×{row.height} · state **{row.state}**"  # type: ignore[attr-defined]
            + (f"  \n_{note}_" if note else ""))


class NavigationPanel(Panel):
    title = "Image"
    order = 20

    def build(self) -> None:
        s = self.s
        self.where = self.gui.add_markdown("…")
        self.error = self.gui.add_html("", visible=False)
        self.go = self.group("Go to", {"◀ Prev (A)": "prev", "Next ▶ (D)": "next", "Unlabelled ▶ (U)": "next_todo"})
        self.jump = self.gui.add_text("Jump to", initial_value="", hint="a position (12, #12) or a file name or part of one (000025); Enter jumps")
        self.button("Go", lambda: s.jump(self.jump.value))
        self.filter = self.gui.add_dropdown("Filter", FILTERS, initial_value="all",
                                            hint=f"{QC_LABEL}: the labelled images the model disagrees with, "
                                                 "most first (after Rank images in Pre-annotate)")
        self.filter.on_update(s.handler(lambda e: self._set_filter()))
        self.progress = self.gui.add_progress_bar(0.0, animated=False)
        self.counts = self.gui.add_markdown("")

    def _set_filter(self) -> None:
        s = self.s
        try:
            s.set_filter(FILTER_NAMES.get(self.filter.value, self.filter.value))
        except Exception:
            self.filter.value = next((k for k, v in FILTER_NAMES.items() if v == s.filter), s.filter)  # still in force
            raise

    def on_image(self) -> None:
        s = self.s
        row = s.image
        note = s.qc_note()
        if row is None:
            self.where.content = f"**No image** in filter `{s.filter}`." + (f"  \n_{html.escape(note)}_" if note else "")
        else:
            pos = f"{(s.index or 0) + 1} / {s.count}" if s.index is not None else f"– / {s.count}"
            self.where.content = _where(pos, row)
        if s.image_error:
            self.error.content = ('<div class="dfpe-error-card"><b>Cannot show this image</b><br>'
                                  f"{html.escape(s.image_error)}<br><i>Navigation still works.</i></div>")
            self.error.visible = True
        else:
            self.error.visible = False
        self.on_progress()

    def on_progress(self) -> None:
        s = self.s
        counts = s.app.counts()
        if not counts:
            return
        total, done = counts["images"] or 1, counts["labelled"]
        self.progress.value = round(100.0 * done / total, 1)
        parts = " · ".join(f"{k.replace('_', ' ')} {v}" for k, v in counts["states"].items())
        self.counts.content = f"**{done} of {counts['images']} labelled** — {parts}"
        if s.image is not None:
            pos = f"{(s.index or 0) + 1} / {s.count}" if s.index is not None else f"– / {s.count}"
            self.where.content = _where(pos, s.image)


PANEL = NavigationPanel
