"""The image as a whole: done with no fruit, a flag or skip with its reason, comments, and
the image's warnings (a fruit with only a box, a pose that is not ok)."""

from __future__ import annotations

import html

from app import image_actions as ia
from app.labels import STATUS_TEXT
from app.panels.base import Panel

#: Comments shown (the newest); the store keeps them all.
SHOWN_COMMENTS = 8


class ImageStatePanel(Panel):
    title = "Image notes"
    order = 25

    def build(self) -> None:
        s = self.s
        self.state = self.gui.add_markdown("")
        self.warnings = self.gui.add_markdown("")
        self.group("Whole image", {"Done, no fruit (G)": "no_fruit"})
        self.text = self.gui.add_text("Reason / comment", initial_value="",
                                      hint="why you flag or skip this image, or a comment for everyone")
        g = self.gui.add_button_group("Note", ("Flag", "Skip", "Comment"))
        g.on_click(s.handler(lambda _e: self._note(g.value), user_only=False))
        self.clear = self.gui.add_button_group("Clear", ("Unflag", "Unskip"), visible=False)
        self.clear.on_click(s.handler(lambda _e: self._clear(self.clear.value), user_only=False))
        self.comments = self.gui.add_markdown("")

    def _note(self, which: str) -> None:
        text = self.text.value or ""
        {"Flag": ia.flag, "Skip": ia.skip, "Comment": ia.comment}[which](self.s, text)
        self.text.value = ""

    def _clear(self, which: str) -> None:
        (ia.unflag if which == "Unflag" else ia.unskip)(self.s)

    def on_image(self) -> None:
        s = self.s
        if s.image is None:
            self.state.content = ""
            self.comments.content = ""
            self.clear.visible = False
            self.on_fruits()
            return
        img, snap = s.image.id, s.image_snapshot()
        lines = []
        me = ia.author(s)
        hide = ia.blind(s, img)  # a blind pass sees only its own notes
        empty_by = [a for a in snap.no_fruit if not hide or a == s.annotator]
        if empty_by:
            lines.append("✓ **done, no fruit** — " + ", ".join(html.escape(a) for a in empty_by))
        flags = [f for f in snap.flags if not hide or f.author == me or f.owner == s.annotator]
        for f in flags:
            if f.kind == "flag":
                lines.append(f"⚑ **flagged** by {html.escape(f.author)}: {html.escape(f.reason)}")
            else:
                lines.append(f"↷ **skipped** by {html.escape(f.owner)}: {html.escape(f.reason)}")
        self.state.content = "  \n".join(lines) if lines else "_No notes on this image._"
        self.clear.visible = any(f.kind == "flag" or f.owner == s.annotator for f in flags)
        notes = [n for n in snap.comments if not hide or n.author == me][-SHOWN_COMMENTS:]
        if hide:
            lines.append("_Others' notes are hidden until your blind pass is submitted._")
            self.state.content = "  \n".join(lines)
        self.comments.content = "\n\n".join(
            f"<span class='dfpe-comment'>**{html.escape(n.author)}** · {n.created_at[:16].replace('T', ' ')}: "
            f"{html.escape(n.text or '')}</span>" for n in notes)
        self.on_fruits()

    def on_fruits(self) -> None:
        s = self.s
        items = []
        if s.fruits and ia.box_only(s.fruits):
            items.append("⚠ " + ia.box_only_text(s.fruits))
        pose = s.pose
        if pose is not None and s.fruits:
            for i, status in enumerate(pose.status_names):
                if status not in ("ok", "missing_keypoint"):
                    items.append(f"⚠ #{i + 1} **{status}** — {STATUS_TEXT.get(status, status)}")
        self.warnings.content = "  \n".join(items)


PANEL = ImageStatePanel
