"""The store and files: folder projects, import atomicity, export, image integrity, the CLI."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dfpe.formats.labelme import read_labelme
from dfpe.store import Project

from .store_fixtures import fruit, make_folder, write_image, write_labelme_for


def _xs(rev) -> list[float]:
    return [f.box.x1 for f in rev.fruits]


def test_plain_folder_opens_as_project(tmp_path: Path) -> None:
    folder = make_folder(tmp_path / "sample", n=6)
    (folder / "truth").mkdir()
    (folder / "truth" / "img_000.json").write_text("{}")  # ground truth is not an annotation
    with Project.open(folder) as p:
        assert p.image_count() == 6
        assert p.annotators() == ["alice", "bob"]
        rows = p.page()
        assert rows[0].path == "images/img_000.jpg" and rows[0].group is None
        assert rows[-1].path == "images/orchard_b/img_005.jpg" and rows[-1].group == "orchard_b"
        alice = p.head(rows[0].id, "alice")
        assert _xs(alice) == [10, 150] and alice.fruits[1].navel.visible is False
        assert p.head(rows[1].id, "bob") is None and p.head(rows[2].id, "bob") is not None
        c = p.status_counts()
        assert c["labelled_by"] == {"alice": 6, "bob": 3} and c["double_annotated"] == 3
        assert c == p.status_counts(exact=True)
        # the DB is now the source of truth: an edit stays, the files are not re-read
        p.save(rows[0].id, "alice", [fruit(12)], alice.id)
    assert (folder / ".dfpe" / "project.sqlite").is_file()
    assert not list((folder / ".dfpe").glob("*.building-*"))
    with Project.open(folder) as p:
        assert _xs(p.head(p.page()[0].id, "alice")) == [12]
        assert sum(1 for e in p.audit_log() if e["action"] == "init") == 1


def test_folder_built_once_by_concurrent_openers(tmp_path: Path) -> None:
    folder = make_folder(tmp_path / "sample", n=4)
    code = "import sys; from dfpe.store import Project; p = Project.open(sys.argv[1]); print(p.image_count(), len(p.history(1)))"
    procs = [subprocess.Popen([sys.executable, "-c", code, str(folder)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(3)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1] for o in outs]
    assert {o[0].strip() for o in outs} == {"4 2"}
    with Project.open(folder) as p:
        assert sum(1 for e in p.audit_log() if e["action"] == "init") == 1
        assert len(p.history(1)) == 2


def _labelled_batch(tmp_path: Path, new_project) -> tuple[Project, Path]:
    imgs = tmp_path / "images"
    for i in range(6):
        write_image(imgs / f"im{i}.jpg", 320, 240, seed=i)
    p = new_project(tmp_path, [imgs], progress=False)
    labels = tmp_path / "labels" / "carol"
    for i in range(6):
        write_labelme_for(labels / f"im{i}.json", imgs / f"im{i}.jpg", 320, 240, [fruit(10 + i)])
    (labels / "im4.json").write_text('{"version": "5.2.1", "shapes": [')  # truncated JSON
    doc = json.loads((labels / "im5.json").read_text())
    doc["shapes"][0]["points"] = [[10, 10], [900, 50]]  # box outside the 320x240 image
    (labels / "im5.json").write_text(json.dumps(doc))
    (labels / "stray.json").write_text(json.dumps({**doc, "imagePath": "../../../etc/passwd"}))  # escapes
    return p, labels


def test_import_accepts_good_files_in_one_batch_and_lists_bad(tmp_path: Path, new_project) -> None:
    p, labels = _labelled_batch(tmp_path, new_project)
    r = p.import_labelme(labels, "carol", progress=False)
    assert r.applied and r.imported == 4
    bad = {Path(path).name: reason for path, reason in r.rejected}
    assert set(bad) == {"im4.json", "im5.json", "stray.json"}
    assert "outside" in bad["im5.json"] and "outside" in bad["stray.json"]
    assert [e["action"] for e in p.audit_log()].count("import_labelme_batch") == 1
    ids = [row.id for row in p.page()]
    assert [_xs(p.head(i, "carol")) if p.head(i, "carol") else None for i in ids] == [[10], [11], [12], [13], None, None]
    # importing the same files again changes nothing and loses nothing
    r2 = p.import_labelme(labels, "carol", progress=False)
    assert r2.imported == 0 and r2.unchanged == 4
    assert len(p.history(ids[0], "carol")) == 1
    p.close()


def test_import_strict_imports_nothing(tmp_path: Path, new_project) -> None:
    p, labels = _labelled_batch(tmp_path, new_project)
    r = p.import_labelme(labels, "carol", strict=True, progress=False)
    assert not r.applied and r.imported == 0 and len(r.rejected) == 3
    assert p.annotators() == [] and p.status_counts()["revisions"] == 0
    p.close()


def test_import_failure_mid_write_rolls_back_everything(tmp_path: Path, monkeypatch, new_project) -> None:
    import dfpe.store.importexport as ie

    p, labels = _labelled_batch(tmp_path, new_project)
    real = ie.write_first_revisions

    def failing(*args, **kwargs):  # a real failure inside the transaction (disk full, …), rows already written
        real(*args, **kwargs)
        raise OSError("disk full")

    monkeypatch.setattr(ie, "write_first_revisions", failing)
    with pytest.raises(OSError):
        p.import_labelme(labels, "carol", progress=False)
    assert p.status_counts()["revisions"] == 0 and p.annotators() == []
    assert p.status_counts() == p.status_counts(exact=True)
    p.close()


def test_import_failure_on_top_of_heads_rolls_back_everything(tmp_path: Path, monkeypatch, new_project) -> None:
    """Images the annotator already has heads on go revision by revision; a failure there undoes the batch too."""
    import dfpe.store.importexport as ie

    p, labels = _labelled_batch(tmp_path, new_project)
    ids = [r.id for r in p.page()]
    mine = p.save(ids[0], "carol", [fruit(50)], None)
    real = ie.insert_revision

    def failing(*args, **kwargs):
        real(*args, **kwargs)
        raise OSError("disk full")

    monkeypatch.setattr(ie, "insert_revision", failing)
    with pytest.raises(OSError):
        p.import_labelme(labels, "carol", progress=False)
    assert p.status_counts()["revisions"] == 1 and p.head(ids[0], "carol").id == mine.id
    assert p.status_counts() == p.status_counts(exact=True)
    p.close()


def test_import_on_top_keeps_history(tmp_path: Path, new_project) -> None:
    p, labels = _labelled_batch(tmp_path, new_project)
    iid = p.page()[0].id
    mine = p.save(iid, "carol", [fruit(50)], None)
    p.import_labelme(labels, "carol", progress=False)
    hist = p.history(iid, "carol")
    assert [h.id for h in hist][0] == mine.id and _xs(hist[-1]) == [10] and hist[-1].parent_id == mine.id
    assert _xs(p.undo(iid, "carol")) == [50]
    p.close()


def test_export_labelme_round_trip_and_which(tmp_path: Path) -> None:
    folder = make_folder(tmp_path / "sample", n=4)
    with Project.open(folder) as p:
        ids = [r.id for r in p.page()]
        d = p.open_dispute(ids[0], "iou", {}, p.head(ids[0], "alice").id, p.head(ids[0], "bob").id)
        p.resolve_dispute(d, "dave", [fruit(77)], "agreed at the meeting")
        out = tmp_path / "out"
        r = p.export("labelme", out, which="consensus", progress=False)
        assert r.exported == 4 and r.from_consensus == 1 and not r.skipped
        back = read_labelme(out / "images" / "img_000.json", roots=[folder])
        assert [f.box.x1 for f in back.annotation.fruits] == [77]
        assert back.image_path == (folder / "images" / "img_000.jpg").resolve()
        # latest ignores consensus; an annotator's name picks that annotator
        r = p.export("labelme", tmp_path / "bob", which="bob", progress=False)
        assert r.exported == 2 and r.unlabelled == 2
        back = read_labelme(tmp_path / "bob" / "images" / "img_000.json", roots=[folder])
        assert [f.box.x1 for f in back.annotation.fruits] == [15, 150]
        with pytest.raises(Exception, match="no annotator"):
            p.export("labelme", tmp_path / "x", which="nobody", progress=False)


def test_export_yolo_and_coco(tmp_path: Path) -> None:
    folder = make_folder(tmp_path / "sample", n=4)
    with Project.open(folder) as p:
        calls: list[tuple[int, int]] = []
        r = p.export("yolo", tmp_path / "yolo", which="alice", progress=False, val_fraction=0.5, on_progress=lambda d, t: calls.append((d, t)))
        assert r.exported == 4 and not r.skipped
        assert calls == [(1, 4), (2, 4), (3, 4), (4, 4), (4, 4)]  # per image, then once at the end
        labels = sorted((tmp_path / "yolo" / "labels").rglob("*.txt"))
        assert len(labels) == 4 and all(len(f.read_text().splitlines()) == 2 for f in labels)
        assert (tmp_path / "yolo" / "data.yaml").is_file()
        r = p.export("coco", tmp_path / "coco", progress=False)
        doc = json.loads((tmp_path / "coco" / "annotations.json").read_text())
        assert len(doc["images"]) == 4 and len(doc["annotations"]) == 8
        assert (folder / doc["images"][0]["file_name"]).is_file()  # relative to the project root
        # and back in: the YOLO dataset imports as another annotator, matched by hash
        r = p.import_yolo(tmp_path / "yolo", "yolo_in", progress=False)
        assert r.imported == 4 and not r.rejected, r.rejected
        iid = p.page()[0].id
        a, y = p.head(iid, "alice").fruits, p.head(iid, "yolo_in").fruits
        assert [round(f.box.x1, 4) for f in y] == [round(f.box.x1, 4) for f in a]
        r = p.import_coco(tmp_path / "coco" / "annotations.json", "coco_in", progress=False)
        assert r.imported == 4 and not r.rejected, r.rejected


def test_integrity_moved_changed_duplicate(tmp_path: Path) -> None:
    folder = make_folder(tmp_path / "sample", n=4, nested=False)
    with Project.open(folder) as p:
        ids = [r.id for r in p.page()]
        before = p.head(ids[0], "alice")
        # moved: the file goes elsewhere; the project still opens and says so
        (folder / "images" / "moved").mkdir()
        os.replace(folder / "images" / "img_000.jpg", folder / "images" / "moved" / "img_000.jpg")
        # changed: new bytes under an old name
        write_image(folder / "images" / "img_001.jpg", 328, 240, seed=99)
    with Project.open(folder) as p:
        rep = p.check_integrity(progress=False)
        assert rep.missing == ["images/img_000.jpg"] and rep.changed == ["images/img_001.jpg"]
        c = p.status_counts()
        assert c["missing"] == 1 and c["changed"] == 1 and c == p.status_counts(exact=True)
        assert [r.id for r in p.page("problems")] == ids[:2]
        # re-adding finds the moved file by hash; annotations follow it
        shutil.copy(folder / "images" / "img_002.jpg", folder / "images" / "copy_of_2.jpg")
        s = p.add_images([folder / "images"], progress=False)
        assert s.moved == [("images/img_000.jpg", "images/moved/img_000.jpg")]
        assert s.duplicates == [("images/copy_of_2.jpg", "images/img_002.jpg")]
        assert s.changed == ["images/img_001.jpg"] and s.added == 0
        img = p.image(ids[0])
        assert img.path == "images/moved/img_000.jpg" and img.integrity == "ok"
        assert p.head(ids[0], "alice").id == before.id
        assert p.image(ids[1]).integrity == "changed"
        p.accept_image_change(ids[1], actor="alice")
        assert p.image(ids[1]).integrity == "ok"
        assert p.check_integrity(rehash=True, progress=False).ok
        assert p.status_counts() == p.status_counts(exact=True)
        # vanish and restore: verify_image flips the flag both ways
        data = (folder / "images" / "img_003.jpg").read_bytes()
        (folder / "images" / "img_003.jpg").unlink()
        assert p.verify_image(ids[3]).integrity == "missing"
        (folder / "images" / "img_003.jpg").write_bytes(data)
        assert p.verify_image(ids[3]).integrity == "ok"


def test_add_rejects_corrupt_images(tmp_path: Path, new_project) -> None:
    imgs = tmp_path / "imgs"
    write_image(imgs / "good.jpg")
    (imgs / "bad.jpg").write_bytes(b"\xff\xd8\xff not really a jpeg")
    p = new_project(tmp_path / "p", [imgs], progress=False)
    assert p.image_count() == 1
    assert [Path(x).name for x, _ in p.last_add.rejected] == ["bad.jpg"]
    p.close()


def _dfpe(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).parent / "dfpe"
    return subprocess.run([str(exe), *args], capture_output=True, text=True, cwd=cwd, timeout=120)


def test_cli_init_status_import_export(tmp_path: Path, pg_dsn: str | None) -> None:
    imgs = tmp_path / "photos"
    for i in range(3):
        write_image(imgs / f"p{i}.jpg", 320, 240, seed=i)
    proj = tmp_path / "proj"
    r = _dfpe("init", str(proj), "--images", str(imgs), "-q", *(["--db", pg_dsn] if pg_dsn else []))
    assert r.returncode == 0, r.stderr
    assert (proj / ".dfpe" / ("store.json" if pg_dsn else "project.sqlite")).is_file()
    assert "3 images registered" in r.stdout
    labels = tmp_path / "lab"
    for i in range(3):
        write_labelme_for(labels / f"p{i}.json", imgs / f"p{i}.jpg", 320, 240, [fruit(10)])
    (labels / "p9.json").write_text("{")
    r = _dfpe("import", str(proj), "--labelme", str(labels), "--annotator", "eve", "--strict", "-q")
    assert r.returncode == 1 and "nothing imported" in r.stdout and "p9.json" in r.stdout
    r = _dfpe("import", str(proj), "--labelme", str(labels), "--annotator", "eve", "-q")
    assert r.returncode == 1 and "3 imported" in r.stdout
    r = _dfpe("status", str(proj), "--json")
    c = json.loads(r.stdout)
    assert c["labelled_by"] == {"eve": 3} and c["images"] == 3
    r = _dfpe("status", str(proj))
    assert r.returncode == 0 and "labelled by: eve 3" in r.stdout
    r = _dfpe("export", str(proj), str(tmp_path / "y"), "--to", "yolo", "-q")
    assert r.returncode == 0, r.stderr + r.stdout
    assert "3 images" in r.stdout and (tmp_path / "y" / "data.yaml").is_file()
    r = _dfpe("add-images", str(proj), str(imgs), "-q")
    assert r.returncode == 0 and "3 already registered" in r.stdout
    r = _dfpe("status", str(tmp_path / "nothing"))
    assert r.returncode == 2 and "no such project" in r.stderr


def test_failed_folder_build_leaves_nothing_half_built(tmp_path: Path, monkeypatch) -> None:
    from dfpe.store.project import Project as P

    folder = make_folder(tmp_path / "sample", n=2)

    def boom(self, *a, **k):
        raise RuntimeError("killed mid-build")

    monkeypatch.setattr(P, "import_labelme", boom)
    with pytest.raises(RuntimeError):
        Project.open(folder)
    assert not (folder / ".dfpe" / "project.sqlite").exists()
    assert not [p.name for p in (folder / ".dfpe").iterdir() if "building" in p.name]
    monkeypatch.undo()
    with Project.open(folder) as p:
        assert p.image_count() == 2 and p.annotators() == ["alice", "bob"]


def test_export_while_another_process_writes(tmp_path: Path) -> None:
    folder = make_folder(tmp_path / "sample", n=6)
    with Project.open(folder) as p:
        iid = p.page()[0].id
    code = (
        "import sys; sys.path.insert(0, sys.argv[2]); from store_fixtures import fruit; from dfpe.store import Project\n"
        "p = Project.open(sys.argv[1]); h = p.head(1, 'alice')\n"
        "for k in range(60):\n    h = p.save(1, 'alice', [fruit(10 + k)], h.id)\n"
        "print('done', flush=True)\n"
    )
    writer = subprocess.Popen([sys.executable, "-c", code, str(folder), str(Path(__file__).parent)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    with Project.open(folder) as p:
        reports = [p.export("labelme", tmp_path / f"out{k}", progress=False) for k in range(4)]
    out, err = writer.communicate(timeout=120)
    assert writer.returncode == 0 and "done" in out, err
    assert all(r.exported == 6 and not r.skipped for r in reports)
    with Project.open(folder) as p:
        assert p.head(iid, "alice").fruits[0].box.x1 == 69 and len(p.history(iid, "alice")) == 61


def test_import_audits_each_revision_and_builds_on_undone_heads(tmp_path: Path, new_project) -> None:
    """First revisions go in set-wise, the rest one by one: the rows are what a save writes either way."""
    p, labels = _labelled_batch(tmp_path, new_project)
    ids = [r.id for r in p.page()]
    first = p.save(ids[1], "carol", [fruit(70)], None)
    assert p.undo(ids[1], "carol", first.id) is None  # a head row that holds nothing
    r = p.import_labelme(labels, "carol", progress=False)
    assert r.imported == 4 and r.unchanged == 0
    assert [_xs(p.head(i, "carol")) for i in ids[:4]] == [[10], [11], [12], [13]]
    assert [h.parent_id for h in p.history(ids[1], "carol")] == [None, None]
    rows = [e for e in p.audit_log() if e["action"] == "import_labelme"]
    assert sorted(e["image_id"] for e in rows) == ids[:4]
    for e in rows:
        assert e["actor"] == "carol" and e["revision_id"] == p.head(e["image_id"], "carol").id
        assert e["detail"] == {"annotator": "carol", "parent": None, "provenance": "manual", "n_fruits": 1}
    assert p.status_counts() == p.status_counts(exact=True)
    assert p.status_counts()["labelled_by"] == {"carol": 4}
    p.close()
