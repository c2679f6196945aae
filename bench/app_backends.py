"""What a labeller feels of the store's backend: the app on a SQLite project and on a
PostgreSQL one, side by side in one run, in the same browser.

Run: python -m bench.app_backends [--reps 30] [--fruits 6] [--runs 1] [--dsn postgresql://…] [--no-report]

Two ``dfpe annotate`` apps in this process, one per backend, on the same 1920×1080 JPEGs with
``--fruits`` labelled fruits each; one headless chromium with a tab on each, the one not being
measured frozen (Chrome's page lifecycle: no frames, no timers). Each step presses
``D`` in one tab, then in the other (who goes first swaps every step), and times, as
``bench.app`` does, the key press to the first frame showing the next image; then saves an
edit of that image through the tab's session (the app's autosave). Reported: that latency,
the server's share of the image switch (store reads, decode, preview, overlay) and the
server's save (the store's revision write), each per backend, with PostgreSQL ÷ SQLite.
PostgreSQL: the server ``--dsn`` names, else a throwaway cluster on loopback (``tests/pg.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.app import _JS_NEXT, _fruits, _stats

BACKENDS = ("SQLite", "PostgreSQL")


def _make_project(root: Path, db: str | None, n_images: int, fruits: int) -> None:
    from dfpe.store import Project
    from tests.app_harness import write_jpeg

    for i in range(n_images):
        write_jpeg(root / "images" / f"frame_{i:03d}.jpg", 1920, 1080, 1000 + i)
    p = Project.init(root, [root / "images"], progress=False, db=db)
    try:
        if fruits:
            row = p.neighbour(None, 1)
            k = 0
            while row is not None:
                p.save(row.id, "bench", _fruits(row.width, row.height, fruits, k), base_revision_id=None)
                row, k = p.neighbour(row.id, 1), k + 1
    finally:
        p.close()


def _edit(s: Any) -> None:
    """An autosave of the image shown: its first fruit's box one pixel wider."""
    if not s.fruits:
        return
    f = s.fruits[0]
    s.commit([f.model_copy(update={"box": f.box.model_copy(update={"x2": f.box.x2 + 1.0})}), *s.fruits[1:]])


def bench(reps: int, fruits: int, dsn: str | None) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    from bench.postgres import postgres
    from tests.app_harness import AppUnderTest, launch_browser, wait_for
    from tests.test_app_browser import VIEWPORT

    tmp = Path(tempfile.mkdtemp(prefix="dfpe-bench-backends-"))
    n_images = reps + 3
    try:
        with postgres(dsn) as pg_dsn:
            roots = {"SQLite": tmp / "sqlite", "PostgreSQL": tmp / "pg"}
            _make_project(roots["SQLite"], None, n_images, fruits)
            _make_project(roots["PostgreSQL"], pg_dsn, n_images, fruits)
            apps = {name: AppUnderTest(root, user="bench") for name, root in roots.items()}
            try:
                with sync_playwright() as pw:
                    browser = launch_browser(pw)
                    try:
                        tabs = {}
                        for name, app in apps.items():
                            page = browser.new_page(viewport=VIEWPORT)
                            page.goto(app.url)
                            s = wait_for(lambda app=app: app.sessions()[0], what=f"the {name} session")
                            wait_for(lambda s=s: s.image is not None, what=f"the {name} first image")
                            page.wait_for_function("() => !!(window.__dfpe && window.__dfpe.photoHook)", timeout=20000)
                            s.worker.idle()
                            page.mouse.move(5, 5)
                            cdp = page.context.new_cdp_session(page)
                            cdp.send("Page.setWebLifecycleState", {"state": "frozen"})
                            tabs[name] = (page, s, cdp)
                        first: dict[str, list[float]] = {n: [] for n in BACKENDS}
                        for _, s, _ in tabs.values():
                            s.timings.clear()
                        for k in range(reps):
                            for name in (BACKENDS if k % 2 == 0 else BACKENDS[::-1]):
                                # one tab renders at a time: the other is frozen (no frames, no
                                # timers), so the two do not share the software renderer's cores
                                page, s, cdp = tabs[name]
                                cdp.send("Page.setWebLifecycleState", {"state": "active"})
                                time.sleep(0.7)
                                r = page.evaluate(_JS_NEXT, "d")
                                s.worker.idle()
                                if r is not None:
                                    first[name].append(r["first"])
                                s.run(lambda s=s: _edit(s))
                                s.worker.idle()
                                time.sleep(0.2)
                                cdp.send("Page.setWebLifecycleState", {"state": "frozen"})
                        server = {n: [1000 * t for t in tabs[n][1].timings.get("show", [])] for n in BACKENDS}
                        save = {n: [1000 * t for t in tabs[n][1].timings.get("save", [])] for n in BACKENDS}
                    finally:
                        browser.close()
            finally:
                for app in apps.values():
                    app.stop()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    samples = {"first_ms": first, "server_ms": server, "save_ms": save}
    return {**_summary(samples), "samples": samples, "reps": reps, "fruits": fruits, "load": os.getloadavg(),
            "dsn_given": dsn is not None}


KEYS = ("first_ms", "server_ms", "save_ms")


def _summary(samples: dict[str, dict[str, list[float]]]) -> dict[str, Any]:
    return {k: {n: _stats(v) for n, v in samples[k].items()} for k in KEYS}


def pooled(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The runs' samples together (the table), each run's own p95 ratios beside (the spread)."""
    samples = {k: {n: [x for r in runs for x in r["samples"][k][n]] for n in BACKENDS} for k in KEYS}
    per_run = {k: [r[k]["PostgreSQL"]["p95"] / r[k]["SQLite"]["p95"] for r in runs] for k in KEYS}
    return {**_summary(samples), "per_run_p95_ratio": per_run, "runs": len(runs), "reps": runs[0]["reps"],
            "fruits": runs[0]["fruits"], "load": os.getloadavg(), "dsn_given": runs[0]["dsn_given"]}


def _markdown(r: dict[str, Any], command: str) -> str:
    def cell(st: dict) -> str:
        return f"{st['median']:.1f} / {st['p95']:.1f}"

    def ratio(key: str) -> str:
        a, b = r[key]["SQLite"]["p95"], r[key]["PostgreSQL"]["p95"]
        return f"{b / a:.2f}×" if a > 0 else "—"

    rows = [("next image → first frame showing it (in the browser)", "first_ms"),
            ("  of which server: store reads, decode, preview, overlay", "server_ms"),
            ("save of an edit (the app's autosave: the store's revision write, server)", "save_ms")]
    n = r["first_ms"]["SQLite"]["n"]
    runs = r.get("runs", 1)
    lines = [
        "## app on SQLite and on PostgreSQL: what a labeller feels",
        "",
        f"Command: `{command}`. Two apps in one process, one per backend, on the same {r['reps'] + 3} "
        f"1920×1080 JPEGs with {r['fruits']} labelled fruits each; one headless chromium (SwiftShader) with a tab on "
        "each, frozen (Chrome's page lifecycle) while the other is measured; every step presses `D` in one tab then "
        "in the other (the order swaps each step) and saves an edit of the image reached. PostgreSQL: a throwaway cluster on loopback (fsync on, default settings)"
        + (" (the server given with --dsn)" if r["dsn_given"] else "") + f". Median / p95 ms over {n} steps per backend" + (f" ({runs} runs of {r['reps']}, one after the other)" if runs > 1 else "") + ".",
        "",
        "| | SQLite | PostgreSQL | PostgreSQL ÷ SQLite (p95) | goal |",
        "| --- | ---: | ---: | ---: | --- |",
    ]
    for label, key in rows:
        a, b = r[key]["SQLite"], r[key]["PostgreSQL"]
        goal = f"≤ 2× SQLite: {'met' if b['p95'] <= 2 * a['p95'] else '**not met**'}"
        lines.append(f"| {label} | {cell(a)} | {cell(b)} | {ratio(key)} | {goal} |")
    load = ", ".join(f"{x:.1f}" for x in r["load"])
    if runs > 1:
        lines += ["", "Each run's own PostgreSQL ÷ SQLite at p95: " + "; ".join(
            f"{label.strip()}: " + ", ".join(f"{x:.2f}×" for x in r["per_run_p95_ratio"][key]) for label, key in rows) + "."]
    lines += ["", "The store's own calls, measured alone, are slower on PostgreSQL by far more than 2× (section "
              "\"Store at scale\": one loopback round trip is already more than SQLite's in-process p95); here they "
              "sit inside what the labeller waits for. The server's share of an image switch is the app's store reads: "
              "the walk's neighbour, position and count and the image after (for the prefetch), each a round trip on "
              "PostgreSQL, then one snapshot of the image (`Project.image_snapshot`: every head, who labelled first, "
              "the proposals, the notes; six statements pipelined, two round trips with its `BEGIN` and `COMMIT`) "
              "that the session and every panel share. The autosave is one round trip (the writes queued behind the "
              "server's own check of the head and the image's size; fsync on in both stores). The 150 ms goal of the next image is `bench.app`'s (one tab, its own protocol); two apps "
              "and two tabs on the same two cores make every figure here higher. Load average (1, 5, 15 min) at the "
              "end: " + load + "."]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--fruits", type=int, default=6)
    ap.add_argument("--dsn", default=None, help="a PostgreSQL server to use (default: a throwaway cluster)")
    ap.add_argument("--runs", type=int, default=1, help="whole runs one after the other, pooled, each one's ratios shown")
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()
    runs = [bench(args.reps, args.fruits, args.dsn) for _ in range(args.runs)]
    r = pooled(runs) if len(runs) > 1 else runs[0]
    print(json.dumps({k: v for k, v in r.items() if k != "samples"}, indent=1))
    if not args.no_report:
        from bench.report import update_section

        cmd = "python -m bench.app_backends" + (f" --reps {args.reps}" if args.reps != 30 else "") \
            + (f" --fruits {args.fruits}" if args.fruits != 6 else "") + (f" --runs {args.runs}" if args.runs != 1 else "")
        update_section("app_backends", _markdown(r, cmd))


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()
