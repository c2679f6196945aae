"""The browser harness for the app's tests and benchmark: a real app, a real chromium.

``make_project`` copies ``sample_data/`` (or, while it is missing, writes a few real JPEGs
in the same layout); ``AppUnderTest`` runs the real :class:`app.server.AnnotateApp` on a
free loopback port in this process, so tests can read the store and the server's view of
each client; ``browser`` launches Debian's chromium through playwright (never
``playwright install``).
"""

from __future__ import annotations

import shutil
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_data"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
ARTIFACTS = ROOT / "artifacts" / "app"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_jpeg(path: Path, width: int, height: int, seed: int) -> None:
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((height, width, 3), np.uint8)
    img[:] = rng.integers(40, 120, 3)
    for _ in range(6):
        c = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        axes = (int(rng.integers(20, width // 6)), int(rng.integers(20, height // 6)))
        cv2.ellipse(img, c, axes, float(rng.integers(0, 180)), 0, 360, tuple(int(x) for x in rng.integers(60, 255, 3)), -1)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 90])


def make_project(dst: Path, n_small: int = 4, n_large: int = 3) -> Path:
    """A fresh project folder; sample_data/ when it is there, else generated JPEGs."""
    if (SAMPLE / "images").is_dir() and any((SAMPLE / "images").iterdir()):
        shutil.copytree(SAMPLE, dst, ignore=shutil.ignore_patterns(".dfpe"))
        return dst
    for i in range(n_small):
        write_jpeg(dst / "images" / f"small_{i:02d}.jpg", 640, 640, i)
    for i in range(n_large):
        write_jpeg(dst / "images" / f"large_{i:02d}.jpg", 1920, 1080, 100 + i)
    return dst


def password_of(name: str) -> str:
    return f"{name}-pass-word"


class AppUnderTest:
    """The real app. ``users`` ({name: role}) makes accounts (password :func:`password_of`):
    then pages log in through the login page (:func:`login`); else the token URL opens it."""

    def __init__(self, project: Path, users: dict[str, str] | None = None, user: str | None = None) -> None:
        from app.server import AnnotateApp

        if users:
            from dfpe.store import Project

            with Project.open(project) as p:
                for name, role in users.items():
                    p.add_user(name, role, password_of(name))
        self.app = AnnotateApp(project, host="127.0.0.1", port=free_port(), user=user).start()

    @property
    def url(self) -> str:
        return self.app.url

    def sessions(self) -> list[Any]:
        return list(self.app.sessions.values())

    def session_named(self, name: str) -> Any:
        return next(s for s in self.sessions() if s.annotator == name)

    def stop(self) -> None:
        self.app.stop()


def wait_for(pred: Callable[[], Any], timeout: float = 20.0, what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout
    while True:
        try:
            v = pred()
        except (KeyError, StopIteration, AssertionError, IndexError, AttributeError):
            v = None
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f}s waiting for {what}")
        time.sleep(0.03)


def settled(session, quiet: float = 0.35, timeout: float = 10.0):
    """The camera once the browser has stopped moving it (wheel dolly is smoothed over ~50 ms)."""
    deadline = time.monotonic() + timeout
    last, since = None, time.monotonic()
    while time.monotonic() < deadline:
        cam = session.camera()
        key = (tuple(np.round(cam.position, 4)), cam.width, cam.height)
        if key != last:
            last, since = key, time.monotonic()
        elif time.monotonic() - since >= quiet:
            return cam
        time.sleep(0.02)
    return session.camera()


def settles_where(session, ok, what: str, timeout: float = 30.0):
    """The settled camera once ``ok(cam)`` holds for it. Under load the browser can pause a
    camera transition for longer than :func:`settled`'s quiet window (SwiftShader frames on
    two busy cores), so one settled reading may be a state on the way; this reads again
    until the camera rests where it should, and fails with the last reading if it never does."""
    last = []

    def rests_there():
        cam = settled(session, quiet=0.5, timeout=5.0)
        last[:] = [cam]
        return ok(cam) and cam

    try:
        return wait_for(rests_there, timeout=timeout, what=what)
    except AssertionError as exc:
        raise AssertionError(f"{exc}; last camera: position {last[0].position if last else None}") from None


def login(page: Any, app: "AppUnderTest", name: str, password: str | None = None) -> None:
    """Log ``page`` in as ``name`` through the login page, as a person would."""
    page.goto(app.app.base_url)
    page.get_by_label("Name").fill(name)
    page.get_by_label("Password").fill(password if password is not None else password_of(name))
    page.get_by_role("button", name="Log in").click()


def harness(workdir: Path, users: dict[str, str]) -> Any:
    """``app_and_browser`` with these accounts ({name: role})."""
    return app_and_browser(workdir, users=users)


def launch_browser(pw: Any) -> Any:
    return pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)


@contextmanager
def app_and_browser(workdir: Path, users: dict[str, str] | None = None) -> Iterator[dict[str, Any]]:
    """A temporary project, the real app serving it, and Debian's chromium driving it."""
    from playwright.sync_api import sync_playwright

    if not Path(CHROMIUM).exists():
        raise RuntimeError("Debian's chromium is required for the browser tests: apt-get install -y chromium")
    project = make_project(workdir / "proj")
    app = AppUnderTest(project, users=users)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    try:
        with sync_playwright() as pw:
            browser = launch_browser(pw)
            try:
                yield {"app": app, "browser": browser, "project": project}
            finally:
                browser.close()
    finally:
        app.stop()
