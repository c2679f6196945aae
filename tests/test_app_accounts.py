"""Accounts: ``dfpe users``, the login page's exchange, throttling, revocation, TLS, roles.

Everything goes through the real gate on a real port: a login is the login page's websocket
frame and ticket, a session is a real viser connection (tests/raw_client.py).
"""

from __future__ import annotations

import ssl
import subprocess

import pytest
from typer.testing import CliRunner
from websockets.exceptions import InvalidStatus

from dfpe.cli import app as cli
from dfpe.store import Project

from .app_harness import AppUnderTest, free_port, make_project, password_of, wait_for
from .raw_client import RawClient, http_get, login_cookie

USERS = {"ann": "annotator", "rev": "reviewer", "rev2": "reviewer", "boss": "admin"}


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    a = AppUnderTest(make_project(tmp_path_factory.mktemp("accounts") / "proj"), users=USERS)
    yield a
    a.stop()


def test_users_command_adds_lists_changes_and_removes(tmp_path):
    proj = make_project(tmp_path / "p")
    r = CliRunner()
    res = r.invoke(cli, ["users", "add", str(proj), "eve", "--role", "reviewer", "--password-stdin"],
                   input="correct horse battery\n")
    assert res.exit_code == 0, res.output
    with Project.open(proj) as p:
        (stored,) = p.db.conn.execute("SELECT pw_hash FROM users WHERE name = 'eve'").fetchone()
        assert stored.startswith("$argon2id$") and "correct horse" not in stored
        assert p.verify_password("eve", "correct horse battery").role == "reviewer"
        assert p.verify_password("eve", "wrong") is None
    assert "eve\treviewer" in r.invoke(cli, ["users", "list", str(proj)]).output
    for args, says in ((["add", str(proj), "eve", "--password-stdin"], "exists"),
                       (["add", str(proj), "x/y", "--password-stdin"], "user name"),
                       (["add", str(proj), "zed", "--role", "boss", "--password-stdin"], "role"),
                       (["add", str(proj), "zed", "--password-stdin"], "at least 8")):
        res = r.invoke(cli, ["users", *args], input="short\n" if "at least" in says else "long enough pw\n")
        assert res.exit_code == 1 and says in res.output, (args, res.output)
    res = r.invoke(cli, ["users", "passwd", str(proj), "eve", "--role", "admin", "--password-stdin"], input="new password 2\n")
    assert res.exit_code == 0 and "admin" in res.output
    res = r.invoke(cli, ["users", "remove", str(proj), "eve"])
    assert res.exit_code == 0
    assert "no users" in r.invoke(cli, ["users", "list", str(proj)]).output
    with Project.open(proj) as p:
        assert [e["action"] for e in p.audit_log() if e["action"].startswith("user_")] == \
            ["user_add", "user_passwd", "user_remove"]


def test_the_login_page_and_a_wrong_password_get_nothing(app):
    port = app.app.port
    status, headers, body = http_get(port, "/")
    assert status == 200 and b"Log in" in body and b"viser" not in body.lower()
    assert "frame-ancestors 'none'" in headers["content-security-policy"]
    status, headers, body = http_get(port, "/?token=" + app.app.token)  # no token mode with accounts
    assert "set-cookie" not in headers and b"Log in" in body
    cookie, answer = login_cookie(port, "ann", "not her password")
    assert cookie is None and answer["error"] == "Wrong name or password."
    cookie, _ = login_cookie(port, "nobody", "whatever it is")
    assert cookie is None
    assert http_get(port, "/__dfpe/enter?ticket=made-up")[0] == 403
    with pytest.raises(InvalidStatus) as e:
        RawClient(app.app, "dfpe_session_%d=v1.x.y.1.2.sig" % port)
    assert e.value.response.status_code == 401


def test_login_gives_a_cookie_once_and_logout_ends_it(app):
    port = app.app.port
    cookie, answer = login_cookie(port, "boss", password_of("boss"))
    assert cookie is not None
    assert http_get(port, f"/__dfpe/enter?ticket={answer['ticket']}")[0] == 403  # a ticket works once
    assert http_get(port, "/", {"Cookie": cookie})[0] == 200
    c = RawClient(app.app, cookie)
    try:
        assert c.session.identity.user == "boss" and c.session.annotator == "boss"
        status, headers, _ = http_get(port, "/__dfpe/logout", {"Cookie": cookie})
        assert status == 303 and "Max-Age=0" in headers["set-cookie"]
        wait_for(lambda: c.session.closed, what="the logged-out socket closed")
    finally:
        c.close()
    status, _, body = http_get(port, "/", {"Cookie": cookie})
    assert status == 200 and b"Log in" in body  # back to the login page: the cookie is dead
    with pytest.raises(InvalidStatus):
        RawClient(app.app, cookie)


def test_failed_logins_are_throttled_per_name(app):
    port = app.app.port
    for _ in range(5):
        assert login_cookie(port, "rev2", "guess guess")[0] is None
    cookie, answer = login_cookie(port, "rev2", password_of("rev2"))  # the right one, too soon
    assert cookie is None and "Too many failed logins" in answer["error"] and answer["retry_after"] > 0
    gate = app.app.gate
    gate.throttle.ok("user:rev2")
    gate.throttle.ok("peer:127.0.0.1")
    assert login_cookie(port, "rev2", password_of("rev2"))[0] is not None


def test_a_password_change_ends_the_old_cookie_and_the_open_page(app):
    port = app.app.port
    cookie, _ = login_cookie(port, "rev", password_of("rev"))
    assert http_get(port, "/", {"Cookie": cookie})[2][:200].find(b"Log in") < 0
    c = RawClient(app.app, cookie)
    try:
        s = c.session
        # what `dfpe users passwd` does, from another process: the same password, a new date
        with Project.open(app.app.project.root) as other:
            other.set_password("rev", password_of("rev"))
        assert b"Log in" in http_get(port, "/", {"Cookie": cookie})[2]  # the cookie is dead
        n = len(app.app.project.audit_log(limit=100000))
        c.run(lambda: s.next_needing_work())  # the open page's next action: refused, its socket closed
        wait_for(lambda: c.session.closed and c.session.client.client_id not in app.app.sessions,
                 what="the open page closed")
        assert len(app.app.project.audit_log(limit=100000)) == n
    finally:
        c.close()


def test_roles_are_checked_on_the_server(app):
    port = app.app.port
    project = app.app.project
    cookie, _ = login_cookie(port, "ann", password_of("ann"))
    c = RawClient(app.app, cookie)
    try:
        s = c.session
        panels = {type(p).__name__: p for p in s.panels}
        assert s.annotator == "ann"
        c.run(lambda: s.set_annotator("boss"))  # a user cannot act as another
        assert s.annotator == "ann"
        c.run(lambda: panels["ExportPanel"]._start())
        assert not (project.root / "exports").exists()
        assert not [e for e in project.audit_log(limit=100000) if e["action"] == "export"]
        c.run(lambda: panels["ReviewPanel"].set_mode("cross-verify"))
        assert panels["ReviewPanel"].mode == "off"
        c.run(panels["DisputesPanel"].refresh_queue)
        assert panels["DisputesPanel"]._rows == []
        # what she may do: label, under her own name, audited with her session and address
        from dfpe.schema import Box, Fruit, Orientation

        w, h = s.image.width, s.image.height
        fruit = Fruit(box=Box(x1=0.1 * w, y1=0.1 * h, x2=0.3 * w, y2=0.4 * h), orientation=Orientation.front)
        c.run(lambda: s.commit([fruit]))
        assert project.head(s.image.id, "ann").fruits[0].box == fruit.box
        row = [e for e in project.audit_log(s.image.id) if e["actor"] == "ann"][-1]
        assert row["session"] == f"{s.identity.sid}/{s.client.client_id}" and row["peer"].startswith("127.0.0.1:")
    finally:
        c.close()


def test_a_public_address_needs_accounts_and_tls_serves_https(tmp_path):
    from app.server import AnnotateApp, ServeError

    proj = make_project(tmp_path / "p")
    with pytest.raises(ServeError, match="no accounts"):
        AnnotateApp(proj, host="0.0.0.0", port=free_port()).start()
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "1", "-subj", "/CN=127.0.0.1"], check=True, capture_output=True, timeout=60)
    with Project.open(proj) as p:
        p.add_user("tls", "admin", "tls-password")
    a = AnnotateApp(proj, port=free_port(), certfile=cert, keyfile=key).start()
    try:
        assert a.url.startswith("https://127.0.0.1:")
        import http.client

        ctx = ssl.create_default_context(cafile=str(cert))
        ctx.check_hostname = False
        conn = http.client.HTTPSConnection("127.0.0.1", a.port, context=ctx, timeout=10)
        conn.request("GET", "/")
        r = conn.getresponse()
        assert r.status == 200 and b"Log in" in r.read()
        import json

        from websockets.sync.client import connect

        with connect(f"wss://127.0.0.1:{a.port}/__dfpe/login", origin=f"https://127.0.0.1:{a.port}", ssl=ctx) as ws:
            ws.send(json.dumps({"user": "tls", "password": "tls-password"}))
            ticket = json.loads(ws.recv(timeout=20))["ticket"]
        conn = http.client.HTTPSConnection("127.0.0.1", a.port, context=ctx, timeout=10)
        conn.request("GET", f"/__dfpe/enter?ticket={ticket}")
        r = conn.getresponse()
        assert r.status == 303 and "Secure" in r.getheader("Set-Cookie")
        with pytest.raises(Exception):  # plain http on the TLS port: no answer
            http_get(a.port, "/")
    finally:
        a.stop()
    with pytest.raises(ServeError, match="cannot load"):
        AnnotateApp(proj, port=free_port(), certfile=tmp_path / "missing.pem").start()


def test_the_throttle_doubles_and_forgets_expired_keys():
    from app.gate import Throttle

    t = Throttle(free=3, max_lock=10.0)
    for i in range(3):
        assert t.wait_s("k", now=100.0) == 0.0
        t.fail("k", now=100.0)
    assert t.wait_s("k", now=100.0) == pytest.approx(1.0)
    t.fail("k", now=101.0)
    assert t.wait_s("k", now=101.0) == pytest.approx(2.0)
    for _ in range(10):
        t.fail("k", now=103.0)
    assert t.wait_s("k", now=103.0) == pytest.approx(10.0)  # capped
    t.MAX_KEYS = 5
    for i in range(20):
        t.fail(f"name{i}", now=200.0)
    assert len(t._fails) <= 6


def test_a_team_server_answers_only_to_its_names_and_given_origins(tmp_path):
    from app.server import AnnotateApp

    proj = make_project(tmp_path / "p")
    with Project.open(proj) as p:
        p.add_user("lead", "admin", "lead-password")
    a = AnnotateApp(proj, host="0.0.0.0", port=free_port(), origins=["http://annotate.lab:8443"]).start()
    try:
        assert a.gate.mode == "accounts"
        port = a.port
        assert http_get(port, "/")[0] == 200  # Host 127.0.0.1:port
        assert http_get(port, "/", {"Host": "annotate.lab:8443"})[0] == 200
        status, _, body = http_get(port, "/", {"Host": f"evil.example:{port}"})
        assert status == 403 and b"--origin" in body
        cookie, _ = login_cookie(port, "lead", "lead-password")
        from websockets.sync.client import connect

        from .raw_client import SUBPROTOCOL

        with connect(f"ws://127.0.0.1:{port}/", additional_headers={"Cookie": cookie},
                     origin="http://annotate.lab:8443", subprotocols=[SUBPROTOCOL], open_timeout=5) as ws:
            assert ws.recv(timeout=10)
        with pytest.raises(InvalidStatus) as e:
            connect(f"ws://127.0.0.1:{port}/", additional_headers={"Cookie": cookie},
                    origin="http://annotate.lab:9999", subprotocols=[SUBPROTOCOL], open_timeout=5)
        assert e.value.response.status_code == 403
        with pytest.raises(InvalidStatus) as e:  # two Host headers: refused, not guessed
            connect(f"ws://127.0.0.1:{port}/", additional_headers={"Cookie": cookie, "Host": "annotate.lab:8443"},
                    origin="http://annotate.lab:8443", subprotocols=[SUBPROTOCOL], open_timeout=5)
        assert e.value.response.status_code == 400
    finally:
        a.stop()
