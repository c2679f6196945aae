"""COCO keypoints: round trips, what pycocotools makes of the output, and bad input."""

from __future__ import annotations

import contextlib
import copy
import io
import json
from pathlib import Path

import numpy as np
import pytest

from dfpe.errors import FormatError
from dfpe.formats.coco import read_coco, to_coco, write_coco

from .formats_data import same_fruits, scene


@pytest.mark.parametrize("single_category", [False, True])
def test_round_trip(tmp_path: Path, single_category: bool) -> None:
    anns = [scene(640, 480, seed=s, path=f"images/s{s}.jpg") for s in range(4)]
    anns.append(scene(6000, 4000, seed=9, path="images/big.jpg"))
    write_coco(tmp_path / "c.json", anns, single_category=single_category)
    back = read_coco(tmp_path / "c.json")
    assert [name for _, name in back] == [a.image.path for a in anns]
    for a, (b, _) in zip(anns, back):
        assert (b.image.width, b.image.height) == (a.image.width, a.image.height)
        same_fruits(a.fruits, b.fruits, tol=1e-6 * max(a.image.width, a.image.height))
    assert [p.name for p in tmp_path.iterdir()] == ["c.json"]


def test_document_shape() -> None:
    doc = to_coco([scene()])
    assert [c["name"] for c in doc["categories"]] == ["fruit_front", "fruit_back"]
    for c in doc["categories"]:
        assert c["keypoints"] == ["stem", "navel"] and c["skeleton"] == [[1, 2]]
    img = doc["images"][0]
    assert img == {"id": 1, "file_name": "images/scene.jpg", "width": 640, "height": 480}
    for a, f in zip(doc["annotations"], scene().fruits):
        x, y, w, h = a["bbox"]
        assert (x, y, x + w, y + h) == pytest.approx(f.box.as_tuple(), abs=1e-9)
        assert a["area"] == pytest.approx(w * h) and a["iscrowd"] == 0
        assert a["category_id"] == (1 if f.orientation.value == "front" else 2)
        vs = a["keypoints"][2::3]
        assert a["num_keypoints"] == sum(v > 0 for v in vs)
        assert vs[0] == (0 if f.stem is None else 2 if f.stem.visible else 1)
    one = to_coco([scene()], single_category=True)
    assert [c["name"] for c in one["categories"]] == ["dragon_fruit"]
    assert {a["attributes"]["orientation"] for a in one["annotations"]} == {"front", "back"}


def test_pycocotools_reads_and_scores_it_perfectly() -> None:
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    doc = to_coco([scene(640, 480, seed=s, path=f"s{s}.jpg") for s in range(3)])
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = copy.deepcopy(doc)
        gt.createIndex()
        dets = [{"image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"],
                 "keypoints": a["keypoints"], "score": 0.9} for a in doc["annotations"]]
        dt = gt.loadRes(dets)
        for iou_type in ("bbox", "keypoints"):
            e = COCOeval(gt, dt, iou_type)
            if iou_type == "keypoints":
                e.params.kpt_oks_sigmas = np.array([0.05, 0.05])
            e.evaluate()
            e.accumulate()
            e.summarize()
            assert e.stats[0] == pytest.approx(1.0), iou_type


def _base() -> dict:
    return to_coco([scene(path="a.jpg"), scene(seed=1, path="b.jpg")])


def _mutations() -> list[tuple[str, object, str]]:
    def m(fn):  # noqa: ANN001, ANN202
        d = _base()
        fn(d)
        return d

    return [
        ("list", [], "top level is a JSON list"),
        ("no categories", m(lambda d: d.pop("categories")), "'categories' is missing"),
        ("no keypoint names", m(lambda d: d["categories"][0].update(keypoints=["a", "b"])), "must list 'stem' and 'navel'"),
        ("dup image id", m(lambda d: d["images"][1].update(id=1)), "id 1 is used twice"),
        ("bad width", m(lambda d: d["images"][0].update(width=0)), r"images\[0\].width = 0"),
        ("unknown image", m(lambda d: d["annotations"][0].update(image_id=99)), "image_id 99 is not an image id"),
    ]


@pytest.mark.parametrize("name,doc,message", _mutations(), ids=[x[0] for x in _mutations()])
def test_structural_errors(tmp_path: Path, name: str, doc: object, message: str) -> None:
    p = tmp_path / "c.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match=message) as exc:
        read_coco(p)
    assert str(p) in str(exc.value)


PER_IMAGE = [
    ("bbox short", lambda a: a.update(bbox=[1, 2, 3]), "bbox = \\[1, 2, 3\\] is not"),
    ("bbox zero", lambda a: a.update(bbox=[1, 2, 0, 3]), "must be > 0"),
    ("bbox nan", lambda a: a.update(bbox=["nan", 2, 3, 3]), "is not a number"),
    ("kp count", lambda a: a.update(keypoints=[1, 2, 2]), "expected 3 per declared keypoint"),
    ("kp v", lambda a: a.update(keypoints=a["keypoints"][:2] + [5] + a["keypoints"][3:]), "visibility 5"),
    ("kp outside", lambda a: a.update(keypoints=[a["bbox"][0] - 50, a["bbox"][1], 2] + a["keypoints"][3:]),
     "stem .* lies 50 px outside its box"),
    ("category", lambda a: a.update(category_id=7), "category_id 7 is not a declared category"),
    ("contradiction", lambda a: a.update(attributes={"orientation": "back" if a["category_id"] == 1 else "front"}),
     "contradicts its category"),
]


@pytest.mark.parametrize("name,mutate,message", PER_IMAGE, ids=[x[0] for x in PER_IMAGE])
def test_bad_annotation_fails_its_image_only(tmp_path: Path, name: str, mutate, message: str) -> None:  # noqa: ANN001
    doc = _base()
    mutate(doc["annotations"][0])  # an annotation of image a.jpg
    p = tmp_path / "c.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match=message):
        read_coco(p)
    errors: list[tuple[str, str]] = []
    got = read_coco(p, errors=errors)
    assert [n for _, n in got] == ["b.jpg"]  # a.jpg left out whole, not half
    assert errors[0][0] == f"{p}#a.jpg" and __import__("re").search(message, errors[0][1])


def test_single_category_needs_orientation_and_paths_stay_relative(tmp_path: Path) -> None:
    doc = to_coco([scene(path="a.jpg")], single_category=True)
    doc["annotations"][0].pop("attributes")
    p = tmp_path / "c.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match="needs attributes.orientation"):
        read_coco(p)
    doc = _base()
    doc["images"][0]["file_name"] = "../../etc/passwd"
    p.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match="must be a relative POSIX path inside the project"):
        read_coco(p)
    doc["annotations"][0]["iscrowd"] = 1
    doc["images"][0]["file_name"] = "a.jpg"
    p.write_text(json.dumps(doc))
    warnings: list[str] = []
    got = read_coco(p, warnings=warnings)
    assert len(got[0][0].fruits) == len(scene().fruits) - 1 and "crowd" in warnings[0]
