"""Store core: revisions, undo/redo, history, optimistic concurrency, state, review tables."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest
from .store_fixtures import fruit, write_image

from dfpe.errors import ConflictError, DfpeError
from dfpe.store import NewImage, Project, StoreError


@pytest.fixture()
def project(tmp_path: Path, new_project) -> Project:
    """Four images, on each backend in turn (SQLite, PostgreSQL: tests/conftest.py)."""
    imgs = tmp_path / "imgs"
    for i in range(4):
        write_image(imgs / f"a{i}.jpg", 320, 240, seed=i)
    return new_project(tmp_path / "proj", [imgs], progress=False)


@pytest.fixture()
def sqlite_project(tmp_path: Path) -> Project:
    imgs = tmp_path / "imgs"
    for i in range(4):
        write_image(imgs / f"a{i}.jpg", 320, 240, seed=i)
    p = Project.init(tmp_path / "proj", [imgs], progress=False)
    yield p
    p.close()


def first(p: Project) -> int:
    return p.page(limit=1)[0].id


def test_init_registers_images_relative_with_hash_and_size(project: Project, tmp_path: Path) -> None:
    rows = project.page()
    assert [r.path for r in rows] == [f"../imgs/a{i}.jpg" for i in range(4)]
    assert all(r.width == 320 and r.height == 240 and len(r.sha256) == 64 for r in rows)
    assert rows[0].abs_path == (tmp_path / "imgs" / "a0.jpg").resolve()
    assert project.image_path(rows[0].id).is_file()
    assert (project.root / ".dfpe" / ".gitignore").read_text().strip().endswith("*")
    with pytest.raises(StoreError, match="already a DFPE project"):
        Project.init(project.root, [])


def test_save_and_head_roundtrip_validated(project: Project) -> None:
    iid = first(project)
    assert project.head(iid, "alice") is None
    r1 = project.save(iid, "alice", [fruit(10)], None)
    head = project.head(iid, "alice")
    assert head.id == r1.id and head.fruits == [fruit(10).model_copy(update={"annotator": "alice"})]
    assert head.author == "alice" and head.provenance == "manual" and head.parent_id is None
    # outside the image, or hostile values: refused by the schema, nothing written
    from dfpe.store import AnnotationError

    with pytest.raises(AnnotationError, match="outside"):
        project.save(iid, "alice", [fruit(300)], r1.id)
    bad = {"box": {"x1": float("nan"), "y1": 1, "x2": 5, "y2": 5}, "orientation": "front"}
    with pytest.raises(AnnotationError, match="box"):
        project.save(iid, "alice", [bad], r1.id)
    with pytest.raises(AnnotationError, match="orientation"):
        project.save(iid, "alice", [{"box": {"x1": 1, "y1": 1, "x2": 5, "y2": 5}, "orientation": "sideways"}], r1.id)
    assert len(project.history(iid)) == 1
    with pytest.raises(TypeError):
        project.save(iid, "alice", [fruit(10)])  # base revision must be given


def test_conflict_refused_never_applied(project: Project) -> None:
    iid = first(project)
    r1 = project.save(iid, "alice", [fruit(10)], None)
    project.save(iid, "alice", [fruit(20)], r1.id)  # tab 1
    with pytest.raises(ConflictError) as ei:
        project.save(iid, "alice", [fruit(30)], r1.id)  # tab 2, stale
    assert ei.value.head_revision_id != r1.id and "reload" in str(ei.value)
    assert [f.box.x1 for f in project.head(iid, "alice").fruits] == [20]
    # first revision of a second writer also conflicts when someone created it meanwhile
    project.save(iid, "bob", [fruit(40)], None)
    with pytest.raises(ConflictError):
        project.save(iid, "bob", [fruit(50)], None)
    # other annotators are independent
    assert [f.box.x1 for f in project.head(iid, "alice").fruits] == [20]


def test_undo_redo_round_trip_and_history(project: Project) -> None:
    iid = first(project)
    revs = []
    base = None
    for k in range(15):  # deeper than ten steps
        r = project.save(iid, "alice", [fruit(10 + k)], base)
        revs.append(r)
        base = r.id
    for k in range(14, 0, -1):
        assert project.undo(iid, "alice").id == revs[k - 1].id
    assert project.undo(iid, "alice") is None  # back to nothing
    assert project.head(iid, "alice") is None and project.image(iid).state == "unlabelled"
    assert project.undo(iid, "alice") is None  # nothing more to undo
    for k in range(15):
        assert project.redo(iid, "alice").id == revs[k].id
    assert project.redo(iid, "alice") is None
    assert project.status_counts() == project.status_counts(exact=True)
    # undo twice then a new edit: the new edit is the redo target; nothing lost
    project.undo(iid, "alice")
    project.undo(iid, "alice")
    new = project.save(iid, "alice", [fruit(99)], revs[12].id)
    assert new.parent_id == revs[12].id
    assert project.redo(iid, "alice") is None
    project.undo(iid, "alice")
    assert project.redo(iid, "alice").id == new.id
    hist = project.history(iid, "alice")
    assert [r.id for r in hist] == [r.id for r in revs] + [new.id]
    assert all(r.author == "alice" for r in hist)
    actions = [e["action"] for e in project.audit_log(iid)]
    assert actions.count("save") == 16 and actions.count("undo") == 18 and actions.count("redo") == 16


def test_undo_with_stale_base_conflicts(project: Project) -> None:
    iid = first(project)
    r1 = project.save(iid, "alice", [fruit(10)], None)
    r2 = project.save(iid, "alice", [fruit(20)], r1.id)
    with pytest.raises(ConflictError):
        project.undo(iid, "alice", base_revision_id=r1.id)
    assert project.undo(iid, "alice", base_revision_id=r2.id).id == r1.id


def test_history_all_annotators_with_authors(project: Project) -> None:
    iid = first(project)
    a = project.save(iid, "alice", [fruit(10)], None)
    b = project.save(iid, "bob", [fruit(12)], None)
    m = project.save(iid, "alice", [fruit(11)], a.id, provenance="model", comment="accepted proposals")
    hist = project.history(iid)
    assert [(r.annotator, r.author, r.provenance) for r in hist] == [
        ("alice", "alice", "manual"), ("bob", "bob", "manual"), ("alice", "alice", "model")]
    assert hist[2].comment == "accepted proposals"
    assert project.annotators() == ["alice", "bob"]
    assert project.heads(iid).keys() == {"alice", "bob"}
    assert project.latest(iid).id == m.id and b.id < m.id


def test_revisions_and_audit_are_append_only(project: Project) -> None:
    iid = first(project)
    project.save(iid, "alice", [fruit(10)], None)
    statements = ("UPDATE revisions SET payload = '[]'", "DELETE FROM revisions", "DELETE FROM audit",
                  "UPDATE audit SET action = 'x'")
    if project.backend == "postgres":  # a plain client of the database, not the store
        import psycopg

        with psycopg.connect(project.db.dsn, autocommit=True) as conn:
            for sql in statements:
                with pytest.raises(psycopg.errors.RaiseException, match="append-only"):
                    conn.execute(sql)
        return
    conn = sqlite3.connect(project.db_path)
    for sql in statements:
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            conn.execute(sql)
    conn.close()


def test_two_writer_threads_lose_nothing(project: Project) -> None:
    iid = first(project)
    conflicts = []
    errors = []

    def writer(tag: int) -> None:
        try:
            for k in range(15):
                while True:
                    head = project.head(iid, "alice")
                    fruits = (head.fruits if head else []) + [fruit(5 + tag * 100 + k * 5, 5 + tag * 60, 4, 4)]
                    try:
                        project.save(iid, "alice", fruits, head.id if head else None)
                        break
                    except ConflictError:
                        conflicts.append(tag)
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(t,)) for t in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    final = project.head(iid, "alice").fruits
    assert len(final) == 45  # every writer's every fruit survived the merges
    assert len(project.history(iid, "alice")) == 45
    # each refused save was a real conflict, not a lost update
    assert sum(1 for e in project.audit_log(iid) if e["action"] == "save") == 45


_WRITER = textwrap.dedent("""
    import sys
    from dfpe.errors import ConflictError
    from dfpe.store import Project
    sys.path.insert(0, sys.argv[3])
    from store_fixtures import fruit
    p = Project.open(sys.argv[1])
    tag = int(sys.argv[2])
    iid = p.page(limit=1)[0].id
    conflicts = 0
    for k in range(20):
        while True:
            head = p.head(iid, "alice")
            fruits = (head.fruits if head else []) + [fruit(5 + tag * 150 + k * 6, 5 + tag * 100, 4, 4)]
            try:
                p.save(iid, "alice", fruits, head.id if head else None)
                break
            except ConflictError:
                conflicts += 1
    print(conflicts)
""")


def test_two_writer_processes_lose_nothing(project: Project) -> None:
    tests_dir = str(Path(__file__).parent)
    procs = [subprocess.Popen([sys.executable, "-c", _WRITER, str(project.root), str(t), tests_dir],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for t in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    for proc, (out, err) in zip(procs, outs):
        assert proc.returncode == 0, err
    iid = first(project)
    assert len(project.head(iid, "alice").fruits) == 40
    assert len(project.history(iid, "alice")) == 40
    assert project.integrity_check() == "ok"


def test_state_rule_and_filters(project: Project) -> None:
    ids = [r.id for r in project.page()]
    project.update_settings(second_pass_fraction=1.0)
    assert project.image(ids[0]).state == "unlabelled"
    ra = project.save(ids[0], "alice", [fruit(10)], None)
    assert project.image(ids[0]).state == "second_pass"
    assert [r.id for r in project.page("needs_second_pass", "bob")] == [ids[0]]
    assert project.page("needs_second_pass", "alice") == []  # not waiting for its own author
    assert [r.id for r in project.page("mine", "alice")] == [ids[0]]
    # cross-verification: bob agrees with the one fruit → done
    project.add_verdict(ids[0], "bob", ra.id, 0, "agreed")
    assert project.image(ids[0]).state == "done"
    # blind double annotation: second pass under way until the comparison is logged
    a1 = project.save(ids[1], "alice", [fruit(10)], None)
    rb = project.save(ids[1], "bob", [fruit(11)], None)
    assert project.image(ids[1]).state == "second_pass"
    assert project.page("needs_second_pass", "bob") == []  # bob has done his part
    from dfpe.store import review_queries as rq

    with project.db.write() as conn:
        rq.record_comparison(conn, ids[1], a1.id, rb.id, "carol", {})
    assert project.image(ids[1]).state == "done"  # the trigger re-derived it
    # a new edit by bob is not compared yet
    rb2 = project.save(ids[1], "bob", [fruit(11.5)], rb.id)
    assert project.image(ids[1]).state == "second_pass"
    rb = project.undo(ids[1], "bob")
    assert rb.id != rb2.id and project.image(ids[1]).state == "done"
    # a dispute makes it disputed until resolved into consensus
    did = project.open_dispute(ids[1], "occluded_keypoint", {"fruit": 0}, project.head(ids[1], "alice").id, rb.id, 10)
    assert project.image(ids[1]).state == "disputed"
    assert [r.id for r in project.page("disputed")] == [ids[1]]
    # no second pass asked for: labelled is final
    project.update_settings(second_pass_fraction=0.0)
    project.save(ids[2], "alice", [fruit(10)], None)
    assert project.image(ids[2]).state == "labelled"
    assert project.image(ids[0]).state == "done" and project.image(ids[1]).state == "disputed"
    rev = project.resolve_dispute(did, "carol", [fruit(10.5)], "navel is behind the rib")
    assert project.image(ids[1]).state == "done"
    assert rev.annotator == "consensus" and rev.author == "carol" and rev.provenance == "consensus"
    assert rev.comment == "navel is behind the rib"
    d = project.dispute(did)
    assert d.status == "resolved" and d.resolved_by == "carol" and d.resolution_revision_id == rev.id
    with pytest.raises(DfpeError, match="already resolved"):
        project.resolve_dispute(did, "carol", [fruit(10.5)], "again")
    c = project.status_counts()
    assert c == project.status_counts(exact=True)  # trigger-kept counts agree with a scan
    assert c["images"] == 4 and c["labelled_by"] == {"alice": 3, "bob": 1}
    assert c["double_annotated"] == 1 and c["consensus"] == 1 and c["disputed"] == 0
    assert c["states"] == {"unlabelled": 1, "labelled": 1, "second_pass": 0, "disputed": 0, "done": 2}
    actions = [e["action"] for e in project.audit_log(ids[1])]
    assert "dispute_open" in actions and "consensus" in actions and "dispute_resolve" in actions


def test_partial_verdicts_keep_second_pass(project: Project) -> None:
    iid = first(project)
    r = project.save(iid, "alice", [fruit(10), fruit(100)], None)
    project.add_verdict(iid, "bob", r.id, 0, "agreed")
    assert project.image(iid).state == "second_pass"
    project.add_verdict(iid, "alice", r.id, 1, "agreed")  # an author cannot review their own work
    assert project.image(iid).state == "second_pass"
    v = project.add_verdict(iid, "bob", r.id, 1, "disputed", proposal=fruit(101), comment="box too wide")
    assert project.image(iid).state == "done"  # no open dispute: the review logic opens them
    assert v.proposal.box.x1 == 101
    assert [x.verdict for x in project.verdicts(iid)] == ["agreed", "agreed", "disputed"]
    with pytest.raises(DfpeError, match="outside"):
        project.add_verdict(iid, "bob", r.id, 5, "agreed")
    with pytest.raises(DfpeError):
        project.add_verdict(iid, "bob", r.id, 0, "maybe")


def test_dispute_queue_order_and_close_all(project: Project) -> None:
    ids = [r.id for r in project.page()]
    revs = {i: project.save(i, "alice", [fruit(10)], None) for i in ids}
    d1 = project.open_dispute(ids[2], "iou", {}, revs[ids[2]].id, None, priority=0)
    d2 = project.open_dispute(ids[3], "occluded_keypoint", {"kp": "navel"}, revs[ids[3]].id, None, priority=10)
    d3 = project.open_dispute(ids[1], "iou", {}, revs[ids[1]].id, None, priority=0)
    d4 = project.open_dispute(ids[3], "orientation", {}, revs[ids[3]].id, None, priority=5)
    assert [d.id for d in project.disputes()] == [d2, d4, d3, d1]
    assert project.disputes()[0].detail == {"kp": "navel"}
    assert [d.id for d in project.disputes(limit=2, offset=1)] == [d4, d3]
    project.resolve_dispute(d2, "carol", [fruit(11)], "take B", close_image_disputes=True)
    assert project.dispute(d4).status == "resolved"
    assert project.image(ids[3]).state == "done"
    assert project.dispute_count("open") == 2


def test_proposals_kept_apart(project: Project) -> None:
    iid = first(project)
    project.put_proposals(iid, "dfpe-kp-v1", [fruit(10).model_copy(update={"confidence": 0.9})])
    project.put_proposals(iid, "dfpe-kp-v1", [fruit(12)])
    project.put_proposals(iid, "other", [])
    props = project.proposals(iid)
    assert [(p.model_name, len(p.fruits)) for p in props] == [("dfpe-kp-v1", 1), ("other", 0)]
    assert props[0].fruits[0].box.x1 == 12
    assert project.head(iid, "alice") is None and project.image(iid).state == "unlabelled"
    assert project.annotators() == []


def test_settings_in_db_and_second_pass_sample(project: Project) -> None:
    s = project.update_settings(m=1.55, second_pass_fraction=0.5, second_pass_seed=3)
    assert s.m == 1.55
    with Project.open(project.root) as again:
        assert again.settings.m == 1.55
        assert again.settings.second_pass_fraction == 0.5
    with pytest.raises(Exception):
        project.update_settings(m=0.5)
    assert project.settings.m == 1.55
    sel1 = [r.second_pass for r in project.page()]
    project.update_settings(second_pass_fraction=0.5, second_pass_seed=3)
    assert [r.second_pass for r in project.page()] == sel1  # reproducible
    assert project.status_counts() == project.status_counts(exact=True)


def test_navigation_queries(tmp_path: Path, new_project) -> None:
    p = new_project(tmp_path / "p", progress=False)
    p.register_images([NewImage(f"img/{i:04d}.jpg", 640, 480, f"{i:064x}") for i in range(50)])
    ids = [r.id for r in p.page(limit=100)]
    assert len(ids) == 50 and p.image_count() == 50
    for i in ids[::3]:
        p.save(i, "alice", [fruit(10)], None)
    mine = ids[::3]
    assert p.neighbour(ids[0], +1, "mine", "alice").id == mine[1]
    assert p.neighbour(ids[4], -1, "mine", "alice").id == mine[1]
    assert p.neighbour(ids[1], +1, "unlabelled").id == ids[2]
    assert p.neighbour(ids[-1], +1) is None
    assert p.neighbour(None, +1, "mine", "alice").id == mine[0]
    assert p.neighbour(None, -1).id == ids[-1]
    assert p.index_of(mine[4], "mine", "alice") == 4
    assert p.index_of(ids[1], "mine", "alice") is None
    assert p.contains(mine[4], "mine", "alice") and not p.contains(ids[1], "mine", "alice")
    assert [r.id for r in p.page("mine", "alice", offset=2, limit=3)] == mine[2:5]
    assert [r.id for r in p.page("mine", "alice", after_id=mine[2], limit=2)] == mine[3:5]
    assert p.image_count("unlabelled") == 50 - len(mine)
    assert [r.path for r in p.find("001")] == ["img/0001.jpg"] + [f"img/{i:04d}.jpg" for i in range(10, 20)]
    assert {r.path for r in p.find("004")} == {"img/0004.jpg"} | {f"img/004{k}.jpg" for k in range(10)}
    assert p.find("%") == []  # LIKE wildcards are literal
    with pytest.raises(DfpeError, match="unknown filter"):
        p.page("nope")
    p.close()


def test_open_errors(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="no such project"):
        Project.open(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(StoreError, match="dfpe init"):
        Project.open(tmp_path / "empty")
    bad = tmp_path / "bad" / ".dfpe"
    bad.mkdir(parents=True)
    (bad / "project.sqlite").write_bytes(b"not a database at all" * 100)
    with pytest.raises(StoreError):
        Project.open(tmp_path / "bad")


def test_threads_use_their_own_connections(sqlite_project: Project) -> None:
    project = sqlite_project  # SQLite: a connection per thread (PostgreSQL borrows from its pool)
    iid = first(project)
    seen = []
    together = threading.Barrier(4)  # all alive at once (a dead thread's connection is closed, its id reused)

    def reader() -> None:
        seen.append(id(project.db.conn))
        project.image(iid)
        together.wait(timeout=10)

    ts = [threading.Thread(target=reader) for _ in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert len(set(seen)) == 4


def test_migration_from_v1(tmp_path: Path) -> None:
    from dfpe.store import db as dbmod
    from dfpe.store.dialect import split_sql

    path = tmp_path / "old.sqlite"
    conn = sqlite3.connect(path, isolation_level=None)
    for stmt in split_sql(dbmod.MIGRATIONS[0]):
        conn.execute(stmt)
    conn.execute("PRAGMA user_version = 1")
    conn.execute("INSERT INTO images (path, sha256, width, height, added_at, n_labelled, state) "
                 "VALUES ('a.jpg', 'x', 10, 10, 'now', 1, 'second_pass')")
    conn.execute("INSERT INTO revisions (image_id, annotator, author, created_at, provenance, n_fruits, payload) "
                 "VALUES (1, 'alice', 'alice', 'now', 'manual', 0, '[]')")
    conn.execute("INSERT INTO heads VALUES (1, 'alice', 1)")
    conn.close()
    d = dbmod.Database(path)
    assert d.conn.execute("PRAGMA user_version").fetchone()[0] == dbmod.SCHEMA_VERSION
    assert d.conn.execute("SELECT sole_annotator, state FROM images").fetchone() == ("alice", "labelled")
    assert d.integrity_check() == "ok"
    d.close()
    with Project.open(path) as p:
        assert p.status_counts() == p.status_counts(exact=True)
        assert p.status_counts()["labelled_by"] == {"alice": 1} and p.status_counts()["images"] == 1
    newer = sqlite3.connect(path)
    newer.execute(f"PRAGMA user_version = {dbmod.SCHEMA_VERSION + 1}")
    newer.close()
    with pytest.raises(StoreError, match="newer"):
        dbmod.Database(path)


def test_writers_wait_for_the_lock_then_fail_clearly(tmp_path: Path, monkeypatch) -> None:
    import time

    from dfpe.store import db as dbmod

    p = Project.init(tmp_path / "p", [], progress=False)
    p.register_images([NewImage("a.jpg", 100, 100, "0" * 64)])
    iid = p.page()[0].id
    other = sqlite3.connect(p.db_path, isolation_level=None, check_same_thread=False)
    other.execute("BEGIN IMMEDIATE")  # another process mid-write
    threading.Timer(0.5, lambda: other.execute("COMMIT")).start()
    t = time.monotonic()
    p.save(iid, "alice", [fruit(10)], None)  # waits for the lock instead of failing
    assert time.monotonic() - t >= 0.4
    p.close()
    monkeypatch.setattr(dbmod, "BUSY_TIMEOUT_MS", 200)
    q = Project.open(tmp_path / "p")
    other.execute("BEGIN IMMEDIATE")
    with pytest.raises(StoreError, match="write lock"):
        q.save(iid, "alice", [fruit(20)], q.head(iid, "alice").id)
    other.execute("ROLLBACK")
    other.close()
    assert [f.box.x1 for f in q.head(iid, "alice").fruits] == [10]
    q.close()


def test_kept_counts_agree_with_a_scan_after_random_work(tmp_path: Path, new_project) -> None:
    import random

    rng = random.Random(7)
    p = new_project(tmp_path / "p", progress=False)
    p.register_images([NewImage(f"i/{k}.jpg", 200, 200, f"{k:064x}") for k in range(30)])
    ids = [r.id for r in p.page()]
    for step in range(300):
        iid, who = rng.choice(ids), rng.choice(["alice", "bob", "carol"])
        op = rng.random()
        if op < 0.45:
            head = p.head(iid, who)
            p.save(iid, who, [fruit(rng.uniform(0, 100))], head.id if head else None)
        elif op < 0.6:
            p.undo(iid, who)
        elif op < 0.7:
            p.redo(iid, who)
        elif op < 0.8 and p.head(iid, who):
            p.open_dispute(iid, "iou", {}, p.head(iid, who).id, None, rng.randint(0, 3))
        elif op < 0.88 and p.disputes(limit=1):
            p.resolve_dispute(p.disputes(limit=1)[0].id, "dave", [fruit(5)], "settled", rng.random() < 0.5)
        elif op < 0.95 and p.head(iid, who):
            h = p.head(iid, who)
            p.add_verdict(iid, "erin", h.id, None, "agreed")
        else:
            p.update_settings(second_pass_fraction=rng.choice([0.0, 0.3, 1.0]), second_pass_seed=rng.randint(0, 5))
        if step % 50 == 0:
            assert p.status_counts() == p.status_counts(exact=True), step
    assert p.status_counts() == p.status_counts(exact=True)
    assert p.integrity_check() == "ok"
    p.close()
