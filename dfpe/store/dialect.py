"""The store's one SQL dialect (SQLite's), translated to PostgreSQL in this one place.

Every query in ``dfpe/store`` is written once, for SQLite; :func:`to_pg` rewrites it for
PostgreSQL (placeholders, upserts, ``json_extract``, case-insensitive ``LIKE``, the
null-safe ``IS NOT``, ``RETURNING id`` so an insert knows its row id), and
:func:`script_to_pg` turns a migration script into PostgreSQL DDL (identity columns,
``BIGINT``/``DOUBLE PRECISION``, byte-order ``"C"`` collation so text sorts as in SQLite,
and each ``CREATE TRIGGER … BEGIN … END`` into a PL/pgSQL function and its trigger). A
later migration written for SQLite translates the same way. Queries that SQLite answers
with its JSON table functions have PostgreSQL twins where they are used
(``dfpe.store.review_queries``).

Translations are cached: the same text is rewritten once per process.
"""

from __future__ import annotations

import re
import sqlite3
from functools import lru_cache

_TRIGGER = re.compile(
    r"CREATE\s+TRIGGER\s+(?P<name>\w+)\s+(?P<timing>BEFORE|AFTER)\s+(?P<event>INSERT|DELETE|UPDATE(?:\s+OF\s+[\w\s,]+?)?)"
    r"\s+ON\s+(?P<table>\w+)(?:\s+WHEN\s+(?P<when>.*?))?\s+BEGIN\b(?P<body>.*)\bEND\s*;?\s*$",
    re.S | re.I,
)
_CREATE_TABLE = re.compile(r"^\s*CREATE\s+TABLE\s+(\w+)\s*\((.*)\)\s*(WITHOUT\s+ROWID)?\s*;?\s*$", re.S | re.I)
_RAISE = re.compile(r"SELECT\s+RAISE\s*\(\s*(?:ABORT|FAIL|ROLLBACK)\s*,\s*('(?:[^']|'')*')\s*\)", re.I)
_IS_NOT = re.compile(r"\bIS\s+NOT\s+(?!NULL\b|DISTINCT\b|TRUE\b|FALSE\b)", re.I)
_INSERT_INTO = re.compile(r"^\s*INSERT\s+(?:OR\s+(REPLACE|IGNORE)\s+)?INTO\s+(\w+)\s*(\(([^)]*)\))?", re.I | re.S)


class Schema:
    """What translation needs to know of the tables: primary keys and identity columns.

    Read off the SQLite migration scripts themselves, so a table added by a later version
    is known without being listed here.
    """

    def __init__(self) -> None:
        self.primary_keys: dict[str, list[str]] = {}
        self.identity: set[str] = set()
        self.references: dict[str, set[str]] = {}

    def learn(self, statement: str) -> None:
        m = _CREATE_TABLE.match(_strip_comments(statement))
        if m is None:
            return
        table, body = m.group(1), m.group(2)
        cols = _split_top(body, ",")
        pk: list[str] = []
        refs: set[str] = set()
        for c in cols:
            c = c.strip()
            tbl_pk = re.match(r"PRIMARY\s+KEY\s*\(([^)]*)\)", c, re.I)
            if tbl_pk:
                pk = [x.strip() for x in tbl_pk.group(1).split(",")]
                continue
            name = c.split()[0] if c else ""
            if re.search(r"\bPRIMARY\s+KEY\b", c, re.I):
                pk = [name]
                if re.match(r"\w+\s+INTEGER\s+PRIMARY\s+KEY", c, re.I):
                    self.identity.add(table)
            for r in re.findall(r"\bREFERENCES\s+(\w+)", c, re.I):
                if r != table:
                    refs.add(r)
        self.primary_keys[table] = pk
        self.references[table] = refs


def _strip_comments(sql: str) -> str:
    return re.sub(r"--[^\n]*", "", sql)


def _split_top(text: str, sep: str) -> list[str]:
    """Split on ``sep`` outside parentheses and quotes."""
    out, depth, buf, quote = [], 0, [], False
    for ch in text:
        if ch == "'":
            quote = not quote
        elif not quote and ch == "(":
            depth += 1
        elif not quote and ch == ")":
            depth -= 1
        if ch == sep and depth == 0 and not quote:
            out.append("".join(buf))
            buf = []
        else:
            buf.append(ch)
    out.append("".join(buf))
    return out


def _outside_quotes(sql: str, fn) -> str:
    """Apply ``fn`` to the parts of ``sql`` outside single-quoted literals."""
    parts = re.split(r"('(?:[^']|'')*')", sql)
    return "".join(p if i % 2 else fn(p) for i, p in enumerate(parts))


def _json_extract(sql: str) -> str:
    """``json_extract(X, '$.a.b')`` → ``((X)::jsonb #>> '{a,b}')`` (text, as compared here)."""
    out = []
    i = 0
    low = sql.lower()
    while True:
        j = low.find("json_extract(", i)
        if j < 0:
            out.append(sql[i:])
            return "".join(out)
        out.append(sql[i:j])
        k = j + len("json_extract(")
        depth, quote, start = 1, False, k
        while depth:
            ch = sql[k]
            if ch == "'":
                quote = not quote
            elif not quote and ch == "(":
                depth += 1
            elif not quote and ch == ")":
                depth -= 1
            k += 1
        args = _split_top(sql[start:k - 1], ",")
        expr, path = _json_extract(args[0].strip()), args[1].strip().strip("'")
        keys = ",".join(path.lstrip("$").lstrip(".").split("."))
        out.append(f"(({expr})::jsonb #>> '{{{keys}}}')")
        i = k


def _qualify_upsert(sql: str) -> str:
    """``DO UPDATE SET n = n + excluded.n``: PostgreSQL wants the old row's ``n`` named by table."""
    m = re.match(r"^\s*INSERT\s+INTO\s+(\w+)\b.*?\bDO\s+UPDATE\s+SET\s+", sql, re.I | re.S)
    if m is None:
        return sql
    table, head, sets = m.group(1), sql[:m.end()], sql[m.end():]
    return head + re.sub(r"\b(\w+)(\s*=\s*)\1\b(?!\s*\.)", rf"\1\2{table}.\1", sets)


def _expressions(sql: str) -> str:
    """Rewrites shared by queries and trigger bodies (no placeholders here)."""
    sql = _qualify_upsert(_json_extract(sql))

    def fix(part: str) -> str:
        part = _IS_NOT.sub("IS DISTINCT FROM ", part)
        part = re.sub(r"\bLIKE\b", "ILIKE", part)
        part = re.sub(r"\bAS\s+INTEGER\s*\)", "AS BIGINT)", part, flags=re.I)
        return part

    return _outside_quotes(sql, fix)


def _upsert(sql: str, schema: Schema) -> str:
    m = _INSERT_INTO.match(sql)
    if m is None or not m.group(1):
        return sql
    kind, table, cols = m.group(1).upper(), m.group(2), m.group(4)
    sql = sql[:m.start()] + f"INSERT INTO {table}" + (f" ({cols})" if cols is not None else "") + sql[m.end():]
    sql = sql.rstrip().rstrip(";")
    if kind == "IGNORE":
        return sql + " ON CONFLICT DO NOTHING"
    pk = schema.primary_keys.get(table)
    if not pk or cols is None:
        raise ValueError(f"INSERT OR REPLACE INTO {table}: needs a column list and a known primary key")
    rest = [c.strip() for c in cols.split(",") if c.strip() not in pk]
    sets = ", ".join(f"{c} = EXCLUDED.{c}" for c in rest)
    return sql + f" ON CONFLICT ({', '.join(pk)}) " + (f"DO UPDATE SET {sets}" if sets else "DO NOTHING")


@lru_cache(maxsize=4096)
def _to_pg_cached(sql: str, returning: bool) -> tuple[str, bool]:
    schema = schema_of_migrations()
    out = _upsert(sql, schema)
    out = _expressions(out)
    out = out.replace("%", "%%")
    out = _outside_quotes(out, lambda p: p.replace("?", "%s"))
    m = _INSERT_INTO.match(out)
    wants_id = bool(returning and m and m.group(2) in schema.identity and not re.search(r"\bRETURNING\b", out, re.I))
    if wants_id:
        out = out.rstrip().rstrip(";") + " RETURNING id"
    return out, wants_id


def to_pg(sql: str, returning: bool = True) -> tuple[str, bool]:
    """(PostgreSQL text, whether ``RETURNING id`` was added for the caller's ``lastrowid``)."""
    return _to_pg_cached(sql, returning)


# -- migrations -------------------------------------------------------------------------
def _ddl(statement: str) -> str:
    s = _strip_comments(statement)
    m = _CREATE_TABLE.match(s)
    if m is not None:
        s = f"CREATE TABLE {m.group(1)} ({m.group(2)})"
    if not re.match(r"^\s*(CREATE\s+TABLE|ALTER\s+TABLE)", s, re.I):
        return s
    s = re.sub(r"\b(\w+)\s+INTEGER\s+PRIMARY\s+KEY\b", r"\1 BIGINT GENERATED BY DEFAULT AS IDENTITY PRIMARY KEY", s, flags=re.I)
    s = re.sub(r"\bINTEGER\b", "BIGINT", s)
    s = re.sub(r"\bREAL\b", "DOUBLE PRECISION", s)
    s = re.sub(r"\bTEXT\b", 'TEXT COLLATE "C"', s)
    return s


def _trigger(m: re.Match) -> list[str]:
    name, timing, event, table = m.group("name"), m.group("timing").upper(), m.group("event"), m.group("table")
    when = m.group("when")
    body = _strip_comments(m.group("body"))
    stmts = [s.strip() for s in _split_top(body, ";") if s.strip()]
    plsql = []
    for s in stmts:
        r = _RAISE.fullmatch(s)
        plsql.append(f"RAISE EXCEPTION {r.group(1)}" if r else _expressions(s))
    ret = "RETURN NULL" if timing == "AFTER" else ("RETURN OLD" if event.upper() == "DELETE" else "RETURN NEW")
    fn = (f"CREATE OR REPLACE FUNCTION {name}_fn() RETURNS trigger LANGUAGE plpgsql AS $dfpe$\nBEGIN\n"
          + "".join(f"  {s};\n" for s in plsql) + f"  {ret};\nEND\n$dfpe$")
    cond = f" WHEN ({_expressions(when)})" if when else ""
    trg = f"CREATE TRIGGER {name} {timing} {event} ON {table} FOR EACH ROW{cond} EXECUTE FUNCTION {name}_fn()"
    return [fn, trg]


def split_sql(script: str) -> list[str]:
    """Statements of a SQLite script (comment lines dropped; a trigger stays whole)."""
    out: list[str] = []
    buf = ""
    for line in script.splitlines(keepends=True):
        if line.strip().startswith("--"):
            continue
        buf += line
        if sqlite3.complete_statement(buf):
            out.append(buf.strip())
            buf = ""
    if buf.strip():
        out.append(buf.strip())
    return out


def script_to_pg(script: str) -> list[str]:
    """A SQLite migration script as PostgreSQL statements (run without parameters)."""
    out: list[str] = []
    for stmt in split_sql(script):
        m = _TRIGGER.match(stmt)
        if m is not None:
            out.extend(_trigger(m))
            continue
        if re.match(r"^\s*DROP\s+TRIGGER\b", stmt, re.I):
            out.append(stmt.rstrip(";"))
            continue
        s = _ddl(stmt)
        if re.match(r"^\s*(CREATE|ALTER|DROP)\b", s, re.I):
            out.append(s.rstrip().rstrip(";"))
        else:  # data statements of a migration: the query translation, no parameters
            out.append(_upsert(_expressions(s), schema_of_migrations()).rstrip().rstrip(";"))
    return out


@lru_cache(maxsize=1)
def schema_of_migrations() -> Schema:
    from dfpe.store.db import MIGRATIONS, SCHEMA_VERSION

    schema = Schema()
    for v in range(SCHEMA_VERSION):
        script = MIGRATIONS[v]
        for stmt in split_sql(script() if callable(script) else script):
            schema.learn(stmt)
    return schema
