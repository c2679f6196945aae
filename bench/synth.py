"""Renderer throughput: images per second at 640×640 and 1920×1080, written files included.

``python -m bench.synth [--count N] [--renderers v1,v2]`` renders N images per size,
camera and renderer with ``dfpe synth``'s own writer (JPEG, LabelMe, truth, manifest) into
a temporary folder, one process, and writes the section "synth" of BENCHMARKS.md. Goals:
≥ 20 images/s at 640×640; renderer v2 within 2–3× of v1's CPU time per image (issue 14).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from bench.report import update_section
from dfpe.synth import render_sample
from dfpe.synth.dataset import write_dataset

GOAL_640 = 20.0


def measure(size: str, camera: str, count: int, root: Path, renderer: str = "v1") -> dict[str, float]:
    w, h = (int(x) for x in size.split("x"))
    render_sample(0, 0, (w, h), camera, renderer=renderer)  # warm caches (noise field, imports)
    t0 = time.perf_counter()
    c0 = time.process_time()
    manifest = write_dataset(root / f"{size}-{camera}-{renderer}", count, seed=1, size=(w, h), camera=camera, progress=False, renderer=renderer)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    fruits = manifest["labelled_fruits"] + manifest["ignored_fruits"] + manifest.get("unlabelled_fruits", 0)
    t1 = time.perf_counter()
    c1 = time.process_time()
    for i in range(count):
        render_sample(1, i, (w, h), camera, renderer=renderer)
    render_only = time.perf_counter() - t1
    render_cpu = time.process_time() - c1
    return {
        "renderer": renderer,
        "size": size,
        "camera": camera,
        "images": count,
        "fruits_per_image": fruits / count,
        "images_per_s": count / wall,
        "images_per_cpu_s": count / cpu,
        "render_only_per_s": count / render_only,
        "render_cpu_ms": 1000 * render_cpu / count,
    }


def label_write_ms(n: int = 50) -> float:
    """Median wall time of one ``write_labelme`` call (atomic, fsync'ed) for a typical render."""
    import statistics

    from dfpe.formats.labelme import write_labelme

    ann = render_sample(1, 1).annotation
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(n):
            t = time.perf_counter()
            write_labelme(Path(tmp) / f"{i}.json", ann, "../images/x.jpg")
            times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--count", type=int, default=200)
    ap.add_argument("--renderers", default="v1,v2", help="comma list of renderers to measure")
    args = ap.parse_args()
    renderers = [r.strip() for r in args.renderers.split(",") if r.strip()]
    rows = []
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        for size in ("640x640", "1920x1080"):
            for camera in ("ortho", "pinhole"):
                for renderer in renderers:  # interleaved, so both see the same load
                    n = args.count if size == "640x640" else max(10, args.count // 4)
                    rows.append(measure(size, camera, n, Path(tmp), renderer))
                    print(json.dumps(rows[-1]))
    lines = [
        f"`python -m bench.synth --count {args.count} --renderers {','.join(renderers)}` — `write_dataset` (render + JPEG q90 + "
        "LabelMe + truth), one process; 1920×1080 with a quarter of the images. Goal: ≥ 20 images/s at 640×640.",
        "",
        "| renderer | size | camera | images | fruits / image | images/s (wall, written) | images/s per CPU-second | render only, images/s | render only, CPU ms / image |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['renderer']} | {r['size']} | {r['camera']} | {r['images']} | {r['fruits_per_image']:.1f} | {r['images_per_s']:.1f} | "
            f"{r['images_per_cpu_s']:.1f} | {r['render_only_per_s']:.1f} | {r['render_cpu_ms']:.1f} |"
        )
    if {"v1", "v2"} <= set(renderers):
        by = {(r["renderer"], r["size"], r["camera"]): r["render_cpu_ms"] for r in rows}
        ratios = [by[("v2", s, c)] / by[("v1", s, c)] for (_, s, c) in by if _ == "v1"]
        lines += ["", f"Renderer v2 against v1, render-only CPU time per image: {min(ratios):.2f}–{max(ratios):.2f}× (goal ≤ 2–3×)."]
    worst = min(r["images_per_s"] for r in rows if r["size"] == "640x640")
    # the goal is stated for every renderer measured
    worst_cpu = min(r["images_per_cpu_s"] for r in rows if r["size"] == "640x640")
    load1 = os.getloadavg()[0]
    label_ms = label_write_ms()
    verdict = "met" if worst >= GOAL_640 else "MISSED"
    lines += [
        "",
        f"Goal (≥ {GOAL_640:g} images/s at 640×640, wall clock, files written): **{verdict}** here ({worst:.1f} images/s at worst) "
        f"with the 2 cores shared by other jobs (load average {load0:.1f} at the start, {load1:.1f} at the end). "
        f"Per CPU-second of this process it renders and writes {worst_cpu:.1f} images at worst (I/O waits excluded: each "
        f"label file is fsync'ed by `write_labelme`: median {label_ms:.1f} ms here); wall-clock rates swing with how "
        "busy the shared cores and disk are, so rerun on an idle machine to judge the goal. `dfpe synth --workers N` "
        "renders in parallel with byte-identical labels.",
    ]
    update_section("synth", "## synth — renderer throughput\n\n" + "\n".join(lines))


if __name__ == "__main__":
    main()
