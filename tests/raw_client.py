"""A viser client without a browser: the ``websockets`` package, the gate's cookie, every frame kept.

It sends viser's first camera message (which makes viser call the app's connect hook), so
the server builds a real :class:`app.session.Session` for it; tests drive that session on
its own worker and read exactly what was sent to this client.
"""

from __future__ import annotations

import http.client
import json
import threading
import time
from typing import Any

import viser
from websockets.sync.client import connect

SUBPROTOCOL = f"viser-v{viser.__version__}"


def http_get(port: int, path: str, headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    c.request("GET", path, headers=headers or {})
    r = c.getresponse()
    return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()


def login_cookie(port: int, name: str, password: str) -> tuple[str | None, dict[str, Any]]:
    """Log in as the login page does (a websocket frame, then the ticket): (cookie or None, answer)."""
    with connect(f"ws://127.0.0.1:{port}/__dfpe/login", origin=f"http://127.0.0.1:{port}", open_timeout=10) as ws:
        ws.send(json.dumps({"user": name, "password": password}))
        answer = json.loads(ws.recv(timeout=20))
    if not answer.get("ok"):
        return None, answer
    status, headers, _ = http_get(port, f"/__dfpe/enter?ticket={answer['ticket']}")
    assert status == 303, status
    return headers["set-cookie"].split(";")[0], answer


def camera_message() -> bytes:
    from bench.soak import _camera_message

    return _camera_message()


class RawClient:
    """Connects with ``cookie``, keeps every frame in :attr:`frames` (a reader thread)."""

    def __init__(self, app: Any, cookie: str) -> None:
        self.app = app
        self.frames: list[bytes] = []
        before = set(app.sessions)
        self.ws = connect(f"ws://127.0.0.1:{app.port}/", additional_headers={"Cookie": cookie},
                          origin=f"http://127.0.0.1:{app.port}", subprotocols=[SUBPROTOCOL], open_timeout=10,
                          max_size=None)
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.ws.send(camera_message())
        deadline = time.monotonic() + 20
        while True:
            new = [s for k, s in list(app.sessions.items()) if k not in before]
            if new and new[0].image is not None:
                self.session = new[0]
                self.session.worker.idle()
                break
            if time.monotonic() > deadline:
                raise AssertionError("the raw client got no session")
            time.sleep(0.02)

    def _read(self) -> None:
        try:
            while True:
                m = self.ws.recv()
                with self._lock:
                    self.frames.append(m if isinstance(m, bytes) else m.encode())
        except Exception:  # noqa: BLE001 - closed
            return

    def run(self, fn: Any) -> None:
        """Run ``fn`` on the session's worker and wait until it and what it sent are done."""
        self.session.run(fn)
        self.session.worker.idle()
        time.sleep(0.3)  # viser flushes its per-client buffer in small windows

    def received(self) -> bytes:
        with self._lock:
            return b"".join(self.frames)

    def close(self) -> None:
        self.ws.close()


def decode_frame(frame: bytes) -> tuple[list[dict[str, Any]], list[bytes]]:
    """viser 1.1.1's wire format: sizes, zstd-compressed msgpack, 8-byte-aligned binary buffers."""
    import msgspec
    import zstandard

    size, csize = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
    inner = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(frame[16:16 + csize], max_output_size=size))
    buffers, off = [], 16 + csize
    for n in inner.get("binaryBufferLengths", ()):
        off += (8 - off % 8) % 8
        buffers.append(frame[off:off + n])
        off += n
    return list(inner.get("messages", ())), buffers


def numbers_and_text(frames: list[bytes]) -> tuple[Any, str]:
    """Every number a client was sent (msgpack values, and binary buffers read as float32) and all its text."""
    import numpy as np

    nums: list[float] = []
    texts: list[str] = []

    def walk(v: Any) -> None:
        if isinstance(v, bool):
            return
        if isinstance(v, (int, float)):
            nums.append(float(v))
        elif isinstance(v, str):
            texts.append(v)
        elif isinstance(v, dict):
            for x in v.values():
                walk(x)
        elif isinstance(v, (list, tuple)):
            for x in v:
                walk(x)

    arrays = [np.zeros(0, np.float32)]
    for f in frames:
        messages, buffers = decode_frame(f)
        walk(messages)
        for b in buffers:
            if len(b) % 4 == 0:
                arrays.append(np.frombuffer(b, np.float32))
    arr = np.concatenate([np.asarray(nums, np.float64), *[a.astype(np.float64) for a in arrays]])
    return arr[np.isfinite(arr)], "\n".join(texts)
