"""One page of the project's image list, sorted and filtered: for a gallery at any size.

A page is one query for its ids (the filter's index, then the sort; only the page's rows
leave SQLite) and three small lookups for those ids (who labelled them, their fruit count,
their flags), so a page costs the same at 100 images or 100,000 and nothing is held in
memory between pages. Plain SQL that PostgreSQL accepts too.
"""

from __future__ import annotations

from dataclasses import dataclass

from dfpe.errors import DfpeError
from dfpe.store.base import StoreBase
from dfpe.store.images import FILTERS, _filter_sql
from dfpe.store.models import CONSENSUS, ImageRow

#: The list's filters: the navigation filters and the flagged images.
LIST_FILTERS = (*FILTERS, "flagged")

_LATEST_FRUITS = (
    "(SELECT r.n_fruits FROM heads h2 JOIN revisions r ON r.id = h2.revision_id "
    f"WHERE h2.image_id = i.id AND h2.annotator != '{CONSENSUS}' ORDER BY r.id DESC LIMIT 1)"
)
#: Sort keys: SQL over the images row ``i`` (ties broken by project order).
SORTS: dict[str, str] = {
    "order": "i.id",
    "name": "i.path",
    "state": ("CASE i.state WHEN 'unlabelled' THEN 0 WHEN 'labelled' THEN 1 WHEN 'second_pass' THEN 2 "
              "WHEN 'disputed' THEN 3 ELSE 4 END"),
    "fruits": f"COALESCE({_LATEST_FRUITS}, -1)",
    "labellers": "i.n_labelled",
}


@dataclass(frozen=True)
class ListedImage:
    image: ImageRow
    #: Human annotators whose head holds a revision, by name.
    labelled_by: tuple[str, ...]
    #: Fruits in the latest human head (None: nobody has labelled it).
    n_fruits: int | None
    flagged: bool
    no_fruit: bool


def _list_sql(filter: str, annotator: str | None) -> tuple[str, str, list]:
    if filter == "flagged":
        return "image_flags f JOIN images i ON i.id = f.image_id", "f.kind = 'flag'", []  # the flags' index
    if filter not in FILTERS:
        raise DfpeError(f"unknown filter {filter!r}; expected one of {', '.join(LIST_FILTERS)}")
    src, where, args, idc = _filter_sql(filter, annotator)
    if src.startswith("heads"):  # 'mine': walk the heads index, the image row for the sort
        return "heads h JOIN images i ON i.id = h.image_id", where, args
    return src, where, args


class ListingMixin(StoreBase):
    def list_count(self, filter: str = "all", annotator: str | None = None) -> int:
        src, where, args = _list_sql(filter, annotator)
        return self.db.conn.execute(f"SELECT count(*) FROM {src} WHERE {where}", args).fetchone()[0]

    def list_images(self, filter: str = "all", annotator: str | None = None, sort: str = "order",
                    descending: bool = False, offset: int = 0, limit: int = 20) -> list[ListedImage]:
        """``limit`` images from ``offset`` of the filtered list in ``sort`` order, with who
        labelled each, its fruit count and its flags."""
        if sort not in SORTS:
            raise DfpeError(f"unknown sort {sort!r}; expected one of {', '.join(SORTS)}")
        src, where, args = _list_sql(filter, annotator)
        d = "DESC" if descending else "ASC"
        with self.db.read() as conn:
            ids = [r[0] for r in conn.execute(
                f"SELECT i.id FROM {src} WHERE {where} ORDER BY {SORTS[sort]} {d}, i.id {d} LIMIT ? OFFSET ?",
                (*args, max(0, int(limit)), max(0, int(offset))))]
            if not ids:
                return []
            q = ",".join("?" * len(ids))
            rows = {r.id: r for r in self._rows_by_id(ids)}  # type: ignore[attr-defined]
            by: dict[int, list[str]] = {}
            for img, ann in conn.execute(
                    f"SELECT image_id, annotator FROM heads WHERE image_id IN ({q}) AND revision_id IS NOT NULL "
                    f"AND annotator != '{CONSENSUS}' ORDER BY image_id, annotator", ids):
                by.setdefault(img, []).append(ann)
            fruits = dict(conn.execute(f"SELECT i.id, {_LATEST_FRUITS} FROM images i WHERE i.id IN ({q})", ids))
            flagged = {r[0] for r in conn.execute(
                f"SELECT image_id FROM image_flags WHERE kind = 'flag' AND image_id IN ({q})", ids)}
            empty = {r[0] for r in conn.execute(
                f"SELECT h.image_id FROM heads h JOIN image_notes n ON n.revision_id = h.revision_id "
                f"WHERE n.kind = 'no_fruit' AND h.image_id IN ({q})", ids)}
        return [ListedImage(rows[i], tuple(by.get(i, ())), fruits.get(i), i in flagged, i in empty)
                for i in ids if i in rows]
