"""One browser's callbacks, run one at a time in arrival order, off viser's event loop.

viser runs plain callbacks in a shared thread pool (no ordering: a drag "update" may run
before its "start") and async ones on the event loop (one slow callback stalls every
client). Each client therefore gets a :class:`SerialWorker`: viser-facing callbacks only
*post* here (non-blocking), the worker runs them in order, so an edit is saved before the
next is looked at. A flood is absorbed by coalescing (only the newest pending drag update
of a node is kept) and by a bounded queue; an exception is logged, never raised into viser.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any

log = logging.getLogger("dfpe.app")

#: Pending callbacks beyond which new ones are dropped (a flooding or stalled client).
MAX_PENDING = 512


class SerialWorker:
    def __init__(self, name: str, max_pending: int = MAX_PENDING,
                 on_exit: Callable[[], Any] | None = None) -> None:
        self.name = name
        self.on_exit = on_exit  # runs on the worker's thread as it ends (release its DB connection)
        self.max_pending = max_pending
        self._items: OrderedDict[Hashable, tuple[Callable[..., Any], tuple[Any, ...]]] = OrderedDict()
        self._cv = threading.Condition()
        self._seq = 0
        self._closed = False
        self._busy = False
        self.dropped = 0
        self._last_drop_log = 0.0
        self._thread = threading.Thread(target=self._run, name=f"dfpe-{name}", daemon=True)
        self._thread.start()

    def post(self, fn: Callable[..., Any], *args: Any, key: Hashable | None = None) -> bool:
        """Queue ``fn(*args)``; with ``key``, replace a pending call of the same key in place."""
        with self._cv:
            if self._closed:
                return False
            if key is not None and key in self._items:
                self._items[key] = (fn, args)
                return True
            if len(self._items) >= self.max_pending:
                self.dropped += 1
                now = time.monotonic()
                if now - self._last_drop_log > 5.0:
                    self._last_drop_log = now
                    log.warning("%s: flooded, %d events dropped so far", self.name, self.dropped)
                return False
            self._seq += 1
            self._items[key if key is not None else ("seq", self._seq)] = (fn, args)
            self._cv.notify()
            return True

    def idle(self, timeout: float = 10.0) -> bool:
        """Wait until nothing is pending or running (tests and benchmarks)."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while self._items or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.05))
        return True

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._items.clear()
            self._cv.notify_all()

    def _run(self) -> None:
        try:
            self._loop()
        finally:
            if self.on_exit is not None:
                try:
                    self.on_exit()
                except Exception:  # noqa: BLE001
                    log.exception("%s: exit hook failed", self.name)

    def _loop(self) -> None:
        while True:
            with self._cv:
                while not self._items and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                _, (fn, args) = self._items.popitem(last=False)
                self._busy = True
            try:
                fn(*args)
            except Exception:  # noqa: BLE001 - the server logs, it does not die
                log.exception("%s: callback %s failed", self.name, getattr(fn, "__name__", fn))
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()
