"""Connect–disconnect soak of ``dfpe annotate``: open files and memory stay flat.

Each cycle is a whole client life as the server sees it: a websocket through the gate (with
the token's cookie), viser's first camera message (which makes viser call the app's connect
hook, so a :class:`app.session.Session` is built, with its worker and panels, and shows the
first image), then a disconnect, waited for until the session is gone. The server runs in
this process, so its open file descriptors and RSS are read from ``/proc/self``.

    python -m bench.soak --cycles 2000
"""

from __future__ import annotations

import argparse
import gc
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def open_files() -> int:
    return len(os.listdir("/proc/self/fd"))


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def _db_conns(app: Any) -> int:
    return len(app.project.db._all)


def _camera_message() -> bytes:
    import msgspec
    from viser import _messages

    msg = _messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, -10.0), fov=0.17, near=0.5, far=1e5,
        image_height=800, image_width=1280, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, -1.0, 0.0))
    return msgspec.msgpack.encode(msg.as_serializable_dict())


def cookie_of(app: Any) -> str:
    import http.client

    c = http.client.HTTPConnection("127.0.0.1", app.port, timeout=10)
    c.request("GET", f"/?token={app.token}")
    r = c.getresponse()
    r.read()
    return r.getheader("Set-Cookie").split(";")[0]


def cycle(app: Any, cookie: str, camera: bytes, timeout: float = 20.0) -> None:
    """One client's life: connect, be served the first image, leave; wait until it is cleaned up."""
    import viser
    from websockets.sync.client import connect

    before = set(app.sessions)
    with connect(f"ws://127.0.0.1:{app.port}/", additional_headers={"Cookie": cookie},
                 origin=f"http://127.0.0.1:{app.port}", subprotocols=[f"viser-v{viser.__version__}"],
                 open_timeout=10, max_size=None) as ws:
        ws.send(camera)
        deadline = time.monotonic() + timeout
        while True:
            new = [s for k, s in list(app.sessions.items()) if k not in before]
            if new and new[0].image is not None:
                new[0].worker.idle(timeout)
                break
            if time.monotonic() > deadline:
                raise RuntimeError("the client was not served its first image in time")
            try:
                ws.recv(timeout=0.02)
            except TimeoutError:
                pass
    deadline = time.monotonic() + timeout
    while any(k not in before for k in list(app.sessions)):
        if time.monotonic() > deadline:
            raise RuntimeError("the session was not closed after the disconnect")
        time.sleep(0.005)


def soak(cycles: int, warmup: int = 20, project: Path | None = None) -> dict[str, Any]:
    """Run ``warmup`` cycles, measure, run ``cycles``, measure again."""
    from app.server import AnnotateApp
    from tests.app_harness import free_port, make_project

    tmp = Path(tempfile.mkdtemp(prefix="dfpe-soak-"))
    try:
        proj = project or make_project(tmp / "proj")
        app = AnnotateApp(proj, port=free_port()).start()
        try:
            cookie, camera = cookie_of(app), _camera_message()
            for _ in range(warmup):
                cycle(app, cookie, camera)
            time.sleep(0.5)
            gc.collect()
            before = {"open_files": open_files(), "rss_mb": rss_mb(), "db_connections": _db_conns(app),
                      "threads": len(__import__("threading").enumerate())}
            t0 = time.perf_counter()
            for _ in range(cycles):
                cycle(app, cookie, camera)
            elapsed = time.perf_counter() - t0
            time.sleep(0.5)
            gc.collect()
            after = {"open_files": open_files(), "rss_mb": rss_mb(), "db_connections": _db_conns(app),
                     "threads": len(__import__("threading").enumerate())}
        finally:
            app.stop()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"cycles": cycles, "warmup": warmup, "before": before, "after": after, "seconds": elapsed}


def _markdown(r: dict[str, Any]) -> str:
    b, a, n = r["before"], r["after"], r["cycles"]
    return "\n".join([
        "## Soak: connect–disconnect cycles of `dfpe annotate`",
        "",
        f"Command: `python -m bench.soak --cycles {n}`. Each cycle: a websocket through the gate with the "
        "token's cookie, viser's first camera message (the app builds a session and shows the first image), "
        f"disconnect, wait until the session is closed. Server in the measuring process; after {r['warmup']} "
        "warm-up cycles.",
        "",
        "| | before | after | per cycle |",
        "|---|---:|---:|---:|",
        f"| open files | {b['open_files']} | {a['open_files']} | {(a['open_files'] - b['open_files']) / n:+.3f} |",
        f"| RSS (MB) | {b['rss_mb']:.1f} | {a['rss_mb']:.1f} | {1024 * (a['rss_mb'] - b['rss_mb']) / n:+.1f} KB |",
        f"| SQLite connections | {b['db_connections']} | {a['db_connections']} | |",
        f"| threads | {b['threads']} | {a['threads']} | |",
        "",
        f"{n:,} cycles took {r['seconds']:.0f} s ({1000 * r['seconds'] / n:.0f} ms a cycle). Each client's worker "
        "thread now closes its SQLite connection as it ends (before, every connection's stayed open: two file "
        "descriptors a client, never freed).",
    ]) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()
    import json
    import logging

    logging.getLogger("dfpe.app").setLevel(logging.WARNING)
    r = soak(args.cycles)
    print(json.dumps(r, indent=1))
    if not args.no_report:
        from bench.report import update_section

        update_section("soak", _markdown(r))


if __name__ == "__main__":
    main()
