"""Filling a new project in bulk: a million images and their first labels in minutes, not hours.

``register_images`` and ``save`` do a handful of statements per row (look-ups, the append,
the head, the audit row, the state refresh) and, on PostgreSQL, every statement is a round
trip and every row's stats trigger updates the same few ``stats`` rows again (one
transaction's row versions pile up, so each update walks further). :meth:`BulkMixin.bulk_load`
writes the same rows set-wise instead: images, revisions, heads and their audit rows by
``executemany`` in batches, the cached states by the state rule's own UPDATE over the new
images, and the ``stats`` counts recomputed once at the end (on PostgreSQL the row-level
stats triggers are switched off inside the transaction meanwhile; SQLite keeps them, they
cost it nothing). One transaction: all of it or none of it. The result is what
``register_images`` followed by one ``save(..., None)`` per label writes.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING

from dfpe.errors import DfpeError
from dfpe.store.base import StoreBase, audit, current_actor, now
from dfpe.store.images import NewImage, _scan_stats
from dfpe.store.models import fruits_to_json
from dfpe.store.revisions import validate_fruits
from dfpe.store.state import _REFRESH, _STATE, second_pass_selected

if TYPE_CHECKING:
    from dfpe.schema import Fruit

#: The tables a bulk load fills.
BULK_TABLES = ("images", "revisions", "heads", "audit", "stats")
#: The row-level triggers that keep ``stats``; recomputed set-wise after a bulk load instead.
STATS_TRIGGERS = (("images", "images_stats_insert"), ("images", "images_stats_update"),
                  ("heads", "heads_stats_insert"), ("heads", "heads_stats_update"))


class BulkMixin(StoreBase):
    def bulk_load(self, images: Sequence[NewImage], labels: Iterable[tuple[int, str, Sequence[Fruit]]] = (),
                  actor: str | None = None, batch: int = 20_000) -> int:
        """Register ``images`` in an empty project and save each label ``(index into images,
        annotator, fruits)`` as that annotator's first revision; returns the revisions written.

        Refused (nothing written) on a project that already has images, for a path listed
        twice, a label naming no image or an (image, annotator) labelled twice, and fruits
        that fail the schema (:class:`dfpe.store.AnnotationError`).
        """
        settings = self.settings  # type: ignore[attr-defined]
        frac, seed = settings.second_pass_fraction, settings.second_pass_seed
        stamp = now()
        pg = self.db.dialect == "postgres"
        with self.db.write() as conn:
            if conn.execute("SELECT 1 FROM images LIMIT 1").fetchone() is not None:
                raise DfpeError(f"{self.root}: bulk_load fills a new project; this one already has images")
            if len({r.path for r in images}) != len(images):
                raise DfpeError("bulk_load: a path is listed twice")
            if pg:
                for table, trigger in STATS_TRIGGERS:
                    conn.execute(f"ALTER TABLE {table} DISABLE TRIGGER {trigger}")
            for k in range(0, len(images), batch):
                conn.executemany(
                    "INSERT INTO images (path, sha256, width, height, grp, file_size, file_mtime, added_at, second_pass) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    [(r.path, r.sha256, r.width, r.height, r.group, r.file_size, r.file_mtime, stamp,
                      int(second_pass_selected(r.sha256, frac, seed))) for r in images[k:k + batch]])
            ids = [r[0] for r in conn.execute("SELECT id FROM images ORDER BY id").fetchall()]
            written = 0
            seen: set[tuple[int, str]] = set()
            chunk: list[tuple[int, str, str, int]] = []
            for index, annotator, fruits in labels:
                if not 0 <= index < len(images):
                    raise DfpeError(f"bulk_load: label for image #{index}, but {len(images)} images are listed")
                if not annotator:
                    raise DfpeError("bulk_load: the annotator name must not be empty")
                if (index, annotator) in seen:
                    raise DfpeError(f"bulk_load: {images[index].path} is labelled twice by {annotator}")
                seen.add((index, annotator))
                im = images[index]
                valid = validate_fruits(fruits, im.width, im.height, annotator)
                chunk.append((ids[index], annotator, fruits_to_json(valid), len(valid)))
                if len(chunk) >= batch:
                    written += write_first_revisions(conn, chunk, stamp)
                    chunk = []
            written += write_first_revisions(conn, chunk, stamp)
            conn.execute(_REFRESH.replace("WHERE id = ?", ""))
            conn.execute(_STATE.replace("WHERE id = ?", ""))
            if pg:
                for table, trigger in STATS_TRIGGERS:
                    conn.execute(f"ALTER TABLE {table} ENABLE TRIGGER {trigger}")
            conn.execute("DELETE FROM stats")
            conn.executemany("INSERT INTO stats (key, n) VALUES (?, ?)", sorted(_scan_stats(conn).items()))
            audit(conn, "bulk_load", actor=actor, detail={"images": len(images), "revisions": written})
        if pg:  # as PostgreSQL's manual advises after a bulk load: planner statistics and the
            # visibility map now, not whenever autovacuum gets to it (index-only scans read the heap until then)
            self.db.vacuum_analyze(BULK_TABLES)
        return written


def write_first_revisions(conn, chunk: list[tuple[int, str, str, int]], stamp: str, action: str = "save") -> int:
    """A batch of first revisions ``(image id, annotator, validated payload, fruits)`` of
    annotators with no head row on those images yet, their heads and their audit rows, as
    ``insert_revision`` writes them one by one (inside the caller's write transaction)."""
    if not chunk:
        return 0
    last = conn.execute("SELECT coalesce(max(id), 0) FROM revisions").fetchone()[0]
    conn.executemany(
        "INSERT INTO revisions (image_id, annotator, author, created_at, provenance, parent_id, n_fruits, payload, comment) "
        "VALUES (?, ?, ?, ?, 'manual', NULL, ?, ?, NULL)",
        [(iid, ann, ann, stamp, n, payload) for iid, ann, payload, n in chunk])
    rows = conn.execute("SELECT id, image_id, annotator, n_fruits FROM revisions WHERE id > ? ORDER BY id",
                        (last,)).fetchall()
    if len(rows) != len(chunk):
        raise DfpeError(f"bulk_load: {len(rows)} revisions appeared for {len(chunk)} written (another writer?)")
    conn.executemany("INSERT INTO heads (image_id, annotator, revision_id) VALUES (?, ?, ?)",
                     [(iid, ann, rid) for rid, iid, ann, _ in rows])
    who = current_actor()
    session, peer = (None, None) if who is None else (who.session, who.peer)
    conn.executemany(
        "INSERT INTO audit (at, actor, action, image_id, revision_id, detail, session, peer) "
        "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        [(stamp, ann, action, iid, rid, json.dumps({"annotator": ann, "parent": None, "provenance": "manual", "n_fruits": n}),
          session, peer) for rid, iid, ann, n in rows])
    return len(rows)
