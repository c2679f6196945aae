"""The workflow state of an image, derived from heads, verdicts and disputes.

The rule, first match wins:

1. ``disputed``    — an open dispute exists for the image;
2. ``done``        — a consensus revision is the consensus head;
3. ``unlabelled``  — no human annotator's head holds a revision (``consensus`` is not human);
4. ``done``        — the second pass happened and left no open dispute: a blind comparison
                     of two current human heads was recorded (audit action
                     ``blind_compare`` with ``detail.a``/``detail.b`` = their revision ids,
                     as ``dfpe.store.review_queries.record_comparison`` writes it), or a
                     reviewer other than the author gave verdicts on a labelled head covering
                     all of its fruits (or one whole-revision verdict, ``fruit_index`` NULL);
5. ``second_pass`` — a second pass is due or under way: labelled by two or more annotators
                     but not yet compared, or labelled once and selected for a second pass
                     (``ProjectSettings.second_pass_fraction``/``second_pass_seed``);
6. ``labelled``    — labelled once, no second pass asked for (the final state for it).

The state and its inputs are cached in ``images`` columns, recomputed inside the same
transaction as every write that can change them (a trigger does it when a comparison is
logged), so filters are one indexed query.
"""

from __future__ import annotations

import hashlib
import sqlite3
from collections.abc import Iterable

from dfpe.store.models import CONSENSUS

#: The audit action of a recorded blind comparison (written by ``dfpe.store.review_queries``).
COMPARE_ACTION = "blind_compare"

_REFRESH = f"""
UPDATE images SET
    n_labelled = (SELECT count(*) FROM heads h
                  WHERE h.image_id = images.id AND h.annotator != '{CONSENSUS}' AND h.revision_id IS NOT NULL),
    consensus = CASE WHEN EXISTS (SELECT 1 FROM heads h
                        WHERE h.image_id = images.id AND h.annotator = '{CONSENSUS}' AND h.revision_id IS NOT NULL)
                THEN 1 ELSE 0 END,
    n_open = (SELECT count(*) FROM disputes d WHERE d.image_id = images.id AND d.status = 'open'),
    reviewed = CASE WHEN EXISTS (
        SELECT 1 FROM heads h JOIN revisions r ON r.id = h.revision_id
        WHERE h.image_id = images.id AND h.annotator != '{CONSENSUS}' AND (
            EXISTS (SELECT 1 FROM verdicts v WHERE v.revision_id = r.id
                    AND v.reviewer != h.annotator AND v.fruit_index IS NULL)
            OR (r.n_fruits > 0 AND r.n_fruits <= (
                SELECT count(DISTINCT v.fruit_index) FROM verdicts v
                WHERE v.revision_id = r.id AND v.reviewer != h.annotator AND v.fruit_index IS NOT NULL))))
        OR EXISTS (
        SELECT 1 FROM audit a WHERE a.image_id = images.id AND a.action = '{COMPARE_ACTION}'
            AND CAST(json_extract(a.detail, '$.a') AS INTEGER) IN (SELECT revision_id FROM heads
                WHERE image_id = images.id AND annotator != '{CONSENSUS}' AND revision_id IS NOT NULL)
            AND CAST(json_extract(a.detail, '$.b') AS INTEGER) IN (SELECT revision_id FROM heads
                WHERE image_id = images.id AND annotator != '{CONSENSUS}' AND revision_id IS NOT NULL))
        THEN 1 ELSE 0 END
WHERE id = ?
"""

_STATE = f"""
UPDATE images SET
  sole_annotator = CASE WHEN n_labelled = 1 THEN (
      SELECT h.annotator FROM heads h WHERE h.image_id = images.id AND h.annotator != '{CONSENSUS}'
      AND h.revision_id IS NOT NULL LIMIT 1) END,
  state = CASE
    WHEN n_open > 0 THEN 'disputed'
    WHEN consensus != 0 THEN 'done'
    WHEN n_labelled = 0 THEN 'unlabelled'
    WHEN reviewed != 0 THEN 'done'
    WHEN n_labelled >= 2 OR second_pass != 0 THEN 'second_pass'
    ELSE 'labelled' END
WHERE id = ?
"""


def refresh(conn: sqlite3.Connection, image_ids: Iterable[int]) -> None:
    """Recompute the cached state of these images (call inside the write transaction)."""
    ids = [(int(i),) for i in set(image_ids)]
    conn.executemany(_REFRESH, ids)
    conn.executemany(_STATE, ids)


def refresh_all_states(conn: sqlite3.Connection) -> None:
    """Re-derive only the state column (after the second-pass selection changed)."""
    conn.execute(_STATE.replace("WHERE id = ?", ""))


def second_pass_selected(sha256: str, fraction: float, seed: int) -> bool:
    """Reproducible sampling by content: the same image gets the same answer anywhere."""
    if fraction >= 1.0:
        return True
    if fraction <= 0.0:
        return False
    h = hashlib.sha256(f"{seed}:{sha256}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2.0**64 < fraction


def compare_trigger_sql() -> str:
    """A trigger that re-derives an image's state when a blind comparison is logged."""
    body = (_REFRESH.replace("WHERE id = ?", "WHERE id = NEW.image_id").strip() + ";\n"
            + _STATE.replace("WHERE id = ?", "WHERE id = NEW.image_id").strip() + ";")
    return (f"CREATE TRIGGER audit_compare_state AFTER INSERT ON audit WHEN NEW.action = '{COMPARE_ACTION}' "
            f"AND NEW.image_id IS NOT NULL BEGIN\n{body}\nEND;")
