"""Zoom to the cursor in the browser harness: how far the image point under the pointer
drifts per wheel notch, and how long a notch takes to move the camera, for the app's zoom
(camera-controls' ``dollyToCursor``, switched on by ``app/client_js.py``) against viser's
own centre zoom, alternated in one run on the same page.

Run: python -m bench.zoom [--reps 12] [--no-report]

* **drift**: the image pixel under the pointer before and after one notch (100 px of wheel
  delta), through the server's view of the camera, in screen px.
* **wheel → camera moved (browser)**: from dispatching the wheel event to the first
  animation frame whose camera position differs (the page measures it itself).
* **wheel → server camera update**: until the server's copy of the camera has changed.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

_JS_WHEEL = """
async ([x, y]) => {
  const ctl = window.__dfpe.controls;
  const p0 = ctl.camera.position.clone();
  const canvas = [...document.querySelectorAll('canvas')].sort((a, b) => b.width * b.height - a.width * a.height)[0];
  const t0 = performance.now();
  canvas.dispatchEvent(new WheelEvent('wheel', {clientX: x, clientY: y, deltaY: -100, bubbles: true, cancelable: true}));
  return await new Promise((resolve) => {
    const tick = () => {
      if (ctl.camera.position.distanceTo(p0) > 1e-6) resolve(performance.now() - t0);
      else if (performance.now() - t0 > 5000) resolve(-1);
      else requestAnimationFrame(tick);
    };
    requestAnimationFrame(tick);
  });
}
"""


def _pct(v: list[float], q: float) -> float:
    v = sorted(v)
    return v[min(len(v) - 1, int(round(q * (len(v) - 1))))]


def run(reps: int) -> dict[str, dict[str, list[float]]]:
    sys.path.insert(0, str(ROOT))
    import numpy as np

    from app.view import image_to_screen
    from tests.app_harness import harness, wait_for
    from tests.test_app_browser import canvas_box, open_as

    out: dict[str, dict[str, list[float]]] = {m: {"drift": [], "browser": [], "server": []} for m in ("cursor", "centre")}
    with harness(Path(tempfile.mkdtemp()), {"bench": "admin"}) as env:
        page, s = open_as(env, "bench")
        page.wait_for_function("() => !!(window.__dfpe && window.__dfpe.zoomToCursor)", timeout=20000)
        w, h = s.image.width, s.image.height
        for k in range(reps):
            for mode in (("cursor", "centre") if k % 2 == 0 else ("centre", "cursor")):
                page.evaluate(f"() => window.__dfpe.setZoomToCursor({'true' if mode == 'cursor' else 'false'})")
                s.run(lambda: s.reset_view())
                s.worker.idle()
                time.sleep(0.4)
                box = canvas_box(page)
                sx, sy = image_to_screen(0.2 * w, 0.25 * h, s.camera())
                x, y = box["x"] + sx * box["width"], box["y"] + sy * box["height"]
                page.mouse.move(x, y)
                before = s.camera()
                t0 = time.perf_counter()
                browser_ms = page.evaluate(_JS_WHEEL, [x, y])
                wait_for(lambda: np.abs(s.camera().position - before.position).max() > 1e-6, what="server camera")
                server_ms = 1000 * (time.perf_counter() - t0)
                time.sleep(0.4)  # the dolly is smoothed over ~50 ms; let it settle
                cam = s.camera()
                nx, ny = image_to_screen(0.2 * w, 0.25 * h, cam)
                drift = float(np.hypot((nx - sx) * box["width"], (ny - sy) * box["height"]))
                out[mode]["drift"].append(drift)
                out[mode]["browser"].append(float(browser_ms))
                out[mode]["server"].append(server_ms)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=12)
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()
    res = run(args.reps)
    rows = []
    for mode, label in (("cursor", "app: zoom to the cursor"), ("centre", "viser's centre zoom")):
        r = res[mode]
        rows.append(f"| {label} | {statistics.median(r['drift']):.1f} | {max(r['drift']):.1f} "
                    f"| {statistics.median(r['browser']):.0f} / {_pct(r['browser'], 0.95):.0f} "
                    f"| {statistics.median(r['server']):.0f} / {_pct(r['server'], 0.95):.0f} |")
    md = ("### Zoom to the cursor (app, headless chromium)\n\n"
          f"One wheel notch (deltaY 100) with the pointer over image point (0.2 W, 0.25 H) of a "
          f"640×640 sample image, fitted view, {args.reps} notches per mode, alternated.\n\n"
          "| zoom | drift of the point under the pointer, median (px) | max (px) "
          "| wheel → camera moved in the browser, median / p95 (ms) | wheel → server camera update, median / p95 (ms) |\n"
          "|---|---|---|---|---|\n" + "\n".join(rows) + "\n\n"
          "Headless chromium renders with SwiftShader (no GPU, a few frames a second here), so the "
          "times are mostly the browser's frame time, the same for both modes: zoom to the cursor "
          "runs in the browser with no round trip.\n\n"
          "Reproduce: `python -m bench.zoom --reps " + str(args.reps) + "`")
    print(md)
    if not args.no_report:
        from bench.report import update_section

        update_section("zoom", md)


if __name__ == "__main__":
    main()
