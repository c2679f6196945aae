"""Simulated annotators: websocket clients saving an edit every second against real `dfpe annotate` processes.

Run: nice -n 19 python -m bench.annotators [--clients 20] [--seconds 30]

Three set-ups, one run: one process on a SQLite project, one process on a PostgreSQL project,
two processes on that same PostgreSQL project (clients alternate between them). Every
client logs in through the login page's websocket as its own account (the gate's cookie),
opens viser's websocket, sends viser's first camera message (the app builds a session and
shows the first image) and then, once a second (a random phase each), a shift-drag
rectangle (viser's rect-select pointer message): the app adds a box and saves it with the
session's base revision, as a browser's drag does. Two accounts have two clients each, on
the same image (one on each process in the two-process set-up): their saves race, and the
one whose base went stale must be refused (ConflictError; the window reloads) and write
nothing.

Measured: save latency inside the server (``Project.save`` in ``Session.commit``, from the
``dfpe.app.save`` debug log, which the bench turns on), the client's round trip (message
sent → first frame back), saves and refusals. Checked after: every save a server
acknowledged is a revision in the store, no revision is unacknowledged, the refused saves
equal the conflicts logged, each (image, annotator)'s revisions form one chain (no stale
base slipped through as a fork), and acknowledged + refused = edits sent.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from bench.postgres import postgres

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

LINE = re.compile(r"(saved|conflict) image=(\d+) annotator=(\S+) (?:revision|base)=(\S+) ms=([\d.]+)")
LAUNCH = ("import logging, sys; logging.getLogger('dfpe.app.save').setLevel(logging.DEBUG); "
          "from dfpe.cli import main; sys.argv = ['dfpe'] + sys.argv[1:]; main()")


def password_of(name: str) -> str:
    return f"{name}-bench-pass"


def accounts(clients: int) -> list[str]:
    """One account a client, except the last two accounts, which have two clients each."""
    names = [f"ann{i:02d}" for i in range(clients - 2)]
    return names[:-2] + [names[-2], names[-2], names[-1], names[-1]] if clients >= 6 else names


def make_project(root: Path, db: str | None, users: list[str]) -> None:
    from dfpe.store import Project
    from tests.app_harness import write_jpeg

    for i in range(20):
        write_jpeg(root / "images" / f"img_{i:03d}.jpg", 640, 480, seed=i)
    p = Project.init(root, [root / "images"], progress=False, db=db)
    for u in sorted(set(users)):
        p.add_user(u, "annotator", password_of(u))
    p.close()


class Server:
    """``dfpe annotate`` in its own process, its save log on, its output in a file."""

    def __init__(self, project: Path, log: Path) -> None:
        from tests.app_harness import free_port

        self.port = free_port()
        self.log = log
        self._fh = open(log, "w")
        self.proc = subprocess.Popen(["nice", "-n", "19", sys.executable, "-c", LAUNCH, "annotate", str(project),
                                      "--port", str(self.port)], stdout=self._fh, stderr=subprocess.STDOUT,
                                     cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
        deadline = time.monotonic() + 600
        while "Open http" not in log.read_text():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"dfpe annotate did not start:\n{log.read_text()}")
            time.sleep(0.2)

    def stop(self) -> str:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self._fh.close()
        return self.log.read_text()


def login(port: int, name: str, timeout: float = 300.0) -> tuple[str | None, dict[str, Any]]:
    """As the login page does (``tests.raw_client.login_cookie``), with room for argon2 on a busy machine."""
    from websockets.sync.client import connect

    from tests.raw_client import http_get

    with connect(f"ws://127.0.0.1:{port}/__dfpe/login", origin=f"http://127.0.0.1:{port}", open_timeout=60,
                 ping_interval=None) as ws:
        ws.send(json.dumps({"user": name, "password": password_of(name)}))
        answer = json.loads(ws.recv(timeout=timeout))
    if not answer.get("ok"):
        return None, answer
    status, headers, _ = http_get(port, f"/__dfpe/enter?ticket={answer['ticket']}")
    if status != 303:
        raise RuntimeError(f"login of {name}: the ticket got HTTP {status}")
    return headers["set-cookie"].split(";")[0], answer


class Client:
    """One annotator's window: logged in, connected, shown its first image; then edits on a clock."""

    def __init__(self, port: int, name: str) -> None:
        import viser
        from websockets.sync.client import connect

        from tests.raw_client import camera_message

        cookie, answer = login(port, name)
        if cookie is None:
            raise RuntimeError(f"login of {name} refused: {answer}")
        self.name = name
        self.arrivals: list[float] = []
        self.ws = connect(f"ws://127.0.0.1:{port}/", additional_headers={"Cookie": cookie},
                          origin=f"http://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
                          open_timeout=60, max_size=None, ping_interval=None)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.ws.send(camera_message())
        self.sent: list[float] = []
        self.round_trips: list[float] = []

    def _read(self) -> None:
        try:
            while True:
                self.ws.recv()
                self.arrivals.append(time.perf_counter())
        except Exception:  # noqa: BLE001 - closed
            return

    def wait_shown(self, quiet: float = 2.0, timeout: float = 300.0) -> None:
        """Until the first image's frames have come and the line has been quiet for ``quiet`` s."""
        deadline = time.monotonic() + timeout
        while not self.arrivals or time.perf_counter() - self.arrivals[-1] < quiet:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{self.name}: no first image in {timeout:.0f} s")
            time.sleep(0.1)

    def edit(self, k: int) -> None:
        import msgspec
        from viser import _messages

        d = 0.01 * (k % 10)
        msg = _messages.ScenePointerMessage(event_type="rect-select", ray_origin=None, ray_direction=None,
                                            screen_pos=((0.42 + d, 0.42), (0.5 + d, 0.52)), modifier="shift")
        t = time.perf_counter()
        self.ws.send(msgspec.msgpack.encode(msg.as_serializable_dict()))
        self.sent.append(t)

    def run(self, seconds: float, stop_at: float, rng: random.Random) -> None:
        time.sleep(rng.random())
        k = 0
        while time.perf_counter() < stop_at:
            t0 = time.perf_counter()
            self.edit(k)
            k += 1
            time.sleep(max(0.0, 1.0 - (time.perf_counter() - t0)))

    def measure_round_trips(self) -> None:
        for t in self.sent:
            after = [a for a in self.arrivals if a > t]
            if after:
                self.round_trips.append(1000 * (after[0] - t))

    def close(self) -> None:
        self.ws.close()


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[int(q * (len(xs) - 1))] if xs else float("nan")


def run_setup(project: Path, processes: int, clients: int, seconds: float, work: Path, tag: str) -> dict[str, Any]:
    from dfpe.store import Project

    p = Project.open(project)
    before = {img.id: len(p.history(img.id)) for img in p.iter_images()}
    p.close()
    servers = [Server(project, work / f"{tag}-{i}.log") for i in range(processes)]
    loads = [os.getloadavg()[0]]
    cl: list[Client] = []
    try:
        names = accounts(clients)
        seen: dict[str, int] = {}
        for i, name in enumerate(names):
            # a pair's two windows on different processes; the others spread evenly
            j = seen.get(name, -1) + 1 if name in seen else i
            seen[name] = j
            cl.append(Client(servers[j % processes].port, name))
        for c in cl:
            c.wait_shown()
        stop_at = time.perf_counter() + seconds
        threads = [threading.Thread(target=c.run, args=(seconds, stop_at, random.Random(i)))
                   for i, c in enumerate(cl)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        sent = sum(len(c.sent) for c in cl)
        deadline = time.monotonic() + 600  # a starved server works through its backlog before it is stopped
        while sum(len(LINE.findall(s.log.read_text())) for s in servers) < sent and time.monotonic() < deadline:
            time.sleep(1.0)
        time.sleep(2.0)  # the last answers' frames
        for c in cl:
            c.measure_round_trips()
        loads.append(os.getloadavg()[0])
    finally:
        for c in cl:
            c.close()
        logs = [s.stop() for s in servers]
    saved: list[tuple[int, str, int, float]] = []
    refused: list[tuple[int, str, float]] = []
    for text in logs:
        for m in LINE.finditer(text):
            kind, img, ann, rid, ms = m.groups()
            if kind == "saved":
                saved.append((int(img), ann, int(rid), float(ms)))
            else:
                refused.append((int(img), ann, float(ms)))
    p = Project.open(project)
    new_revs: dict[int, list] = {}
    forks = 0
    for img in p.iter_images():
        hist = p.history(img.id)
        new_revs[img.id] = hist[before.get(img.id, 0):]
        for ann in {r.annotator for r in hist}:
            chain = p.history(img.id, ann)
            forks += sum(1 for a, b in zip(chain, chain[1:]) if b.parent_id != a.id)
    p.close()
    stored = {r.id for revs in new_revs.values() for r in revs}
    acked = {rid for _, _, rid, _ in saved}
    sent = sum(len(c.sent) for c in cl)
    pair_names = {n for n in accounts(clients) if accounts(clients).count(n) > 1}
    return {
        "processes": processes, "clients": clients, "seconds": seconds, "sent": sent,
        "saved": len(saved), "refused": len(refused),
        "refused_by_pairs": sum(1 for _, a, _ in refused if a in pair_names),
        "lost": len(acked - stored), "unacknowledged": len(stored - acked), "forks": forks,
        "accounted": sent == len(saved) + len(refused),
        "save_ms": [statistics.median(x[3] for x in saved), _pct([x[3] for x in saved], 0.95),
                    max(x[3] for x in saved)] if saved else [float("nan")] * 3,
        "round_trip_ms": (lambda rt: [statistics.median(rt), _pct(rt, 0.95), max(rt)])(
            [x for c in cl for x in c.round_trips]) if any(c.round_trips for c in cl) else [float("nan")] * 3,
        "load": loads,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--dsn", help="an empty PostgreSQL database or schema (default: a throwaway cluster)")
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()
    results: dict[str, dict] = {}
    with postgres(args.dsn) as dsn:
        work = Path(tempfile.mkdtemp(prefix="dfpe-bench-annotators-"))
        try:
            users = accounts(args.clients)
            make_project(work / "sqlite", None, users)
            make_project(work / "pg", dsn, users)
            for label, proj, n in (("SQLite, one process", work / "sqlite", 1), ("PostgreSQL, one process", work / "pg", 1),
                                   ("PostgreSQL, two processes", work / "pg", 2)):
                print(f"annotators: {label} …", file=sys.stderr, flush=True)
                results[label] = run_setup(proj, n, args.clients, args.seconds, work, f"s{len(results)}")
                print(label, json.dumps(results[label]), flush=True)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    md = _markdown(args, results)
    print(md)
    if not args.no_report:
        from bench.report import update_section

        update_section("annotators", md)


def _markdown(args, results: dict[str, dict]) -> str:
    lines = [
        f"## {args.clients} simulated annotators on `dfpe annotate`",
        "",
        f"Command: `python -m bench.annotators --clients {args.clients} --seconds {args.seconds:g}`. "
        "Each client is a websocket logged in as its own account that sends a shift-drag rectangle once a "
        "second (the app adds a box and saves it against the window's base revision); two accounts have two "
        "windows each on the same image (on different processes in the two-process set-up), so one of each "
        "pair keeps saving on a stale base. Save latency: `Project.save` inside the server (its debug log); "
        "round trip: message sent → first frame back at the client. Goal: save p95 ≤ 50 ms.",
        "",
        "| set-up | edits sent | saved | refused (stale base) | lost / unacknowledged / forks | "
        "save ms median / p95 / max | round trip ms median / p95 / max | goal |",
        "| --- | ---: | ---: | ---: | --- | --- | --- | --- |",
    ]
    for label, r in results.items():
        ok = r["save_ms"][1] <= 50 and r["lost"] == 0 and r["unacknowledged"] == 0 and r["forks"] == 0 and r["accounted"]
        lines.append(
            f"| {label} | {r['sent']} | {r['saved']} | {r['refused']} ({r['refused_by_pairs']} by the pairs) | "
            f"{r['lost']} / {r['unacknowledged']} / {r['forks']}{'' if r['accounted'] else ' (sent ≠ saved + refused)'} | "
            f"{' / '.join(f'{x:.1f}' for x in r['save_ms'])} | {' / '.join(f'{x:.0f}' for x in r['round_trip_ms'])} | "
            f"{'met' if ok else '**not met**'} |")
    loads = [x for r in results.values() for x in r["load"]]
    lines += [
        "",
        f"Machine load (1-minute load average, {os.cpu_count()} cores) before and after each set-up: "
        f"{', '.join(f'{x:.1f}' for x in loads)}" + (
            ": the machine was busy, so the latencies include waiting for a core." if max(loads) > os.cpu_count() else
            ": the machine was otherwise quiet. 20 clients, their servers and PostgreSQL share its cores."),
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
