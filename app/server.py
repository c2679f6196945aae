"""The annotation server: one viser server over one project, one :class:`Session` per browser."""

from __future__ import annotations

import errno
import getpass
import logging
import secrets
import socket
import ssl
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dfpe.errors import DfpeError

from .images import ImageCache
from .model_runner import ModelRunner
from .training import TrainingJob

log = logging.getLogger("dfpe.app")

_APPS: list["AnnotateApp"] = []
LOOPBACK = ("127.0.0.1", "localhost", "::1")


class ServeError(DfpeError):
    """The server cannot start as asked (no accounts for a public address, a bad certificate)."""


class AnnotateApp:
    """``start()`` serves in the background (tests, benchmarks); ``serve_forever()`` for the CLI.

    Without accounts in the project the server opens only on loopback and only with its
    random ``token`` (in :attr:`url`); with accounts (``dfpe users``) it shows a login page.
    """

    def __init__(self, project_path: str | Path, host: str = "127.0.0.1", port: int = 8080, *,
                 token: str | None = None, user: str | None = None, certfile: str | Path | None = None,
                 keyfile: str | Path | None = None, origins: Sequence[str] = (), model: str = "default",
                 device: str | None = "cpu", verify: bool = True) -> None:
        from dfpe.store import Project

        self.project = Project.open(project_path, progress=True)
        self.host, self.port = host, port
        self.token = token or secrets.token_urlsafe(24)
        self.loopback_user = user or _os_user()
        self.certfile, self.keyfile = certfile, keyfile
        self.origins = tuple(origins)
        self.gate: Any = None
        self.images = ImageCache()
        self.model = ModelRunner(model, device=device, project=self.project, verify=verify)
        self.training = TrainingJob(self.project.root, on_change=lambda: self.broadcast("on_training"))
        self.sessions: dict[int, Any] = {}
        self._lock = threading.Lock()
        self._counts: tuple[float, dict[str, Any]] | None = None
        self._disputes: tuple[float, tuple[int, int], Any] | None = None
        self._settings: tuple[float, Any] | None = None
        self.server: Any = None

    # -- life cycle ---------------------------------------------------------------------------
    def start(self) -> "AnnotateApp":
        from .viser_hook import gated_server

        try:
            self.gate = self._make_gate()
            tls = self._ssl_context()
            if self.port:
                _require_free(self.host, self.port)
            self.server = gated_server(self.gate, host=self.host, port=self.port, ssl_context=tls,
                                       label="DFPE Studio", verbose=False)
            bound = self.server.get_port()
            if self.port and bound != self.port:  # viser walks on to the next free port: we do not
                self.server.stop()
                raise ServeError(_busy(self.host, self.port))
        except BaseException:
            self.project.close()
            raise
        self.port = self.server.get_port()
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False,
                                        show_share_button=False)
        self.server.scene.set_up_direction("-y")  # the image's "up": orbiting turns about its vertical
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        _APPS.append(self)
        return self

    def _make_gate(self) -> Any:
        from .gate import Gate

        loopback = self.host in LOOPBACK
        tls = self.certfile is not None
        if self.project.has_users():
            hosts = set(LOOPBACK) | {self.host}
            if self.host in ("0.0.0.0", "::", ""):
                hosts |= _own_names()
            hosts.discard("")
            hosts.discard("0.0.0.0")
            hosts.discard("::")
            return Gate(hosts=hosts, tls=tls, accounts=self.project, extra_origins=self.origins)
        if not loopback:
            raise ServeError(
                f"{self.project.root}: refusing to serve on {self.host}: the project has no accounts, so anyone "
                f"who can reach the address would own it. Add one first: dfpe users add {self.project.root} NAME "
                "--role admin (or serve on 127.0.0.1)")
        return Gate(hosts=LOOPBACK, tls=tls, token=self.token, loopback_user=self.loopback_user,
                    extra_origins=self.origins)

    def _ssl_context(self) -> ssl.SSLContext | None:
        if self.certfile is None and self.keyfile is None:
            return None
        if self.certfile is None:
            raise ServeError("--keyfile needs --certfile")
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        ctx.minimum_version = ssl.TLSVersion.TLSv1_2
        try:
            ctx.load_cert_chain(str(self.certfile), None if self.keyfile is None else str(self.keyfile))
        except (OSError, ssl.SSLError) as exc:
            raise ServeError(f"{self.certfile}: cannot load the TLS certificate/key ({exc})") from exc
        return ctx

    @property
    def base_url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::", "") else self.host
        host = f"[{host}]" if ":" in host else host
        return f"{'https' if self.certfile else 'http'}://{host}:{self.port}/"

    @property
    def url(self) -> str:
        """What to open: with the token in token mode (it becomes a cookie), else the login page."""
        if self.gate is not None and self.gate.mode == "token":
            return f"{self.base_url}?token={self.token}"
        return self.base_url

    def serve_forever(self) -> None:
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def stop(self) -> None:
        self.training.stop()
        for s in list(self.sessions.values()):
            s.close()
        self.sessions.clear()
        if self.server is not None:
            self.server.stop()
        self.images.close()
        self.project.close()
        if self in _APPS:
            _APPS.remove(self)

    # -- clients ------------------------------------------------------------------------------
    def identity_of(self, client: Any) -> Any:
        from .viser_hook import connection_of

        return self.gate.identity_of(connection_of(self.server, client.client_id))

    def _connect(self, client: Any) -> None:
        from .actions import register_hotkeys
        from .session import Session

        identity = self.identity_of(client)
        if identity is None:  # the gate let no such connection through; never serve one
            log.error("client %s: no identity from the gate: not served", client.client_id)
            return
        try:
            session = Session(self, client, identity)
            register_hotkeys(session)
        except Exception:  # noqa: BLE001 - one bad client must not stop the server
            log.exception("client %s: could not set up", client.client_id)
            return
        with self._lock:
            self.sessions[client.client_id] = session
        session.run(session.start)
        log.info("client %s connected", client.client_id)

    def _disconnect(self, client: Any) -> None:
        with self._lock:
            session = self.sessions.pop(client.client_id, None)
        if session is not None:
            session.close()
        log.info("client %s disconnected", client.client_id)

    def broadcast(self, hook: str) -> None:
        """Run a panel hook (e.g. ``on_model``) on every client's own worker."""
        with self._lock:
            sessions = list(self.sessions.values())
        for s in sessions:
            s.run(lambda s=s: s.emit(hook))

    # -- shared, cached project facts ---------------------------------------------------------
    def counts(self, max_age: float = 1.0) -> dict[str, Any]:
        now = time.monotonic()
        cached = self._counts
        if cached is None or now - cached[0] > max_age:
            try:
                self._counts = cached = (now, self.project.status_counts())
            except Exception:  # noqa: BLE001
                log.exception("status counts failed")
                return {} if cached is None else cached[1]
        return cached[1]

    def open_disputes(self, limit: int, tier: int, max_age: float = 1.0, fresh: bool = False) -> tuple[list[Any], dict[str, int]]:
        """The open dispute queue (its first ``limit``) and its breakdown by cause, shared by
        every tab for ``max_age`` s: each image switch redrew it, three statements (three round
        trips on PostgreSQL) per switch per tab. ``fresh``: read now (after a change, on request)."""
        now = time.monotonic()
        cached = self._disputes
        if fresh or cached is None or cached[1] != (limit, tier) or now - cached[0] > max_age:
            got = (self.project.disputes("open", limit=limit), self.project.dispute_breakdown("open", tier))
            self._disputes = cached = (now, (limit, tier), got)
        return cached[2]

    def settings(self, max_age: float = 5.0) -> Any:
        now = time.monotonic()
        if self._settings is None or now - self._settings[0] > max_age:
            self._settings = (now, self.project.settings)
        return self._settings[1]


def _busy(host: str, port: int) -> str:
    return (f"port {port} on {host} is already in use (another dfpe annotate, or another program); "
            f"stop it or choose another with --port. Not moving on to another port by itself: a tab left "
            f"open on {port} would then show a different project")


def _require_free(host: str, port: int) -> None:
    """Refuse a port something already listens on (viser would quietly take the next one).

    ``SO_REUSEADDR`` as the server itself binds, so a port left in TIME_WAIT by a server
    that just stopped still counts as free; Linux refuses it for a port in LISTEN."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    bind_host = {"localhost": "127.0.0.1", "": "0.0.0.0"}.get(host, host)
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((bind_host, port))
        except OSError as exc:
            if exc.errno in (errno.EADDRINUSE, errno.EACCES):
                raise ServeError(_busy(host, port) if exc.errno == errno.EADDRINUSE else
                                 f"port {port} on {host}: not allowed ({exc.strerror}); choose another with --port") from None
            raise


def _own_names() -> set[str]:
    """This machine's names and addresses (for the Host/Origin allowlist of a 0.0.0.0 server)."""
    names = {socket.gethostname(), socket.getfqdn()}
    for n in list(names):
        try:
            names |= set(socket.gethostbyname_ex(n)[2])
        except OSError:
            pass
    return {n for n in names if n}


def _os_user() -> str:
    from dfpe.store.users import NAME_RE

    try:
        name = getpass.getuser()
    except Exception:  # noqa: BLE001 - no user name in this environment
        name = ""
    return name if NAME_RE.match(name) and name.lower() != "consensus" else "admin"


def session_of_client(client_id: int) -> Any:
    for app in _APPS:
        s = app.sessions.get(client_id)
        if s is not None:
            return s
    raise KeyError(client_id)
