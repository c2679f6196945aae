"""Image-level statements: "done, no fruit", flags and skips with reasons, comments (schema v7),
and the CLI's clean printing (``dfpe status``, ``dfpe status --check``, ``dfpe pose``), on real
SQLite, real files and the real CLI in a subprocess."""

from __future__ import annotations

import json
import re
import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from dfpe.errors import DfpeError
from dfpe.store import Project
from dfpe.store import db as dbmod

from .store_fixtures import fruit, write_image

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_data"


def _cli(*args: str, cwd: Path, umask: int | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "COLUMNS": "80"}
    pre = (lambda: os.umask(umask)) if umask is not None else None
    return subprocess.run([sys.executable, "-m", "dfpe.cli", *args], cwd=cwd, capture_output=True, text=True,
                          env=env, preexec_fn=pre, timeout=300)


@pytest.fixture()
def proj(tmp_path: Path, new_project) -> Project:
    """On SQLite and on PostgreSQL (``backend``, tests/conftest.py)."""
    for i in range(4):
        write_image(tmp_path / "p" / "images" / f"img_{i}.jpg", 320, 240, seed=i)
    return new_project(tmp_path / "p", [tmp_path / "p" / "images"], progress=False)


def test_schema_v7_notes_are_append_only(proj: Project) -> None:
    assert dbmod.SCHEMA_VERSION >= 7
    img = proj.page()[0].id
    proj.add_comment(img, "alice", "two fruits hide behind the leaf")
    statements = ("UPDATE image_notes SET text = 'x'", "DELETE FROM image_notes")
    if getattr(proj.db, "dsn", None):  # PostgreSQL: the same triggers, raised by the server
        import psycopg

        assert proj.db.schema_version() == dbmod.SCHEMA_VERSION
        with psycopg.connect(proj.db.dsn, autocommit=True) as conn:
            for sql in statements:
                with pytest.raises(psycopg.errors.RaiseException, match="append-only"):
                    conn.execute(sql)
        return
    assert proj.db.conn.execute("PRAGMA user_version").fetchone()[0] == dbmod.SCHEMA_VERSION
    for sql in statements:
        with pytest.raises(sqlite3.IntegrityError, match="append-only"):
            proj.db.conn.execute(sql)


def test_a_v6_project_migrates_to_v7_keeping_its_work(tmp_path: Path) -> None:
    write_image(tmp_path / "p" / "images" / "a.jpg")
    with Project.init(tmp_path / "p", [tmp_path / "p" / "images"], progress=False) as p:
        p.save(p.page()[0].id, "alice", [fruit(10)], base_revision_id=None)
        path = p.db_path
    conn = sqlite3.connect(path)
    conn.execute("DROP TABLE image_flags")
    for t in ("image_notes_no_update", "image_notes_no_delete"):
        conn.execute(f"DROP TRIGGER {t}")
    conn.execute("DROP TABLE image_notes")
    for t in ("disputes_stats_insert", "disputes_stats_update", "disputes_stats_delete"):  # version 8's
        conn.execute(f"DROP TRIGGER {t}")
    conn.execute("DELETE FROM stats WHERE key = 'open_disputes'")
    conn.execute("PRAGMA user_version = 6")
    conn.commit()
    conn.close()
    with Project.open(tmp_path / "p") as p:
        assert p.db.conn.execute("PRAGMA user_version").fetchone()[0] == dbmod.SCHEMA_VERSION
        img = p.page()[0].id
        assert len(p.head(img, "alice").fruits) == 1
        p.flag_image(img, "blurry", "bob")
        assert p.flag_counts()["flagged"] == 1


def test_done_no_fruit_is_labelled_undoable_audited_and_refused_over_fruits(proj: Project) -> None:
    a, b = (r.id for r in proj.page()[:2])
    rev = proj.mark_no_fruit(a, "alice", base_revision_id=None)
    assert rev.n_fruits == 0 and proj.is_no_fruit(a, "alice")
    assert proj.image(a).state != "unlabelled"
    assert proj.status_counts()["labelled"] == 1 and proj.flag_counts()["no_fruit"] == 1
    assert [e["action"] for e in proj.audit_log(a)][-1] == "no_fruit"
    assert proj.mark_no_fruit(a, "alice", base_revision_id=rev.id).id == rev.id  # twice: one revision
    assert len(proj.history(a)) == 1
    # undo takes the statement back with its revision; redo brings both back
    proj.undo(a, "alice")
    assert not proj.is_no_fruit(a, "alice") and proj.image(a).state == "unlabelled"
    proj.redo(a, "alice")
    assert proj.is_no_fruit(a, "alice") and proj.flag_counts()["no_fruit"] == 1
    # an image with fruits is not "no fruit": refused, nothing written
    proj.save(b, "alice", [fruit(10)], base_revision_id=None)
    n = len(proj.history(b))
    with pytest.raises(DfpeError, match="delete them"):
        proj.mark_no_fruit(b, "alice", base_revision_id=proj.head(b, "alice").id)
    assert len(proj.history(b)) == n and not proj.is_no_fruit(b, "alice")


def test_next_to_label_skips_no_fruit_flagged_and_my_skips(proj: Project) -> None:
    ids = [r.id for r in proj.page()]
    proj.mark_no_fruit(ids[0], "alice", base_revision_id=None)
    proj.flag_image(ids[1], "not a dragon fruit field", "bob")
    proj.skip_image(ids[2], "alice", "cannot tell the navel in this light")
    assert proj.next_to_label(None, "alice").id == ids[3]
    # bob's turn: alice's skip is hers, so bob is offered it; the flag holds for everyone
    assert proj.next_to_label(None, "bob").id == ids[2]
    assert proj.unflag_image(ids[1], "carol", "it is one after all")
    assert proj.next_to_label(None, "alice").id == ids[1]
    assert not proj.unflag_image(ids[1], "carol")  # nothing left to clear
    kinds = [n.kind for n in proj.image_notes(ids[1])]
    assert kinds == ["flag", "unflag"]
    assert [f.kind for f in proj.image_flags(ids[2])] == ["skip"] and proj.image_flags(ids[2])[0].owner == "alice"
    with pytest.raises(DfpeError, match="needs a reason"):
        proj.flag_image(ids[3], "  ", "bob")
    assert proj.flag_counts() == {"flagged": 0, "skipped": 1, "no_fruit": 1, "comments": 0}


def test_no_fruit_exports_as_an_image_without_objects(proj: Project, tmp_path: Path) -> None:
    ids = [r.id for r in proj.page()]
    proj.mark_no_fruit(ids[0], "alice", base_revision_id=None)
    proj.save(ids[1], "alice", [fruit(10)], base_revision_id=None)
    out = tmp_path / "yolo"
    report = proj.export("yolo", out, progress=False, val_fraction=0.0)
    labels = {p.stem: p.read_text() for p in out.rglob("labels/*/*.txt")}
    name0 = Path(proj.image(ids[0]).path).stem
    assert labels[name0] == ""  # an empty label file: Ultralytics' background image
    assert labels[Path(proj.image(ids[1]).path).stem].strip()
    assert (out / "images" / "train" / f"{name0}.jpg").exists()
    assert report.unlabelled == 2
    coco = tmp_path / "coco"
    proj.export("coco", coco, progress=False)
    doc = json.loads((coco / "annotations.json").read_text())
    names = {im["file_name"].rsplit("/", 1)[-1]: im["id"] for im in doc["images"]}
    assert f"{name0}.jpg" in names
    assert not [a for a in doc["annotations"] if a["image_id"] == names[f"{name0}.jpg"]]


def _sample(tmp_path: Path) -> Path:
    dst = tmp_path / "s"
    shutil.copytree(SAMPLE, dst, ignore=shutil.ignore_patterns(".dfpe"))
    return dst


def test_status_counts_flags_and_no_fruit_and_check_prints_cleanly(tmp_path: Path) -> None:
    s = _sample(tmp_path)
    with Project.open(s) as p:
        todo = p.page("unlabelled")
        p.mark_no_fruit(todo[0].id, "carol", base_revision_id=None)
        p.flag_image(todo[1].id, "lens fogged", "carol")
        p.skip_image(todo[2].id, "carol", "too dark")
        p.add_comment(todo[2].id, "carol", "ask bob")
    proc = _cli("status", str(s), "--check", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "done with no fruit 1, flagged 1, skipped by someone 1, comments 1" in proc.stdout
    assert "21 labelled" in proc.stdout  # the sample's 20 and carol's empty one
    assert f"flagged: {todo[1].path}: lens fogged (carol)" in proc.stdout
    assert "\r" not in proc.stderr and "it/s" not in proc.stderr and "image/s" not in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
    doc = json.loads(_cli("status", str(s), "--json", cwd=tmp_path).stdout)
    assert doc["flagged"] == 1 and doc["no_fruit"] == 1


def test_pose_prints_one_aligned_line_per_fruit_with_signed_intervals(tmp_path: Path) -> None:
    s = _sample(tmp_path)
    files = sorted((s / "labels" / "alice").glob("*.json"))[:4]
    proc = _cli("pose", *[str(f.relative_to(s)) for f in files], cwd=s)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    n_fruits = sum(len([sh for sh in json.loads(f.read_text())["shapes"] if sh["shape_type"] == "rectangle"])
                   for f in files)
    assert len(lines) == 1 + n_fruits, proc.stdout  # nothing wrapped onto a second line
    status_col = lines[0].index("status")
    for line in lines[1:]:
        assert line.split()[0].endswith(".json") and "…" not in line.split()[0]  # whole names
        assert line[status_col - 2:status_col] == "  " and line[status_col] != " "  # one column
        if " back " in line and "ok" in line:  # a back fruit's yaw is negative, its interval too
            m = re.search(r"(-?[\d.]+)° \((-?\d+)…(-?\d+)°\)", line)
            yaw, lo, hi = (float(x) for x in m.groups())
            assert yaw < 0 and lo < hi <= 0 and lo - 0.5 <= yaw <= hi + 0.5, line
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    proc = _cli("pose", str(bad), cwd=s)
    assert proc.returncode == 1 and "bad.json" in proc.stderr and "Traceback" not in proc.stderr
    assert proc.stdout == ""  # no empty table after the error


def test_yolo_export_folders_follow_the_umask(tmp_path: Path) -> None:
    s = _sample(tmp_path)
    proc = _cli("export", str(s), str(tmp_path / "out"), "--to", "yolo", cwd=tmp_path, umask=0o022)
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "out"
    for d in (out, out / "labels", out / "labels" / "train", out / "images"):
        assert oct(d.stat().st_mode & 0o777) == oct(0o755), d
    label = next(out.rglob("labels/*/*.txt"))
    assert oct(label.stat().st_mode & 0o777) == oct(0o644)
