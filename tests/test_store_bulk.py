"""``Project.bulk_load`` writes what ``register_images`` + one ``save`` per label write (both backends)."""

from __future__ import annotations

import hashlib

import pytest

from dfpe.errors import ConflictError, DfpeError
from dfpe.store import AnnotationError, NewImage
from dfpe.schema import ProjectSettings

from .store_fixtures import fruit


def _images(n: int) -> list[NewImage]:
    return [NewImage(f"images/g{i // 10}/img_{i:04d}.jpg", 200, 100, hashlib.sha256(str(i).encode()).hexdigest(),
                     f"g{i // 10}") for i in range(n)]


def _labels(n: int) -> list[tuple[int, str, list]]:
    out = []
    for i in range(n):
        if i % 5 == 4:
            continue  # unlabelled
        out.append((i, "alice", [fruit(5 + i % 7), fruit(60)]))
        if i % 3 == 0:
            out.append((i, "bob", [fruit(8)]))
        if i % 11 == 0:
            out.append((i, "carol", []))  # an empty revision: labelled, no fruit
    return out


def _snapshot(p) -> dict:
    def row(r):
        return (r.annotator, r.author, r.provenance, r.parent_id, [f.model_dump() for f in r.fruits])

    return {
        "status": {k: v for k, v in p.status_counts().items()},
        "exact": p.status_counts(exact=True),
        "images": [(r.path, r.sha256, r.width, r.height, r.group, r.state, r.second_pass) for r in p.iter_images()],
        "heads": {r.path: {a: row(h) for a, h in p.heads(r.id).items()} for r in p.iter_images()},
        "filters": {f: [r.id for r in p.page(f, "bob", limit=1000)] for f in
                    ("all", "unlabelled", "labelled", "mine", "needs_second_pass", "done")},
        "saves": sorted((e["image_id"], e["detail"]["annotator"], e["detail"]["n_fruits"])
                        for e in p.audit_log(limit=10_000) if e["action"] == "save"),
    }


def test_bulk_load_matches_register_and_save(new_project, tmp_path):
    n = 60
    settings = ProjectSettings(second_pass_fraction=0.3)
    slow = new_project(tmp_path / "slow", progress=False, settings=settings)
    slow.register_images(_images(n))
    ids = [r.id for r in slow.iter_images()]
    for i, ann, fr in _labels(n):
        slow.save(ids[i], ann, fr, None)
    fast = new_project(tmp_path / "fast", progress=False, settings=settings)
    written = fast.bulk_load(_images(n), _labels(n), batch=7)  # several batches
    assert written == len(_labels(n))
    a, b = _snapshot(slow), _snapshot(fast)
    assert b["status"] == b["exact"]  # the recomputed stats agree with a scan
    assert a == b
    assert fast.status_counts()["revisions"] == written
    # The loaded project behaves as any other afterwards: triggers back on, ids continue.
    first = next(iter(fast.iter_images()))
    head = fast.head(first.id, "alice")
    rev = fast.save(first.id, "alice", [fruit(20)], head.id)
    assert rev.parent_id == head.id and rev.id == written + 1
    with pytest.raises(ConflictError):
        fast.save(first.id, "alice", [fruit(30)], head.id)
    fast.save(list(fast.iter_images())[4].id, "dave", [fruit(40)], None)
    assert fast.status_counts() == fast.status_counts(exact=True)


def test_bulk_load_refuses_bad_input_and_writes_nothing(new_project, tmp_path):
    p = new_project(tmp_path / "p", progress=False)
    imgs = _images(5)
    with pytest.raises(DfpeError, match="labelled twice"):
        p.bulk_load(imgs, [(0, "alice", [fruit(5)]), (0, "alice", [fruit(6)])])
    with pytest.raises(DfpeError, match="#9"):
        p.bulk_load(imgs, [(9, "alice", [fruit(5)])])
    with pytest.raises(AnnotationError):
        p.bulk_load(imgs, [(1, "alice", [fruit(190)])])  # the box leaves the 200-px image
    with pytest.raises(DfpeError, match="listed twice"):
        p.bulk_load([*imgs, imgs[0]], [])
    assert p.image_count() == 0 and p.status_counts()["revisions"] == 0
    assert p.status_counts() == p.status_counts(exact=True)
    p.bulk_load(imgs, [(1, "alice", [fruit(5)])])
    with pytest.raises(DfpeError, match="already has images"):
        p.bulk_load(_images(8)[5:], [])
    assert p.image_count() == 5


def test_bulk_load_of_large_batches_in_one_transaction(new_project, tmp_path):
    """Batches of thousands of rows, several in the one pipelined transaction on PostgreSQL
    (a statement prepared for one batch was once gone by the next)."""
    n = 4500
    p = new_project(tmp_path / "big", progress=False)
    labels = [(i, "alice", [fruit(5 + i % 7)]) for i in range(0, n, 3)]
    assert p.bulk_load(_images(n), labels, batch=2000) == len(labels)
    assert sum(1 for _ in p.iter_images()) == n
    assert p.status_counts()["labelled"] == len(labels)
