"""The app in headless chromium for the browser benches: one way to start it, wait for its
first image and take it all down again, whatever the bench does in between."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


@contextmanager
def browsed_app(project: Path, **app_kw: Any) -> Iterator[tuple[Any, Any, Any, Any]]:
    """(app, browser, page, session): ``AppUnderTest(project, **app_kw)`` with one tab open on
    it, the first image shown and the tab's worker idle; the browser and the app are closed
    on the way out."""
    from playwright.sync_api import sync_playwright

    from tests.app_harness import AppUnderTest, launch_browser, wait_for
    from tests.test_app_browser import VIEWPORT

    app = AppUnderTest(project, **app_kw)
    try:
        with sync_playwright() as pw:
            browser = launch_browser(pw)
            try:
                page = browser.new_page(viewport=VIEWPORT)
                page.goto(app.url)
                s = wait_for(lambda: app.sessions()[0], what="session")
                wait_for(lambda: s.image is not None, what="first image")
                s.worker.idle()
                yield app, browser, page, s
            finally:
                browser.close()
    finally:
        app.stop()
