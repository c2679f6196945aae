"""A busy ``--port`` is an error naming the port, never a quiet move to the next one (a tab
left open on the old port would then show another project)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from .app_harness import make_project

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture()
def busy_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        yield s.getsockname()[1]


def test_start_on_a_busy_port_is_refused_naming_it(tmp_path: Path, busy_port: int) -> None:
    from app.server import AnnotateApp, ServeError

    project = make_project(tmp_path / "proj")
    app = AnnotateApp(project, host="127.0.0.1", port=busy_port)
    with pytest.raises(ServeError, match=f"port {busy_port} on 127.0.0.1 is already in use"):
        app.start()
    assert app.server is None  # nothing was left serving on another port
    with pytest.raises(Exception, match="closed"):
        app.project.image_count()


def test_cli_annotate_on_a_busy_port_exits_with_the_port_named(tmp_path: Path, busy_port: int) -> None:
    project = make_project(tmp_path / "proj")
    proc = subprocess.run([sys.executable, "-m", "dfpe.cli", "annotate", str(project), "--port", str(busy_port)],
                          capture_output=True, text=True, timeout=300, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert f"port {busy_port}" in proc.stderr and "--port" in proc.stderr
    assert "Traceback" not in proc.stderr and "Open http" not in proc.stdout
