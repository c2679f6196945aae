"""Shared fixtures: the store's tests run against SQLite and PostgreSQL alike (``backend``)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from . import pg


@pytest.fixture(scope="session")
def pg_cluster() -> Iterator[pg.Cluster]:
    """One PostgreSQL cluster for the whole run, stopped at the end."""
    try:
        import psycopg  # noqa: F401
        import psycopg_pool  # noqa: F401
    except ImportError as exc:
        pg.unavailable(f"psycopg is not installed ({exc}; pip install -e '.[test]')")
    try:
        cluster = pg.Cluster()
    except (RuntimeError, OSError) as exc:
        pg.unavailable(str(exc))
    yield cluster
    cluster.stop()


@pytest.fixture(params=["sqlite", "postgres"])
def backend(request: pytest.FixtureRequest) -> str:
    """Which store the test's projects live in."""
    return request.param


@pytest.fixture()
def pg_dsn(backend: str, request: pytest.FixtureRequest) -> str | None:
    """A fresh PostgreSQL schema's DSN for this test (None on SQLite)."""
    if backend != "postgres":
        return None
    return request.getfixturevalue("pg_cluster").new_schema()


@pytest.fixture()
def new_project(backend: str, request: pytest.FixtureRequest) -> Iterator[Callable[..., object]]:
    """``new_project(path, image_dirs=(), **kw)``: ``Project.init`` on the test's backend
    (each PostgreSQL project in its own fresh schema)."""
    from dfpe.store import Project

    made: list = []

    def make(path: Path, image_dirs=(), **kw):
        if backend == "postgres":
            kw.setdefault("db", request.getfixturevalue("pg_cluster").new_schema())
        p = Project.init(path, image_dirs, **kw)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()
