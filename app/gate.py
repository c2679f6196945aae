"""The closed door in front of viser: who may open the app, checked in the HTTP handshake.

Every HTTP request and websocket upgrade passes :meth:`Gate.process_request` before viser
sees it (:mod:`app.viser_hook`), so a refused connection gets one HTTP error and never a
websocket frame. Two modes:

* **token** (loopback, no accounts): ``/?token=…`` (printed by ``dfpe annotate``, as Jupyter
  does) is exchanged for a session cookie; the person is the OS user (or ``--user``), admin.
* **accounts** (``dfpe users``): a login page; the credentials travel in a websocket frame to
  ``/__dfpe/login`` (viser's HTTP layer answers GET only), the answer is a one-use ticket that
  ``/__dfpe/enter`` turns into the cookie. Failed logins are throttled per name and per address.

The cookie is ``HttpOnly; SameSite=Strict`` (``Secure`` under TLS), signed with a secret that
lives only in this process, and expires; ``/__dfpe/logout`` revokes it and drops its sockets.
Host and Origin must be in an exact allowlist (DNS rebinding, cross-site websockets).
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import hmac
import html
import http
import json
import logging
import secrets
import threading
import time
import weakref
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qs, urlsplit

from websockets.datastructures import Headers
from websockets.http11 import Response

log = logging.getLogger("dfpe.app")

PREFIX = "/__dfpe/"
LOGIN_WS = PREFIX + "login"
ENTER = PREFIX + "enter"
LOGOUT = PREFIX + "logout"
#: A session cookie's life (seconds).
SESSION_TTL = 12 * 3600.0
TICKET_TTL = 60.0
#: Failed logins allowed (per name, per address) before each further try waits 2^k s (≤ 5 min).
FREE_FAILURES = 5
MAX_LOCK_S = 300.0


@dataclass(frozen=True)
class Identity:
    """A person the gate let in; ``sid`` names their login session in the audit log."""

    user: str
    role: str
    sid: str
    peer: str
    mode: str  # "token" | "accounts"
    issued: float = 0.0  # when the cookie was issued (epoch s)


class Throttle:
    """Failed attempts per key; after ``FREE_FAILURES`` each one locks the key a doubling while."""

    def __init__(self, free: int = FREE_FAILURES, max_lock: float = MAX_LOCK_S) -> None:
        self.free, self.max_lock = free, max_lock
        self._fails: dict[str, tuple[int, float]] = {}
        self._lock = threading.Lock()

    def wait_s(self, key: str, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        with self._lock:
            n, until = self._fails.get(key, (0, 0.0))
        return max(0.0, until - now)

    #: Keys kept at most (a flood of made-up names must not grow the server without bound).
    MAX_KEYS = 10_000

    def fail(self, key: str, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        with self._lock:
            if len(self._fails) >= self.MAX_KEYS:  # forget the keys no longer locked
                self._fails = {k: v for k, v in self._fails.items() if v[1] > now}
            n, _ = self._fails.get(key, (0, 0.0))
            n += 1
            lock = 0.0 if n < self.free else min(2.0 ** (n - self.free), self.max_lock)
            self._fails[key] = (n, now + lock)

    def ok(self, key: str) -> None:
        with self._lock:
            self._fails.pop(key, None)


def _b64(s: str) -> str:
    return base64.urlsafe_b64encode(s.encode()).decode().rstrip("=")


def _unb64(s: str) -> str:
    return base64.urlsafe_b64decode(s + "=" * (-len(s) % 4)).decode()


class Gate:
    """``accounts``: a :class:`dfpe.store.Project` with users (else token mode with ``token``)."""

    def __init__(self, *, hosts: Iterable[str], tls: bool, token: str | None = None, accounts: Any = None,
                 loopback_user: str = "admin", extra_origins: Iterable[str] = (), ttl: float = SESSION_TTL) -> None:
        if accounts is None and not token:
            raise ValueError("the gate needs a token or accounts")
        self.hosts = {h.lower() for h in hosts}
        self.scheme = "https" if tls else "http"
        self.token = token
        self.accounts = accounts
        self.loopback_user = loopback_user
        self.extra_origins = {o.rstrip("/").lower() for o in extra_origins}
        self.ttl = ttl
        self._secret = secrets.token_bytes(32)
        self._revoked: dict[str, float] = {}
        self._tickets: dict[str, tuple[str, float]] = {}
        self._lock = threading.Lock()
        self.throttle = Throttle()
        self._identity: weakref.WeakKeyDictionary[Any, Identity] = weakref.WeakKeyDictionary()
        self.refused = 0  # handshakes refused (tests, logs)

    @property
    def mode(self) -> str:
        return "token" if self.accounts is None else "accounts"

    # -- what viser calls ----------------------------------------------------------------
    def identity_of(self, connection: Any) -> Identity | None:
        return None if connection is None else self._identity.get(connection)

    def wrap_handler(self, inner: Callable[[Any], Any]) -> Callable[[Any], Any]:
        async def handler(connection: Any) -> None:
            if urlsplit(connection.request.path).path == LOGIN_WS:
                await self._login(connection)
                return
            if connection not in self._identity:  # cannot happen: process_request refused it
                await connection.close(1008, "not authenticated")
                return
            await inner(connection)

        return handler

    def process_request(self, connection: Any, request: Any, inner: Callable[[Any, Any], Any]) -> Response | None:
        try:
            resp = self._decide(connection, request, inner)
        except Exception:  # noqa: BLE001 - a bug here must refuse, never let through
            log.exception("gate: request refused after an error")
            resp = self._page(http.HTTPStatus.INTERNAL_SERVER_ERROR, "Error", "The server logged an error.")
        if resp is not None:
            resp.headers["X-Frame-Options"] = "DENY"
            resp.headers["Referrer-Policy"] = "no-referrer"
            resp.headers["X-Content-Type-Options"] = "nosniff"
            if resp.status_code >= 400:
                self.refused += 1
        return resp

    # -- the decision --------------------------------------------------------------------
    def _decide(self, connection: Any, request: Any, inner: Callable[[Any, Any], Any]) -> Response | None:
        headers = request.headers
        port = self._local_port(connection)
        hosts = headers.get_all("Host")
        if len(hosts) != 1 or len(headers.get_all("Origin")) > 1 or len(headers.get_all("Cookie")) > 1:
            return self._text(http.HTTPStatus.BAD_REQUEST, "bad request: one Host, at most one Origin and Cookie")
        host = hosts[0].lower()
        if not self._host_ok(host, port):
            return self._text(http.HTTPStatus.FORBIDDEN, f"forbidden: host {host!r} is not one of this server's names "
                              "(a name or address it should answer to: dfpe annotate --origin http://NAME:PORT)")
        url = urlsplit(request.path)
        path, query = url.path, parse_qs(url.query)
        upgrade = (headers.get("Upgrade") or "").lower() == "websocket"
        if upgrade:
            origin = (headers.get("Origin") or "").rstrip("/").lower()
            if not self._origin_ok(origin, port):
                log.warning("gate: websocket from origin %r refused", origin)
                return self._text(http.HTTPStatus.FORBIDDEN, "forbidden: cross-origin websocket")
        peer = _peer(connection)
        if upgrade and path == LOGIN_WS:
            return None if self.mode == "accounts" else self._text(http.HTTPStatus.NOT_FOUND, "not found")
        if path == LOGOUT:
            return self._logout(headers, port)
        if path == ENTER and not upgrade:
            return self._enter(query.get("ticket", [""])[0], peer, port)
        if self.mode == "token" and "token" in query and not upgrade:
            return self._token_login(query["token"][0], port)
        ident = self._session(headers, port, peer)
        if ident is None:
            if upgrade:
                return self._text(http.HTTPStatus.UNAUTHORIZED, "unauthorized")
            if path in ("/", "/index.html"):
                return self._login_page() if self.mode == "accounts" else self._token_page()
            return self._text(http.HTTPStatus.UNAUTHORIZED, "unauthorized")
        if path.startswith(PREFIX):
            return self._text(http.HTTPStatus.NOT_FOUND, "not found")
        if upgrade:
            self._identity[connection] = ident
            return None
        resp = inner(connection, request)
        if resp is not None:
            resp.headers["Cache-Control"] = "no-store"
        return resp

    def _local_port(self, connection: Any) -> int:
        sock = connection.transport.get_extra_info("sockname")
        return int(sock[1])

    def authorities(self, port: int) -> set[str]:
        out = set()
        for h in self.hosts:
            name = f"[{h}]" if ":" in h and not h.startswith("[") else h
            out.add(f"{name}:{port}")
            if (self.scheme, port) in (("http", 80), ("https", 443)):
                out.add(name)
        return out

    def _host_ok(self, host: str, port: int) -> bool:
        return host in self.authorities(port) or any(urlsplit(o).netloc == host for o in self.extra_origins)

    def _origin_ok(self, origin: str, port: int) -> bool:
        return origin in {f"{self.scheme}://{a}" for a in self.authorities(port)} or origin in self.extra_origins

    # -- cookies -------------------------------------------------------------------------
    def cookie_name(self, port: int) -> str:
        return f"dfpe_session_{port}"  # cookies ignore the port: two servers on one host must not clash

    def issue(self, user: str, port: int) -> str:
        sid = secrets.token_hex(8)
        iat_ms = int(time.time() * 1000) + 1  # rounded up: never "before" a password change it follows
        body = f"v1.{sid}.{_b64(user)}.{iat_ms}.{iat_ms // 1000 + int(self.ttl)}"
        return f"{body}.{self._sign(body)}"

    def _sign(self, body: str) -> str:
        return hmac.new(self._secret, body.encode(), hashlib.sha256).hexdigest()

    def _cookie_header(self, value: str, port: int, max_age: int) -> str:
        secure = "; Secure" if self.scheme == "https" else ""
        return f"{self.cookie_name(port)}={value}; Path=/; Max-Age={max_age}; HttpOnly; SameSite=Strict{secure}"

    def _cookie_value(self, headers: Any, port: int) -> str | None:
        name = self.cookie_name(port)
        for raw in headers.get_all("Cookie"):
            for part in raw.split(";"):
                k, _, v = part.strip().partition("=")
                if k == name:
                    return v
        return None

    def verify(self, value: str | None, peer: str = "") -> Identity | None:
        """The identity a cookie value proves, or None (bad signature, expired, revoked, gone)."""
        if not value:
            return None
        body, _, sig = value.rpartition(".")
        if not hmac.compare_digest(self._sign(body), sig):
            return None
        try:
            v, sid, user_b64, iat_s, exp_s = body.split(".", 4)
            user, iat, exp = _unb64(user_b64), int(iat_s) / 1000, float(exp_s)
        except ValueError:
            return None
        if v != "v1" or exp < time.time():
            return None
        with self._lock:
            if sid in self._revoked:
                return None
        if self.accounts is None:
            return Identity(user, "admin", sid, peer, "token", iat)
        row = self.accounts.user(user)
        if row is None or iat < row.pw_changed_at:
            return None
        return Identity(row.name, row.role, sid, peer, "accounts", iat)

    def still_valid(self, ident: Identity) -> bool:
        """Whether an open session may go on: not logged out, and (accounts) the user still
        exists with the same role and password as when the cookie was issued."""
        with self._lock:
            if ident.sid in self._revoked:
                return False
        if self.accounts is None:
            return True
        row = self.accounts.user(ident.user)
        return row is not None and row.role == ident.role and ident.issued >= row.pw_changed_at

    def _session(self, headers: Any, port: int, peer: str) -> Identity | None:
        return self.verify(self._cookie_value(headers, port), peer)

    def _set_cookie_and_go(self, user: str, port: int) -> Response:
        h = Headers()
        h["Location"] = "/"
        h["Set-Cookie"] = self._cookie_header(self.issue(user, port), port, int(self.ttl))
        h["Cache-Control"] = "no-store"
        h["Content-Length"] = "0"
        return Response(http.HTTPStatus.SEE_OTHER.value, "See Other", h, b"")

    def _token_login(self, given: str, port: int) -> Response:
        if self.token and hmac.compare_digest(given.encode(), self.token.encode()):
            return self._set_cookie_and_go(self.loopback_user, port)
        log.warning("gate: a wrong access token was tried")
        return self._page(http.HTTPStatus.FORBIDDEN, "Wrong token",
                          "This is not the access token of this server. Open the URL that "
                          "<code>dfpe annotate</code> printed in its terminal.")

    def _enter(self, ticket: str, peer: str, port: int) -> Response:
        with self._lock:
            got = self._tickets.pop(ticket, None) if ticket else None
        if got is None or got[1] < time.monotonic():
            return self._page(http.HTTPStatus.FORBIDDEN, "Login expired", 'Please <a href="/">log in</a> again.')
        return self._set_cookie_and_go(got[0], port)

    def _logout(self, headers: Any, port: int) -> Response:
        ident = self.verify(self._cookie_value(headers, port))
        if ident is not None:
            self.revoke(ident.sid)
        h = Headers()
        h["Location"] = "/"
        h["Set-Cookie"] = self._cookie_header("", port, 0)
        h["Content-Length"] = "0"
        return Response(http.HTTPStatus.SEE_OTHER.value, "See Other", h, b"")

    def revoke(self, sid: str) -> None:
        """End a login session: its cookie stops working and its open sockets are closed."""
        with self._lock:
            self._revoked[sid] = time.time() + self.ttl
            now = time.time()
            for k in [k for k, t in self._revoked.items() if t < now]:
                del self._revoked[k]
        for conn, ident in list(self._identity.items()):
            if ident.sid == sid:
                try:
                    asyncio.get_running_loop().create_task(conn.close(1008, "logged out"))
                except RuntimeError:
                    pass

    # -- login over a websocket frame ------------------------------------------------------
    async def _login(self, connection: Any) -> None:
        peer = _peer(connection)
        try:
            raw = await asyncio.wait_for(connection.recv(), timeout=30.0)
            msg = json.loads(raw)
            user, password = str(msg.get("user", ""))[:64], str(msg.get("password", ""))[:1024]
        except Exception:  # noqa: BLE001 - junk or silence: just close
            await connection.close(1008, "bad login message")
            return
        answer = await asyncio.get_running_loop().run_in_executor(None, self.try_login, user, password, peer)
        await connection.send(json.dumps(answer))
        await connection.close()

    def try_login(self, user: str, password: str, peer: str) -> dict[str, Any]:
        """``{"ok": True, "ticket": …}`` or ``{"ok": False, "error": …}`` (throttled per name and address)."""
        keys = (f"user:{user.lower()}", f"peer:{peer.rpartition(':')[0] or peer}")
        wait = max(self.throttle.wait_s(k) for k in keys)
        if wait > 0:
            log.warning("gate: login for %r from %s throttled (%.0f s)", user, peer, wait)
            return {"ok": False, "error": f"Too many failed logins; try again in {wait:.0f} s.", "retry_after": wait}
        row = self.accounts.verify_password(user, password) if self.accounts is not None else None
        if row is None:
            for k in keys:
                self.throttle.fail(k)
            log.warning("gate: failed login for %r from %s", user, peer)
            return {"ok": False, "error": "Wrong name or password."}
        for k in keys:
            self.throttle.ok(k)
        ticket = secrets.token_urlsafe(24)
        with self._lock:
            now = time.monotonic()
            for k in [k for k, (_, t) in self._tickets.items() if t < now]:
                del self._tickets[k]
            self._tickets[ticket] = (row.name, now + TICKET_TTL)
        log.info("gate: %s logged in from %s", row.name, peer)
        return {"ok": True, "ticket": ticket}

    # -- pages ---------------------------------------------------------------------------
    @staticmethod
    def _text(status: http.HTTPStatus, text: str) -> Response:
        body = (text + "\n").encode()
        h = Headers()
        h["Content-Type"] = "text/plain; charset=utf-8"
        h["Content-Length"] = str(len(body))
        h["Cache-Control"] = "no-store"
        return Response(status.value, status.phrase, h, body)

    @staticmethod
    def _page(status: http.HTTPStatus, title: str, body_html: str, script: str = "") -> Response:
        doc = (f"<!doctype html><html><head><meta charset='utf-8'><title>DFPE Studio – {html.escape(title)}</title>"
               "<style>body{font-family:system-ui,sans-serif;max-width:28em;margin:4em auto;color:#222}"
               "input,button{font-size:1em;padding:.4em;margin:.2em 0;width:100%;box-sizing:border-box}"
               "#msg{color:#b00}</style></head>"
               f"<body><h2>DFPE Studio</h2><h3>{html.escape(title)}</h3>{body_html}"
               f"{'<script>' + script + '</script>' if script else ''}</body></html>").encode()
        h = Headers()
        h["Content-Type"] = "text/html; charset=utf-8"
        h["Content-Length"] = str(len(doc))
        h["Cache-Control"] = "no-store"
        h["Content-Security-Policy"] = "default-src 'none'; style-src 'unsafe-inline'; script-src 'unsafe-inline'; " \
                                       "connect-src 'self'; form-action 'none'; frame-ancestors 'none'"
        return Response(status.value, status.phrase, h, doc)

    def _token_page(self) -> Response:
        return self._page(http.HTTPStatus.UNAUTHORIZED, "Access token needed",
                          "<p>This server only opens with its access token. Open the URL that "
                          "<code>dfpe annotate</code> printed in its terminal "
                          "(<code>…/?token=…</code>).</p>")

    def _login_page(self) -> Response:
        form = ("<form id='f'><label>Name<input id='u' name='u' autocomplete='username' required></label>"
                "<label>Password<input id='p' name='p' type='password' autocomplete='current-password' required>"
                "</label><button id='go' type='submit'>Log in</button></form><p id='msg'></p>")
        script = ("document.getElementById('f').onsubmit=function(e){e.preventDefault();"
                  "var m=document.getElementById('msg');m.textContent='';"
                  "var ws=new WebSocket((location.protocol==='https:'?'wss://':'ws://')+location.host+'"
                  + LOGIN_WS + "');"
                  "ws.onopen=function(){ws.send(JSON.stringify({user:document.getElementById('u').value,"
                  "password:document.getElementById('p').value}))};"
                  "ws.onmessage=function(ev){var r=JSON.parse(ev.data);if(r.ok){location.href='" + ENTER
                  + "?ticket='+encodeURIComponent(r.ticket)}else{m.textContent=r.error}};"
                  "ws.onerror=function(){m.textContent='Cannot reach the server.'}};")
        return self._page(http.HTTPStatus.OK, "Log in", form, script)


def _peer(connection: Any) -> str:
    addr = getattr(connection, "remote_address", None)
    if not addr:
        return ""
    return f"{addr[0]}:{addr[1]}"
