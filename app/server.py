"""The annotation server: one viser server over one project, one :class:`Session` per browser."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

from .images import ImageCache
from .model_runner import ModelRunner
from .training import TrainingJob

log = logging.getLogger("dfpe.app")

_APPS: list["AnnotateApp"] = []


class AnnotateApp:
    """``start()`` serves in the background (tests, benchmarks); ``serve_forever()`` for the CLI."""

    def __init__(self, project_path: str | Path, host: str = "127.0.0.1", port: int = 8080,
                 model: str = "default", device: str | None = "cpu") -> None:
        from dfpe.store import Project

        self.project = Project.open(project_path, progress=True)
        self.host, self.port = host, port
        self.images = ImageCache()
        self.model = ModelRunner(model, device=device, project=self.project)
        self.training = TrainingJob(self.project.root, on_change=lambda: self.broadcast("on_training"))
        self.sessions: dict[int, Any] = {}
        self._lock = threading.Lock()
        self._counts: tuple[float, dict[str, Any]] | None = None
        self._settings: tuple[float, Any] | None = None
        self.server: Any = None

    # -- life cycle ---------------------------------------------------------------------------
    def start(self) -> "AnnotateApp":
        import viser

        self.server = viser.ViserServer(host=self.host, port=self.port, label="DFPE Studio", verbose=False)
        self.port = self.server.get_port()
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False,
                                        show_share_button=False)
        self.server.scene.set_up_direction("-y")  # the image's "up": orbiting turns about its vertical
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        _APPS.append(self)
        return self

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.port}/"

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
    def _connect(self, client: Any) -> None:
        from .actions import register_hotkeys
        from .session import Session

        try:
            session = Session(self, client)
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

    def settings(self, max_age: float = 5.0) -> Any:
        now = time.monotonic()
        if self._settings is None or now - self._settings[0] > max_age:
            self._settings = (now, self.project.settings)
        return self._settings[1]


def session_of_client(client_id: int) -> Any:
    for app in _APPS:
        s = app.sessions.get(client_id)
        if s is not None:
            return s
    raise KeyError(client_id)
