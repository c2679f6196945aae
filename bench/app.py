"""The annotation app in the browser harness: image switch latency, drag feedback, memory.

Run: python -m bench.app [--reps 30] [--images 100000] [--no-report]

1. **next image → rendered** (1920×1080 JPEGs, goal p95 ≤ 150 ms): in headless chromium
   (SwiftShader, no GPU), the page itself presses ``D`` and watches the WebGL canvas
   (sampled through a 32×18 2D copy each animation frame); the time is from the key press
   to the first frame that shows the new image (the frame whose sample the canvas then
   keeps). The server's own share (decode, JPEG encode, store reads, overlay) is reported
   beside it. Steps alternate between three page-side paths (app/client_js.py), side by side
   in one run: the app's (D no longer also drives viser's keyboard camera, the photo decoded
   as its bytes arrive, an opaque texture without mipmaps), the cheaper texture alone, and
   viser's own (the path before).
2. **keypoint drag → overlay sent** (goal p95 ≤ 30 ms): real mouse drags of a stem in the
   browser; server time from the drag event's arrival on the client's worker to the updated
   overlay (handles, box, pose ellipse, axis, spheroid, label) queued to the websocket.
3. **server memory with a 100,000-image project open** (goal ≤ 400 MB): the app runs as
   its own process on the project ``bench.store`` generates (its generator, reused), a
   browser connects and steps through images and filters; peak RSS (VmHWM) of the server.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out" / "app"
#: window.__dfpe.setPhotoTextures modes, alternated step by step: the app's path, the cheaper
#: texture alone, viser's own.
TEXTURE_MODES = ("auto", "texture", "viser")

_JS_NEXT = """
async (key) => {
  const c = [...document.querySelectorAll('canvas')].sort((a, b) => b.width * b.height - a.width * a.height)[0];
  const probe = document.createElement('canvas'); probe.width = 32; probe.height = 18;
  const ctx = probe.getContext('2d', {willReadFrequently: true});
  const sig = () => { ctx.drawImage(c, 0, 0, 32, 18); const d = ctx.getImageData(0, 0, 32, 18).data;
    let h = 0; for (let i = 0; i < d.length; i += 4) { h = (Math.imul(h, 31) + d[i] + 3 * d[i + 1] + 7 * d[i + 2]) | 0; }
    return h; };
  const before = sig();
  const t0 = performance.now();
  const opts = {key: key, code: 'Key' + key.toUpperCase(), bubbles: true};
  document.body.dispatchEvent(new KeyboardEvent('keydown', opts));
  document.body.dispatchEvent(new KeyboardEvent('keyup', opts));
  return await new Promise((resolve) => {
    let cur = before, since = t0;
    const tick = () => {
      const t = performance.now(), s = sig();
      if (s !== cur) { cur = s; since = t; }
      if (cur !== before && t - since > 400) { resolve(since - t0); return; }
      if (t - t0 > 15000) { resolve(-1); return; }
      requestAnimationFrame(tick);
    };
    requestAnimationFrame(tick);
  });
}
"""


def _pct(values: list[float], q: float) -> float:
    v = sorted(values)
    if not v:
        return float("nan")
    k = (len(v) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(v) - 1)
    return v[lo] + (v[hi] - v[lo]) * (k - lo)


def _stats(values: list[float]) -> dict:
    return {"n": len(values), "median": statistics.median(values) if values else float("nan"),
            "p95": _pct(values, 0.95), "max": max(values) if values else float("nan")}


def bench_browser(reps: int) -> dict:
    from bench.browsed import browsed_app
    from dfpe.schema import Box, Fruit, Keypoint, Orientation
    from tests.app_harness import write_jpeg
    from tests.test_app_browser import drag, to_page

    tmp = Path(tempfile.mkdtemp(prefix="dfpe-bench-app-"))
    try:
        for i in range(len(TEXTURE_MODES) * reps + 2):
            write_jpeg(tmp / "proj" / "images" / f"frame_{i:03d}.jpg", 1920, 1080, 1000 + i)
        # token mode: the app's user is "bench"
        with browsed_app(tmp / "proj", user="bench") as (app, browser, page, s):
            time.sleep(1.0)
            page.mouse.move(5, 5)
            page.wait_for_function("() => !!(window.__dfpe && window.__dfpe.photoHook)", timeout=20000)
            s.timings.clear()
            by_mode: dict[str, list[float]] = {mode: [] for mode in TEXTURE_MODES}
            for _ in range(reps):
                for mode in TEXTURE_MODES:
                    page.evaluate("(m) => window.__dfpe.setPhotoTextures(m)", mode)
                    time.sleep(0.7)  # the shown photo redrawn in this mode before the probe's "before"
                    ms = page.evaluate(_JS_NEXT, "d")
                    s.worker.idle()
                    if ms >= 0:
                        by_mode[mode].append(ms)
            page.evaluate("() => window.__dfpe.setPhotoTextures('auto')")
            browser_ms = by_mode["auto"]
            server_ms = [1000 * t for t in s.timings.get("show", [])]
            floor_ms = _floor(page, s, reps)
            # drag: one fruit with stem and navel, selected, dragged by real mouse moves
            w, h = s.image.width, s.image.height
            fruit = Fruit(box=Box(x1=0.3 * w, y1=0.2 * h, x2=0.5 * w, y2=0.8 * h), orientation=Orientation.front,
                          stem=Keypoint(x=0.4 * w, y=0.25 * h), navel=Keypoint(x=0.41 * w, y=0.75 * h))
            s.run(lambda: (s.commit([fruit], select=0)))
            s.worker.idle()
            s.timings.pop("drag_update", None)
            for k in range(6):
                f = s.fruits[0]
                a = to_page(page, s, f.stem.x, f.stem.y)
                drag(page, a, (a[0] + (25 if k % 2 == 0 else -25), a[1] + 12), steps=40)
                s.worker.idle()
            drag_ms = [1000 * t for t in s.timings.get("drag_update", [])]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"next_browser_ms": _stats(browser_ms), "next_texture_only_ms": _stats(by_mode["texture"]),
            "next_viser_ms": _stats(by_mode["viser"]),
            "next_server_ms": _stats(server_ms), "drag_server_ms": _stats(drag_ms),
            "floor_ms": _stats(floor_ms), "reps": reps, "load": os.getloadavg()}


def _floor(page, s, reps: int) -> list[float]:
    """The harness's floor: a sphere moved by the server → that frame rendered (no image involved)."""
    import threading

    js = _JS_NEXT.replace(
        "document.body.dispatchEvent(new KeyboardEvent('keydown', opts));\n  "
        "document.body.dispatchEvent(new KeyboardEvent('keyup', opts));", "")
    js = js.replace("const t0 = performance.now();", "const t0 = performance.now() + 50;")
    assert "dispatchEvent" not in js
    h = s.client.scene.add_icosphere("/bench_probe", radius=150, color=(255, 0, 0), position=(300, 300, -5))
    out = []
    for k in range(reps):
        def move(k: int = k) -> None:
            time.sleep(0.05)  # the page starts watching first; its clock starts at +50 ms
            h.position = (300 + 400 * (k % 2 + 1), 300, -5)

        th = threading.Thread(target=move)
        th.start()
        ms = page.evaluate(js, "x")
        th.join()
        if ms >= 0:
            out.append(ms)
    h.remove()
    return out


def _big_project(n: int) -> Path:
    """bench.store's generated project (reused if a run already made one of this size)."""
    for cand in (ROOT / "bench" / "out" / "store", OUT / f"store_{n}"):
        g = cand / "generate.json"
        if (cand / "project" / ".dfpe" / "project.sqlite").exists() and g.exists() and json.loads(g.read_text())["images"] == n:
            return cand / "project"
    out = OUT / f"store_{n}"
    from bench.store import step_generate

    print(f"app bench: generating a {n}-image project with bench.store's generator …", file=sys.stderr, flush=True)
    res = step_generate(out, n)
    (out / "generate.json").write_text(json.dumps(res))
    return out / "project"


def _vm(pid: int) -> dict:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(("VmHWM", "VmRSS")):
            k, v = line.split(":")
            out[k] = int(v.split()[0]) / 1024.0
    return out


def bench_memory(n: int) -> dict:
    from playwright.sync_api import sync_playwright

    from tests.app_harness import free_port, launch_browser
    from tests.test_app_browser import VIEWPORT

    project = _big_project(n)
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "dfpe.cli", "annotate", str(project), "--port", str(port)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        t0 = time.perf_counter()
        while True:
            line = proc.stdout.readline()
            if not line or line.startswith("Open http"):
                break
        url = line.split()[1] if line.startswith("Open http") else f"http://127.0.0.1:{port}/"  # with its token
        t_open = time.perf_counter() - t0
        idle = _vm(proc.pid)
        with sync_playwright() as pw:
            browser = launch_browser(pw)
            page = browser.new_page(viewport=VIEWPORT)
            page.goto(url)
            page.get_by_text("1 / ").first.wait_for(timeout=60000)
            page.mouse.move(5, 5)
            for key in ["d"] * 15 + ["u"] * 5 + ["a"] * 5:
                page.keyboard.press(key)
                time.sleep(0.15)
            time.sleep(2.0)
            loaded = _vm(proc.pid)
            browser.close()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    return {"images": n, "ready_s": t_open, "idle_rss_mb": idle.get("VmRSS"), "peak_rss_mb": loaded.get("VmHWM"),
            "rss_mb": loaded.get("VmRSS")}


def _markdown(b: dict, m: dict | None) -> str:
    nb, ns, dr = b["next_browser_ms"], b["next_server_ms"], b["drag_server_ms"]

    def row(name: str, s: dict, goal: str, limit: float | None) -> str:
        verdict = "" if limit is None else ("met" if s["p95"] <= limit else "**missed**")
        return f"| {name} | {s['n']} | {s['median']:.0f} | {s['p95']:.0f} | {s['max']:.0f} | {goal} {verdict} |"

    lines = [
        "## app (`dfpe annotate`)",
        "",
        "Reproduce: `python -m bench.app` (headless Debian chromium through playwright, SwiftShader "
        "software WebGL, browser and server on the same machine).",
        "",
        "| measure | n | median ms | p95 ms | max ms | goal |",
        "| --- | --- | --- | --- | --- | --- |",
        row("next image → new image rendered (1920×1080 JPEG, in the browser; the app's path)", nb, "p95 ≤ 150 ms", 150),
        row("  alternated: the cheaper texture only (opaque, no mipmaps; the JPEG decoded by viser's <img>)",
            b["next_texture_only_ms"], "p95 ≤ 150 ms", 150),
        row("  alternated: viser's own path (D also drives its camera; blended, mipmapped texture from an <img>: before)",
            b["next_viser_ms"],
            "p95 ≤ 150 ms", 150),
        row("  of which server: decode + JPEG encode + store + overlay", ns, "", None),
        row("  harness floor: a sphere moved by the server → rendered (no image)", b["floor_ms"], "", None),
        row("keypoint drag event → updated overlay sent (server)", dr, "p95 ≤ 30 ms", 30),
        "",
        f"Load average during the browser runs: {b['load'][0]:.1f} on {os.cpu_count()} cores (the machine is "
        "shared); the browser's software renderer, the server and the load share those cores, so the "
        "floor row says how much of the image-switch time any scene update costs here.",
    ]
    if m is None:
        old = _previous_memory_line()
        if old:
            lines += ["", old]
    else:
        verdict = "met" if m["peak_rss_mb"] <= 400 else "**missed**"
        lines += ["", f"Server memory with a {m['images']:,}-image project open (bench.store's generator), after a "
                      f"browser stepped through 25 images: peak RSS **{m['peak_rss_mb']:.0f} MB** (goal ≤ 400 MB: "
                      f"{verdict}); {m['idle_rss_mb']:.0f} MB before any browser connected; ready to serve "
                      f"{m['ready_s']:.1f} s after start (Python start-up included)."]
    return "\n".join(lines)


def _previous_memory_line() -> str | None:
    """The memory paragraph of the section as last written, with its date (``--skip-memory``
    re-measures only the browser rows)."""
    import re

    from bench.report import BENCHMARKS

    text = BENCHMARKS.read_text() if BENCHMARKS.exists() else ""
    sec = re.search(r"<!-- BEGIN app -->(.*?)<!-- END app -->", text, re.S)
    if sec is None:
        return None
    line = next((ln for ln in sec.group(1).splitlines() if ln.startswith("Server memory with")), None)
    if line is None:
        return None
    if "(not re-measured" in line:
        return line
    when = re.search(r"_Measured (.+?) on ", sec.group(1))
    return f"{line} (not re-measured in this run: from {when.group(1) if when else 'an earlier run'}, `--skip-memory`)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--images", type=int, default=100_000)
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    b = bench_browser(args.reps)
    m = None if args.skip_memory else bench_memory(args.images)
    print(json.dumps({"browser": b, "memory": m}, indent=1))
    if not args.no_report:
        from bench.report import update_section

        update_section("app", _markdown(b, m))


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()
