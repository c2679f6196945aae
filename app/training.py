"""One training job per app, run as a separate ``dfpe train PROJECT --register NAME`` process.

A process, not a thread: training holds the GIL and a CPU core for minutes, and a separate,
niced process on one thread leaves the server (and the other core) to the annotators.
Progress arrives as the command's JSON lines; every client's Train panel reads the shared
state. Cancelling kills the process group and removes the run folder; nothing is
registered unless the run finished (registration is the command's last step).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger("dfpe.app")


@dataclass
class TrainingState:
    status: str = "idle"  #: idle, running, finished, failed, cancelled
    name: str = ""
    init: str = ""
    minutes: float = 0.0
    started_by: str | None = None
    started_at: float = 0.0
    last: dict[str, Any] = field(default_factory=dict)
    summary: dict[str, Any] | None = None
    error: str | None = None


class TrainingJob:
    def __init__(self, project_root: Path, on_change: Callable[[], None] | None = None, min_interval_s: float = 0.5) -> None:
        self.root = Path(project_root)
        self.state = TrainingState()
        self._proc: subprocess.Popen[str] | None = None
        self._lock = threading.Lock()
        self._on_change = on_change or (lambda: None)
        self._min_interval = min_interval_s
        self._last_told = 0.0

    @property
    def running(self) -> bool:
        return self.state.status == "running"

    def start(self, name: str, init: str, minutes: float, actor: str | None = None) -> None:
        """Raises RuntimeError when a job already runs (one at a time: two would halve both)."""
        with self._lock:
            if self.running:
                raise RuntimeError(f"training {self.state.name!r} is already running")
            cmd = [sys.executable, "-m", "dfpe.cli", "train", str(self.root), "--init", init, "--register", name,
                   "--time-limit", f"{minutes:g}", "--threads", "1", "--progress-json", "--out", str(self._run_dir(name))]
            if actor:
                cmd += ["--by", actor]
            if shutil.which("nice"):
                cmd = ["nice", "-n", "10", *cmd]
            self._stderr = tempfile.TemporaryFile(mode="w+")
            self._proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._stderr, text=True, start_new_session=True,
                                          env={**os.environ, "OMP_NUM_THREADS": "1"})
            self.state = TrainingState("running", name, init, minutes, actor, time.time())
        threading.Thread(target=self._read, name="dfpe-train-reader", daemon=True).start()
        self._tell(force=True)

    def _run_dir(self, name: str) -> Path:
        return self.root / "runs" / name

    def cancel(self) -> bool:
        with self._lock:
            proc = self._proc
            if proc is None or proc.poll() is not None or not self.running:
                return False
            self.state.status = "cancelled"
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        return True

    def _tell(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_told >= self._min_interval:
            self._last_told = now
            try:
                self._on_change()
            except Exception:  # noqa: BLE001 - a listener's failure must not stop the reader
                log.exception("training listener failed")

    def _read(self) -> None:
        proc = self._proc
        assert proc is not None and proc.stdout is not None
        for line in proc.stdout:
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                continue
            self.state.last = event
            if event.get("stage") == "done":
                self.state.summary = event.get("summary")
            self._tell()
        rc = proc.wait()
        self._stderr.seek(0)
        err = self._stderr.read()
        self._stderr.close()
        if self.state.status == "cancelled":
            shutil.rmtree(self._run_dir(self.state.name), ignore_errors=True)
        elif rc == 0 and self.state.summary is not None:
            self.state.status = "finished"
        else:
            self.state.status = "failed"
            lines = [ln for ln in err.strip().splitlines() if ln.strip()]
            self.state.error = (lines[-1] if lines else f"exit status {rc}")[:500]
            log.warning("training %s failed (%s): %s", self.state.name, rc, err[-2000:])
        self._tell(force=True)

    def stop(self) -> None:
        """On server shutdown: a running job is cancelled, not orphaned."""
        self.cancel()
