"""Writes whose audit entry names the id of the row they insert, as one statement on PostgreSQL.

On SQLite a statement costs microseconds and the row's id is known the moment it is
inserted, so the row and its audit entry are two statements. On PostgreSQL each statement
whose result must be read is a round trip to the server (and, in a busy app process, a
wait for the GIL): there the row and its audit entry are one ``WITH … INSERT … RETURNING``
statement whose result nobody waits for until the caller asks for the id, so it travels
with the commit (:mod:`dfpe.store.pg`). The audit row is byte for byte what
:func:`dfpe.store.base.audit` writes; triggers fire as for separate statements.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from typing import Any

from dfpe.store.base import AUDIT_INSERT, audit, audit_row, on_postgres

#: The audit values of a chained insert, each cast so that PostgreSQL need not guess a type.
_AUDIT_SELECT = ("SELECT CAST(? AS TEXT), CAST(? AS TEXT), CAST(? AS TEXT), CAST(? AS INTEGER), {revision}, "
                 "CAST(? AS TEXT) || CAST(id AS TEXT) || CAST(? AS TEXT), CAST(? AS TEXT), CAST(? AS TEXT) FROM n")


def detail_around_id(id_key: str, rest: dict[str, Any]) -> tuple[str, str]:
    """``json.dumps({id_key: ID, **rest})`` split around ID, so the server can put the id in."""
    text = json.dumps({id_key: 0, **rest}, default=str)
    head = json.dumps({id_key: 0})[:-2]
    return head, text[len(head) + 1:]


def insert_audited(
    conn: Any,
    insert_sql: str,
    params: Sequence[Any],
    action: str,
    *,
    actor: str | None,
    image_id: int | None,
    id_key: str,
    detail: dict[str, Any],
) -> Callable[[], int]:
    """``insert_sql`` (one row into a table with an ``id``), then its audit entry, whose
    detail is ``{id_key: the new id, **detail}``; returns how to read the new id."""
    if not on_postgres(conn):
        new_id = conn.execute(insert_sql, params).lastrowid
        audit(conn, action, actor=actor, image_id=image_id, detail={id_key: new_id, **detail})
        return lambda: new_id
    at, who, act, img, _, _, session, peer = audit_row(action, actor=actor, image_id=image_id)
    head, tail = detail_around_id(id_key, detail)
    cur = conn.execute(
        f"WITH n AS ({insert_sql} RETURNING id) {AUDIT_INSERT}"
        + _AUDIT_SELECT.format(revision="CAST(NULL AS INTEGER)") + " RETURNING (SELECT id FROM n)",
        (*params, at, who, act, img, head, tail, session, peer))
    return lambda: cur.fetchone()[0]


#: The types of ``revisions.INSERT_REVISION``'s values, in its order (a SELECT's values need casts).
_REVISION_TYPES = ("INTEGER", "TEXT", "TEXT", "TEXT", "TEXT", "INTEGER", "INTEGER", "TEXT", "TEXT")


def append_revision_pg(
    conn: Any,
    values: Sequence[Any],
    image_id: int,
    annotator: str,
    action: str,
    actor: str,
    detail: dict[str, Any],
    condition: tuple[str, Sequence[Any]] | None = None,
) -> Callable[[], int | None]:
    """PostgreSQL: a revision (``values`` in ``revisions.INSERT_REVISION``'s order), the head
    moved onto it and its audit entry, in one statement; returns how to read the new id.
    ``condition`` (SQL and its values): all three only when it holds when the statement runs
    (the id read is then None), so that the save need not read anything first."""
    from dfpe.store.revisions import INSERT_REVISION

    at, who, act, img, _, text, session, peer = audit_row(action, actor=actor, image_id=image_id, detail=detail)
    if condition is not None:  # the same row, selected from ``ok``: one row when the condition holds, else none
        insert = INSERT_REVISION[: INSERT_REVISION.index(" VALUES")] + " SELECT " + ", ".join(
            f"CAST(? AS {t})" for t in _REVISION_TYPES) + " FROM ok"
        head, extra = f"WITH ok AS (SELECT 1 AS one WHERE {condition[0]}), n AS ({insert} RETURNING id), ", \
            tuple(condition[1])
    else:
        head, extra = f"WITH n AS ({INSERT_REVISION} RETURNING id), ", ()
    cur = conn.execute(
        head +
        "h AS (INSERT INTO heads (image_id, annotator, revision_id) SELECT CAST(? AS INTEGER), CAST(? AS TEXT), id FROM n "
        "ON CONFLICT (image_id, annotator) DO UPDATE SET revision_id = excluded.revision_id) "
        f"{AUDIT_INSERT}SELECT CAST(? AS TEXT), CAST(? AS TEXT), CAST(? AS TEXT), CAST(? AS INTEGER), id, "
        "CAST(? AS TEXT), CAST(? AS TEXT), CAST(? AS TEXT) FROM n RETURNING revision_id",
        (*extra, *values, image_id, annotator, at, who, act, img, text, session, peer))

    def new_id() -> int | None:
        row = cur.fetchone()
        return None if row is None else row[0]

    return new_id
