"""The project store at scale: a generated project of 100,000 images and 200,000 fruits.

Run: python -m bench.store [--images 100000] [--out bench/out/store]
Goals (issue 4): open ≤ 1 s; next-image and filtered-page queries (unlabelled, disputed, by
annotator) ≤ 20 ms; ``dfpe status`` ≤ 1 s as a subprocess (Python start-up included);
export of everything to YOLO in files/s against a plain loop that does only the export's
file I/O (one label file and one image link per image, no database, no validation); peak
memory of each step.

How the project is generated: rows go in through the store's own API (``register_images``
and ``save``, inside one write transaction so that generation does not pay 100,000 fsyncs).
The image files are hard links of a tiny 64×48 JPEG (one copy per folder), in 100 folders of 1,000 (the
folders are the split groups); each image is registered with a distinct synthetic SHA-256
(the files being identical, the hash is not the file's — the integrity check is not part
of this benchmark). Work: alice labels 90 % of the images with two fruits each, bob labels
10 % of those too (blind second pass: 200,000 fruits in heads in all), 1,000 images get an
open dispute and 500 more a resolved one (consensus). Every step runs in its own process so
that its peak RSS is its own.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bench.timing import repeat_ms

ROOT = Path(__file__).resolve().parent.parent


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def fruits(k: int):
    """Two fruits for image ``k``: varied enough to exercise every column, cheap to make."""
    from dfpe.schema import Box, Fruit, Keypoint, Orientation

    out = []
    for j in range(2):
        x = 2.0 + j * 30 + (k % 7) * 0.5
        out.append(Fruit(box=Box(x1=x, y1=4.0, x2=x + 24.0, y2=40.0),
                         orientation=Orientation.front if (k + j) % 3 else Orientation.back,
                         stem=Keypoint(x=x + 12.0, y=6.0), navel=Keypoint(x=x + 12.0, y=37.0, visible=(k + j) % 5 != 0)))
    return out


def step_generate(out: Path, n: int) -> dict:
    import cv2
    import numpy as np

    from dfpe.store import NewImage, Project

    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    tiny = out / "tiny.jpg"
    out.mkdir(parents=True)
    cv2.imwrite(str(tiny), np.full((48, 64, 3), 120, np.uint8))
    p = Project.init(out / "project", [], progress=False)
    records = []
    for i in range(n):
        rel = f"images/g{i // 1000:03d}/img_{i:06d}.jpg"
        dst = out / "project" / rel
        if i % 1000 == 0:
            dst.parent.mkdir(parents=True, exist_ok=True)
            src = dst.parent / ".tiny.jpg"  # one source per folder: file systems cap links per inode
            shutil.copyfile(tiny, src)
        os.link(src, dst)
        records.append(NewImage(rel, 64, 48, hashlib.sha256(str(i).encode()).hexdigest(), f"g{i // 1000:03d}"))
    t_files = time.perf_counter() - t0
    p.register_images(records)
    t_reg = time.perf_counter() - t0 - t_files
    rng = random.Random(0)
    ids = [r.id for r in p.iter_images()]
    labelled = [i for i in ids if rng.random() < 0.9]
    second = set(rng.sample(labelled, len(labelled) // 9))  # 10 % of all images
    t1 = time.perf_counter()
    fruits_written = 0
    with p.db.write():
        for k, iid in enumerate(labelled):
            p.save(iid, "alice", fruits(k), None)
            fruits_written += 2
            if iid in second:
                p.save(iid, "bob", fruits(k + 1), None)
                fruits_written += 2
    t_save = time.perf_counter() - t1
    disputed = rng.sample(sorted(second), min(1500, len(second)))
    with p.db.write():
        for j, iid in enumerate(disputed):
            a, b = p.head(iid, "alice"), p.head(iid, "bob")
            did = p.open_dispute(iid, "occluded_keypoint" if j % 3 == 0 else "iou", {"fruit": 0}, a.id, b.id,
                                 priority=10 if j % 3 == 0 else 0)
            if j >= len(disputed) * 2 // 3:
                p.resolve_dispute(did, "carol", a.fruits, "benchmark consensus")
    p.close()
    return {"images": n, "fruits": fruits_written, "files_s": t_files, "register_s": t_reg, "save_s": t_save,
            "total_s": time.perf_counter() - t0, "db_mb": (out / "project" / ".dfpe" / "project.sqlite").stat().st_size / 1e6}


def step_open(out: Path, n: int) -> dict:
    t0 = time.perf_counter()
    from dfpe.store import Project

    t_import = time.perf_counter() - t0
    t1 = time.perf_counter()
    p = Project.open(out / "project")
    count = p.image_count()
    first = p.neighbour(None, +1, "unlabelled")
    _ = p.settings
    t_open = time.perf_counter() - t1
    p.close()
    return {"import_s": t_import, "open_s": t_open, "images": count, "first_unlabelled": first.id if first else None}


def step_queries(out: Path, n: int) -> dict:
    from dfpe.store import Project

    p = Project.open(out / "project")
    rng = random.Random(1)
    total = p.image_count()
    res: dict[str, list[float]] = {}
    cases = [("unlabelled", None), ("disputed", None), ("mine", "alice"), ("mine", "bob"),
             ("needs_second_pass", "bob"), ("done", None), ("all", None)]
    for flt, who in cases:
        count = p.image_count(flt, who)

        def nxt():
            p.neighbour(rng.randint(1, total), rng.choice((1, -1)), flt, who)

        def page():
            p.page(flt, who, offset=rng.randint(0, max(0, count - 50)), limit=50)

        def idx():
            p.index_of(rng.randint(1, total), flt, who)

        def keyset():
            p.page(flt, who, limit=50, after_id=rng.randint(1, total))

        key = flt if who is None else f"{flt}({who})"
        res[f"next {key}"] = list(repeat_ms(nxt, 200))
        res[f"page {key}"] = list(repeat_ms(page, 100))
        res[f"page-after {key}"] = list(repeat_ms(keyset, 100))
        res[f"index_of {key}"] = list(repeat_ms(idx, 50))
        res[f"count {key}"] = [count]
    res["status_counts"] = list(repeat_ms(p.status_counts, 10))
    res["head+image"] = list(repeat_ms(lambda: (p.image(rng.randint(1, total)), p.head(rng.randint(1, total), "alice")), 200))
    iid = p.page("mine", "alice", limit=1)[0].id
    state = {"base": p.head(iid, "alice").id}

    def edit():
        r = p.save(iid, "alice", fruits(rng.randint(0, 99)), state["base"])
        state["base"] = r.id

    res["save (fsync'd commit)"] = list(repeat_ms(edit, 50))
    res["find"] = list(repeat_ms(lambda: p.find("img_0500"), 20))
    p.close()
    return {"queries": res}


def step_status(out: Path, n: int) -> dict:
    exe = Path(sys.executable).parent / "dfpe"
    ts = []
    for _ in range(5):
        t = time.perf_counter()
        r = subprocess.run([str(exe), "status", str(out / "project")], capture_output=True, text=True)
        ts.append(time.perf_counter() - t)
        assert r.returncode == 0, r.stderr
    help_ts = []
    for _ in range(3):
        t = time.perf_counter()
        subprocess.run([str(exe), "--help"], capture_output=True, text=True)
        help_ts.append(time.perf_counter() - t)
    bare = []
    for _ in range(3):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", "pass"], capture_output=True)
        bare.append(time.perf_counter() - t)
    return {"status_s": sorted(ts), "help_s": min(help_ts), "python_s": min(bare), "output": r.stdout}


def step_export(out: Path, n: int) -> dict:
    from dfpe.store import Project

    dst = out / "yolo"
    if dst.exists():
        shutil.rmtree(dst)
    p = Project.open(out / "project")
    t = time.perf_counter()
    r = p.export("yolo", dst, which="consensus", progress=False, val_fraction=0.2)
    dt = time.perf_counter() - t
    p.close()
    return {"export_s": dt, "exported": r.exported, "fruits": r.fruits, "from_consensus": r.from_consensus,
            "skipped": len(r.skipped), "files_per_s": r.exported / dt}


def step_floor(out: Path, n: int) -> dict:
    """The export's bare file I/O: a label file and an image symlink per exported image."""
    dst = out / "floor"
    if dst.exists():
        shutil.rmtree(dst)
    (dst / "labels").mkdir(parents=True)
    (dst / "images").mkdir(parents=True)
    sources = sorted(p for p in (out / "project" / "images").rglob("*.jpg") if not p.name.startswith("."))
    line = "0 0.5 0.5 0.3 0.7 0.5 0.1 2 0.5 0.9 1 0 0 0 0 0 0\n" * 2
    t = time.perf_counter()
    count = 0
    for src in sources:
        (dst / "labels" / (src.stem + ".txt")).write_text(line)
        os.symlink(src, dst / "images" / src.name)
        count += 1
    dt = time.perf_counter() - t
    return {"floor_s": dt, "files": count, "files_per_s": count / dt}


STEPS = {"generate": step_generate, "open": step_open, "queries": step_queries, "status": step_status,
         "export": step_export, "floor": step_floor}


def _run_step(name: str, out: Path, n: int) -> dict:
    r = subprocess.run([sys.executable, "-m", "bench.store", "--step", name, "--out", str(out), "--images", str(n)],
                       capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        raise SystemExit(f"step {name} failed:\n{r.stderr}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _fmt_ms(v: list[float]) -> str:
    return f"{v[0]:.2f} / {v[1]:.2f} / {v[2]:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=100_000)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "store")
    ap.add_argument("--step", choices=sorted(STEPS))
    ap.add_argument("--no-report", action="store_true", help="Print, do not write BENCHMARKS.md.")
    ap.add_argument("--reuse", action="store_true", help="Reuse the project (and results) of an earlier run in --out.")
    ap.add_argument("--only", help="With --reuse: rerun only these steps (comma-separated), keep the other results.")
    args = ap.parse_args()
    if args.step:
        load = os.getloadavg()[0]
        res = STEPS[args.step](args.out, args.images)
        res["peak_rss_mb"] = _rss_mb()
        res["load"] = max(load, os.getloadavg()[0])
        print(json.dumps(res))
        return
    saved = args.out / "results.json"
    results = json.loads(saved.read_text()) if args.reuse and saved.is_file() else {}
    wanted = args.only.split(",") if args.only else list(STEPS)
    for name in ("generate", "open", "queries", "status", "export", "floor"):
        if name in results and (name not in wanted or (name == "generate" and args.reuse)):
            continue
        print(f"store bench: {name} …", file=sys.stderr, flush=True)
        results[name] = _run_step(name, args.out, args.images)
        saved.write_text(json.dumps(results))
    print(json.dumps(results, indent=1))
    if not args.no_report:
        from bench.report import update_section

        update_section("store", _markdown(results, args.images))
    shutil.rmtree(args.out / "floor", ignore_errors=True)
    shutil.rmtree(args.out / "yolo", ignore_errors=True)


def _markdown(r: dict, n: int) -> str:
    g, o, q, s, e, f = (r[k] for k in ("generate", "open", "queries", "status", "export", "floor"))
    qq = q["queries"]

    def verdict(ok: bool) -> str:
        return "met" if ok else "**missed**"

    def worst(prefix: str) -> tuple[float, float, float, str]:
        keys = [k for k in qq if k.startswith(prefix)]
        k = max(keys, key=lambda k: qq[k][1])
        return max(qq[x][0] for x in keys), qq[k][1], max(qq[x][2] for x in keys), k
    status_med = statistics.median(s["status_s"])
    lines = [
        "## Project store (`dfpe.store`)",
        "",
        f"Command: `python -m bench.store --images {n}`. Generated project: {g['images']:,} images, "
        f"{g['fruits']:,} fruits in heads (alice 90 %, bob a second pass on 10 %), 1,500 disputes "
        f"(500 resolved into consensus); database {g['db_mb']:.0f} MB. Image files are hard links of one "
        "tiny JPEG (see the module docstring). Each step runs in its own process; peak RSS is that process's.",
        "",
        "| step | measured | goal | peak RSS |",
        "| --- | --- | --- | --- |",
        f"| generate (register {g['images']:,} rows, {g['fruits']:,} fruits through `save`) | "
        f"{g['total_s']:.1f} s (register {g['register_s']:.1f} s, saves {g['save_s']:.1f} s) | — | {g['peak_rss_mb']:.0f} MB |",
        f"| open, in a fresh process: import `dfpe.store` + `Project.open` + count + first unlabelled + settings "
        f"(the first settings read imports pydantic) | {(o['open_s'] + o['import_s']) * 1000:.0f} ms "
        f"(import {o['import_s'] * 1000:.0f} ms) | ≤ 1 s: {verdict(o['open_s'] + o['import_s'] <= 1)} | {o['peak_rss_mb']:.0f} MB |",
        f"| `dfpe status` subprocess, median of 5 (bare `python -c pass`: {s.get('python_s', float('nan')):.2f} s, "
        f"`dfpe --help`: {s['help_s']:.2f} s) | "
        f"{status_med:.2f} s (max {max(s['status_s']):.2f} s) | ≤ 1 s: {verdict(status_med <= 1)} | — |",
        *(f"| {label}, worst over all filters: median / p95 / max | {m:.2f} / {p:.2f} / {x:.2f} ms (worst p95: {k}) | "
          f"≤ 20 ms: {verdict(p <= 20)} (p95) | {q['peak_rss_mb']:.0f} MB |"
          for label, (m, p, x, k) in (("next-image", worst("next ")), ("filtered page of 50 at a random offset", worst("page ")),
                                       ("filtered page of 50 after a random id (keyset)", worst("page-after")))),
        f"| export all to YOLO (consensus, else latest; links) | {e['exported']:,} images in {e['export_s']:.1f} s = "
        f"{e['files_per_s']:,.0f} images/s | vs floor {f['files_per_s']:,.0f} files/s: "
        f"{e['files_per_s'] / f['files_per_s']:.2f}× of the floor | {e['peak_rss_mb']:.0f} MB |",
        f"| plain-loop floor (write a label file + symlink per image) | {f['files']:,} in {f['floor_s']:.1f} s | — | {f['peak_rss_mb']:.0f} MB |",
        "",
        f"Machine load (1-min load average on {os.cpu_count()} cores, shared with other jobs) during the steps: "
        + ", ".join(f"{k} {r[k].get('load', float('nan')):.1f}" for k in ("generate", "open", "queries", "status", "export", "floor"))
        + ". Latency tails (p95/max) on a loaded machine are mostly scheduling, not SQLite.",
        "",
        "A page at an offset walks the filter's index up to the offset (about 0.1 µs a skipped row on an "
        "idle core): deep offsets into the 80,000-row filters are the slow rows below. `page(after_id=…)` "
        "(keyset) costs the same at any depth.",
        "",
        "Query latencies, ms (median / p95 / max; random start positions; `count` = rows in the filter):",
        "",
        "| query | ms |",
        "| --- | --- |",
    ]
    for k, v in qq.items():
        lines.append(f"| {k} | {int(v[0]):,} rows |" if k.startswith("count") else f"| {k} | {_fmt_ms(v)} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
