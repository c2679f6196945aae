"""The image list: one page of thumbnails with state, who labelled each and its fruits,
sorted and filtered; a row's button opens that image.

Only the page on screen is queried and sent (``Project.list_images``), so it works the same
at 100,000 images. Nothing is built until the list is first asked for (the folder starts
closed): a labeller who never opens it pays nothing on each image change.
"""

from __future__ import annotations

import html

from dfpe.store.listing import LIST_FILTERS, SORTS

from app import image_actions as ia
from app.panels.base import Panel
from app.thumbs import THUMBNAILS

PAGE = 8


class GalleryPanel(Panel):
    title = "Image list"
    order = 22
    expand = False

    def build(self) -> None:
        s = self.s
        self.offset = 0
        self.active = False
        self.rows: list = []
        self.filter = self.gui.add_dropdown("List filter", LIST_FILTERS, initial_value="all")
        self.sort = self.gui.add_dropdown("Sort by", tuple(SORTS), initial_value="order",
                                          hint="project order, file name, state, fruits (latest labels), labellers")
        self.descending = self.gui.add_checkbox("Descending", initial_value=False)
        for el in (self.filter, self.sort, self.descending):
            el.on_update(s.handler(lambda _e: self._restart()))
        self.pager = self.gui.add_button_group("Pages", ("◀ Page", "Show list", "Page ▶"))
        self.pager.on_click(s.handler(lambda _e: self._page(self.pager.value), user_only=False))
        self.info = self.gui.add_markdown("_Press **Show list**._")
        self.grid = self.gui.add_html("")
        self.open: list = []
        for k in range(PAGE):
            b = self.gui.add_button(f"{k + 1}", visible=False)
            b.on_click(s.handler(lambda _e, k=k: self._open(k)))
            self.open.append(b)

    # -- what the user does --------------------------------------------------------------
    def _restart(self) -> None:
        self.offset = 0
        self.active = True
        self.render()

    def _page(self, which: str) -> None:
        self.active = True
        if which == "◀ Page":
            self.offset = max(0, self.offset - PAGE)
        elif which == "Page ▶":
            if self.offset + PAGE < self._count():
                self.offset += PAGE
        self.render()

    def _open(self, k: int) -> None:
        if k >= len(self.rows):
            return
        s = self.s
        if s._hold_leaving():
            return
        s.show(s.project.image(self.rows[k].image.id))

    # -- drawing -------------------------------------------------------------------------
    def _count(self) -> int:
        return self.s.project.list_count(self.filter.value, self.s.annotator)

    def render(self) -> None:
        s = self.s
        total = self._count()
        if self.offset >= total:
            self.offset = max(0, (total - 1) // PAGE * PAGE)
        self.rows = s.project.list_images(self.filter.value, s.annotator, self.sort.value, bool(self.descending.value),
                                          offset=self.offset, limit=PAGE)
        pages = max(1, -(-total // PAGE))
        self.info.content = (f"page **{self.offset // PAGE + 1} of {pages}** · {total} images in `{self.filter.value}`"
                             f" · by {self.sort.value}{' ↓' if self.descending.value else ''}")
        here = s.image.id if s.image is not None else None
        tiles = []
        for k, r in enumerate(self.rows):
            img = r.image
            ring = "outline:3px solid #1c7ed6;" if img.id == here else ""
            tiles.append(
                f"<figure class='dfpe-tile' data-image='{img.id}' style='display:inline-block;margin:2px;width:112px;"
                f"vertical-align:top;{ring}'><img src='{THUMBNAILS.get(img.abs_path, img.sha256)}' "
                f"style='max-width:112px;max-height:84px' alt=''><figcaption style='font-size:10px;line-height:1.2'>"
                f"<b>{k + 1}</b> {html.escape(img.name)}<br>{html.escape(self._caption(r))}</figcaption></figure>")
        self.grid.content = "<div>" + "".join(tiles) + "</div>" if tiles else "<i>No images in this list.</i>"
        for k, b in enumerate(self.open):
            if k < len(self.rows):
                r = self.rows[k]
                b.label = f"{k + 1} · {r.image.name} · {self._caption(r)}"
                b.visible = True
            else:
                b.visible = False

    def _caption(self, r) -> str:
        parts = [r.image.state.replace("_", " ")]
        if ia.blind(self.s, r.image.id):  # nothing of others' work on an image under a blind pass
            return " · ".join(parts + ["blind pass"])
        if r.no_fruit:
            parts.append("no fruit")
        elif r.n_fruits is not None:
            parts.append(f"{r.n_fruits} fruit{'s' if r.n_fruits != 1 else ''}")
        if r.labelled_by:
            parts.append("by " + ", ".join(r.labelled_by))
        if r.flagged:
            parts.append("⚑ flagged")
        return " · ".join(parts)

    def on_image(self) -> None:
        if self.active:
            self.render()


PANEL = GalleryPanel
