"""One keypoint rule on every route (dfpe.keypoints): a navel a little above a tight box is
the same YOLO line through store save → ``dfpe export``, ``dfpe import`` → export and
``dfpe convert``; one well outside is refused by all of them and is keypoint_outside_box for
``dfpe pose`` and the app's status. Real files, real CLI, real SQLite."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from app.labels import pose_line
from dfpe.formats.labelme import to_labelme_dict
from dfpe.geometry import pose_of_fruits
from dfpe.keypoints import box_tolerance
from dfpe.schema import Annotation, Box, Fruit, ImageRecord, Keypoint
from dfpe.store import Project

from .formats_data import write_image

W, H = 640, 480
BOX = Box(x1=200, y1=100, x2=320, y2=260)  # diagonal 200 px: tolerance 4 px


def _fruit(navel_y: float) -> Fruit:
    return Fruit(box=BOX, orientation="front", stem=Keypoint(x=250, y=240), navel=Keypoint(x=270, y=navel_y))


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dfpe.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def _layout(root: Path, navel_y: float) -> Path:
    """root/images/im.jpg and root/labels/alice/im.json (sample_data's layout)."""
    write_image(root / "images" / "im.jpg", W, H)
    ann = Annotation(image=ImageRecord(path="images/im.jpg", width=W, height=H), annotator="alice",
                     fruits=[_fruit(navel_y)])
    lab = root / "labels" / "alice" / "im.json"
    lab.parent.mkdir(parents=True)
    lab.write_text(json.dumps(to_labelme_dict(ann, "../../images/im.jpg")))
    return lab


def _yolo_line(dataset: Path) -> str:
    (txt,) = list(dataset.glob("labels/*/*.txt"))
    return txt.read_text().strip()


def _three_routes(tmp_path: Path, navel_y: float) -> dict[str, subprocess.CompletedProcess]:
    out: dict[str, subprocess.CompletedProcess] = {}
    # (a) the app's route: Project.save, then dfpe export.
    a = tmp_path / "a"
    write_image(a / "images" / "im.jpg", W, H)
    p = Project.init(a, [a / "images"], progress=False)
    try:
        image_id = p.image_by_path("images/im.jpg").id
        p.save(image_id, "alice", [_fruit(navel_y)], base_revision_id=None)
    finally:
        p.close()
    out["save"] = _run("export", str(a), str(tmp_path / "ya"), "--to", "yolo", "-q", cwd=tmp_path)
    # (b) dfpe import → dfpe export.
    b = tmp_path / "b"
    _layout(tmp_path / "src_b", navel_y)
    write_image(b / "images" / "im.jpg", W, H)
    assert _run("init", str(b), "--images", str(b / "images"), "-q", cwd=tmp_path).returncode == 0
    out["import"] = _run("import", str(b), "--labelme", str(tmp_path / "src_b" / "labels" / "alice"),
                         "--annotator", "alice", "-q", cwd=tmp_path)
    out["import_export"] = _run("export", str(b), str(tmp_path / "yb"), "--to", "yolo", "-q", cwd=tmp_path)
    # (c) dfpe convert, from inside the folder as the README does it.
    _layout(tmp_path / "c", navel_y)
    out["convert"] = _run("convert", "labels/alice", "out/yolo", "--to", "yolo", "-q", cwd=tmp_path / "c")
    out["pose"] = _run("pose", "--json", "labels/alice/im.json", cwd=tmp_path / "c")
    return out


def test_a_navel_just_above_the_box_is_one_yolo_line_on_every_route(tmp_path: Path) -> None:
    over = 3.0
    assert over < box_tolerance(BOX)
    r = _three_routes(tmp_path, BOX.y1 - over)
    for k in ("save", "import", "import_export", "convert", "pose"):
        assert r[k].returncode == 0, (k, r[k].stdout, r[k].stderr)
    lines = {_yolo_line(tmp_path / "ya"), _yolo_line(tmp_path / "yb"), _yolo_line(tmp_path / "c" / "out" / "yolo")}
    assert len(lines) == 1, lines
    vals = lines.pop().split()
    # k2 (navel) is kept, visible, and clamped onto the box's top edge.
    assert vals[10] == "2" and float(vals[9]) == pytest.approx(BOX.y1 / H, abs=1e-9)
    assert float(vals[8]) == pytest.approx(270 / W, abs=1e-9)
    (row,) = json.loads(r["pose"].stdout)["fruits"]
    assert row["status"] == "ok"
    pose = pose_of_fruits([_fruit(BOX.y1 - over)])
    assert pose.status_names == ["ok"]
    assert row["roll_deg"] == pytest.approx(float(pose.roll_deg[0]))
    # …and the pose is that of the clamped point, the one the YOLO line holds.
    on_edge = pose_of_fruits([_fruit(BOX.y1)])
    assert float(pose.yaw_deg[0]) == pytest.approx(float(on_edge.yaw_deg[0]))


def test_a_navel_well_above_the_box_is_refused_on_every_route(tmp_path: Path) -> None:
    over = 9.0
    assert over > box_tolerance(BOX)
    r = _three_routes(tmp_path, BOX.y1 - over)
    assert r["save"].returncode == 1  # the store keeps an edit in progress; the export refuses it
    assert "images/im.jpg" in r["save"].stdout and "fruit #1: navel (270, 91) lies 9 px outside its box" in r["save"].stdout
    assert not list((tmp_path / "ya").glob("labels/*/*.txt"))
    assert r["import"].returncode == 1
    assert "im.json" in r["import"].stdout and "navel at (270, 91) lies outside every dragon_fruit box" in r["import"].stdout
    assert r["convert"].returncode == 1
    assert "navel at (270, 91) lies outside every dragon_fruit box: 9 px outside the nearest" in r["convert"].stdout
    assert not (tmp_path / "c" / "out").exists()
    (row,) = json.loads(r["pose"].stdout)["fruits"]
    assert row["status"] == "keypoint_outside_box"
    # The app's status line reads the same geometry.
    pose = pose_of_fruits([_fruit(BOX.y1 - over)])
    assert pose.status_names == ["keypoint_outside_box"]
    assert pose_line(pose, 0).startswith("⚠ keypoint_outside_box")


def test_the_rule_scales_with_the_box_and_has_a_floor() -> None:
    import numpy as np

    from dfpe.geometry import estimate_pose
    from dfpe.keypoints import clamp, keeps, tolerance_px

    np.testing.assert_allclose(tolerance_px([[0, 0, 300, 400], [0, 0, 30, 40]]), [10.0, 2.0])
    big = Box(x1=0, y1=0, x2=300, y2=400)
    assert keeps(big, Keypoint(x=309.9, y=200)) and not keeps(big, Keypoint(x=310.1, y=200))
    assert keeps(big, Keypoint(x=-9.9, y=-9.9)) and not keeps(big, Keypoint(x=150, y=410.5))
    np.testing.assert_allclose(clamp([[309.0, -3.0], [10.0, 20.0]], [[0, 0, 300, 400]] * 2), [[300, 0], [10, 20]])
    boxes = np.array([[0, 0, 300, 400]] * 3, float)
    stems = np.array([[150, 409.9], [150, 410.1], [150, 400]], float)
    navels = np.array([[150, 20]] * 3, float)
    r = estimate_pose(boxes, stems, navels, np.ones(3, bool))
    assert r.status_names == ["ok", "keypoint_outside_box", "ok"]
    assert r.yaw_deg[0] == pytest.approx(r.yaw_deg[2]) and r.n[0] == pytest.approx(r.n[2])
