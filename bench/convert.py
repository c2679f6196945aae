"""Benchmark: 8,476 LabelMe files (the paper's dataset size) → a YOLO dataset.

Side by side in one run, on the same generated folder, interleaved and repeated:

* the I/O floor: a loop that only ``json.load``s every file;
* ``dfpe.formats.convert.convert(..., to="yolo")``: the whole pipeline (read + checks +
  keypoint assignment + models + labels + validator + image links + data.yaml + rename),
  once with the default image-header check and once trusting imageWidth/imageHeight.

The folder: ``labels/*.json`` (LabelMe 5.2.1, imageData null, 4 fruits each, one overlapping
pair per image so the assignment solver runs) and ``images/*.jpg``, 8,476 distinct files
that are copies of one 320×240 JPEG (every header read is a real open of its own file). An
``--embed`` variant stores the image as base64 imageData too (LabelMe's default), which
makes the floor heavier and the ratio kinder; the lean variant is the demanding one.

Peak memory is measured in separate passes under ``tracemalloc`` (Python allocations), so
that the tracing cost stays out of the timings.

Head to head (``--labelme2yolo BIN``, the default when the executable is found): the
installed commands as a user runs them, on one folder with each JSON beside its JPEG
(LabelMe's layout, the one labelme2yolo 0.4.0 reads): ``dfpe convert SRC OUT --to yolo``
against ``labelme2yolo --json_dir SRC --output_dir OUT`` (boxes only, images copied),
alternated, best of N, wall and CPU (user + system of the child) each.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np

N_PAPER = 8476


def _fruit_shapes(rng: np.random.Generator, w: int, h: int) -> list[dict]:
    shapes = []
    centres = [(0.3 * w, 0.3 * h), (0.36 * w, 0.34 * h), (0.7 * w, 0.7 * h), (0.75 * w, 0.25 * h)]
    for i, (cx, cy) in enumerate(centres):
        hw, hh = rng.uniform(0.08, 0.12) * w, rng.uniform(0.08, 0.12) * h
        t, a = rng.uniform(0.3, 0.9), rng.uniform(0, 2 * np.pi)
        dx, dy = t * hw * np.cos(a), t * hh * np.sin(a)
        shapes.append({"label": "dragon_fruit", "points": [[cx - hw, cy - hh], [cx + hw, cy + hh]], "group_id": i % 2,
                       "description": "", "shape_type": "rectangle", "flags": {}, "mask": None})
        for name, sx, sy, gid in (("stem", cx + dx, cy + dy, int(rng.random() < 0.3)), ("navel", cx - dx, cy - dy, 0)):
            shapes.append({"label": name, "points": [[sx, sy]], "group_id": gid, "description": "",
                           "shape_type": "point", "flags": {}, "mask": None})
    rng.shuffle(shapes)
    return shapes


def generate(root: Path, n: int, embed: bool, beside: bool = False) -> tuple[int, int]:
    """Write the folder; returns (total JSON bytes, image bytes each). ``beside``: each JSON
    next to its JPEG in one folder (LabelMe's own layout, the one labelme2yolo reads)."""
    import cv2

    w, h = 320, 240
    rng = np.random.default_rng(0)
    img = np.full((h, w, 3), 90, np.uint8)
    img[::8] = 30
    ok, enc = cv2.imencode(".jpg", img)
    assert ok
    jpeg = enc.tobytes()
    data = base64.b64encode(jpeg).decode() if embed else None
    labels, images = (root, root) if beside else (root / "labels", root / "images")
    labels.mkdir(parents=True, exist_ok=True)
    images.mkdir(exist_ok=True)
    rel = "" if beside else "../images/"
    total = 0
    for i in range(n):
        (images / f"img_{i:05d}.jpg").write_bytes(jpeg)
        doc = {"version": "5.2.1", "flags": {}, "shapes": _fruit_shapes(rng, w, h),
               "imagePath": f"{rel}img_{i:05d}.jpg", "imageData": data, "imageHeight": h, "imageWidth": w}
        text = json.dumps(doc, indent=2)
        (labels / f"img_{i:05d}.json").write_text(text)
        total += len(text)
    return total, len(jpeg)


def floor(root: Path) -> int:
    n = 0
    for p in sorted((root / "labels").glob("*.json")):
        with open(p, "rb") as fh:
            json.load(fh)
        n += 1
    return n


def write_floor(root: Path, out: Path) -> int:
    """The least any converter to this layout must do: read each JSON, write one label file
    and one image link (no checks, no maths)."""
    out.mkdir(parents=True)
    n = 0
    for p in sorted((root / "labels").glob("*.json")):
        with open(p, "rb") as fh:
            doc = json.load(fh)
        with open(out / (p.stem + ".txt"), "w") as fh:
            fh.write(f"0 0.5 0.5 0.1 0.1 {len(doc['shapes'])}\n")
        os.symlink(root / "images" / (p.stem + ".jpg"), out / (p.stem + ".jpg"))
        n += 1
    return n


def run_convert(root: Path, out: Path, check_image: bool) -> int:
    from dfpe.formats import convert as conv

    summary = conv.ConvertSummary()
    sources = conv.iter_labelme(root, summary, check_image=check_image)
    from dfpe.formats.yolo import export_yolo_dataset

    items = ((s.annotation, s.image_path, s.image_bytes) for s in sources)
    res = export_yolo_dataset(items, out, val_fraction=0.2, progress=False)
    if summary.skipped or res.skipped:
        raise SystemExit(f"benchmark data was skipped: {(summary.skipped + res.skipped)[:3]}")
    return res.exported


def timed(fn: Callable[[], int]) -> tuple[float, int]:
    t = time.perf_counter()
    n = fn()
    return time.perf_counter() - t, n


def peak_mib(fn: Callable[[], int]) -> float:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def bench(n: int, repeats: int, embed: bool, tmp: Path) -> dict[str, object]:
    root = tmp / ("embedded" if embed else "lean")
    t0 = time.perf_counter()
    json_bytes, img_bytes = generate(root, n, embed)
    gen_s = time.perf_counter() - t0
    out = tmp / "out"
    runs: dict[str, list[float]] = {"floor": [], "write_floor": [], "convert": [], "convert_trusted": []}
    def fresh(check: bool) -> Callable[[], int]:
        return lambda: run_convert(root, out, check)

    jobs = {"floor": lambda: floor(root), "write_floor": lambda: write_floor(root, out), "convert": fresh(True),
            "convert_trusted": fresh(False)}
    timed(jobs["floor"])  # warm the page cache and imports
    timed(jobs["convert"])
    for _ in range(repeats):
        for name, fn in jobs.items():
            shutil.rmtree(out, ignore_errors=True)  # each timed export starts from nothing
            dt, count = timed(fn)
            assert count == n, (name, count)
            runs[name].append(dt)
    mem = {}
    for name, fn in jobs.items():
        shutil.rmtree(out, ignore_errors=True)
        mem[name] = peak_mib(fn)
    med = {k: statistics.median(v) for k, v in runs.items()}
    shutil.rmtree(root)
    shutil.rmtree(out, ignore_errors=True)
    return {"embed": embed, "n": n, "json_mib": json_bytes / 2**20, "img_bytes": img_bytes, "gen_s": gen_s,
            "median_s": med, "runs": runs, "peak_mib": mem}


def _child(cmd: list[str]) -> tuple[float, float, subprocess.CompletedProcess[str]]:
    """(wall s, CPU s of the child: user + system, the finished process)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise SystemExit(f"{cmd[:3]} failed ({done.returncode}): {done.stderr[-2000:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), done


def head_to_head(n: int, repeats: int, l2y: str, tmp: Path, serial: bool) -> dict[str, object]:
    """dfpe convert and labelme2yolo on the same JSON-beside-JPEG folder, alternated."""
    src = tmp / "beside"
    generate(src, n, embed=False, beside=True)
    out = tmp / "h2h-out"
    dfpe = [sys.executable, "-m", "dfpe.cli", "convert", str(src), str(out), "--to", "yolo", "-q"]
    cmds = {"dfpe": dfpe, **({"dfpe_serial": [*dfpe, "--workers", "1"]} if serial else {}),
            "labelme2yolo": [l2y, "--json_dir", str(src), "--output_dir", str(out)]}
    runs: dict[str, list[tuple[float, float]]] = {k: [] for k in cmds}
    stderr_lines = warnings = 0
    for r in range(repeats):
        order = list(cmds) if r % 2 == 0 else list(cmds)[::-1]  # alternate who goes first
        for name in order:
            shutil.rmtree(out, ignore_errors=True)
            wall, cpu, done = _child(cmds[name])
            runs[name].append((wall, cpu))
            if name == "dfpe":
                labels = sum(1 for _ in (out / "labels").rglob("*.txt"))
                assert labels == n, labels
                stderr_lines = len(done.stderr.splitlines())
                warnings = int(next(ln.split()[0] for ln in done.stdout.splitlines() if ln.endswith("warning(s)")))
    # Start-up: the same commands on a folder of one file (interpreter, imports, pool-free run).
    one = tmp / "one"
    one.mkdir()
    for f in ("img_00000.json", "img_00000.jpg"):
        shutil.copyfile(src / f, one / f)
    startup: dict[str, list[tuple[float, float]]] = {"dfpe": [], "labelme2yolo": []}
    for r in range(2 * repeats):
        for name in (["dfpe", "labelme2yolo"] if r % 2 == 0 else ["labelme2yolo", "dfpe"]):
            shutil.rmtree(out, ignore_errors=True)
            cmd = [*dfpe[:4], str(one), *dfpe[5:]] if name == "dfpe" else [l2y, "--json_dir", str(one), "--output_dir",
                                                                              str(out)]
            wall, cpu, _ = _child(cmd)
            startup[name].append((wall, cpu))
    shutil.rmtree(out, ignore_errors=True)
    shutil.rmtree(one)
    shutil.rmtree(src)
    best = {k: (min(w for w, _ in v), min(c for _, c in v)) for k, v in runs.items()}
    return {"n": n, "repeats": repeats, "runs": runs, "best": best, "stderr_lines": stderr_lines,
            "startup": {k: (min(w for w, _ in v), min(c for _, c in v)) for k, v in startup.items()},
            "load": " / ".join(f"{x:.1f}" for x in os.getloadavg()) + " (1, 5, 15 min)",
            "warnings": warnings, "workers": len(os.sched_getaffinity(0))}


def h2h_table(h: dict[str, object]) -> str:
    best: dict[str, tuple[float, float]] = h["best"]  # type: ignore[assignment]
    ref_w, ref_c = best["labelme2yolo"]
    desc = {"dfpe": f"`dfpe convert --to yolo` (all checks, {h['workers']} reader processes)",
            "dfpe_serial": "`dfpe convert --to yolo --workers 1`",
            "labelme2yolo": "`labelme2yolo` 0.4.0 (boxes only, no checks)"}
    lines = ["| files | converter | best wall s | × labelme2yolo | best CPU s | × labelme2yolo | all wall s |",
             "| ---: | --- | ---: | ---: | ---: | ---: | --- |"]
    runs: dict[str, list[tuple[float, float]]] = h["runs"]  # type: ignore[assignment]
    for k, (w, c) in best.items():
        lines.append(f"| {int(h['n']):,} | {desc[k]} | {w:.2f} | {w / ref_w:.1f} | {c:.2f} | {c / ref_c:.1f} | "
                     f"{', '.join(f'{x:.1f}' for x, _ in runs[k])} |")
    return "\n".join(lines)


def table(results: list[dict[str, object]]) -> str:
    lines = ["| files | imageData | pipeline | median s | files/s | × floor | × write floor | peak traced MiB |",
             "| ---: | --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in results:
        med: dict[str, float] = r["median_s"]  # type: ignore[assignment]
        mem: dict[str, float] = r["peak_mib"]  # type: ignore[assignment]
        n = int(r["n"])  # type: ignore[arg-type]
        label = f"embedded ({int(r['img_bytes']) / 1024:.0f} KiB JPEG)" if r["embed"] else "null"
        for name, desc in (("floor", "`json.load` only (I/O floor)"),
                           ("write_floor", "`json.load` + write a label + link the image, no checks"),
                           ("convert", "`convert --to yolo` (image headers checked, default)"),
                           ("convert_trusted", "`convert --to yolo` trusting imageWidth/Height")):
            ratio = med[name] / med["floor"]
            ratio_w = med[name] / med["write_floor"]
            lines.append(f"| {n:,} | {label} | {desc} | {med[name]:.2f} | {n / med[name]:,.0f} | "
                         f"{ratio:.2f} | {ratio_w:.2f} | {mem[name]:.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=N_PAPER)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variants", default="lean", help="lean, embedded or both (comma-separated)")
    ap.add_argument("--no-write", action="store_true", help="print only; leave BENCHMARKS.md alone")
    ap.add_argument("--labelme2yolo", default=shutil.which("labelme2yolo"),
                    help="labelme2yolo 0.4.0 executable for the head-to-head (default: the one on PATH)")
    ap.add_argument("--h2h-repeats", type=int, default=2, help="head-to-head: best of this many alternated runs")
    ap.add_argument("--serial", action="store_true", help="head-to-head: also time --workers 1")
    ap.add_argument("--no-floors", action="store_true", help="only the head-to-head (skip the floor table)")
    args = ap.parse_args(argv)
    results = []
    h2h: dict[str, object] | None = None
    with tempfile.TemporaryDirectory(prefix="dfpe-bench-convert-") as d:
        if args.labelme2yolo:
            h2h = head_to_head(args.n, args.h2h_repeats, args.labelme2yolo, Path(d), args.serial)
            print(json.dumps(h2h, default=str), file=sys.stderr)
        for v in ([] if args.no_floors else args.variants.split(",")):
            results.append(bench(args.n, args.repeats, v.strip() == "embedded", Path(d)))
            print(json.dumps({k: v for k, v in results[-1].items() if k != "runs"}, default=str), file=sys.stderr)
    md = markdown(results, h2h, args)
    print(md)
    if not args.no_write:
        from bench.report import update_section

        update_section("convert", md)


def markdown(results: list[dict[str, object]], h2h: dict[str, object] | None, args: argparse.Namespace) -> str:
    cmd = "python -m bench.convert" + ("" if args.n == N_PAPER else f" --n {args.n}") + \
        ("" if args.repeats == 3 else f" --repeats {args.repeats}") + \
        ("" if args.variants == "lean" else f" --variants {args.variants}") + \
        (f" --labelme2yolo {args.labelme2yolo}" if args.labelme2yolo else "") + \
        ("" if args.h2h_repeats == 2 else f" --h2h-repeats {args.h2h_repeats}") + \
        (" --serial" if args.serial else "") + (" --no-floors" if args.no_floors else "")
    md = f"""## convert — LabelMe folder → YOLO dataset

Command: `{cmd}`
"""
    if h2h is not None:
        best: dict[str, tuple[float, float]] = h2h["best"]  # type: ignore[assignment]
        ratio_w = best["dfpe"][0] / best["labelme2yolo"][0]
        ratio_c = best["dfpe"][1] / best["labelme2yolo"][1]
        verdict = ("met" if ratio_w <= 1.0 else f"**not met**: {ratio_w:.1f}× labelme2yolo's wall time "
                   f"({ratio_c:.1f}× its CPU time)")
        md += f"""
### Head to head with labelme2yolo 0.4.0

{h2h_table(h2h)}

Goal (issue 16): at or below labelme2yolo's time while doing all that `dfpe convert` does —
{verdict}. Both are the installed commands as a user runs them (interpreter start and
imports included), on one folder of {int(h2h['n']):,} LabelMe 5.2.1 files with each JSON beside its
JPEG (bench/convert.py's generator: 4 fruits each, overlapping pairs, shapes shuffled),
alternated (who goes first swaps each round), best of {h2h['repeats']}; CPU = user + system
time of the child, the fairer figure on this shared machine, where wall time also counts
waiting for a core. labelme2yolo (Rust, threads) writes boxes only, copies the images and
checks nothing; `dfpe convert` validates every file (hostile-input bounds, imagePath
containment, each image header opened for its size after EXIF orientation, the keypoint
rule and assignment, the label validator's rules: proved on the numbers as they are written, the text read back where the proof does not hold), writes 17-number pose labels and image links, and
moves the dataset into place only when every file passed. Its warnings: {int(h2h['warnings']):,}
on this folder, printed as {int(h2h['stderr_lines'])} line(s) on stderr (one per kind, `--verbose` lists
them all). Load average during the run: {h2h['load']}.
"""
        su: dict[str, tuple[float, float]] = h2h["startup"]  # type: ignore[assignment]
        md += f"""
Start-up, the same commands on a folder of one file (best of {2 * int(h2h['repeats'])}, alternated): `dfpe convert`
{su['dfpe'][0]:.2f} s wall / {su['dfpe'][1]:.2f} s CPU (interpreter start, imports, the
command line), labelme2yolo {su['labelme2yolo'][0]:.3f} s / {su['labelme2yolo'][1]:.3f} s.
"""
        if "dfpe_serial" in best:
            (pw, pc), (sw, sc) = best["dfpe"], best["dfpe_serial"]
            md += f"""
{h2h['workers']} reader processes against one: {sw / pw:.2f}× the speed in wall time for {pc / sc:.2f}× the
CPU (fork, pickling the prepared labels, the writer's share). The pool can only use cores
that are idle; where other jobs keep them busy it gains little.
"""
    if results:
        md += floors_md(results, args)
    return md


def floors_md(results: list[dict[str, object]], args: argparse.Namespace) -> str:
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    lean = next((r for r in results if not r["embed"]), results[0])
    med: dict[str, float] = lean["median_s"]  # type: ignore[assignment]
    ratio = med["convert"] / med["floor"]
    ratio_t = med["convert_trusted"] / med["floor"]
    write_ratio = med["write_floor"] / med["floor"]
    verdict = "met" if ratio <= 2.0 else f"**missed**: {ratio:.1f}× the floor"
    per_file_us = {k: 1e6 * v / int(lean["n"]) for k, v in med.items()}  # type: ignore[call-overload]
    mem: dict[str, float] = lean["peak_mib"]  # type: ignore[assignment]
    limit = ("Creating the two files per image that the Ultralytics layout needs already costs more than the "
             "goal allows here, so no converter writing this layout can meet it on this filesystem."
             if write_ratio > 2.0 else
             "The two file creations per image that the layout needs take most of the goal's allowance.")
    return f"""
### Against the I/O floor (in-process, one reader)

{table(results)}

Goal: conversion within 2× of the `json.load` floor — {verdict} ({ratio_t:.1f}× when
imageWidth/imageHeight are trusted instead of opening every image header). Per file:
floor {per_file_us['floor']:.0f} µs, the bare minimum of this layout (read the JSON, create
one label file and one image link, no checks) {per_file_us['write_floor']:.0f} µs
= {write_ratio:.1f}× the floor on its own, the full pipeline {per_file_us['convert']:.0f} µs. {limit}
The gap is Python per file: the hostile-input checks, the keypoint assignment (one
overlapping pair per image), the pydantic models, label formatting and the validator every
label passes before it is written; profiled, no single part dominates.

Median of {args.repeats} interleaved runs each; each timed conversion starts from an empty
destination and builds a complete dataset (labels validated, images symlinked, data.yaml,
folder renamed into place). Folder: {lean['n']:,} LabelMe 5.2.1 files, imageData null, 4 fruits
each (one overlapping pair, shapes shuffled, so the assignment solver runs), each referencing
its own image file (copies of one 320×240 JPEG). Peak memory: Python allocations under
tracemalloc in separate passes ({mem['convert']:.1f} MiB for the conversion against
{mem['floor']:.1f} MiB for the floor): files are streamed one at a time; what grows is the
summary (here 4 ambiguity warnings per file, one output name per image). Process max RSS
{rss:.0f} MiB including the numpy/scipy/pydantic imports. The machine is shared (2 cores, other
jobs running), so absolute times are noisy; compare the ratios of interleaved runs.
"""


if __name__ == "__main__":
    main()
