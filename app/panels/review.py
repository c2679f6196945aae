"""Second pass (DESIGN §7): cross-verification — walk another annotator's fruits, agree or
dispute each with an edited proposal and a comment — and blind double annotation — label
without seeing anyone else's work, then submit for comparison. The logic is dfpe.review's."""

from __future__ import annotations

import html

from app.panels.base import Panel, set_options
from app.panels.review_edit import ProposalEditor
from app.panels.review_overlay import COLOUR_A, COLOUR_EDIT, LEGEND, clear, draw_versions
from dfpe.review.workflow import annotators_in_order, blind_compare, cross_verify
from dfpe.store import CONSENSUS

MODES = {"Off": "off", "Cross-verify": "cross-verify", "Blind": "blind"}
ROOT = "/review/cross"


class ReviewPanel(Panel):
    title = "Second pass"
    order = 62
    expand = False

    @property
    def mode(self) -> str:
        """The tab's review mode (the session's: other panels read it there)."""
        return self.s.review_mode

    @mode.setter
    def mode(self, mode: str) -> None:
        self.s.review_mode = mode

    @property
    def blind_images(self) -> set[int]:
        """Blind passes started in this tab, not yet submitted (the session's)."""
        return self.s.blind_images

    def build(self) -> None:
        self.rev = None  # the revision under review
        self.k: int | None = None  # its fruit being looked at; None: a missed fruit being drawn
        self.mode_bg = self.gui.add_button_group("Review mode", tuple(MODES))
        self.mode_bg.on_click(self.s.handler(lambda e: self.set_mode(MODES[self.mode_bg.value]), user_only=False))
        self.info = self.gui.add_markdown("_Cross-verify someone's work, or label blind for a second pass._")
        self.whose = self.gui.add_dropdown("Whose work", ("—",), visible=False)
        self.whose.on_update(self.s.handler(lambda e: self._load_target()))
        self.prev_b = self.button("◀ Fruit", lambda: self.step(-1), visible=False)
        self.next_b = self.button("Fruit ▶", lambda: self.step(1), visible=False)
        self.agree_b = self.button("Agree", self.agree, visible=False, color="green")
        self.editor = ProposalEditor(self, self._redraw)
        self.comment = self.gui.add_text("Comment", initial_value="", visible=False,
                                         hint="why you dispute it (kept in the audit log)")
        self.dispute_b = self.button("Dispute (with the draft)", self.dispute, visible=False, color="red")
        self.submit_b = self.button("Submit for comparison", self.submit, visible=False)

    # -- mode ------------------------------------------------------------------------------
    def set_mode(self, mode: str) -> None:
        s = self.s
        if mode == "cross-verify":
            why = None
            if not s.may("reviewer"):
                why = f"cross-verification needs the reviewer role; you are {s.annotator} ({s.role})"
            elif s.image is not None and s.image.id in self.blind_images:
                why = "submit your blind pass of this image before cross-verifying it"
            if why is not None:
                self._show_mode()
                raise PermissionError(why)
        if mode == "blind" and s.image is not None:
            self.blind_images.add(s.image.id)
        s.review_mode = mode
        cross = mode == "cross-verify"
        for h in (self.whose, self.prev_b, self.next_b, self.agree_b, self.comment, self.dispute_b):
            h.visible = cross
        self.editor.set_visible(cross)
        self.submit_b.visible = mode == "blind"
        if cross:
            s.claim_review_view(self)  # one review view at a time: a dispute open here closes
            s.interaction.set_tool("edit")
        else:
            s.drop_review_view(self)
            clear(s, ROOT)
        self.on_image()
        s.emit("on_review_mode")  # e.g. "Labelled by" hides others' work during a blind pass

    def release_review_view(self) -> None:
        """A dispute was opened in this tab: cross-verification stops."""
        if self.mode == "cross-verify":
            self.set_mode("off")

    def on_review_request(self, mode: str, whose: str | None) -> None:
        self.set_mode(mode)
        if whose is not None and whose in self.whose.options:
            self.whose.value = whose
            self._load_target()

    def _show_mode(self) -> None:
        label = next(k for k, v in MODES.items() if v == self.mode)
        try:
            self.mode_bg.value = label
        except Exception:  # noqa: BLE001 - cosmetic: the buttons show the mode still in force
            pass

    def on_image(self) -> None:
        s = self.s
        if self.mode == "off":
            self.info.content = "_Cross-verify someone's work, or label blind for a second pass._"
            return
        if s.image is None:
            self.info.content = "_No image._"
            return
        snap = s.image_snapshot()
        others = [a for a in annotators_in_order(s.project, s.image.id, snap) if a not in (s.annotator, CONSENSUS)]
        if self.mode == "blind":
            clear(s, ROOT)
            self.blind_images.add(s.image.id)
            mine = snap.head(s.annotator)
            self.info.content = (
                "**Blind second pass.** You see only your own labels"
                + (f"; {len(others)} other annotator(s) labelled this image (hidden)." if others else
                   "; nobody else has labelled this image yet.")
                + ("  \nLabel it, then **Submit for comparison**." if mine is not None else "  \nLabel it first.")
            )
            return
        set_options(self.whose, tuple(others) or ("—",))
        if others:
            self.whose.value = others[0] if self.whose.value not in others else self.whose.value
        self._load_target()

    on_identity = on_image

    # -- cross-verification ----------------------------------------------------------------
    def _load_target(self) -> None:
        s = self.s
        if self.mode != "cross-verify" or s.image is None or not s.may("reviewer") or s.image.id in self.blind_images:
            return
        name = self.whose.value
        self.rev = s.project.head(s.image.id, name) if name and name != "—" else None
        self.k = 0 if self.rev is not None and self.rev.fruits else None
        self.editor.start(self._fruit())
        self._redraw()

    def _fruit(self):
        if self.rev is None or self.k is None or not 0 <= self.k < len(self.rev.fruits):
            return None
        return self.rev.fruits[self.k]

    def step(self, d: int) -> None:
        if self.rev is None or not self.rev.fruits:
            return
        self.k = ((self.k or 0) + d) % len(self.rev.fruits)
        self.editor.start(self._fruit())
        self.comment.value = ""
        self._redraw()

    def _verdicts(self) -> dict[int | None, str]:
        if self.rev is None or not self.s.annotator:
            return {}
        out: dict[int | None, str] = {}
        for v in self.s.project.verdicts(self.rev.image_id, self.rev.id):
            if v.reviewer == self.s.annotator:
                out[v.fruit_index] = v.verdict
        return out

    def _redraw(self) -> None:
        s = self.s
        if self.mode != "cross-verify":
            return
        if self.rev is None:
            clear(s, ROOT)
            self.info.content = "_No one else's work on this image to cross-verify._"
            return
        fruits = self.rev.fruits
        new_fruit = self.editor.base is None and self.editor.fruit is not None  # a fruit they missed
        a = None if new_fruit else self._fruit()
        context = [f for j, f in enumerate(fruits) if new_fruit or j != self.k]
        draft = self.editor.proposal if self.editor.changed else None
        draw_versions(s, ROOT, [(f"{self.rev.annotator} #{(self.k or 0) + 1}", a, COLOUR_A),
                                ("your proposal", draft, COLOUR_EDIT)], context)
        verdicts = self._verdicts()
        done = sum(1 for j in range(len(fruits)) if j in verdicts)
        where = (f"fruit **{self.k + 1} / {len(fruits)}**" if self.k is not None and a is not None
                 else "**a fruit they missed**" if new_fruit else "no fruits (agree if the image has none)")
        self.info.content = (
            f"Reviewing **{html.escape(self.rev.annotator)}**'s revision {self.rev.id}: {where}; "
            f"your verdicts {done} / {len(fruits)}"
            + (f" (this one: **{verdicts[self.k]}**)" if self.k in verdicts else "")
            + f"  \n{LEGEND}  \n{self.editor.describe()}"
        )

    def agree(self) -> None:
        s = self.s
        if not s.require_annotator() or self.rev is None:
            return
        s.require_role("reviewer", "cross-verification")
        if not self.rev.fruits:  # an image they found empty: one verdict on the whole revision
            cross_verify(s.project, s.image.id, s.annotator, self.rev.id, None, "agreed")
            s.notify("Agreed", f"{self.rev.annotator} labelled no fruit here, and you agree.")
        elif self.k is not None:
            cross_verify(s.project, s.image.id, s.annotator, self.rev.id, self.k, "agreed")
            s.notify("Agreed", f"Fruit {self.k + 1} of {self.rev.annotator}.")
        else:
            return
        s.image = s.project.image(s.image.id)
        s.emit("on_progress")
        self._advance()

    def dispute(self) -> None:
        s = self.s
        if not s.require_annotator() or self.rev is None:
            return
        s.require_role("reviewer", "cross-verification")
        comment = (self.comment.value or "").strip()
        if not self.editor.changed and not comment:
            raise ValueError("change the draft (or mark it 'not a fruit') or write a comment to dispute")
        index = self.k if self.editor.base is not None else None
        proposal = self.editor.proposal
        _, did = cross_verify(s.project, s.image.id, s.annotator, self.rev.id, index, "disputed", proposal,
                              comment or None)
        d = s.project.dispute(did)
        s.image = s.project.image(s.image.id)
        s.emit("on_progress")
        s.notify("Disputed", f"Dispute #{did} ({d.cause.replace('_', ' ')}) is in the queue.")
        self.comment.value = ""
        self._advance()

    def _advance(self) -> None:
        if self.rev is not None and self.rev.fruits and self.k is not None and self.k + 1 < len(self.rev.fruits):
            self.step(1)
        else:
            self.editor.start(self._fruit())
            self._redraw()

    # -- blind -----------------------------------------------------------------------------
    def submit(self) -> None:
        s = self.s
        if not s.require_annotator() or s.image is None:
            return
        if s.project.head(s.image.id, s.annotator) is None:
            raise ValueError("label this image before submitting it")
        order = annotators_in_order(s.project, s.image.id)
        if len(order) < 2:
            s.notify("Submitted", "Nobody else has labelled this image yet; it will be compared when they have.")
            return
        out = blind_compare(s.project, s.image.id, actor=s.annotator)
        self.blind_images.discard(s.image.id)  # submitted: the comparison may be looked at now
        s.image = s.project.image(s.image.id)
        s.emit("on_progress")
        if out.already_compared:
            s.notify("Already compared", "These two versions were compared before; nothing new.")
        elif out.dispute_ids:
            s.notify("Compared", f"{len(out.dispute_ids)} dispute(s) opened for the dispute queue.")
        else:
            s.notify("Compared", "Both annotations agree: no dispute.")


PANEL = ReviewPanel
