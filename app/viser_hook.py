"""Everything that reaches into viser's internals, in one place (viser is pinned to 1.1.1).

viser 1.1.1 serves its page and its websocket on one ``websockets.asyncio.server.serve`` and
checks neither Origin nor identity. The gate (:mod:`app.gate`) must run in that server's
opening handshake, before viser registers a client, so that a refused connection receives no
byte of scene or GUI. viser offers no hook there, so :func:`gated_server` builds the
``ViserServer`` while its background thread's call to ``serve`` is intercepted:

* ``process_request`` is wrapped: the gate answers (a refusal, the login page, a cookie) or
  lets viser's own static-file handler run;
* the connection handler is wrapped: the gate's own websocket endpoints (login) never reach
  viser, and every other connection is remembered with its identity;
* an ``ssl`` context is passed when TLS is configured;
* the share tunnel (``request_share_url``) is disabled on the instance.

``tests/test_app_gate.py::test_viser_internals_still_match`` fails when any of these moves.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import websockets.asyncio.server as ws_server

_ORIGINAL_SERVE = ws_server.serve
_HOOK = threading.local()
_PATCH_LOCK = threading.Lock()
#: The qualified name of viser's static-file ``process_request`` (checked: the hook only wraps that one).
VISER_HTTP_QUALNAME = "WebsockServer._background_worker.<locals>.viser_http_server"
VISER_HANDLER_QUALNAME = "WebsockServer._background_worker.<locals>.ws_handler"


class HookError(RuntimeError):
    """viser's internals are not what this hook was written for (a viser upgrade)."""


def _serve(handler: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    hook = getattr(_HOOK, "value", None)
    if hook is None:
        return _ORIGINAL_SERVE(handler, *args, **kwargs)
    inner = kwargs.get("process_request")
    if inner is None or getattr(inner, "__qualname__", "") != VISER_HTTP_QUALNAME \
            or getattr(handler, "__qualname__", "") != VISER_HANDLER_QUALNAME:
        hook["error"] = "viser's serve() call no longer looks like 1.1.1's"
        raise HookError(hook["error"])
    gate = hook["gate"]
    kwargs["process_request"] = lambda conn, req: gate.process_request(conn, req, inner)
    if hook.get("ssl") is not None:
        kwargs["ssl"] = hook["ssl"]
    hook["installed"] = True
    return _ORIGINAL_SERVE(gate.wrap_handler(handler), *args, **kwargs)


def _install_patch() -> None:
    with _PATCH_LOCK:
        if ws_server.serve is not _serve:
            ws_server.serve = _serve  # type: ignore[assignment]


def gated_server(gate: Any, *, host: str, port: int, ssl_context: Any = None, **kwargs: Any) -> Any:
    """A ``viser.ViserServer`` whose every HTTP request and websocket goes through ``gate``."""
    import viser
    from viser import infra

    _install_patch()
    hook: dict[str, Any] = {"gate": gate, "ssl": ssl_context}
    worker = infra.WebsockServer._background_worker

    def _hooked_worker(self: Any, ready_sem: Any) -> None:
        _HOOK.value = hook  # the serve() call happens on this (viser's) thread
        try:
            worker(self, ready_sem)
        except HookError:
            ready_sem.release()  # let the constructor return; it then raises
        finally:
            _HOOK.value = None

    with _PATCH_LOCK:  # one gated construction at a time: the class attribute is swapped
        infra.WebsockServer._background_worker = _hooked_worker  # type: ignore[method-assign]
        try:
            server = viser.ViserServer(host=host, port=port, **kwargs)
        finally:
            infra.WebsockServer._background_worker = worker  # type: ignore[method-assign]
    if not hook.get("installed"):
        try:
            server.stop()
        finally:
            raise HookError(hook.get("error", "the gate could not be installed in viser's server"))
    _disable_share(server)
    return server


def _disable_share(server: Any) -> None:
    """viser routes a client's ShareUrlRequest to ``self.request_share_url``: refuse it."""
    import logging

    log = logging.getLogger("dfpe.app")

    def _refuse(*_a: Any, **_k: Any) -> None:
        server._dfpe_share_refused = getattr(server, "_dfpe_share_refused", 0) + 1
        log.warning("a client asked for viser's public share tunnel: refused")
        return None

    server.request_share_url = _refuse
    server._dfpe_share_refused = 0


def connection_of(server: Any, client_id: int) -> Any:
    """The websockets connection behind a viser client id (its request headers, its peer)."""
    return server._websock_server._live_connections.get(client_id)


def close_client(server: Any, client_id: int, reason: str = "session ended") -> None:
    """Close one client's websocket from any thread (its page then shows viser's reconnect)."""
    import asyncio

    ws = server._websock_server
    conn, loop = ws._live_connections.get(client_id), ws._background_event_loop
    if conn is not None and loop is not None:
        asyncio.run_coroutine_threadsafe(conn.close(1008, reason), loop)
