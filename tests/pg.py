"""A throwaway PostgreSQL cluster for the store's tests: loopback, a free port, a temp folder.

``initdb -A trust`` and ``pg_ctl -w start`` as the tests' own user; PostgreSQL refuses to
run as root, so under root (CI) the cluster runs as the ``postgres`` system user that
Debian's package creates. Each test gets its own schema (the DSN's ``search_path``).

Missing binaries or psycopg: the PostgreSQL tests skip, unless ``DFPE_REQUIRE_PG=1`` (set
by ``.ci/run``), when they fail.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import uuid
from pathlib import Path

import pytest

REQUIRE = os.environ.get("DFPE_REQUIRE_PG") == "1"


def find_bin(name: str) -> str | None:
    """``pg_ctl``/``initdb`` on PATH, else in Debian's /usr/lib/postgresql/<ver>/bin (newest)."""
    found = shutil.which(name)
    if found:
        return found
    def version(path: str) -> tuple[int, ...]:
        return tuple(int(x) for x in path.split("/")[4].split(".") if x.isdigit())

    cands = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"), key=version)
    return cands[-1] if cands else None


def unavailable(why: str):
    if REQUIRE:
        pytest.fail(f"PostgreSQL tests required (DFPE_REQUIRE_PG=1) but {why}", pytrace=False)
    pytest.skip(f"PostgreSQL not available: {why}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    def __init__(self) -> None:
        self.initdb, self.pg_ctl = find_bin("initdb"), find_bin("pg_ctl")
        if not self.initdb or not self.pg_ctl:
            raise RuntimeError("initdb/pg_ctl not found (apt-get install postgresql)")
        self.dir = Path(tempfile.mkdtemp(prefix="dfpe-pg-"))
        self.data = self.dir / "data"
        self.port = _free_port()
        self.as_user: list[str] = []
        if os.geteuid() == 0:
            try:
                pw = pwd.getpwnam("postgres")
            except KeyError:
                raise RuntimeError("running as root and there is no 'postgres' user to run the cluster as") from None
            os.chown(self.dir, pw.pw_uid, pw.pw_gid)
            self.as_user = ["runuser", "-u", "postgres", "--"]
        self._run([self.initdb, "-D", str(self.data), "-A", "trust", "-U", "postgres", "-E", "UTF8",
                   "--locale=C.UTF-8" if _has_c_utf8() else "--no-locale"])
        self._run([self.pg_ctl, "-D", str(self.data), "-w", "-t", "60", "-l", str(self.dir / "log"), "-o",
                   f"-c listen_addresses=127.0.0.1 -p {self.port} -c unix_socket_directories='' "
                   "-c max_connections=200 -c fsync=on", "start"])
        self.dsn = f"postgresql://postgres@127.0.0.1:{self.port}/postgres"

    def _run(self, cmd: list[str]) -> None:
        r = subprocess.run(self.as_user + cmd, capture_output=True, text=True, timeout=600)  # initdb on a starved machine
        if r.returncode != 0:
            log = (self.dir / "log").read_text() if (self.dir / "log").exists() else ""
            raise RuntimeError(f"{' '.join(cmd)} failed: {r.stdout}{r.stderr}{log}")

    def new_schema(self) -> str:
        """A DSN whose search_path is a fresh, empty schema."""
        import psycopg

        name = "t_" + uuid.uuid4().hex[:12]
        with psycopg.connect(self.dsn, autocommit=True) as c:
            c.execute(f"CREATE SCHEMA {name}")
        return f"{self.dsn}?options=-csearch_path%3D{name}"

    def stop(self) -> None:
        try:
            self._run([self.pg_ctl, "-D", str(self.data), "-m", "fast", "-w", "stop"])
        finally:
            shutil.rmtree(self.dir, ignore_errors=True)


def _has_c_utf8() -> bool:
    try:
        r = subprocess.run(["locale", "-a"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return False
    return any(x.lower() in ("c.utf8", "c.utf-8") for x in r.stdout.split())
