"""The annotation app in the browser harness: image switch latency, drag feedback, memory.

Run: python -m bench.app [--reps 30] [--images 100000] [--skip-memory] [--no-report]

1. **next image → shown** (1920×1080 JPEGs, goal p95 ≤ 150 ms): in headless chromium
   (SwiftShader, no GPU), the page itself presses ``D`` and watches the WebGL canvas
   (sampled through a 32×18 2D copy each animation frame) until it has kept one sample for
   400 ms. Two times from the key press: the first frame that shows the new image (the first
   sample within a few grey levels of the kept one: on the app's path the photo's 960×540
   preview) and the kept frame (the full-resolution texture). The server's own share is
   reported beside it. Steps alternate between four paths (:data:`TEXTURE_MODES`), side by
   side in one run: the app's (a preview, then the full texture; viser's queue held while
   each decodes; viser's empty background pass left out), the same without the preview, the
   app's path before (decoded as it arrives, same-size swaps) and viser's own. The floor (a
   sphere moved by the server, no image) alternates the app's page-side path with the one before.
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

import numpy as np

from app.client_js import HOLD_MS

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out" / "app"
#: The paths alternated step by step, as (page-side mode of window.__dfpe.setPhotoTextures,
#: the server's two-stage photo, the overlay redrawn in place): the app's (a preview first, the full texture after it, viser's
#: queue held while each decodes); the same without the preview; the app's path before both
#: (the photo decoded as it arrives, same-size swaps); viser's own.
TEXTURE_MODES = {"auto": ("auto", True, True), "hold": ("auto", False, True), "early": ("early", False, False),
                 "viser": ("viser", False, False)}

_JS_NEXT = """
async (key) => {
  const c = [...document.querySelectorAll('canvas')].sort((a, b) => b.width * b.height - a.width * a.height)[0];
  const probe = document.createElement('canvas'); probe.width = 32; probe.height = 18;
  const ctx = probe.getContext('2d', {willReadFrequently: true});
  const sample = () => { ctx.drawImage(c, 0, 0, 32, 18); return ctx.getImageData(0, 0, 32, 18).data; };
  const hash = (d) => { let h = 0; for (let i = 0; i < d.length; i += 4) { h = (Math.imul(h, 31) + d[i] + 3 * d[i + 1] + 7 * d[i + 2]) | 0; }
    return h; };
  const dist = (a, b) => { let s = 0; for (let i = 0; i < a.length; i += 4) { s += Math.abs(a[i] - b[i]) + Math.abs(a[i + 1] - b[i + 1]) + Math.abs(a[i + 2] - b[i + 2]); }
    return s / (3 * a.length / 4); };
  const first = sample(), before = hash(first);
  const t0 = performance.now();
  const opts = {key: key, code: 'Key' + key.toUpperCase(), bubbles: true};
  document.body.dispatchEvent(new KeyboardEvent('keydown', opts));
  document.body.dispatchEvent(new KeyboardEvent('keyup', opts));
  return await new Promise((resolve) => {
    let cur = before, since = t0;
    const changes = [];
    const tick = () => {
      const t = performance.now(), d = sample(), s = hash(d);
      if (s !== cur) { cur = s; since = t; changes.push({t, d}); }
      if (cur !== before && t - since > 400) {
        // the first frame that shows the new image: within a few grey levels (at 32×18) of
        // the frame the canvas keeps, as a preview of the same photo is and the old photo is not
        const last = changes[changes.length - 1].d, d0 = dist(first, last);
        const shown = changes.find((f) => dist(f.d, last) <= Math.max(2, 0.1 * d0));
        resolve({first: shown.t - t0, settled: since - t0, changes: changes.length, d0});
        return;
      }
      if (t - t0 > 15000) { resolve(null); return; }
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


#: Paths alternated on the images with labelled fruits (their overlay redrawn at each switch).
FRUIT_MODES = ("auto", "early")
#: Paths alternated on photos that change size at each step (portrait, landscape, …): the
#: mounted photo node resized in place ("auto") or a new node, viser's own path ("node").
RESIZE_MODES = ("auto", "node")


def _fruits(w: int, h: int, n: int, seed: int) -> list:
    """``n`` labelled fruits (box, stem, navel) side by side across a ``w × h`` photo."""
    from dfpe.schema import Box, Fruit, Keypoint, Orientation

    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        x1 = (k + 0.15) * w / n
        x2 = x1 + 0.6 * w / n
        y1, y2 = float(rng.uniform(0.1, 0.3)) * h, float(rng.uniform(0.6, 0.9)) * h
        cx = (x1 + x2) / 2
        out.append(Fruit(box=Box(x1=x1, y1=y1, x2=x2, y2=y2), orientation=Orientation.front,
                         stem=Keypoint(x=cx, y=y1 + 0.1 * (y2 - y1)), navel=Keypoint(x=cx + 5, y=y2 - 0.1 * (y2 - y1))))
    return out


def bench_browser(reps: int, fruits: int = 6) -> dict:
    from bench.browsed import browsed_app
    from dfpe.schema import Box, Fruit, Keypoint, Orientation
    from tests.app_harness import write_jpeg
    from tests.test_app_browser import drag, to_page

    tmp = Path(tempfile.mkdtemp(prefix="dfpe-bench-app-"))
    try:
        n_fruit_steps = len(FRUIT_MODES) * reps if fruits else 0
        for i in range(len(TEXTURE_MODES) * reps + 2 * n_fruit_steps + 3):
            write_jpeg(tmp / "proj" / "images" / f"frame_{i:03d}.jpg", 1920, 1080, 1000 + i)
        for i in range(len(RESIZE_MODES) * reps + 2):  # after the frames: portrait and landscape in turn
            write_jpeg(tmp / "proj" / "images" / f"mixed_{i:03d}.jpg", *((1080, 1920) if i % 2 == 0 else (1920, 1080)), 3000 + i)
        # token mode: the app's user is "bench"
        with browsed_app(tmp / "proj", user="bench") as (app, browser, page, s):
            time.sleep(1.0)
            page.mouse.move(5, 5)
            page.wait_for_function("() => !!(window.__dfpe && window.__dfpe.photoHook)", timeout=20000)
            s.timings.clear()
            by_mode: dict[str, list[dict]] = {mode: [] for mode in TEXTURE_MODES}
            with_fruits: dict[str, list[dict]] = {mode: [] for mode in FRUIT_MODES}
            server: dict[str, list[float]] = {mode: [] for mode in TEXTURE_MODES}
            server_fruits: dict[str, list[float]] = {mode: [] for mode in FRUIT_MODES}
            with_props: dict[str, list[dict]] = {mode: [] for mode in FRUIT_MODES}
            server_props: dict[str, list[float]] = {mode: [] for mode in FRUIT_MODES}
            server_full: list[float] = []
            full_after = 0

            with_sizes: dict[str, list[dict]] = {mode: [] for mode in RESIZE_MODES}
            server_sizes: dict[str, list[float]] = {mode: [] for mode in RESIZE_MODES}

            def step(mode: str, times: dict[str, list[dict]], server_ms: dict[str, list[float]]) -> None:
                nonlocal full_after
                page_mode, two_stage, in_place = TEXTURE_MODES["auto" if times is with_sizes else mode]
                page.evaluate("(m) => window.__dfpe.setPhotoTextures(m)", page_mode)
                s.overlay.two_stage, s.overlay.in_place = two_stage, in_place
                s.overlay.resize_in_place = mode != "node"
                time.sleep(0.7)  # the shown photo redrawn in this mode before the probe's "before"
                n_show, n_full = len(s.timings.get("show", [])), len(s.timings.get("show_full", []))
                r = page.evaluate(_JS_NEXT, "d")
                s.worker.idle()
                server_ms[mode] += [1000 * t for t in s.timings.get("show", [])[n_show:]]
                if mode == "auto" and times is by_mode:
                    server_full.extend(1000 * t for t in s.timings.get("show_full", [])[n_full:])
                    tex = page.evaluate("() => window.__dfpe.photos['/image'] || null")
                    full_after += bool(tex and (tex["width"], tex["height"]) == (s.image.width, s.image.height))
                if r is not None:
                    times[mode].append(r)

            for _ in range(reps):
                for mode in TEXTURE_MODES:
                    step(mode, by_mode, server)
            if fruits:
                def label() -> None:  # the images still ahead get `fruits` labelled fruits each
                    row = s.image
                    for k in range(n_fruit_steps + 1):
                        row = s.project.neighbour(row.id, 1)
                        if row is None:
                            break
                        s.project.save(row.id, s.annotator, _fruits(row.width, row.height, fruits, k), base_revision_id=None)

                s.run(label)
                s.worker.idle()
                for _ in range(reps):
                    for mode in FRUIT_MODES:
                        step(mode, with_fruits, server_fruits)

                def propose() -> None:  # pre-annotation: the images still ahead get `fruits` proposals each
                    row = s.image
                    for k in range(n_fruit_steps + 1):
                        row = s.project.neighbour(row.id, 1)
                        if row is None:
                            break
                        props = [f.model_copy(update={"confidence": 0.9 - 0.05 * j})
                                 for j, f in enumerate(_fruits(row.width, row.height, fruits, 500 + k))]
                        s.project.put_proposals(row.id, "bench", props)

                s.run(propose)
                s.worker.idle()
                for _ in range(reps):
                    for mode in FRUIT_MODES:
                        step(mode, with_props, server_props)
            while s.image is not None and not s.image.name.startswith("mixed_"):  # on to the photos of two sizes
                s.run(lambda: s.step(1))
                s.worker.idle()
            for _ in range(reps):
                for mode in RESIZE_MODES:
                    step(mode, with_sizes, server_sizes)
            page.evaluate("() => window.__dfpe.setPhotoTextures('auto')")
            s.overlay.two_stage, s.overlay.in_place, s.overlay.resize_in_place = True, True, True
            hold = page.evaluate("() => ({held: window.__dfpe.hold.held, timeouts: window.__dfpe.hold.timeouts,"
                                 " linked: window.__dfpe.early.linked, skipped: window.__dfpe.early.skipped})")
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
    return {"modes": {mode: {"first_ms": _stats([r["first"] for r in rs]), "settled_ms": _stats([r["settled"] for r in rs]),
                             "server_ms": _stats(server[mode])} for mode, rs in by_mode.items()},
            "server_full_ms": _stats(server_full), "full_after": [full_after, reps], "fruits": fruits, "hold": hold,
            "preview_first": sum(r["first"] < r["settled"] - 1 for r in by_mode["auto"]),
            "with_fruits": {mode: {"first_ms": _stats([r["first"] for r in rs]),
                                   "settled_ms": _stats([r["settled"] for r in rs]),
                                   "server_ms": _stats(server_fruits[mode])} for mode, rs in with_fruits.items()},
            "with_sizes": {mode: {"first_ms": _stats([r["first"] for r in rs]), "settled_ms": _stats([r["settled"] for r in rs]),
                                  "server_ms": _stats(server_sizes[mode])} for mode, rs in with_sizes.items()},
            "with_proposals": {mode: {"first_ms": _stats([r["first"] for r in rs]),
                                      "server_ms": _stats(server_props[mode])} for mode, rs in with_props.items()},
            "drag_server_ms": _stats(drag_ms), "floor_ms": _stats(floor_ms["auto"]),
            "floor_before_ms": _stats(floor_ms["early"]), "reps": reps, "load": os.getloadavg()}


def _floor(page, s, reps: int) -> dict[str, list[float]]:
    """The harness's floor: a sphere moved by the server → that frame rendered (no image
    involved), alternated between the app's page-side path and the one before it (which
    draws viser's empty background pass)."""
    import threading

    js = _JS_NEXT.replace(
        "document.body.dispatchEvent(new KeyboardEvent('keydown', opts));\n  "
        "document.body.dispatchEvent(new KeyboardEvent('keyup', opts));", "")
    js = js.replace("const t0 = performance.now();", "const t0 = performance.now() + 50;")
    assert "dispatchEvent" not in js
    h = s.client.scene.add_icosphere("/bench_probe", radius=150, color=(255, 0, 0), position=(300, 300, -5))
    out: dict[str, list[float]] = {"auto": [], "early": []}
    k = 0
    for _ in range(reps):
        for mode in out:
            page.evaluate("(m) => window.__dfpe.setPhotoTextures(m)", mode)
            time.sleep(0.5)
            k += 1

            def move(k: int = k) -> None:
                time.sleep(0.05)  # the page starts watching first; its clock starts at +50 ms
                h.position = (300 + 400 * (k % 2 + 1), 300, -5)

            th = threading.Thread(target=move)
            th.start()
            r = page.evaluate(js, "x")
            th.join()
            if r is not None:
                out[mode].append(r["settled"])
    page.evaluate("() => window.__dfpe.setPhotoTextures('auto')")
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
    md, dr = b["modes"], b["drag_server_ms"]

    def row(name: str, s: dict, goal: str, limit: float | None) -> str:
        verdict = "" if limit is None else ("met" if s["p95"] <= limit else "**missed**")
        return f"| {name} | {s['n']} | {s['median']:.0f} | {s['p95']:.0f} | {s['max']:.0f} | {goal} {verdict} |"

    full_n, reps = b["full_after"]
    auto = md["auto"]
    lines = [
        "## app (`dfpe annotate`)",
        "",
        "Reproduce: `python -m bench.app` (headless Debian chromium through playwright, SwiftShader "
        "software WebGL, browser and server on the same machine).",
        "",
        "| measure | n | median ms | p95 ms | max ms | goal |",
        "| --- | --- | --- | --- | --- | --- |",
        row("next image → first frame showing it (1920×1080 JPEG, in the browser; the app's path: its "
            "960×540 preview)", md["auto"]["first_ms"], "p95 ≤ 150 ms", 150),
        row("  the app's path → the full-resolution texture on screen (the frame the canvas keeps)",
            md["auto"]["settled_ms"], "", None),
        row("  alternated: the same without the preview (one stage; viser's queue held while the photo decodes)",
            md["hold"]["first_ms"], "p95 ≤ 150 ms", 150),
        row("  alternated: the app's path before (decoded as it arrives, same-size swap, no hold, viser's empty background pass drawn)",
            md["early"]["first_ms"], "p95 ≤ 150 ms", 150),
        row("  alternated: viser's own path (D also drives its camera; blended, mipmapped texture from an <img>)",
            md["viser"]["first_ms"], "p95 ≤ 150 ms", 150),
        row("  of which server, the app's path: decode + preview + store + overlay (the full texture's encode after)",
            md["auto"]["server_ms"], "", None),
        row("  of which server, one stage: decode + JPEG encode + store + overlay", md["early"]["server_ms"], "", None),
        row("  server, after the switch: the full texture's JPEG encode", b["server_full_ms"], "", None),
        row("  harness floor: a sphere moved by the server → rendered (no image; the app's path)", b["floor_ms"], "", None),
        row("  alternated: the same floor with viser's empty background pass drawn (the path before)",
            b["floor_before_ms"], "", None),
        *([row(f"next image with {b['fruits']} labelled fruits (boxes and keypoints drawn) → first frame showing it; "
               "the app's path (their nodes updated in place)", b["with_fruits"]["auto"]["first_ms"], "p95 ≤ 150 ms", 150),
           row("  alternated: the app's path before (every fruit node removed and added again)",
               b["with_fruits"]["early"]["first_ms"], "p95 ≤ 150 ms", 150),
           row("  of which server, the app's path", b["with_fruits"]["auto"]["server_ms"], "", None),
           row("  of which server, the path before", b["with_fruits"]["early"]["server_ms"], "", None),
           row(f"next image with {b['fruits']} proposals (pre-annotation: boxes, keypoints, labels drawn) → first frame "
               "showing it; the app's path (their nodes updated in place)", b["with_proposals"]["auto"]["first_ms"],
               "p95 ≤ 150 ms", 150),
           row("  alternated: the app's path before (every proposal node removed and added again)",
               b["with_proposals"]["early"]["first_ms"], "p95 ≤ 150 ms", 150),
           row("  of which server, the app's path", b["with_proposals"]["auto"]["server_ms"], "", None),
           row("  of which server, the path before", b["with_proposals"]["early"]["server_ms"], "", None)]
          if b.get("fruits") else []),
        *([row("next image of another size (1080×1920 and 1920×1080 in turn) → first frame showing it; the app's path "
               "(the mounted photo node resized, two stages)", b["with_sizes"]["auto"]["first_ms"], "p95 ≤ 150 ms", 150),
           row("  the app's path → the full-resolution texture on screen", b["with_sizes"]["auto"]["settled_ms"], "", None),
           row("  alternated: the path before (a new photo node: viser's own path)", b["with_sizes"]["node"]["first_ms"],
               "p95 ≤ 150 ms", 150),
           row("  of which server, the app's path", b["with_sizes"]["auto"]["server_ms"], "", None),
           row("  of which server, the path before", b["with_sizes"]["node"]["server_ms"], "", None)]
          if b.get("with_sizes") else []),
        row("keypoint drag event → updated overlay sent (server)", dr, "p95 ≤ 30 ms", 30),
        "",
        "The first frame showing the new image is the first whose 32×18 sample of the canvas is within "
        "a few grey levels of the frame the canvas then keeps (the full-resolution photo); on the app's "
        "path that frame shows the photo's 960×540 preview (at the fitted view beside the panel, a "
        "1920-px photo is drawn about 970 screen px wide, so the preview shows what is there to see), and "
        f"the full texture replaces it in place ({b['preview_first']} of {auto['first_ms']['n']} of the app's "
        f"steps had a first frame before the kept one); after {full_n} of {reps} of them the texture on "
        "screen was the full-resolution one. For the other paths the first and the kept frame are one. "
        f"viser's queue was held for {b['hold']['held']} messages in the run and let go by the "
        f"{HOLD_MS} ms limit {b['hold']['timeouts']} times (else each time its photo was on screen).",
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
    ap.add_argument("--fruits", type=int, default=6, help="labelled fruits on each image of the second loop (0: none)")
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    b = bench_browser(args.reps, args.fruits)
    m = None if args.skip_memory else bench_memory(args.images)
    print(json.dumps({"browser": b, "memory": m}, indent=1))
    if not args.no_report:
        from bench.report import update_section

        update_section("app", _markdown(b, m))


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()
