"""The store at the issue's scale on SQLite and on PostgreSQL, side by side in one run.

Run: nice -n 19 python -m bench.store_scale [--images 1000000] [--files 100000] [--dsn postgresql://…] [--files-dir DIR]

The same project on each backend: ``--images`` images (1,000 a folder), alice labels 90 % of
them with two fruits, bob a second pass on 10 % (two fruits): 2 fruits an image in heads; 1 %
get an open dispute. Rows go in through the store's bulk loader (``Project.bulk_load``, which
writes what ``register_images`` + ``save`` write, set-wise) and the disputes through
``open_dispute``. Image files exist only for the first ``--files`` images (hard links of one
tiny 64×48 JPEG per folder, in a temp folder shared by both projects as ``../images/…``): the
measured reads never open the others. Measured per backend: open (``Project.open`` + count +
first unlabelled + settings), ``status_counts``, ``status_counts`` + ``flag_counts`` (what ``dfpe status``
asks) and ``dfpe status`` as a subprocess, next image
and keyset page of the image list under every filter (the worst filter is reported),
``import_labelme`` of ``--files`` real LabelMe files (written once by the bench, as carol's
work on the images that have files) and ``export('yolo', which='carol')`` of those images.
Without ``--dsn`` a throwaway PostgreSQL cluster is started on loopback (``tests/pg.py``);
every temp file, database and cluster is removed at the end.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.postgres import postgres
from bench.store import fruits
from bench.store_backends import FILTERS
from bench.timing import repeat_ms

ROOT = Path(__file__).resolve().parent.parent
PER_FOLDER = 1000
#: What ``dfpe status`` asks the store besides opening it: the kept counts and the note counts.
STATUS_QUERIES = "status and note counts (`dfpe status`'s queries)"
_T0 = time.perf_counter()


def say(msg: str) -> None:
    """A progress line with the time since the bench started (a 1,000,000-image run takes ~20 min)."""
    t = int(time.perf_counter() - _T0)
    print(f"[{t // 60:3d}:{t % 60:02d}] {msg}", flush=True)


def _rel(i: int) -> str:
    return f"images/g{i // PER_FOLDER:04d}/img_{i:07d}.jpg"


def make_files(work: Path, files: int) -> None:
    """The real image files (hard links of a tiny JPEG) and carol's LabelMe file for each."""
    import cv2
    import numpy as np

    from dfpe.formats.labelme import to_labelme_dict
    from dfpe.schema import Annotation, ImageRecord

    tiny = work / "tiny.jpg"
    cv2.imwrite(str(tiny), np.full((48, 64, 3), 120, np.uint8))
    for i in range(files):
        dst = work / _rel(i)
        if i % PER_FOLDER == 0:
            dst.parent.mkdir(parents=True, exist_ok=True)
            src = dst.parent / ".tiny.jpg"  # one source per folder: file systems cap links per inode
            shutil.copyfile(tiny, src)
        os.link(src, dst)
        js = work / "labelme" / dst.parent.name / (dst.stem + ".json")
        js.parent.mkdir(parents=True, exist_ok=True)
        ann = Annotation(image=ImageRecord(path=dst.name, width=64, height=48), annotator="carol",
                         fruits=fruits(i + 3))
        # the format's own writer's dict, without its per-file fsync (set-up, not measured)
        js.write_text(json.dumps(to_labelme_dict(ann, os.path.relpath(dst, js.parent)), indent=2) + "\n")


def generate(root: Path, n: int, db: str | None) -> dict[str, float]:
    from dfpe.store import NewImage, Project

    t0 = time.perf_counter()
    p = Project.init(root, [], progress=False, db=db)
    images = [NewImage("../" + _rel(i), 64, 48, hashlib.sha256(str(i).encode()).hexdigest(),
                       f"g{i // PER_FOLDER:04d}") for i in range(n)]

    def labels():
        for k in range(n):
            if k % 10 == 9:
                continue
            yield k, "alice", fruits(k)
            if k % 10 == 0:
                yield k, "bob", fruits(k + 1)

    p.bulk_load(images, labels())
    t_load = time.perf_counter() - t0
    say(f"  bulk_load of {n:,} images: {t_load:.0f} s")
    with p.db.write():
        for k in range(1, n, 100):
            p.open_dispute(k + 1, "iou", {}, p.head(k + 1, "alice").id, None, k % 3)  # ids are 1-based
    out = {"load_s": t_load, "disputes_s": time.perf_counter() - t0 - t_load, "total_s": time.perf_counter() - t0}
    p.close()
    return out


def round_trips(root: Path) -> dict[str, int]:
    """Round trips to PostgreSQL per interactive call, counted from libpq's protocol trace
    (as ``tests/test_store_round_trips.py`` counts them): exact, unlike a timing."""
    from dfpe.store import Project
    from dfpe.store import pg as pgmod
    from tests.test_store_round_trips import Trace

    trace = Trace(Path(tempfile.mkdtemp(prefix="dfpe-trace-")))
    configure = pgmod._configure

    def traced(conn) -> None:
        configure(conn)
        trace.attach(conn)

    pgmod._configure = traced
    try:
        trace.reset()
        p = Project.open(root)
        p.image_count()
        p.neighbour(None, +1, "unlabelled")
        _ = p.settings
        out = {"open (s)": trace.round_trips(), "status counts": trace.count(p.status_counts),
               STATUS_QUERIES: trace.count(lambda: (p.status_counts(), p.flag_counts())),
               "one round trip (`SELECT 1`)": trace.count(lambda: p.db.conn.execute("SELECT 1").fetchone())}
        total = p.image_count()
        out["next image"] = max(trace.count(lambda: p.neighbour(total // 2, 1, flt, who)) for flt, who in FILTERS)
        out["keyset page of 50"] = max(trace.count(lambda: p.page(flt, who, limit=50, after_id=total // 2))
                                       for flt, who in FILTERS)
        p.close()
    finally:
        pgmod._configure = configure
        for conn, fh in trace.conns:
            if not conn.closed:
                conn.pgconn.untrace()
            fh.close()
        shutil.rmtree(trace.folder, ignore_errors=True)
    return out


def measure(root: Path, work: Path, files: int) -> dict[str, list[float]]:
    from dfpe.store import Project

    out: dict[str, list[float]] = {}
    opens = []
    for _ in range(5):
        t = time.perf_counter()
        p = Project.open(root)
        p.image_count()
        p.neighbour(None, +1, "unlabelled")
        _ = p.settings
        opens.append(time.perf_counter() - t)
        p.close()
    out["open (s)"] = [statistics.median(opens), max(opens)]
    say(f"  open: {out['open (s)']}")
    exe = Path(sys.executable).parent / "dfpe"
    runs = []
    for _ in range(3):
        t = time.perf_counter()
        r = subprocess.run([str(exe), "status", str(root)], capture_output=True, text=True, timeout=600)
        runs.append(time.perf_counter() - t)
        if r.returncode != 0:
            raise SystemExit(f"dfpe status {root} failed: {r.stderr}")
    out["`dfpe status` subprocess (s)"] = [statistics.median(runs), max(runs)]
    p = Project.open(root)
    rng = random.Random(1)
    total = p.image_count()
    # the floor under every interactive figure: one statement that does nothing, through the store's connection
    select1 = lambda: p.db.conn.execute("SELECT 1").fetchone()  # noqa: E731
    repeat_ms(select1, 50)  # warm (every pooled connection prepares it after a few uses)
    out["one round trip (`SELECT 1`)"] = list(repeat_ms(select1, 1000)[:2])
    out["status counts"] = list(repeat_ms(p.status_counts, 200)[:2])
    out[STATUS_QUERIES] = list(repeat_ms(lambda: (p.status_counts(), p.flag_counts()), 200)[:2])
    say(f"  status counts, SELECT 1: {out['status counts']}, {out['one round trip (`SELECT 1`)']}")
    worst_next, worst_page = [0.0, 0.0], [0.0, 0.0]
    which_next = which_page = ""
    for flt, who in FILTERS:
        nxt = list(repeat_ms(lambda: p.neighbour(rng.randint(1, total), rng.choice((1, -1)), flt, who), 200)[:2])
        page = list(repeat_ms(lambda: p.page(flt, who, limit=50, after_id=rng.randint(1, total)), 100)[:2])
        name = flt if who is None else f"{flt}({who})"
        if nxt[1] >= worst_next[1]:
            worst_next, which_next = nxt, name
        if page[1] >= worst_page[1]:
            worst_page, which_page = page, name
    out[f"next image (worst filter: {which_next})"] = worst_next
    out[f"keyset page of 50 (worst filter: {which_page})"] = worst_page
    say(f"  next image {worst_next} ({which_next}), page {worst_page} ({which_page}); importing {files:,} files")
    t = time.perf_counter()
    rep = p.import_labelme(work / "labelme", "carol", progress=False)
    dt = time.perf_counter() - t
    if rep.imported != files or rep.rejected:
        raise SystemExit(f"import_labelme: {rep}")
    out[f"import {files:,} LabelMe files (s)"] = [dt]
    say(f"  import: {dt:.0f} s")
    dst = work / "yolo"
    t = time.perf_counter()
    ex = p.export("yolo", dst, which="carol", progress=False)
    dt = time.perf_counter() - t
    shutil.rmtree(dst, ignore_errors=True)
    if ex.exported != files:
        raise SystemExit(f"export: {ex.exported} exported, expected {files}")
    out[f"YOLO export of {files:,} images (s)"] = [dt]
    say(f"  export: {dt:.0f} s")
    counts = p.status_counts()
    if counts != p.status_counts(exact=True):
        raise SystemExit("stats disagree with a scan")
    p.close()
    return out


def _cell(v: list[float], key: str) -> str:
    if key.endswith("(s)"):
        return f"{v[0]:.2f}" if len(v) == 1 else f"{v[0]:.2f} (max {v[1]:.2f})"
    return " / ".join(f"{x:.3f}" if x < 0.1 else f"{x:.2f}" for x in v[:2])


def _goal(key: str, sq: list[float], pg: list[float]) -> str:
    within = pg[-1] <= 2 * sq[-1]
    if key.startswith("open"):
        ok, goal = pg[0] <= 1.0 and within, "≤ 1 s and ≤ 2× SQLite"
    elif key.startswith("next image"):
        ok, goal = pg[1] <= 20 and within, "≤ 20 ms p95 and ≤ 2× SQLite"
    elif key.startswith("`dfpe status`"):
        ok, goal = pg[0] <= 1.0 and within, "≤ 1 s and ≤ 2× SQLite"
    elif key.startswith(("status counts", STATUS_QUERIES, "keyset")):
        ok, goal = within, "≤ 2× SQLite (p95)"
    elif key.startswith("one round trip"):
        return "— (the floor under every PostgreSQL figure)"
    else:
        return "— (bulk, not interactive)"
    return f"{goal}: {'met' if ok else '**not met**'}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=1_000_000)
    ap.add_argument("--files", type=int, default=100_000, help="images with real files, imported and exported")
    ap.add_argument("--dsn", help="an empty PostgreSQL database or schema (default: a throwaway cluster)")
    ap.add_argument("--no-report", action="store_true", help="do not write BENCHMARKS.md")
    ap.add_argument("--files-dir", type=Path, help="keep the image and LabelMe files here and reuse them on the "
                    "next run (their making is not measured; at 100,000 files it takes minutes)")
    args = ap.parse_args()
    files = min(args.files, args.images)
    sys.path.insert(0, str(ROOT))
    loads = [os.getloadavg()[0]]
    keep = args.files_dir is not None
    with postgres(args.dsn) as dsn:
        work = args.files_dir.resolve() if keep else Path(tempfile.mkdtemp(prefix="dfpe-bench-scale-"))
        made = work / ".files"  # how many files a kept folder holds
        try:
            t = time.perf_counter()
            for name in ("SQLite", "PostgreSQL", "yolo"):  # a kept folder's projects from an interrupted run
                shutil.rmtree(work / name, ignore_errors=True)
            if not (keep and made.exists() and made.read_text().strip() == str(files)):
                shutil.rmtree(work / "images", ignore_errors=True)
                shutil.rmtree(work / "labelme", ignore_errors=True)
                work.mkdir(parents=True, exist_ok=True)
                make_files(work, files)
                made.write_text(f"{files}\n")
            t_files = time.perf_counter() - t
            say(f"files: {files:,} images + LabelMe files in {t_files:.0f} s" + (f" (kept in {work})" if keep else ""))
            gen, res = {}, {}
            trips: dict[str, int] = {}
            for name, db in (("SQLite", None), ("PostgreSQL", dsn)):
                say(f"{name}: generating {args.images:,} images")
                gen[name] = generate(work / name, args.images, db)
                loads.append(os.getloadavg()[0])
                say(f"{name} generated {gen[name]}")
                res[name] = measure(work / name, work, files)
                loads.append(os.getloadavg()[0])
                say(f"{name} {res[name]}")
            trips = round_trips(work / "PostgreSQL")
            say(f"PostgreSQL round trips {trips}")
        finally:
            for name in (("SQLite", "PostgreSQL", "yolo") if keep else ()):
                shutil.rmtree(work / name, ignore_errors=True)
            if not keep:
                shutil.rmtree(work, ignore_errors=True)
    md = _markdown(args, files, gen, res, loads, trips)
    print(md)
    if not args.no_report:
        from bench.report import update_section

        update_section(f"store_scale_{args.images}", md)  # a section per size: the 200,000 run's stays


def _trips(key: str, trips: dict[str, int]) -> str:
    for k, v in trips.items():
        if key.startswith(k.replace(" (s)", "")):
            return str(v)
    return "—"


def _markdown(args, files: int, gen: dict, res: dict, loads: list[float], trips: dict[str, int]) -> str:
    n = args.images
    n_fruits = 2 * (n - n // 10) + 2 * len(range(0, n, 10))
    lines = [
        f"## Store at scale: {n:,} images on SQLite and PostgreSQL",
        "",
        f"Command: `python -m bench.store_scale --images {n} --files {args.files}`. One run, the same "
        f"project on each backend: {n:,} images, {n_fruits:,} fruits in heads (alice 90 %, bob 10 %), "
        f"{len(range(1, n, 100)):,} open disputes; loaded with `Project.bulk_load`, disputes through `open_dispute`. "
        f"PostgreSQL 15 on loopback in a throwaway cluster (fsync on, default settings). Only the first {files:,} "
        "images have files (hard links of a 64×48 JPEG); the import and export use those. Interactive figures: "
        "median / p95 ms.",
        "",
        "| | SQLite | PostgreSQL | PostgreSQL ÷ SQLite | PostgreSQL round trips | goal |",
        "| --- | ---: | ---: | ---: | ---: | --- |",
        f"| load (bulk_load, s) | {gen['SQLite']['load_s']:.0f} | {gen['PostgreSQL']['load_s']:.0f} | "
        f"{gen['PostgreSQL']['load_s'] / gen['SQLite']['load_s']:.1f}× | — | — |",
        f"| {len(range(1, n, 100)):,} × open_dispute in one transaction (s) | {gen['SQLite']['disputes_s']:.1f} | "
        f"{gen['PostgreSQL']['disputes_s']:.1f} | {gen['PostgreSQL']['disputes_s'] / gen['SQLite']['disputes_s']:.1f}× | — | — |",
    ]
    sq_keys, pg_keys = list(res["SQLite"]), list(res["PostgreSQL"])
    for ks, kp in zip(sq_keys, pg_keys):
        a, b = res["SQLite"][ks], res["PostgreSQL"][kp]
        label = ks if ks == kp else f"{ks} / PostgreSQL: {kp.split('worst filter: ')[-1][:-1]}"
        ratio = b[-1] / a[-1] if a[-1] else float("nan")
        lines.append(f"| {label} | {_cell(a, ks)} | {_cell(b, kp)} | {ratio:.1f}× | {_trips(ks, trips)} | {_goal(ks, a, b)} |")
    floor = res["PostgreSQL"]["one round trip (`SELECT 1`)"]
    below = [ks for ks in sq_keys if not ks.endswith("(s)") and not ks.startswith("one round trip")
             and floor[1] > 2 * res["SQLite"][ks][1]]
    lines += [
        "",
        f"The floor: one round trip to the loopback PostgreSQL through the store's pooled connection (`SELECT 1`) "
        f"takes {floor[0]:.2f} ms median, {floor[1]:.2f} ms p95; every interactive call above is the number of round "
        "trips in its row (counted from libpq's protocol trace) times that, plus the server's own work. "
        + (f"For {', '.join(k.split(' (')[0] for k in below)} one round trip alone is over 2× SQLite's in-process "
           "p95, so no query plan can meet \"within 2× of SQLite\" there; only not asking the server at all "
           "(a cache in the process) could." if below else
           "One round trip is within 2× of every SQLite interactive p95, so the goal is reachable in principle."),
        "",
        f"Machine load (1-minute load average, {os.cpu_count()} cores) at start, after each backend's load and "
        f"after its measurements: {', '.join(f'{x:.1f}' for x in loads)}" + (
            ": the machine was busy, so tails are partly scheduling." if max(loads) > (os.cpu_count() or 1) else
            ": the machine was otherwise quiet."),
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
