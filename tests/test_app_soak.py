"""No leak per connection: hundreds of client lives leave open files, threads and memory flat."""

from __future__ import annotations

import threading

import pytest

from bench.soak import soak

pytestmark = pytest.mark.slow


def test_connect_disconnect_cycles_keep_files_threads_and_memory_flat():
    r = soak(300, warmup=20)
    b, a = r["before"], r["after"]
    assert a["open_files"] - b["open_files"] <= 2, r  # the leak was two per connection (600 here)
    assert a["db_connections"] == b["db_connections"], r
    assert a["threads"] == b["threads"], r
    assert (a["rss_mb"] - b["rss_mb"]) * 1024 / r["cycles"] < 100, r  # KB a cycle; the leak was ~265


def test_a_finished_thread_gives_its_connection_back(tmp_path):
    from dfpe.store import Project

    p = Project.init(tmp_path / "p", progress=False)
    try:
        base = p.db.open_connections

        def use(release: bool) -> None:
            p.image_count()
            if release:
                p.db.release_thread()

        t = threading.Thread(target=use, args=(True,))
        t.start()
        t.join()
        assert p.db.open_connections == base
        for _ in range(5):  # threads that never say so: pruned when the next connection is made
            t = threading.Thread(target=use, args=(False,))
            t.start()
            t.join()
        assert p.db.open_connections <= base + 1
        p.image_count()  # this thread's connection still works
    finally:
        p.close()
