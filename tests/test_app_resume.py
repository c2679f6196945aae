"""Resume after a reload, against a tab that answers when it likes.

The tab's answer (its localStorage) is a round trip that a silent or slow tab may never make,
so the first image goes up at once and the answer is acted on when it arrives: it moves a tab
still on its first image, never one whose user has moved on. The tab is a raw websocket
client (tests/raw_client.py) that answers viser's localStorage request by hand.
"""

from __future__ import annotations

import time

import msgspec
import pytest
from viser import _messages

from app import goto
from bench.soak import cookie_of

from .app_harness import AppUnderTest, make_project, wait_for
from .raw_client import RawClient, decode_frame


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    a = AppUnderTest(make_project(tmp_path_factory.mktemp("resume") / "proj"))
    yield a
    a.stop()


def messages_of(c: RawClient, kind: str) -> list[dict]:
    with c._lock:
        frames = list(c.frames)
    return [m for f in frames for m in decode_frame(f)[0] if m.get("type") == kind]


def answer(c: RawClient, request: dict, value: str | None) -> None:
    msg = _messages.LocalStorageGetItemResponseMessage(value=value, error=None, request_uuid=request["request_uuid"])
    c.ws.send(msgspec.msgpack.encode(msg.as_serializable_dict()))


def connect(app: AppUnderTest) -> tuple[RawClient, dict, float]:
    """A tab, the resume question it was asked, and how long its first image took."""
    t0 = time.monotonic()
    c = RawClient(app.app, cookie_of(app.app))
    took = time.monotonic() - t0
    req = wait_for(lambda: messages_of(c, "LocalStorageGetItemRequestMessage"), what="the resume question")[0]
    assert req["key"] == goto.storage_key(app.app.project, c.session.annotator)
    return c, req, took


def test_a_silent_tab_gets_its_first_image_at_once_and_a_later_answer_takes_it_back(app):
    rows = app.app.project.page("all", None, 0, 10)
    c, req, took = connect(app)
    try:
        assert took < 2.5, took  # the ask waits up to 3 s: it no longer holds up the first image
        assert c.session.image.id == rows[0].id
        answer(c, req, rows[3].path)
        wait_for(lambda: c.session.image.id == rows[3].id, what="the tab back on the image it showed last")
    finally:
        c.close()


def test_a_late_answer_does_not_take_a_user_who_moved_on_away(app):
    rows = app.app.project.page("all", None, 0, 10)
    c, req, _ = connect(app)
    try:
        c.run(lambda: c.session.step(1))  # the user moves on before the tab answers
        moved = c.session.image
        assert moved.id == rows[1].id
        answer(c, req, rows[3].path)
        wait_for(lambda: not c.session._resuming, what="the answer handled")
        c.session.worker.idle()
        assert c.session.image.id == moved.id
        # and the tab now remembers where the user went (held back while the answer was awaited)
        wait_for(lambda: any(m["value"] == moved.path for m in messages_of(c, "LocalStorageSetItemMessage")),
                 what="the moved-to image remembered")
    finally:
        c.close()
