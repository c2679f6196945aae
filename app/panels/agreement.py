"""Inter-annotator agreement of the project (the same summary as ``dfpe review-report``):
κ for orientation and visibility, IoU/OKS/keypoint/Δroll/Δyaw plots, disputes by cause,
images awaiting a second pass. Computed on demand (a large project takes seconds)."""

from __future__ import annotations

import html

from app.panels.base import Panel
from dfpe.review.report import figure_arrays
from dfpe.review.summary import agreement_summary


def _f(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"


class AgreementPanel(Panel):
    title = "Agreement"
    order = 66
    expand = False

    def build(self) -> None:
        self.button("Compute agreement", self.compute)
        self.text = self.gui.add_markdown("_Press **Compute agreement**._")
        self.images: list = []
        self.summary = None

    def compute(self) -> None:
        s = agreement_summary(self.s.project)
        self.summary = s
        blocks = "\n".join(
            f"**{html.escape(p.label)}**: {p.images} images, {p.matched} fruit pairs  \n"
            f"κ orientation {_f(p.kappa_orientation)} · κ visibility {_f(p.kappa_visibility)}  \n"
            f"IoU median {_f(p.stats['iou']['median'])} · {p.disputed_pairs} disputed · "
            f"{p.only_a + p.only_b} unmatched\n"
            for p in s.pairs
        )
        d = s.disputes
        # one short block per pair, not a wide table: the panel is ~400 px and a table's
        # columns were cut off
        self.text.content = (
            f"**{s.images} images**, {s.second_pass_selected} selected for a second pass, "
            f"**{s.awaiting_second_pass} awaiting it** ({s.awaiting_comparison} only need the comparison).  \n"
            f"Disputes: {d['open']} open, {d['resolved']} resolved.\n\n"
            + (blocks if s.pairs else "_No image has two annotators' work yet._")
        )
        for h in self.images:
            h.remove()
        self.images = []
        with self.folder:
            for caption, rgb in figure_arrays(s, narrow=True).items():
                self.images.append(self.gui.add_image(rgb, label=caption, format="png"))


PANEL = AgreementPanel
