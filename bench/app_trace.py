"""Where headless chromium spends a "next image" (``D``) of ``dfpe annotate``: a Chrome trace.

Run: python -m bench.app_trace [--steps 10] [--no-report]

bench/app.py times next image → new image rendered; this runs the same step (its page-side
probe, 1920×1080 JPEGs) under Chrome's tracing and splits each step's window (from the key
press to the frame the canvas keeps) by thread: the GPU thread's WebGL work (SwiftShader
drawing frames and uploading the texture), the JPEG decode, the compositor's draw, and the
harness's own canvas read-back. The figures are with tracing on, so slower than bench/app.py's;
the shares are what to read.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

OUT = ROOT / "bench" / "out" / "app"
CATEGORIES = ["devtools.timeline", "disabled-by-default-devtools.timeline", "blink.user_timing", "gpu", "cc", "viz",
              "toplevel", "v8"]


def run_trace(steps: int, path: Path) -> list[float]:
    """``steps`` next-image presses under tracing (trace written to ``path``); their times (ms)."""
    from bench.app import _JS_NEXT
    from bench.browsed import browsed_app
    from tests.app_harness import write_jpeg

    tmp = Path(tempfile.mkdtemp(prefix="dfpe-bench-trace-"))
    try:
        for i in range(steps + 4):
            write_jpeg(tmp / "proj" / "images" / f"frame_{i:03d}.jpg", 1920, 1080, 1000 + i)
        with browsed_app(tmp / "proj", user="bench") as (app, browser, page, s):
            time.sleep(1.0)
            page.mouse.move(5, 5)
            for _ in range(2):  # warm: the first switches compile shaders
                page.evaluate(_JS_NEXT, "d")
                s.worker.idle()
            browser.start_tracing(page=page, path=str(path), categories=CATEGORIES)
            times = []
            for k in range(steps):
                page.evaluate(f"() => performance.mark('dfpe-step-{k}')")
                r = page.evaluate(_JS_NEXT, "d")
                times.append(r["settled"] if r is not None else -1.0)  # the window: key press → the kept frame
                s.worker.idle()
            browser.stop_tracing()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return times


def split(trace: Path, times: list[float]) -> dict[str, Any]:
    """Each step's window, by thread and kind of work (ms per step, medians over the steps)."""
    doc = json.loads(trace.read_text())
    events = doc["traceEvents"] if isinstance(doc, dict) else doc
    threads = {(e["pid"], e["tid"]): e["args"]["name"] for e in events if e.get("name") == "thread_name"}
    marks = {e["name"]: e["ts"] for e in events if str(e.get("name", "")).startswith("dfpe-step-")}
    spans = [e for e in events if e.get("ph") == "X" and "dur" in e]

    def of(thread: str, name: str) -> list[dict]:
        return [e for e in spans if threads.get((e["pid"], e["tid"])) == thread and e["name"] == name]

    kinds = {"gpu_webgl": of("CrGpuMain", "CommandBuffer::Flush"),
             "jpeg_decode": of("CrRendererMain", "Decode Image"),
             "compositor_draw": of("VizCompositorThread", "Display::DrawAndSwap"),
             "harness_readback": of("CrRendererMain", "GLES2::ReadPixels")}
    rows: dict[str, list[float]] = {k: [] for k in kinds}
    frames, longest, windows = [], [], []
    for k, ms in enumerate(times):
        t0 = marks.get(f"dfpe-step-{k}")
        if t0 is None or ms < 0:
            continue
        t1 = t0 + ms * 1000
        windows.append((t0, t1))
        for kind, evs in kinds.items():
            rows[kind].append(sum(min(e["ts"] + e["dur"], t1) - max(e["ts"], t0)
                                  for e in evs if e["ts"] < t1 and e["ts"] + e["dur"] > t0) / 1000)
        inside = [e["dur"] / 1000 for e in kinds["gpu_webgl"] if t0 <= e["ts"] < t1 and e["dur"] > 5000]
        frames.append(len(inside))
        longest.append(max(inside, default=0.0))
    idle = [e["dur"] / 1000 for e in kinds["gpu_webgl"] if e["dur"] > 5000
            and not any(a <= e["ts"] < b for a, b in windows)]
    med = statistics.median
    return {"steps": len(windows), "next_ms": med([t for t in times if t >= 0]),
            **{k: med(v) for k, v in rows.items() if v},
            "webgl_frames": med(frames), "longest_frame_ms": med(longest),
            "idle_frame_ms": med(idle) if idle else float("nan"), "load": os.getloadavg()}


def _markdown(r: dict[str, Any], steps: int) -> str:
    share = 100 * r["gpu_webgl"] / r["next_ms"]
    return "\n".join([
        "## app trace: where the browser spends a next image",
        "",
        f"Reproduce: `python -m bench.app_trace --steps {steps}` (Chrome tracing of headless chromium, SwiftShader; "
        "bench/app.py's probe, 1920×1080 JPEGs). Medians over the steps, ms within each step's window "
        "(key press → the frame the canvas keeps); tracing slows everything, read the shares.",
        "",
        "| | ms per step |",
        "| --- | ---: |",
        f"| next image (under tracing) | {r['next_ms']:.0f} |",
        f"| GPU thread: WebGL command buffers (SwiftShader draws frames, uploads the texture) | "
        f"{r['gpu_webgl']:.0f} ({share:.0f} %) |",
        f"|   WebGL frames in the window; the longest one | {r['webgl_frames']:.1f}; {r['longest_frame_ms']:.0f} |",
        f"|   a frame outside the steps (nothing changed) | {r['idle_frame_ms']:.0f} |",
        f"| renderer: JPEG decode | {r.get('jpeg_decode', float('nan')):.0f} |",
        f"| compositor: draw and swap | {r.get('compositor_draw', float('nan')):.0f} |",
        f"| harness: the probe's canvas read-back (waits for the GPU) | {r.get('harness_readback', float('nan')):.0f} |",
        "",
        f"Load average {r['load'][0]:.1f} on {os.cpu_count()} cores. The server's share is bench/app.py's row.",
    ]) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / "next_image_trace.json"
    times = run_trace(args.steps, path)
    r = split(path, times)
    print(json.dumps({"times_ms": times, **r}, indent=1))
    if not args.no_report:
        from bench.report import update_section

        update_section("app_trace", _markdown(r, args.steps))


if __name__ == "__main__":
    main()
