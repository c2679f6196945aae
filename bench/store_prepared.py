"""PostgreSQL bulk writes prepared (psycopg's cache, the store's way) and unprepared, side by side.

Run: nice -n 19 python -m bench.store_prepared [--images 2000] [--rounds 3] [--dsn postgresql://…]

``executemany`` once ran unprepared in the store's pipelined transactions: a bulk load of
45,000 images had failed with ``prepared statement "_pg3_2" does not exist``. The cause was
psycopg's cache being emptied by a late-read ``ALTER`` result (see ``dfpe.store.pg``); that
fixed, the batches run prepared again. This bench times both ways on the same work, in
turn, round after round (so a busy machine's load falls on both alike), each round in a
fresh schema: ``bulk_load`` of ``--images`` images (alice labels 90 %, bob 10 %) and then
``import_labelme`` of ``--images`` real LabelMe files as carol (the files made by
``bench.store_scale``). Without ``--dsn`` a throwaway cluster on loopback (``tests/pg.py``).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from bench.postgres import postgres

ROOT = Path(__file__).resolve().parent.parent


@contextmanager
def unprepared() -> Iterator[None]:
    """``PgConnection.executemany`` as it was before the fix: ``prepare_threshold=None``."""
    from dfpe.store import pg
    from dfpe.store.dialect import to_pg

    def executemany(self: pg.PgConnection, sql: str, rows: Sequence[Sequence[Any]]) -> pg.PgCursor:
        text, _ = to_pg(sql, returning=False)
        cur = self.raw.cursor()
        rows = [list(r) for r in rows]
        if rows:
            threshold, self.raw.prepare_threshold = self.raw.prepare_threshold, None
            try:
                cur.executemany(text, rows)
            finally:
                self.raw.prepare_threshold = threshold
        return pg.PgCursor(cur, False, self._sync if rows else None)

    saved = pg.PgConnection.executemany
    pg.PgConnection.executemany = executemany  # type: ignore[method-assign]
    try:
        yield
    finally:
        pg.PgConnection.executemany = saved  # type: ignore[method-assign]


@contextmanager
def prepared() -> Iterator[None]:
    yield


def one_round(work: Path, n: int, dsn: str, name: str) -> tuple[float, float]:
    from bench.store_scale import generate
    from dfpe.store import Project

    root = work / f"p-{name}"
    load = generate(root, n, dsn)["load_s"]
    p = Project.open(root)
    t = time.perf_counter()
    rep = p.import_labelme(work / "labelme", "carol", progress=False)
    dt = time.perf_counter() - t
    if rep.imported != n or rep.rejected:
        raise SystemExit(f"import_labelme ({name}): {rep}")
    if p.status_counts() != p.status_counts(exact=True):
        raise SystemExit(f"{name}: stats disagree with a scan")
    p.close()
    shutil.rmtree(root, ignore_errors=True)
    return load, dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=2000, help="images, and LabelMe files imported")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--dsn", help="a PostgreSQL server (default: a throwaway cluster); each round gets a new schema")
    ap.add_argument("--no-report", action="store_true", help="do not write BENCHMARKS.md")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from bench.store_scale import make_files

    import psycopg

    times: dict[str, dict[str, list[float]]] = {m: {"load": [], "import": []} for m in ("prepared", "unprepared")}
    with postgres(args.dsn, schema=False) as server:
        work = Path(tempfile.mkdtemp(prefix="dfpe-bench-prepared-"))
        try:
            make_files(work, args.images)
            modes = {"prepared": prepared, "unprepared": unprepared}
            for r in range(-1, args.rounds):  # round -1 warms the server and the caches, not counted
                order = list(modes) if r % 2 == 0 else list(modes)[::-1]  # alternate which goes first
                for mode in order:
                    schema = f"bench_{mode}_{r + 1}"
                    with psycopg.connect(server, autocommit=True) as c:
                        c.execute(f"CREATE SCHEMA {schema}")
                    dsn = f"{server}{'&' if '?' in server else '?'}options=-csearch_path%3D{schema}"
                    with modes[mode]():
                        load, imp = one_round(work, args.images, dsn, f"{mode}{r + 1}")
                    with psycopg.connect(server, autocommit=True) as c:
                        c.execute(f"DROP SCHEMA {schema} CASCADE")
                    print(f"round {r} {mode}: bulk_load {load:.2f} s, import {imp:.2f} s", flush=True)
                    if r >= 0:
                        times[mode]["load"].append(load)
                        times[mode]["import"].append(imp)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    n = args.images

    def cell(v: list[float]) -> str:
        return f"{statistics.median(v):.2f} ({', '.join(f'{x:.2f}' for x in v)})"

    pr, un = times["prepared"], times["unprepared"]
    lines = [
        "## PostgreSQL bulk writes: prepared and unprepared",
        "",
        f"Command: `python -m bench.store_prepared --images {n} --rounds {args.rounds}`. Each round, in turn and "
        f"in alternating order, a fresh schema: `bulk_load` of {n:,} images (alice 90 %, bob 10 %), then "
        f"`import_labelme` of {n:,} LabelMe files as carol. Unprepared is `executemany` with "
        "`prepare_threshold=None`, the store's workaround before the cause was fixed. PostgreSQL on loopback in a "
        "throwaway cluster. Seconds: median (every round).",
        "",
        "| | prepared (now) | unprepared (before) | unprepared ÷ prepared |",
        "| --- | ---: | ---: | ---: |",
        f"| bulk_load of {n:,} images (s) | {cell(pr['load'])} | {cell(un['load'])} | "
        f"{statistics.median(un['load']) / statistics.median(pr['load']):.2f}× |",
        f"| import {n:,} LabelMe files (s) | {cell(pr['import'])} | {cell(un['import'])} | "
        f"{statistics.median(un['import']) / statistics.median(pr['import']):.2f}× |",
    ]
    md = "\n".join(lines)
    print(md)
    if not args.no_report:
        from bench.report import update_section

        update_section("store_prepared", md)


if __name__ == "__main__":
    main()
