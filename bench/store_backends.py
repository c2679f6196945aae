"""The store on SQLite and on PostgreSQL side by side, in one run, on the same generated project.

Run: python -m bench.store_backends [--images 20000] [--dsn postgresql://…]
Without ``--dsn`` a throwaway PostgreSQL cluster is started on loopback (``tests/pg.py``), in a
temp folder, and stopped at the end. Each backend gets the same project through the store's
own API: ``--images`` images, alice labels 90 % of them (two fruits each), bob 10 % of those,
1 % get an open dispute. Then, per backend: open (``Project.open`` + first unlabelled + settings),
``status_counts``, next image and keyset page under every filter (the worst filter is reported),
a single writer's save, and two writer threads saving at once (different images). Interactive
figures are median / p95 in ms. This is the issue's interactive set at a small scale, not its
1,000,000-image run.
"""

from __future__ import annotations

import argparse
import hashlib
import random
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

from bench.postgres import postgres
from bench.store import fruits
from bench.timing import repeat_ms

ROOT = Path(__file__).resolve().parent.parent
FILTERS = [("unlabelled", None), ("disputed", None), ("mine", "alice"), ("mine", "bob"),
           ("needs_second_pass", "bob"), ("done", None), ("all", None)]


def generate(root: Path, n: int, db: str | None) -> float:
    from dfpe.store import NewImage, Project

    t0 = time.perf_counter()
    p = Project.init(root, [], progress=False, db=db)
    p.register_images([NewImage(f"images/g{i // 1000:03d}/img_{i:06d}.jpg", 64, 48,
                                hashlib.sha256(str(i).encode()).hexdigest(), f"g{i // 1000:03d}") for i in range(n)])
    ids = [r.id for r in p.iter_images()]
    with p.db.write():
        for k, iid in enumerate(ids):
            if k % 10 == 9:
                continue
            ra = p.save(iid, "alice", fruits(k), None)
            if k % 10 == 0:
                p.save(iid, "bob", fruits(k + 1), None)
            if k % 100 == 1:
                p.open_dispute(iid, "iou", {}, ra.id, None, k % 3)
    p.close()
    return time.perf_counter() - t0


def measure(root: Path) -> dict[str, list[float]]:
    from dfpe.store import Project

    out: dict[str, list[float]] = {}
    t = time.perf_counter()
    p = Project.open(root)
    p.image_count()
    p.neighbour(None, +1, "unlabelled")
    _ = p.settings
    out["open (s)"] = [time.perf_counter() - t]
    rng = random.Random(1)
    total = p.image_count()
    out["status counts"] = list(repeat_ms(p.status_counts, 20)[:2])
    worst_next, worst_page = [0.0, 0.0], [0.0, 0.0]
    for flt, who in FILTERS:
        nxt = list(repeat_ms(lambda: p.neighbour(rng.randint(1, total), rng.choice((1, -1)), flt, who), 200)[:2])
        page = list(repeat_ms(lambda: p.page(flt, who, limit=50, after_id=rng.randint(1, total)), 100)[:2])
        worst_next = max(worst_next, nxt, key=lambda v: v[1])
        worst_page = max(worst_page, page, key=lambda v: v[1])
    out["next image (worst filter)"] = worst_next
    out["keyset page of 50 (worst filter)"] = worst_page
    mine = [r.id for r in p.page("mine", "alice", limit=200)]
    state = {"base": p.head(mine[0], "alice").id}

    def edit() -> None:
        state["base"] = p.save(mine[0], "alice", fruits(rng.randint(0, 99)), state["base"]).id

    out["save"] = list(repeat_ms(edit, 100)[:2])
    times: list[float] = []
    lock = threading.Lock()

    def writer(iid: int) -> None:
        base = p.head(iid, "alice").id
        for k in range(50):
            t0 = time.perf_counter()
            base = p.save(iid, "alice", fruits(k), base).id
            with lock:
                times.append((time.perf_counter() - t0) * 1000)

    ts = [threading.Thread(target=writer, args=(iid,)) for iid in mine[1:3]]
    for th in ts:
        th.start()
    for th in ts:
        th.join()
    times.sort()
    out["save, two writer threads"] = [statistics.median(times), times[int(0.95 * (len(times) - 1))]]
    assert p.status_counts() == p.status_counts(exact=True)
    p.close()
    return out


def _cell(v: list[float], key: str) -> str:
    if key.endswith("(s)"):
        return f"{v[0]:.3f}"
    return f"{v[0]:.2f} / {v[1]:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=20000)
    ap.add_argument("--dsn", help="an empty PostgreSQL database or schema (default: a throwaway cluster)")
    ap.add_argument("--no-report", action="store_true", help="do not write BENCHMARKS.md")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    with postgres(args.dsn) as dsn:
        work = Path(tempfile.mkdtemp(prefix="dfpe-bench-backends-"))
        try:
            gen, res = {}, {}
            for name, db in (("SQLite", None), ("PostgreSQL", dsn)):
                gen[name] = generate(work / name, args.images, db)
                res[name] = measure(work / name)
                print(name, f"generated in {gen[name]:.1f} s", res[name], flush=True)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    keys = list(res["SQLite"])
    lines = [
        "## Store: SQLite and PostgreSQL side by side",
        "",
        f"`python -m bench.store_backends --images {args.images}` — one run, the same project on each backend "
        f"({args.images:,} images, {int(args.images * 0.9 * 2 + args.images * 0.09 * 2):,} fruits in heads, "
        f"{args.images // 100:,} open disputes); PostgreSQL 15 on loopback in a throwaway cluster. "
        "Interactive figures: median / p95 ms.",
        "",
        "| | SQLite | PostgreSQL | PostgreSQL ÷ SQLite (p95) |",
        "| --- | ---: | ---: | ---: |",
        f"| generate (s, through the store's API) | {gen['SQLite']:.1f} | {gen['PostgreSQL']:.1f} | "
        f"{gen['PostgreSQL'] / gen['SQLite']:.1f}× |",
    ]
    for k in keys:
        a, b = res["SQLite"][k], res["PostgreSQL"][k]
        ratio = b[-1] / a[-1] if a[-1] else float("nan")
        lines.append(f"| {k} | {_cell(a, k)} | {_cell(b, k)} | {ratio:.1f}× |")
    md = "\n".join(lines)
    print(md)
    if not args.no_report:
        from bench.report import update_section

        update_section("store_backends", md)


if __name__ == "__main__":
    main()
