"""Crash safety: every acknowledged edit survives SIGKILL of the writing process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from dfpe.store import NewImage, Project

_CHILD = textwrap.dedent("""
    import sys
    from dfpe.schema import Box, Fruit, Keypoint, Orientation
    from dfpe.store import Project
    p = Project.open(sys.argv[1])
    ids = [r.id for r in p.page(limit=1000)]
    heads = {}
    for k in range(1000):
        iid = ids[k % len(ids)]
        x = 1.0 + (k % 500) + (k // 500) * 0.25
        f = Fruit(box=Box(x1=x, y1=5.0, x2=x + 20.0, y2=45.0), orientation=Orientation.front,
                  stem=Keypoint(x=x + 10.0, y=7.0), navel=Keypoint(x=x + 10.0, y=40.0, visible=k % 2 == 0))
        rev = p.save(iid, "alice", [f], heads.get(iid))
        heads[iid] = rev.id
        # acknowledged only once save() has returned, i.e. after COMMIT
        print(f"{k} {iid} {rev.id} {x!r}", flush=True)
""")


def test_acknowledged_edits_survive_sigkill(tmp_path: Path, new_project) -> None:
    p = new_project(tmp_path / "proj", progress=False)
    p.register_images([NewImage(f"img/{i:03d}.jpg", 640, 480, f"{i:064x}") for i in range(37)])
    p.close()
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(tmp_path / "proj")],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    acked: list[tuple[int, int, int, float]] = []
    target = 300  # kill mid-stream, well before the 1,000th edit
    deadline = time.monotonic() + 120
    assert child.stdout is not None
    while len(acked) < target and time.monotonic() < deadline:
        line = child.stdout.readline()
        if not line:
            break
        k, iid, rid, x = line.split()
        acked.append((int(k), int(iid), int(rid), float(x)))
    os.kill(child.pid, signal.SIGKILL)
    child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL, child.stderr.read()
    assert len(acked) == target, child.stderr.read()

    with Project.open(tmp_path / "proj") as q:
        assert q.integrity_check() == "ok"
        for k, iid, rid, x in acked:
            rev = q.revision(rid)
            assert rev.image_id == iid and rev.annotator == "alice"
            assert rev.fruits[0].box.x1 == x
        # each image's head is at least its last acknowledged revision (the child may have
        # committed more than we read before the kill, never less)
        last: dict[int, int] = {}
        for k, iid, rid, x in acked:
            last[iid] = rid
        for iid, rid in last.items():
            assert q.head(iid, "alice").id >= rid
        total = sum(len(q.history(iid, "alice")) for iid in last)
        assert total >= target
        assert total < 1000  # the kill really came mid-stream
        # the project is fully writable after the crash
        iid = acked[0][1]
        q.save(iid, "alice", [], q.head(iid, "alice").id)
