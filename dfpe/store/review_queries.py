"""Bulk, read-mostly queries behind the review workflow and the agreement report.

They sit beside the store's own API (``dfpe.store.review``) because they serve one
consumer, ``dfpe.review``: whole-project scans that must not go through one call per
image (the report over 10⁵ images), and the audit record of a blind comparison. Every
query is a single indexed SELECT; payloads come back as JSON text for the caller to parse.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from typing import Any

from dfpe.store.base import audit
from dfpe.store.models import CONSENSUS
from dfpe.store.project import Project
from dfpe.store.revisions import FIRST_REVISIONS
from dfpe.store.state import COMPARE_ACTION  # the store's state rule watches for this action


@dataclass(frozen=True)
class HeadRow:
    image_id: int
    path: str
    annotator: str
    revision_id: int
    #: The annotator's first revision on the image: who came first is annotator A.
    first_revision_id: int
    payload: str | None


def double_annotated_heads(project: Project, payload: bool = True) -> list[HeadRow]:
    """The human heads of every image that two or more annotators labelled, by image
    (``payload`` False: without the JSON, for callers that read ``double_annotated_fruits``)."""
    rows = project.db.conn.execute(
        "SELECT i.id, i.path, h.annotator, r.id, "
        "  (SELECT min(r2.id) FROM revisions r2 WHERE r2.image_id = i.id AND r2.annotator = h.annotator), "
        f"  {'r.payload' if payload else 'NULL'} "
        "FROM images i JOIN heads h ON h.image_id = i.id JOIN revisions r ON r.id = h.revision_id "
        f"WHERE i.n_labelled >= 2 AND h.annotator != '{CONSENSUS}' ORDER BY i.id, 5",
    ).fetchall()
    return [HeadRow(*r) for r in rows]


@dataclass(frozen=True)
class VerdictRow:
    image_id: int
    path: str
    reviewer: str
    annotator: str
    revision_id: int
    fruit_index: int | None
    verdict: str
    proposal: str | None
    payload: str


def latest_verdicts(project: Project) -> list[VerdictRow]:
    """Each reviewer's last word on each fruit of each revision (a reviewer may change their mind)."""
    rows = project.db.conn.execute(
        "SELECT v.image_id, i.path, v.reviewer, r.annotator, v.revision_id, v.fruit_index, v.verdict, "
        "       v.proposal, r.payload "
        "FROM verdicts v JOIN revisions r ON r.id = v.revision_id JOIN images i ON i.id = v.image_id "
        "WHERE v.id IN (SELECT max(id) FROM verdicts GROUP BY revision_id, reviewer, coalesce(fruit_index, -1)) "
        "ORDER BY v.image_id, v.id"
    ).fetchall()
    return [VerdictRow(*r) for r in rows]


def dispute_cause_counts(project: Project) -> list[dict[str, Any]]:
    """Disputes counted by (mode, annotator pair, status, cause) — every cause a dispute
    carries, not only its most urgent one — plus ``primary`` for the queue's own cause."""
    conn = project.db.conn
    out: list[dict[str, Any]] = []
    if project.db.dialect == "postgres":  # SQLite's json_each/json_type, in PostgreSQL's words
        every_cause = (
            "SELECT d.detail::jsonb ->> 'mode', d.detail::jsonb ->> 'a_annotator', d.detail::jsonb ->> 'b_annotator', "
            "       d.status, c.value, count(*) "
            "FROM disputes d, jsonb_array_elements_text(CASE WHEN jsonb_typeof(d.detail::jsonb -> 'causes') = 'array' "
            "     THEN d.detail::jsonb -> 'causes' ELSE jsonb_build_array(d.cause) END) c "
            "GROUP BY 1, 2, 3, 4, 5")
    else:
        every_cause = (
            "SELECT json_extract(d.detail, '$.mode'), json_extract(d.detail, '$.a_annotator'), "
            "       json_extract(d.detail, '$.b_annotator'), d.status, c.value, count(*) "
            "FROM disputes d, json_each(CASE WHEN json_type(d.detail, '$.causes') = 'array' "
            "                           THEN json_extract(d.detail, '$.causes') ELSE json_array(d.cause) END) c "
            "GROUP BY 1, 2, 3, 4, 5")
    for mode, a, b, status, cause, n in conn.execute(every_cause):
        out.append({"mode": mode, "a": a, "b": b, "status": status, "cause": cause, "count": n, "primary": False})
    for mode, a, b, status, cause, n in conn.execute(
        "SELECT json_extract(detail, '$.mode'), json_extract(detail, '$.a_annotator'), "
        "       json_extract(detail, '$.b_annotator'), status, cause, count(*) FROM disputes GROUP BY 1, 2, 3, 4, 5"
    ):
        out.append({"mode": mode, "a": a, "b": b, "status": status, "cause": cause, "count": n, "primary": True})
    return out


def awaiting_second_pass(project: Project, limit: int = 200) -> tuple[int, list[str], dict[str, int], int]:
    """Images whose second pass is due: (count, the first ``limit`` paths (-1: all), count by
    the annotator who labelled them, how many of them are labelled twice but not compared).

    The store's ``second_pass`` state covers both: selected and labelled once (waiting for
    a second person), and labelled by two people whose work has not been compared yet.
    """
    conn = project.db.conn
    n, twice = conn.execute(
        "SELECT count(*), count(*) FILTER (WHERE n_labelled >= 2) FROM images WHERE state = 'second_pass'").fetchone()
    paths = [r[0] for r in conn.execute(
        "SELECT path FROM images WHERE state = 'second_pass' ORDER BY id LIMIT ?", (int(limit),))]
    by = dict(conn.execute(
        "SELECT h.annotator, count(*) FROM images i JOIN heads h ON h.image_id = i.id "
        f"WHERE i.state = 'second_pass' AND i.n_labelled = 1 AND h.annotator != '{CONSENSUS}' "
        "AND h.revision_id IS NOT NULL GROUP BY h.annotator ORDER BY h.annotator").fetchall())
    return int(n), paths, by, int(twice)


def comparison_recorded(conn: sqlite3.Connection, image_id: int, a_revision_id: int, b_revision_id: int) -> bool:
    row = conn.execute(
        "SELECT 1 FROM audit WHERE image_id = ? AND action = ? AND CAST(json_extract(detail, '$.a') AS INTEGER) = ? "
        "AND CAST(json_extract(detail, '$.b') AS INTEGER) = ? LIMIT 1",
        (int(image_id), COMPARE_ACTION, int(a_revision_id), int(b_revision_id)),
    ).fetchone()
    return row is not None


def record_comparison(
    conn: sqlite3.Connection, image_id: int, a_revision_id: int, b_revision_id: int, actor: str | None, detail: dict[str, Any]
) -> None:
    """Log a blind comparison (inside the caller's write transaction)."""
    audit(conn, COMPARE_ACTION, actor=actor, image_id=int(image_id), revision_id=int(b_revision_id),
          detail={"a": int(a_revision_id), "b": int(b_revision_id), **json.loads(json.dumps(detail, default=str))})


def image_ids_to_compare(project: Project) -> list[int]:
    """Images with two or more human heads (candidates for a blind comparison)."""
    return [r[0] for r in project.db.conn.execute("SELECT id FROM images WHERE n_labelled >= 2 ORDER BY id")]


def first_revision_ids(project: Project, image_id: int) -> dict[str, int]:
    """Each human annotator's first revision id on the image (who labelled it first)."""
    return dict(project.db.conn.execute(FIRST_REVISIONS, (int(image_id),)).fetchall())


def compared_revision_pairs(project: Project) -> set[tuple[int, int]]:
    """(A revision, B revision) of every blind comparison ever logged."""
    return {(int(a), int(b)) for a, b in project.db.conn.execute(
        "SELECT json_extract(detail, '$.a'), json_extract(detail, '$.b') FROM audit WHERE action = ?",
        (COMPARE_ACTION,))}


#: One row per fruit of a payload, unpacked by SQLite's JSON functions (no Python parsing).
_FRUIT_FIELDS = (
    "'$.box.x1'", "'$.box.y1'", "'$.box.x2'", "'$.box.y2'", "'$.orientation'",
    "'$.stem.x'", "'$.stem.y'", "'$.stem.visible'", "'$.navel.x'", "'$.navel.y'", "'$.navel.visible'",
)
FRUIT_COLUMNS = ("revision_id", "index", "x1", "y1", "x2", "y2", "front",
                 "stem_x", "stem_y", "stem_visible", "navel_x", "navel_y", "navel_visible")


def double_annotated_fruits(project: Project) -> dict[str, Any]:
    """Every fruit of the human heads of double-annotated images as numpy columns
    (``FRUIT_COLUMNS``), sorted by revision and fruit index; absent keypoints are NaN."""
    import numpy as np

    if project.db.dialect == "postgres":  # jsonb_array_elements for json_each; booleans as 1/0 like SQLite's
        def field(p: str) -> str:
            path = "{" + p.strip("'").removeprefix("$.").replace(".", ",") + "}"
            if p.endswith("visible'"):
                return f"CASE (f.value #> '{path}') WHEN 'true' THEN 1 WHEN 'false' THEN 0 END"
            if p.endswith("orientation'"):
                return f"(f.value #>> '{path}')"
            return f"(f.value #>> '{path}')::float8"

        extract = ", ".join(field(p) for p in _FRUIT_FIELDS)
        source = "jsonb_array_elements(r.payload::jsonb) WITH ORDINALITY f(value, ord)"
        key = "f.ord - 1"
    else:
        extract = ", ".join(f"json_extract(f.value, {p})" for p in _FRUIT_FIELDS)
        source, key = "json_each(r.payload) f", "f.key"
    rows = project.db.conn.execute(
        f"SELECT r.id, {key}, {extract} "
        "FROM images i JOIN heads h ON h.image_id = i.id JOIN revisions r ON r.id = h.revision_id, "
        f"     {source} "
        f"WHERE i.n_labelled >= 2 AND h.annotator != '{CONSENSUS}' ORDER BY 1, 2"
    ).fetchall()
    cols = list(zip(*rows)) if rows else [()] * len(FRUIT_COLUMNS)
    out: dict[str, Any] = {}
    for name, col in zip(FRUIT_COLUMNS, cols):
        if name == "front":
            out[name] = np.array([v == "front" for v in col], dtype=bool)
        elif name in ("revision_id", "index"):
            out[name] = np.array(col, dtype=np.int64)
        else:  # None (absent) becomes NaN
            out[name] = np.array(col, dtype=np.float64)
    return out


SUPERSEDE_ACTION = "dispute_superseded"


def supersede_blind_disputes(
    project: Project, image_id: int, a_annotator: str, b_annotator: str, a_revision_id: int, b_revision_id: int,
    actor: str | None,
) -> list[int]:
    """Close the open blind disputes of this annotator pair on this image that were about
    older revisions (inside the caller's write transaction, before the new comparison opens
    its own). They are marked resolved without a consensus revision, the reason in
    ``resolution_comment`` and the audit log: whatever still differs is disputed anew."""
    from dfpe.store.base import now
    from dfpe.store.state import refresh

    conn = project.db.conn
    ids = [r[0] for r in conn.execute(
        "SELECT id FROM disputes WHERE image_id = ? AND status = 'open' "
        "AND json_extract(detail, '$.mode') = 'blind' AND json_extract(detail, '$.a_annotator') = ? "
        "AND json_extract(detail, '$.b_annotator') = ? "
        "AND NOT (coalesce(a_revision_id, -1) = ? AND coalesce(b_revision_id, -1) = ?)",
        (int(image_id), a_annotator, b_annotator, int(a_revision_id), int(b_revision_id)))]
    if not ids:
        return []
    why = f"superseded: {a_annotator}/{b_annotator} revisions {a_revision_id}/{b_revision_id} compared anew"
    stamp = now()
    who = actor or f"blind:{a_annotator}/{b_annotator}"
    for did in ids:
        conn.execute("UPDATE disputes SET status = 'resolved', resolved_at = ?, resolved_by = ?, "
                     "resolution_comment = ? WHERE id = ?", (stamp, who, why, did))
        audit(conn, SUPERSEDE_ACTION, actor=who, image_id=int(image_id),
              detail={"dispute": did, "a": int(a_revision_id), "b": int(b_revision_id)})
    refresh(conn, [int(image_id)])
    return ids


def superseded_count(project: Project) -> int:
    """Disputes closed because a newer comparison of the same pair replaced them."""
    return project.db.conn.execute(
        "SELECT count(*) FROM disputes WHERE status = 'resolved' AND resolution_revision_id IS NULL "
        "AND resolution_comment LIKE 'superseded:%'").fetchone()[0]


def awaiting_paths(project: Project) -> list[str]:
    """Every image whose second pass is due, by path, in project order."""
    return [r[0] for r in project.db.conn.execute("SELECT path FROM images WHERE state = 'second_pass' ORDER BY id")]
