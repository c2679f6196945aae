"""Two real `dfpe annotate` processes on one PostgreSQL project, a browser context on each.

Nothing is shared between the two servers but the database: a box saved through one is
what the other builds on; a save from a window whose version is stale is refused and the
window reloads (the store's ConflictError across processes, as within one); both servers
count the same states, and a dispute opened elsewhere shows in both.
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from dfpe.store import Project

from .app_harness import ARTIFACTS, CHROMIUM, free_port, launch_browser, password_of, wait_for, write_jpeg

pytestmark = pytest.mark.browser

VIEWPORT = {"width": 1400, "height": 900}


class AnnotateProcess:
    """``dfpe annotate PROJECT --port P`` in its own process; ready once it prints its address."""

    def __init__(self, project: Path) -> None:
        self.port = free_port()
        exe = Path(sys.executable).parent / "dfpe"
        self.proc = subprocess.Popen([str(exe), "annotate", str(project), "--port", str(self.port)],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        try:
            wait_for(lambda: any("Open http" in x for x in self.lines) or self.proc.poll() is not None,
                     timeout=300, what="dfpe annotate to start")  # torch and viser import slowly on a busy machine
            assert self.proc.poll() is None, "".join(self.lines)
        except BaseException:
            self.stop()
            raise
        self.url = f"http://127.0.0.1:{self.port}/"

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)


def _login(page, url: str, name: str) -> None:
    page.goto(url)
    page.get_by_label("Name").fill(name)
    page.get_by_label("Password").fill(password_of(name))
    page.get_by_role("button", name="Log in").click()


def _canvas(page) -> dict:
    boxes = [c.bounding_box() for c in page.locator("canvas").all()]
    return max((b for b in boxes if b), key=lambda b: b["width"] * b["height"])


def _drag(page, fx0: float, fy0: float, fx1: float, fy1: float) -> None:
    """Draw a box between two points given as fractions of the canvas (the image sits in its middle)."""
    for btn in page.locator(".mantine-Notification-root button").all():
        try:
            btn.click(timeout=1000)
        except Exception:  # noqa: BLE001 - it may have closed itself meanwhile
            pass
    page.get_by_role("button", name="Box", exact=True).click()  # a new box selects the Stem tool
    c = _canvas(page)
    a = (c["x"] + fx0 * c["width"], c["y"] + fy0 * c["height"])
    b = (c["x"] + fx1 * c["width"], c["y"] + fy1 * c["height"])
    page.mouse.move(*a)
    page.mouse.down()
    page.mouse.move(a[0] + (b[0] - a[0]) * 0.1, a[1] + (b[1] - a[1]) * 0.1, steps=3)
    page.mouse.move(*b, steps=12)
    page.mouse.up()


def _counts_text(page) -> str:
    loc = page.get_by_text(re.compile(r"of \d+ labelled"))
    wait_for(lambda: loc.count() > 0, timeout=60, what="the progress counts")
    return loc.first.locator("xpath=..").inner_text()  # the bold count and the states after it


def _queue(page, summary: str) -> tuple[str, str]:
    """(the Disputes panel's summary, the first entry of its queue) once the summary says ``summary``."""
    loc = page.get_by_text(re.compile(r"\d+ open"))
    text = wait_for(lambda: loc.count() > 0 and summary in (t := loc.first.locator("xpath=..").inner_text()) and t,
                    timeout=60, what=f"the dispute queue saying {summary!r}")
    queue = page.locator("xpath=//label[normalize-space(.)='Queue']/ancestor::*[.//input][1]//input").first
    return text, queue.input_value()


def _alice_heads(project: Path) -> dict[int, int]:
    with Project.open(project) as p:
        return {r.id: len(h.fruits) for r in p.page() if (h := p.head(r.id, "alice")) is not None}


def test_two_annotate_processes_share_one_postgres_project(tmp_path: Path, pg_cluster) -> None:
    from playwright.sync_api import sync_playwright

    if not Path(CHROMIUM).exists():
        pytest.fail("Debian's chromium is required for the browser tests: apt-get install -y chromium")
    proj = tmp_path / "proj"
    for i in range(3):
        write_jpeg(proj / "images" / f"im_{i}.jpg", 640, 640, i)
    with Project.init(proj, [proj / "images"], progress=False, db=pg_cluster.new_schema()) as p:
        p.add_user("alice", "annotator", password_of("alice"))
        p.add_user("rita", "reviewer", password_of("rita"))
        first = p.page()[0].id
    servers: list[AnnotateProcess] = []
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    try:
        for _ in range(2):  # appended one by one: a server that fails to start never orphans the other
            servers.append(AnnotateProcess(proj))
        with sync_playwright() as pw:
            browser = launch_browser(pw)
            try:
                pages = []
                for s in servers:  # alice in two windows, each on its own server process
                    page = browser.new_context(viewport=VIEWPORT).new_page()
                    _login(page, s.url, "alice")
                    assert "0 of 3 labelled" in _counts_text(page)
                    pages.append(page)
                page_a, page_b = pages
                time.sleep(1.0)  # both windows show their first image
                # A saves a box through server 1
                _drag(page_a, 0.42, 0.42, 0.48, 0.50)
                wait_for(lambda: _alice_heads(proj) == {first: 1}, timeout=30, what="A's box in the store")
                # B, on server 2, still holds the version before A's box: refused, and it reloads
                _drag(page_b, 0.52, 0.52, 0.58, 0.60)
                wait_for(lambda: page_b.get_by_text("Reloaded").count() > 0, timeout=30,
                         what="window B told its edit was refused")
                page_b.screenshot(path=str(ARTIFACTS / "two_processes_b_reloaded.png"))
                time.sleep(0.5)
                assert _alice_heads(proj) == {first: 1}  # A's work was not overwritten
                # now B builds on A's box: its save keeps both
                _drag(page_b, 0.52, 0.52, 0.58, 0.60)
                wait_for(lambda: _alice_heads(proj) == {first: 2}, timeout=30, what="B's box on top of A's")
                # and A, stale in its turn, is refused by server 1
                _drag(page_a, 0.30, 0.30, 0.36, 0.38)
                wait_for(lambda: page_a.get_by_text("Reloaded").count() > 0, timeout=30,
                         what="window A told its edit was refused")
                time.sleep(0.5)
                assert _alice_heads(proj) == {first: 2}
                with Project.open(proj) as p:
                    assert [e["action"] for e in p.audit_log(first)].count("save") == 2
                    counts = p.status_counts()
                    assert counts["labelled"] == 1 and counts == p.status_counts(exact=True)
                    # a reviewer elsewhere opens a dispute: both servers count it
                    did = p.open_dispute(first, "iou", {"note": "from another machine"},
                                         p.head(first, "alice").id, None, 3)
                    assert [d.id for d in p.disputes()] == [did]
                texts = []
                for page in pages:
                    page.reload()
                    texts.append(wait_for(lambda page=page: (t := _counts_text(page)) and "disputed 1" in t and t,
                                          timeout=60, what="the counts after the dispute"))
                assert texts[0] == texts[1] and "1 of 3 labelled" in texts[0], texts
                page_a.screenshot(path=str(ARTIFACTS / "two_processes_a_counts.png"))
                # the dispute queue: a second, more urgent dispute; a reviewer on each server sees
                # the same queue in the same order, and a resolution made elsewhere in both
                with Project.open(proj) as p:
                    second = p.page()[1].id
                    urgent = p.open_dispute(second, "occluded_keypoint", {}, p.save(second, "alice", [], None).id,
                                            None, 100)
                reviewers = []
                for s in servers:
                    page = browser.new_context(viewport=VIEWPORT).new_page()
                    _login(page, s.url, "rita")
                    _counts_text(page)
                    page.get_by_text("Disputes", exact=True).first.click()  # the folder starts closed
                    reviewers.append(page)
                queues = [_queue(page, "2 open") for page in reviewers]
                assert queues[0] == queues[1] and queues[0][1].startswith(f"#{urgent} occluded keypoint"), queues
                with Project.open(proj) as p:
                    p.resolve_dispute(did, "rita", [f.model_dump() for f in p.head(first, "alice").fruits], "fine")
                for page in reviewers:
                    page.get_by_role("button", name="Refresh queue").click()
                queues = [_queue(page, "1 open") for page in reviewers]
                assert queues[0] == queues[1] and queues[0][1].startswith(f"#{urgent} "), queues
                reviewers[1].screenshot(path=str(ARTIFACTS / "two_processes_b_queue.png"))
            finally:
                browser.close()
    finally:
        for s in servers:
            s.stop()
    for s in servers:
        assert "Traceback" not in "".join(s.lines), "".join(s.lines)
