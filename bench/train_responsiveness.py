"""Does the app stay responsive while it trains? Next-image latency in headless chromium with
and without a "Train on this project" job running on the same machine, in one run.

    python -m bench.train_responsiveness [--reps 24] [--no-report]

The sample project, the real app and Debian's chromium (bench.app's probe: the page presses
``D`` and watches the canvas until it shows the new image; the server's own share beside
it). Blocks of steps through the same images alternate: idle, training, idle, training; the
training job is the app's own (a niced ``dfpe train PROJECT --register`` process on one
thread). Writes the section "train_responsiveness" of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from bench.app import _JS_NEXT, _stats
from bench.report import update_section


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=24, help="image steps per block")
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()

    from bench.browsed import browsed_app
    from tests.app_harness import make_project, wait_for

    tmp = Path(tempfile.mkdtemp(prefix="dfpe-bench-train-"))
    results: dict[str, dict[str, list[float]]] = {"idle": {"browser": [], "server": []}, "training": {"browser": [], "server": []}}
    loads: dict[str, list[float]] = {"idle": [], "training": []}
    try:
        with browsed_app(make_project(tmp / "proj")) as (app, browser, page, s):
            job = app.app.training
            # the identity is the token mode's user (the OS user): no name to set
            first = s.image
            page.mouse.move(5, 5)
            for block, mode in enumerate(("idle", "training", "idle", "training")):
                if mode == "training":
                    job.start(f"bench{block}", "default", 30.0)
                    wait_for(lambda: job.state.last.get("stage") == "detector", timeout=300, what="training steps")
                s.run(lambda: s.show(first))
                s.worker.idle()
                time.sleep(1.0)
                s.timings.clear()
                for _ in range(args.reps):
                    r = page.evaluate(_JS_NEXT, "d")
                    s.worker.idle()
                    if r is not None:  # the first frame showing the new image (bench.app's goal row)
                        results[mode]["browser"].append(r["first"])
                results[mode]["server"] += [1000 * t for t in s.timings.get("show", [])]
                loads[mode].append(os.getloadavg()[0])
                if mode == "training":
                    assert job.state.status == "running", f"the training job stopped: {job.state.error}"
                    job.cancel()
                    wait_for(lambda: job.state.status == "cancelled" and job._proc.poll() is not None, timeout=60,
                             what="training cancelled")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    st = {m: {k: _stats(v) for k, v in r.items()} for m, r in results.items()}
    ratio = st["training"]["browser"]["p95"] / st["idle"]["browser"]["p95"]
    text = "\n".join([
        "## train_responsiveness",
        "",
        "Next image in headless chromium (SwiftShader) on the sample project, with and without the app's own training "
        f"job running (a niced `dfpe train PROJECT --register` process, one thread), blocks of {args.reps} steps "
        "alternating idle / training / idle / training in one run.",
        "",
        "| | next image, browser p95 | median | server share p95 | load average |",
        "| --- | --- | --- | --- | --- |",
        *[f"| {m} | {st[m]['browser']['p95']:.0f} ms | {st[m]['browser']['median']:.0f} ms | {st[m]['server']['p95']:.1f} ms | "
          f"{sum(loads[m]) / len(loads[m]):.1f} |" for m in ("idle", "training")],
        "",
        f"Training makes the browser's p95 {ratio:.2f}× the idle one.",
        "",
        f"Command: `python -m bench.train_responsiveness --reps {args.reps}`",
    ])
    print(text)
    if not args.no_report:
        update_section("train_responsiveness", text)


if __name__ == "__main__":
    main()
