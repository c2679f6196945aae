"""PostgreSQL for the store benches: the server named by ``--dsn``, else a throwaway cluster on
loopback (``tests/pg.py``, in a temp folder) for the length of the run."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def postgres(dsn: str | None, *, schema: bool = True) -> Iterator[str]:
    """``dsn`` as given; without one, a throwaway cluster for the block: a fresh schema of it
    (``schema``), or the cluster's own DSN for a bench that makes its schemas itself. The
    cluster is stopped and its folder removed after the block, whatever happened in it."""
    if dsn is not None:
        yield dsn
        return
    from tests.pg import Cluster

    cluster = Cluster()
    try:
        yield cluster.new_schema() if schema else cluster.dsn
    finally:
        cluster.stop()
