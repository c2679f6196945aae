"""Round trips to PostgreSQL on the interactive paths, counted from libpq's own protocol trace.

A round trip is a wait for the server: a simple ``Query``, a ``Flush`` request, or a
``Sync`` not sent together with a ``Flush``. The messages the client sends are in the order
the code sends them, so the count is exact and the same on every run (unlike timings).
Before: a save was eleven round trips, opening a dispute (one revision named) eight and
next image four. An annotator's save was then two (BEGIN, the lock and the read of the image and its
head; then the writes with the COMMIT); of an image this process has read, it is now one (the writes
queued behind the server's own check of the head, the size and that something changed).
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from dfpe.errors import ConflictError
from dfpe.store import NewImage, Project

from .store_fixtures import fruit


class Trace:
    """Every pooled connection of the projects opened while it is installed, traced to its own file."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.conns: list = []

    def attach(self, conn) -> None:
        from psycopg import pq

        fh = open(self.folder / f"conn{len(self.conns)}.trace", "w")
        conn.pgconn.trace(fh.fileno())
        conn.pgconn.set_trace_flags(pq.Trace.SUPPRESS_TIMESTAMPS)
        self.conns.append((conn, fh))

    def sent(self) -> list[str]:
        """Message types the client sent, connection by connection, since the last ``reset``."""
        out: list[str] = []
        for _, fh in self.conns:
            fh.flush()
            for line in Path(fh.name).read_text().splitlines():
                parts = line.split("\t")
                if parts[0] == "F" and len(parts) > 2:
                    out.append(parts[2].split()[0])
        return out

    def round_trips(self) -> int:
        sent = self.sent()
        return sum(1 for i, m in enumerate(sent)
                   if m in ("Query", "Flush") or (m == "Sync" and sent[i + 1:i + 2] != ["Flush"]))

    def reset(self) -> None:
        for _, fh in self.conns:
            fh.flush()
            fh.seek(0)
            fh.truncate()

    def count(self, fn: Callable[[], object]) -> int:
        self.reset()
        fn()
        return self.round_trips()


@pytest.fixture()
def traced(pg_cluster, monkeypatch, tmp_path: Path) -> Iterator[tuple[Project, Trace]]:
    from dfpe.store import pg as pgmod

    trace = Trace(Path(tempfile.mkdtemp(dir=tmp_path)))
    configure = pgmod._configure

    def traced_configure(conn) -> None:
        configure(conn)
        trace.attach(conn)

    monkeypatch.setattr(pgmod, "_configure", traced_configure)
    p = Project.init(tmp_path / "p", [], progress=False, db=pg_cluster.new_schema())
    p.register_images([NewImage(f"{i}.jpg", 200, 100, f"{i:064d}") for i in range(3)])
    yield p, trace
    p.close()
    for conn, fh in trace.conns:
        if not conn.closed:
            conn.pgconn.untrace()
        fh.close()


def test_an_annotators_save_is_one_round_trip(traced) -> None:
    p, trace = traced
    iid = p.page()[0].id  # the image read: its size is known to this process
    first = p.save(iid, "alice", [fruit(10)], None)
    revs = [first]
    for k in range(3):  # later saves too (psycopg prepares a statement run five times: same count)
        assert trace.count(lambda: revs.append(p.save(iid, "alice", [fruit(11 + k)], revs[-1].id))) == 1
    # unchanged: the one-trip try writes nothing, then the careful path (two) returns the head
    assert trace.count(lambda: p.save(iid, "alice", [fruit(13)], revs[-1].id)) == 3
    assert p.save(iid, "alice", [fruit(13)], revs[-1].id) == revs[-1]
    # what the save returned is what the database holds, and the audit and state followed
    assert [p.revision(r.id) for r in revs] == revs
    assert [r.parent_id for r in revs] == [None, *[r.id for r in revs[:-1]]]
    saves = [e for e in p.audit_log(iid) if e["action"] == "save"]
    assert [e["revision_id"] for e in saves] == [r.id for r in revs]
    assert saves[-1]["detail"] == {"annotator": "alice", "parent": revs[-2].id, "provenance": "manual", "n_fruits": 1}
    assert p.image(iid).state in ("labelled", "second_pass")  # which one: the project's second-pass sample
    assert p.status_counts()["labelled_by"] == {"alice": 1}


def test_a_stale_save_is_refused_across_processes_and_writes_nothing(traced, pg_cluster) -> None:
    p, trace = traced
    iid = p.page()[0].id
    other = Project.open(p.root)  # its own pool: another app process on the same project
    try:
        a = p.save(iid, "alice", [fruit(10)], None)
        b = other.save(iid, "alice", [fruit(20)], a.id)
        before = (len(p.history(iid)), len(p.audit_log(iid)), p.status_counts())
        with pytest.raises(ConflictError):
            p.save(iid, "alice", [fruit(30)], a.id)  # a's base went stale in the other process
        with pytest.raises(ConflictError):
            other.save(iid, "alice", [fruit(30)], None)
        assert (len(p.history(iid)), len(p.audit_log(iid)), p.status_counts()) == before
        assert p.head(iid, "alice") == b
        c = p.save(iid, "alice", [fruit(30)], b.id)  # and the project is writable afterwards
        assert other.head(iid, "alice") == c
    finally:
        other.close()


def test_open_dispute_is_two_round_trips_and_logs_its_id(traced) -> None:
    p, trace = traced
    iid = p.page()[1].id
    a = p.save(iid, "alice", [fruit(10)], None)
    ids: list[int] = []
    assert trace.count(lambda: ids.append(p.open_dispute(iid, "iou", {"x": 1}, a.id, None, 3, "carol"))) == 2
    d = p.dispute(ids[0])
    assert (d.image_id, d.cause, d.a_revision_id, d.priority, d.status) == (iid, "iou", a.id, 3, "open")
    entry = p.audit_log(iid)[-1]
    assert entry["action"] == "dispute_open" and entry["actor"] == "carol"
    assert entry["detail"] == {"dispute": ids[0], "cause": "iou", "priority": 3, "a": a.id, "b": None}
    assert p.image(iid).state == "disputed"


def test_next_image_and_a_page_are_one_round_trip(traced) -> None:
    p, trace = traced
    ids = [r.id for r in p.page()]
    got: list = []
    assert trace.count(lambda: got.append(p.neighbour(ids[0], 1, "unlabelled"))) == 1
    assert trace.count(lambda: got.append(p.page("unlabelled", limit=2, after_id=ids[0]))) == 1
    assert got[0].id == ids[1] and [r.id for r in got[1]] == ids[1:]
    assert trace.count(lambda: p.status_counts()) == 1
    assert trace.count(lambda: p.flag_counts()) == 1  # with the status counts, all that `dfpe status` asks


def test_a_write_whose_result_nobody_read_still_fails_the_whole_transaction(traced) -> None:
    """Pipelined, a failing statement raises at the commit instead of where it was sent: the
    transaction is still refused whole, and the connection serves the next write."""
    import psycopg

    from dfpe.store.base import audit

    p, _ = traced
    iid = p.page()[0].id
    rev = p.save(iid, "alice", [fruit(10)], None)
    before = p.audit_log()
    with pytest.raises(psycopg.errors.RaiseException, match="append-only"):
        with p.db.write() as conn:
            audit(conn, "probe", image_id=iid)  # sent, not waited for
            conn.execute("UPDATE revisions SET comment = 'x'")  # refused by the trigger
    with pytest.raises(RuntimeError):
        with p.db.write() as conn:
            audit(conn, "probe", image_id=iid)
            raise RuntimeError("the caller gives up after a write it never read back")
    assert p.audit_log() == before and p.revision(rev.id).comment is None
    assert p.save(iid, "alice", [fruit(20)], rev.id).parent_id == rev.id


def test_undo_and_redo_are_two_round_trips(traced) -> None:
    p, trace = traced
    iid = p.page()[2].id
    a = p.save(iid, "alice", [fruit(10)], None)
    b = p.save(iid, "alice", [fruit(20)], a.id)
    got: list = []
    assert trace.count(lambda: got.append(p.undo(iid, "alice", base_revision_id=b.id))) == 2
    assert trace.count(lambda: got.append(p.undo(iid, "alice", base_revision_id=a.id))) == 2
    assert trace.count(lambda: got.append(p.redo(iid, "alice", base_revision_id=None))) == 2
    assert trace.count(lambda: got.append(p.redo(iid, "alice", base_revision_id=a.id))) == 2
    assert got == [a, None, a, b] and p.head(iid, "alice") == b
    with pytest.raises(ConflictError):
        p.undo(iid, "alice", base_revision_id=a.id)
    assert p.redo(iid, "alice") is None and p.head(iid, "alice") == b
    assert [e["action"] for e in p.audit_log(iid)][-4:] == ["undo", "undo", "redo", "redo"]
