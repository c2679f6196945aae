"""``dfpe convert`` end to end through the real CLI (typer's CliRunner and one subprocess)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from dfpe.cli import app
from dfpe.formats.coco import read_coco
from dfpe.formats.labelme import read_labelme, write_labelme
from dfpe.formats.yolo import read_yolo_dataset, validate_yolo_labels

from .formats_data import same_fruits, scene, write_image

runner = CliRunner()


def _project(tmp_path: Path, n: int = 6) -> tuple[Path, dict[str, object]]:
    """A LabelMe folder the way annotators keep one: labels/ beside images/."""
    src = tmp_path / "src"
    anns = {}
    for i in range(n):
        w, h = (640, 480) if i % 2 else (800, 600)
        write_image(src / "images" / f"im{i}.jpg", w, h, seed=i)
        ann = scene(w, h, seed=i, path=f"images/im{i}.jpg")
        write_labelme(src / "labels" / f"im{i}.json", ann, f"../images/im{i}.jpg")
        anns[f"im{i}"] = ann
    return src, anns


def _invoke(*args: str):  # noqa: ANN202
    return runner.invoke(app, ["convert", *args, "-q"])


def test_labelme_to_yolo_and_back(tmp_path: Path) -> None:
    src, anns = _project(tmp_path)
    r = _invoke(str(src), str(tmp_path / "yolo"), "--to", "yolo", "--val-fraction", "0.5")
    assert r.exit_code == 0, r.output
    assert "converted 6 image(s)" in r.output and "skipped 0 files" in r.output
    data = yaml.safe_load((tmp_path / "yolo" / "data.yaml").read_text())
    assert data["kpt_shape"] == [4, 3] and data["names"] == {0: "fruit_front", 1: "fruit_back"}
    for lab in (tmp_path / "yolo" / "labels").glob("*/*.txt"):
        assert validate_yolo_labels(lab.read_text(), 2, lab) == []
    back = {img.stem: a for a, img in read_yolo_dataset(tmp_path / "yolo")}
    for k, ann in anns.items():
        same_fruits(ann.fruits, back[k].fruits, 1e-6 * 800)
    # YOLO → LabelMe: a folder of JSON the LabelMe reader takes back.
    r = _invoke(str(tmp_path / "yolo"), str(tmp_path / "lm"), "--to", "labelme", "--copy-images")
    assert r.exit_code == 0, r.output
    jsons = sorted((tmp_path / "lm").rglob("*.json"))
    assert len(jsons) == 6
    for j in jsons:
        res = read_labelme(j)
        assert res.image_exists and not res.image_path.is_symlink()
        same_fruits(anns[j.stem].fruits, res.annotation.fruits, 1e-6 * 800)


def test_labelme_to_coco_to_labelme(tmp_path: Path) -> None:
    src, anns = _project(tmp_path, 4)
    r = _invoke(str(src), str(tmp_path / "coco.json"), "--to", "coco")
    assert r.exit_code == 0, r.output
    items = read_coco(tmp_path / "coco.json")
    assert sorted(n for _, n in items) == [f"images/im{i}.jpg" for i in range(4)]
    for a, name in items:
        same_fruits(anns[Path(name).stem].fruits, a.fruits, 0.0)
    r = _invoke(str(tmp_path / "coco.json"), str(tmp_path / "lm"), "--to", "labelme", "--images", str(src))
    assert r.exit_code == 0, r.output
    for i in range(4):
        res = read_labelme(tmp_path / "lm" / "images" / f"im{i}.json", roots=[tmp_path])
        assert res.image_path == (src / "images" / f"im{i}.jpg").resolve()
        same_fruits(anns[f"im{i}"].fruits, res.annotation.fruits, 0.0)


def test_skips_are_reported_and_set_the_exit_status(tmp_path: Path) -> None:
    src, _ = _project(tmp_path, 3)
    (src / "labels" / "broken.json").write_text('{"shapes": [')
    doc = json.loads((src / "labels" / "im0.json").read_text())
    (src / "labels" / "escape.json").write_text(json.dumps({**doc, "imagePath": "../../../etc/passwd"}))
    (src / "labels" / "wrong_size.json").write_text(json.dumps({**doc, "imageWidth": 1000}))
    (src / "labels" / "escape_img.json").write_text(json.dumps({**doc, "imagePath": "../images/im9.jpg"}))
    write_image(tmp_path / "outside.jpg", 800, 600)
    (src / "images" / "im9.jpg").symlink_to(tmp_path / "outside.jpg")
    before = sorted(p.name for p in tmp_path.iterdir())
    r = _invoke(str(src), str(tmp_path / "out" / "yolo"), "--to", "yolo")
    assert r.exit_code == 1, r.output
    assert "refused 4 file(s)" in r.output and "nothing written" in r.output
    assert f"{src / 'labels' / 'broken.json'}: not valid JSON" in r.output
    assert f"{src / 'labels' / 'escape.json'}: imagePath '../../../etc/passwd' resolves to" in r.output
    assert "--root" in r.output  # the refusal names the fix
    assert "escape_img.json: imagePath '../images/im9.jpg' resolves to" in r.output  # the symlink escape
    assert "wrong_size.json: imageWidth x imageHeight = 1000x600" in r.output
    # A failed convert leaves nothing behind: not the dataset, not the folder made for it.
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    for to, dst in (("labelme", "lm"), ("coco", "c/coco.json")):
        r = _invoke(str(src), str(tmp_path / dst), "--to", to)
        assert r.exit_code == 1 and "nothing written" in r.output, r.output
        assert sorted(p.name for p in tmp_path.iterdir()) == before
    # --skip-invalid writes the good files and exits 0.
    r = _invoke(str(src), str(tmp_path / "yolo"), "--to", "yolo", "--skip-invalid")
    assert r.exit_code == 0 and "skipped 4 file(s)" in r.output and "converted 3 image(s)" in r.output
    assert sorted(p.stem for p in (tmp_path / "yolo" / "labels").glob("*/*.txt")) == ["im0", "im1", "im2"]
    r = _invoke(str(src), str(tmp_path / "lm"), "--to", "labelme", "--skip-invalid")
    assert r.exit_code == 0
    assert sorted(p.name for p in (tmp_path / "lm").rglob("*.json")) == ["im0.json", "im1.json", "im2.json"]
    assert not list((tmp_path / "lm").glob(".dfpe-partial-*"))


def test_nothing_to_convert_writes_nothing(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    r = _invoke(str(tmp_path / "empty"), str(tmp_path / "out" / "yolo"), "--to", "yolo")
    assert r.exit_code == 1 and "nothing to convert" in r.output and "train with" not in r.output
    assert not (tmp_path / "out").exists()


def test_yolo_import_skips_bad_labels(tmp_path: Path) -> None:
    src, _ = _project(tmp_path, 4)
    assert _invoke(str(src), str(tmp_path / "yolo"), "--to", "yolo").exit_code == 0
    bad = next((tmp_path / "yolo" / "labels").glob("*/im1.txt"))
    bad.write_text("0 0.5 0.5 0.2 0.2 1.5 0.5 2 0 0 0 0 0 0 0 0 0\n")
    r = _invoke(str(tmp_path / "yolo"), str(tmp_path / "coco.json"), "--to", "coco")
    assert r.exit_code == 1 and f"{bad}: line 1: keypoint coordinate 1.5 > 1.01" in r.output
    assert not (tmp_path / "coco.json").exists()
    r = _invoke(str(tmp_path / "yolo"), str(tmp_path / "coco.json"), "--to", "coco", "--skip-invalid")
    assert r.exit_code == 0 and len(read_coco(tmp_path / "coco.json")) == 3


def test_single_class_and_bad_arguments(tmp_path: Path) -> None:
    src, _ = _project(tmp_path, 2)
    r = _invoke(str(src), str(tmp_path / "y1"), "--to", "yolo", "--single-class", "--copy-images")
    assert r.exit_code == 0, r.output
    assert yaml.safe_load((tmp_path / "y1" / "data.yaml").read_text())["names"] == {0: "dragon_fruit"}
    assert not any(p.is_symlink() for p in (tmp_path / "y1" / "images").glob("*/*"))
    assert _invoke(str(tmp_path / "nothing"), str(tmp_path / "o"), "--to", "yolo").exit_code == 2
    assert _invoke(str(src), str(tmp_path / "o"), "--to", "pascal").exit_code == 2
    assert _invoke(str(src), str(tmp_path / "o"), "--to", "yolo", "--val-fraction", "2").exit_code == 2


def test_coco_to_yolo_single_file_and_trusted_sizes(tmp_path: Path) -> None:
    src, anns = _project(tmp_path, 3)
    assert _invoke(str(src), str(tmp_path / "c.json"), "--to", "coco").exit_code == 0
    r = _invoke(str(tmp_path / "c.json"), str(tmp_path / "y"), "--to", "yolo", "--images", str(src))
    assert r.exit_code == 0, r.output
    back = {img.stem: a for a, img in read_yolo_dataset(tmp_path / "y")}
    for k, ann in anns.items():
        same_fruits(ann.fruits, back[k].fruits, 1e-6 * 800)
    # A single LabelMe file as SRC.
    r = _invoke(str(src / "labels" / "im0.json"), str(tmp_path / "one"), "--to", "labelme", "--root", str(src))
    assert r.exit_code == 0 and "converted 1 image(s)" in r.output
    # --trust-sizes skips the header check: a wrong imageWidth then goes through unnoticed by design.
    doc = json.loads((src / "labels" / "im1.json").read_text())
    (src / "labels" / "im1.json").write_text(json.dumps({**doc, "imageWidth": 700}))
    assert _invoke(str(src), str(tmp_path / "t1"), "--to", "coco").exit_code == 1
    assert _invoke(str(src), str(tmp_path / "t2"), "--to", "coco", "--trust-sizes").exit_code == 0


@pytest.mark.slow
def test_installed_command_runs(tmp_path: Path) -> None:
    src, _ = _project(tmp_path, 2)
    exe = Path(sys.executable).parent / "dfpe"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "dfpe.cli"]
    p = subprocess.run([*cmd, "convert", str(src), str(tmp_path / "y"), "--to", "yolo"], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "converted 2 image(s)" in p.stdout and "yolo export" in p.stderr  # the tqdm bar


def test_one_warning_line_per_kind(tmp_path: Path) -> None:
    src, _ = _project(tmp_path, 6)
    for f in sorted((src / "labels").glob("*.json")):
        doc = json.loads(f.read_text())
        for sh in doc["shapes"]:
            if sh["shape_type"] == "point":
                sh["group_id"] = None  # "has no group_id; taken as visible": one warning per point
        doc["shapes"].append({"label": "leaf", "points": [[1, 1], [5, 5], [1, 5]], "group_id": None,
                              "shape_type": "polygon"})
        f.write_text(json.dumps(doc))
    r = _invoke(str(src), str(tmp_path / "y"), "--to", "yolo")
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.output.splitlines() if ln.startswith("warning:")]
    n_points = sum(1 for f in (src / "labels").glob("*.json")
                   for sh in json.loads(f.read_text())["shapes"] if sh["shape_type"] == "point")
    no_gid = [ln for ln in lines if "has no group_id; taken as visible" in ln]
    assert len(no_gid) == 2  # one for stems, one for navels
    assert sum(int(ln.rsplit("— ", 1)[1].split()[0].replace(",", "")) for ln in no_gid) == n_points
    (leaf,) = [ln for ln in lines if "'leaf' of type 'polygon' ignored" in ln]
    assert "— 6 of this kind" in leaf
    total = int(r.output.rsplit(" warning(s)", 1)[0].rsplit("\n", 1)[1])
    assert total >= n_points + 6 and len(lines) <= total - n_points  # one line per kind, not per warning
    r = runner.invoke(app, ["convert", str(src), str(tmp_path / "y"), "--to", "yolo", "-q", "--verbose"])
    assert len([ln for ln in r.output.splitlines() if ln.startswith("warning:")]) == total
