"""The smaller import holes of issue 15 (item 7) and issue 16 (item 3), each through the real
CLI or reader on real files: truncated images, FIFOs, duplicate JSON keys, duplicate COCO
annotation ids, too many fruits in one image, a YOLO ``path:`` outside its folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from dfpe.errors import FormatError
from dfpe.formats.coco import read_coco, to_coco
from dfpe.formats.labelme import read_labelme, to_labelme_dict
from dfpe.formats.yolo import read_yolo_dataset
from dfpe.schema import Annotation, Box, Fruit, ImageRecord, Keypoint

from .formats_data import write_image


def _run(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dfpe.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


def _truncate(path: Path, keep: float = 0.6) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
def test_truncated_image_refused_by_init_and_add_images(tmp_path: Path, suffix: str) -> None:
    write_image(tmp_path / "imgs" / "good.jpg", 320, 240)
    bad = write_image(tmp_path / "imgs" / f"cut{suffix}", 640, 480, seed=5)
    _truncate(bad)
    r = _run("init", "proj", "--images", "imgs", "-q", cwd=tmp_path)
    assert r.returncode == 1, r.stdout + r.stderr
    assert f"rejected: {bad.resolve()}: corrupt or truncated image data" in r.stdout
    assert "1 images registered" in r.stdout
    write_image(tmp_path / "more" / "fine.png", 100, 80, seed=2)
    bad2 = write_image(tmp_path / "more" / f"cut2{suffix}", 640, 480, seed=6)
    _truncate(bad2, 0.9)
    r = _run("add-images", "proj", "more", "-q", cwd=tmp_path)
    assert r.returncode == 1 and "1 added" in r.stdout
    assert f"rejected: {bad2.resolve()}: corrupt or truncated image data" in r.stdout


def test_add_images_skips_a_fifo_instead_of_hanging(tmp_path: Path) -> None:
    write_image(tmp_path / "imgs" / "a.jpg", 320, 240)
    os.mkfifo(tmp_path / "imgs" / "pipe.jpg")
    r = _run("init", "proj", "--images", "imgs", "-q", cwd=tmp_path, timeout=60)
    assert r.returncode == 0 and "1 images registered" in r.stdout
    assert "pipe.jpg: not a regular file" in r.stderr
    os.mkfifo(tmp_path / "imgs" / "pipe2.png")
    r = _run("add-images", "proj", "imgs", "-q", cwd=tmp_path, timeout=60)
    assert r.returncode == 0 and "pipe2.png: not a regular file" in r.stderr


def _labelme_text(tmp_path: Path) -> str:
    write_image(tmp_path / "img.jpg", 640, 480)
    ann = Annotation(image=ImageRecord(path="img.jpg", width=640, height=480), annotator="a",
                     fruits=[Fruit(box=Box(x1=10, y1=10, x2=200, y2=200), orientation="front",
                                   stem=Keypoint(x=50, y=50), navel=Keypoint(x=150, y=150))])
    return json.dumps(to_labelme_dict(ann, "img.jpg"), indent=1)


def test_duplicate_json_keys_refused_on_import_and_convert(tmp_path: Path) -> None:
    text = _labelme_text(tmp_path / "src")
    dup = text.rstrip().rstrip("}") + ', "shapes": []\n}'
    (tmp_path / "src" / "img.json").write_text(dup)
    assert json.loads(dup)["shapes"] == []  # what a plain json.load would have imported
    with pytest.raises(FormatError, match=r"img\.json: invalid JSON: key 'shapes' appears twice in one object"):
        read_labelme(tmp_path / "src" / "img.json")
    r = _run("convert", "src", "out", "--to", "yolo", "-q", cwd=tmp_path)
    assert r.returncode == 1 and "key 'shapes' appears twice" in r.stdout and not (tmp_path / "out").exists()
    # Nested objects too (a shape with two labels).
    nested = text.replace('"label": "dragon_fruit",', '"label": "dragon_fruit", "label": "stem",', 1)
    (tmp_path / "src" / "img.json").write_text(nested)
    with pytest.raises(FormatError, match="key 'label' appears twice"):
        read_labelme(tmp_path / "src" / "img.json")
    write_image(tmp_path / "p" / "images" / "img.jpg", 640, 480)
    (tmp_path / "lab").mkdir()
    (tmp_path / "lab" / "img.json").write_text(dup.replace('"img.jpg"', '"../p/images/img.jpg"'))
    assert _run("init", "p", "--images", "p/images", "-q", cwd=tmp_path).returncode == 0
    r = _run("import", "p", "--labelme", "lab", "--annotator", "x", "-q", cwd=tmp_path)
    assert r.returncode == 1 and "key 'shapes' appears twice" in r.stdout and "0 imported" in r.stdout


def _coco_doc(n_images: int = 2, fruits: int = 2) -> dict:
    items = []
    for i in range(n_images):
        fr = [Fruit(box=Box(x1=10 + j, y1=10, x2=60 + j, y2=60), orientation="front",
                    stem=Keypoint(x=20 + j, y=20), navel=Keypoint(x=50 + j, y=50)) for j in range(fruits)]
        items.append(Annotation(image=ImageRecord(path=f"im{i}.jpg", width=640, height=480), annotator="a",
                                fruits=fr))
    return to_coco(items)


def test_duplicate_coco_annotation_ids_and_keys_refused(tmp_path: Path) -> None:
    doc = _coco_doc()
    doc["annotations"][3]["id"] = doc["annotations"][0]["id"]
    (tmp_path / "c.json").write_text(json.dumps(doc))
    with pytest.raises(FormatError, match=r"c\.json: annotations\[3\]\.id 1 is used twice \(first by annotations\[0\]\)"):
        read_coco(tmp_path / "c.json")
    text = json.dumps(_coco_doc())
    (tmp_path / "d.json").write_text(text[:-1] + ', "annotations": []}')
    with pytest.raises(FormatError, match="key 'annotations' appears twice"):
        read_coco(tmp_path / "d.json")


def test_fruit_cap_per_image(tmp_path: Path) -> None:
    from dfpe.schema import MAX_FRUITS_PER_IMAGE

    doc = _coco_doc(n_images=2, fruits=1)
    extra = [dict(doc["annotations"][1], id=10 + k) for k in range(MAX_FRUITS_PER_IMAGE)]
    doc["annotations"].extend(extra)  # image 2 now has 1,001 fruits
    (tmp_path / "c.json").write_text(json.dumps(doc))
    errors: list[tuple[str, str]] = []
    items = read_coco(tmp_path / "c.json", errors=errors)
    assert [name for _, name in items] == ["im0.jpg"]
    assert errors == [(f"{tmp_path / 'c.json'}#im1.jpg",
                       f"image 'im1.jpg' has {MAX_FRUITS_PER_IMAGE + 1:,} fruits, more than the "
                       f"{MAX_FRUITS_PER_IMAGE:,} allowed per image")]
    # LabelMe: a file with 1,001 boxes is refused.
    write_image(tmp_path / "img.jpg", 640, 480)
    box = {"label": "dragon_fruit", "points": [[1, 1], [30, 30]], "group_id": 0, "shape_type": "rectangle"}
    lm = {"version": "5.2.1", "flags": {}, "shapes": [box] * (MAX_FRUITS_PER_IMAGE + 1), "imagePath": "img.jpg",
          "imageData": None, "imageWidth": 640, "imageHeight": 480}
    (tmp_path / "img.json").write_text(json.dumps(lm))
    with pytest.raises(FormatError, match=r"img\.json: 1,001 dragon_fruit boxes, more than the 1,000 allowed"):
        read_labelme(tmp_path / "img.json")
    with pytest.raises(ValueError, match="1,001 fruits"):
        Annotation(image=ImageRecord(path="x.jpg", width=640, height=480), annotator="a",
                   fruits=[Fruit(box=Box(x1=1, y1=1, x2=30, y2=30), orientation="front")] * 1001)


def test_yolo_path_outside_the_folder_is_an_error(tmp_path: Path) -> None:
    write_image(tmp_path / "ds" / "images" / "train" / "a.jpg", 320, 240)
    (tmp_path / "ds" / "labels" / "train").mkdir(parents=True)
    data = {"path": str(tmp_path / "elsewhere"), "train": "images/train", "val": "images/train",
            "kpt_shape": [4, 3], "flip_idx": [0, 1, 2, 3], "names": {0: "fruit_front", 1: "fruit_back"}}
    (tmp_path / "ds" / "data.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(FormatError, match=r"data\.yaml: path = .*elsewhere.* lies outside the dataset folder"):
        list(read_yolo_dataset(tmp_path / "ds"))
    r = _run("convert", "ds", "out.json", "--to", "coco", "-q", cwd=tmp_path)
    assert r.returncode == 2 and "lies outside the dataset folder" in r.stderr
    for ok in (str(tmp_path / "ds"), ".", None):
        if ok is None:
            data.pop("path")
        else:
            data["path"] = ok
        (tmp_path / "ds" / "data.yaml").write_text(yaml.safe_dump(data))
        assert len(list(read_yolo_dataset(tmp_path / "ds"))) == 1
