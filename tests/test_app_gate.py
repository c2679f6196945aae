"""The closed door: nothing of the app reaches a connection the gate did not let in.

A raw websocket client (the ``websockets`` package viser itself uses) stands in for a
script; Debian's chromium on a second loopback port stands in for a hostile web page.
"""

from __future__ import annotations

import http.client
import http.server
import inspect
import threading
import time
from pathlib import Path

import msgspec
import pytest
import viser
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from .app_harness import CHROMIUM, AppUnderTest, free_port, launch_browser, make_project, wait_for

SUBPROTOCOL = f"viser-v{viser.__version__}"


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    a = AppUnderTest(make_project(tmp_path_factory.mktemp("gate") / "proj"))
    yield a
    a.stop()


def _get(port: int, path: str, headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    c.request("GET", path, headers=headers or {})
    r = c.getresponse()
    return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()


def _cookie(app) -> str:
    status, headers, _ = _get(app.app.port, f"/?token={app.app.token}")
    assert status == 303 and headers["location"] == "/"
    c = headers["set-cookie"]
    assert "HttpOnly" in c and "SameSite=Strict" in c
    return c.split(";")[0]


def _frames(port: int, headers: dict[str, str], origin: str | None, listen: float = 2.0) -> list[bytes]:
    """Every frame a raw client gets in ``listen`` seconds; raises InvalidStatus when refused."""
    got: list[bytes] = []
    with connect(f"ws://127.0.0.1:{port}/", additional_headers=headers, origin=origin,
                 subprotocols=[SUBPROTOCOL], open_timeout=5) as ws:
        deadline = time.monotonic() + listen
        while time.monotonic() < deadline:
            try:
                got.append(ws.recv(timeout=max(0.05, deadline - time.monotonic())))
            except TimeoutError:
                break
    return got


def test_viser_internals_still_match():
    """What app/viser_hook.py relies on; a viser upgrade that moves any of it fails here."""
    from viser import infra

    from app import viser_hook

    assert viser.__version__ == "1.1.1"
    worker = infra.WebsockServer._background_worker
    assert list(inspect.signature(worker).parameters) == ["self", "ready_sem"]
    nested = {c.co_qualname for c in worker.__code__.co_consts if inspect.iscode(c)}
    assert viser_hook.VISER_HTTP_QUALNAME in nested and viser_hook.VISER_HANDLER_QUALNAME in nested
    src = inspect.getsource(worker)
    assert "websockets.asyncio.server.serve(" in src and "process_request=" in src
    assert "self._live_connections[client_id] = connection" in src
    assert "self._background_event_loop = event_loop" in src
    assert "self.request_share_url" in inspect.getsource(viser.ViserServer.__init__)


def test_no_cookie_no_frame_and_the_page_is_shut(app):
    port = app.app.port
    with pytest.raises(InvalidStatus) as e:
        _frames(port, {}, f"http://127.0.0.1:{port}")
    assert e.value.response.status_code == 401
    status, _, body = _get(port, "/")
    assert status == 401 and b"token" in body and b"viser" not in body.lower()
    assert _get(port, "/index.html")[0] == 401
    assert app.sessions() == []


def test_a_wrong_token_or_forged_cookie_gets_nothing(app):
    port = app.app.port
    status, headers, _ = _get(port, "/?token=not-the-token")
    assert status == 403 and "set-cookie" not in headers
    real = _cookie(app)
    name, _, value = real.partition("=")
    forged = f"{name}={value[:-4]}0000"  # a broken signature
    other_server = f"{name}=v1.0123456789abcdef.YWRtaW4.1.99999999999.{'0' * 64}"
    for cookie in (forged, other_server, f"dfpe_session_1={value}"):
        with pytest.raises(InvalidStatus) as e:
            _frames(port, {"Cookie": cookie}, f"http://127.0.0.1:{port}")
        assert e.value.response.status_code == 401
        assert _get(port, "/", {"Cookie": cookie})[0] == 401
    assert app.sessions() == []


def test_the_cookie_from_another_origin_or_host_is_refused(app):
    port = app.app.port
    cookie = _cookie(app)
    for origin in ("http://evil.example", f"http://127.0.0.1:{port + 1}", f"https://127.0.0.1:{port}", None):
        with pytest.raises(InvalidStatus) as e:
            _frames(port, {"Cookie": cookie}, origin)
        assert e.value.response.status_code == 403
    # DNS rebinding: the right address under another name
    assert _get(port, "/", {"Cookie": cookie, "Host": f"evil.example:{port}"})[0] == 403
    assert app.sessions() == []


def test_the_token_cookie_opens_a_session_and_the_share_tunnel_stays_shut(app):
    port = app.app.port
    cookie = _cookie(app)
    assert _get(port, "/", {"Cookie": cookie})[0] == 200
    with connect(f"ws://127.0.0.1:{port}/", additional_headers={"Cookie": cookie}, origin=f"http://127.0.0.1:{port}",
                 subprotocols=[SUBPROTOCOL], open_timeout=5) as ws:
        assert ws.recv(timeout=10)  # viser speaks
        ws.send(msgspec.msgpack.encode({"type": "ShareUrlRequest"}))
        wait_for(lambda: app.app.server._dfpe_share_refused == 1, what="the share request refused")
        assert app.app.server._share_tunnel is None


EVIL = """<!doctype html><html><body><script>
var out = {opened: false, messages: 0, error: false, closed: null};
window.result = out;
var ws = new WebSocket("ws://127.0.0.1:%(port)d/", ["%(proto)s"]);
ws.binaryType = "arraybuffer";
ws.onopen = function () { out.opened = true; };
ws.onmessage = function () { out.messages += 1; };
ws.onerror = function () { out.error = true; };
ws.onclose = function (e) { out.closed = e.code; document.title = "done"; };
</script></body></html>"""


@pytest.mark.browser
def test_a_page_from_another_origin_gets_no_session(app):
    from playwright.sync_api import sync_playwright

    if not Path(CHROMIUM).exists():
        pytest.fail("Debian's chromium is required: apt-get install -y chromium")
    port, evil_port = app.app.port, free_port()
    page_html = (EVIL % {"port": port, "proto": SUBPROTOCOL}).encode()

    class Evil(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(page_html)))
            self.end_headers()
            self.wfile.write(page_html)

        def log_message(self, *a):  # quiet
            pass

    evil = http.server.ThreadingHTTPServer(("127.0.0.1", evil_port), Evil)
    threading.Thread(target=evil.serve_forever, daemon=True).start()
    try:
        with sync_playwright() as pw:
            browser = launch_browser(pw)
            try:
                ctx = browser.new_context()
                victim = ctx.new_page()
                victim.goto(app.url)  # the victim has opened the app: the browser holds its cookie
                s = wait_for(lambda: app.sessions()[0], what="the victim's session")
                wait_for(lambda: s.image is not None, what="the victim's first image")
                assert s.identity.role == "admin" and s.identity.mode == "token"
                attacker = ctx.new_page()
                attacker.goto(f"http://127.0.0.1:{evil_port}/")
                attacker.wait_for_function("document.title === 'done'", timeout=20000)
                result = attacker.evaluate("window.result")
                assert result["opened"] is False and result["messages"] == 0, result
                assert len(app.sessions()) == 1  # only the victim's
            finally:
                browser.close()
    finally:
        evil.shutdown()
    wait_for(lambda: not app.sessions(), what="the victim's session closed")
