"""LabelMe 5.2.1: exact shape of the output, lossless round trips, assignment, hostile input."""

from __future__ import annotations

import base64
import json
import os
import random
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dfpe.errors import FormatError, ImageError
from dfpe.formats.labelme import read_labelme, to_labelme_dict, write_labelme
from dfpe.schema import Annotation, Box, Fruit, ImageRecord, Keypoint

from .formats_data import same_fruits, scene, write_image


def _doc(shapes: list[dict], w: int = 640, h: int = 480, image: str = "img.jpg", **extra: object) -> dict:
    return {"version": "5.2.1", "flags": {}, "shapes": shapes, "imagePath": image, "imageData": None,
            "imageHeight": h, "imageWidth": w, **extra}


def _rect(x1: float, y1: float, x2: float, y2: float, gid: int | None = 0, label: str = "dragon_fruit") -> dict:
    return {"label": label, "points": [[x1, y1], [x2, y2]], "group_id": gid, "description": "",
            "shape_type": "rectangle", "flags": {}, "mask": None}


def _pt(label: str, x: float, y: float, gid: int | None = 0) -> dict:
    return {"label": label, "points": [[x, y]], "group_id": gid, "description": "", "shape_type": "point",
            "flags": {}, "mask": None}


def _write(path: Path, doc: object) -> Path:
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture
def img(tmp_path: Path) -> Path:
    return write_image(tmp_path / "img.jpg", 640, 480)


def test_output_is_exactly_labelme_521() -> None:
    ann = scene()
    doc = to_labelme_dict(ann, "scene.jpg")
    assert list(doc) == ["version", "flags", "shapes", "imagePath", "imageData", "imageHeight", "imageWidth"]
    assert doc["version"] == "5.2.1" and doc["flags"] == {} and doc["imageData"] is None
    assert (doc["imageWidth"], doc["imageHeight"]) == (640, 480)
    for s in doc["shapes"]:
        assert list(s) == ["label", "points", "group_id", "description", "shape_type", "flags", "mask"]
        assert s["description"] == "" and s["flags"] == {} and s["mask"] is None
        assert all(isinstance(c, float) for p in s["points"] for c in p)
    rects = [s for s in doc["shapes"] if s["shape_type"] == "rectangle"]
    assert {s["label"] for s in rects} == {"dragon_fruit"} and {s["group_id"] for s in rects} == {0, 1}
    points = [s for s in doc["shapes"] if s["shape_type"] == "point"]
    assert {s["label"] for s in points} == {"stem", "navel"} and {s["group_id"] for s in points} == {0, 1}
    assert len(rects) == len(ann.fruits)
    assert len(points) == sum((f.stem is not None) + (f.navel is not None) for f in ann.fruits)


@pytest.mark.parametrize("seed", range(25))
def test_round_trip_with_shuffled_shapes_and_overlaps(tmp_path: Path, seed: int) -> None:
    write_image(tmp_path / "images" / "scene.jpg", 640, 480)
    ann = scene(seed=seed)
    write_labelme(tmp_path / "scene.json", ann, "images/scene.jpg")
    doc = json.loads((tmp_path / "scene.json").read_text())
    random.Random(seed).shuffle(doc["shapes"])  # LabelMe shapes are flat and unordered
    for s in doc["shapes"]:  # any corner order
        if s["shape_type"] == "rectangle" and seed % 2:
            s["points"] = s["points"][::-1]
    _write(tmp_path / "scene.json", doc)
    res = read_labelme(tmp_path / "scene.json")
    same_fruits(ann.fruits, res.annotation.fruits, tol=0.0)  # exact: floats survive JSON
    assert res.image_path == (tmp_path / "images" / "scene.jpg").resolve() and res.image_exists
    assert res.annotation.image.path == "images/scene.jpg"
    # The overlapping boxes are reported, naming the file and the point.
    assert any("lies in 2 boxes" in w and "scene.json" in w for w in res.warnings)


def test_assignment_uses_pair_midpoint_not_nearest_centre(tmp_path: Path, img: Path) -> None:
    # A's stem is nearer B's centre than A's own; the stem-navel midpoint still says A.
    shapes = [_rect(0, 50, 200, 150, 0), _rect(10, 40, 110, 160, 1),
              _pt("stem", 20, 100), _pt("navel", 180, 100, 1), _pt("stem", 60, 60), _pt("navel", 60, 140)]
    res = read_labelme(_write(tmp_path / "a.json", _doc(shapes)))
    a, b = res.annotation.fruits
    assert (a.stem.x, a.navel.x) == (20, 180) and not a.navel.visible
    assert (b.stem.y, b.navel.y) == (60, 140)
    assert b.orientation.value == "back"


def test_corner_orders_and_four_point_rectangles(tmp_path: Path, img: Path) -> None:
    shapes = [{**_rect(0, 0, 0, 0), "points": [[300, 200], [100, 50]]},
              {**_rect(0, 0, 0, 0, 1), "points": [[400, 300], [500, 300], [500, 400], [400, 400]]}]
    f1, f2 = read_labelme(_write(tmp_path / "a.json", _doc(shapes))).annotation.fruits
    assert f1.box.as_tuple() == (100, 50, 300, 200) and f2.box.as_tuple() == (400, 300, 500, 400)


def test_warnings_for_stray_points_unknown_labels_and_extra_points(tmp_path: Path, img: Path) -> None:
    shapes = [_rect(100, 100, 200, 200), _pt("stem", 150, 120), _pt("navel", 150, 180),
              _pt("stem", 160, 130),  # a second stem for the only box
              {"label": "leaf", "points": [[1, 1], [5, 5], [1, 5]], "group_id": None, "shape_type": "polygon"},
              {**_rect(10, 10, 50, 50), "shape_type": "circle"}]
    res = read_labelme(_write(tmp_path / "a.json", _doc(shapes)))
    assert len(res.annotation.fruits) == 1 and res.annotation.fruits[0].stem.y == 120  # midpoint picks (150,120)
    text = "\n".join(res.warnings)
    assert "shapes[3] stem at (160, 130) not used" in text
    assert "'leaf' of type 'polygon' ignored" in text and "'dragon_fruit' of type 'circle' ignored" in text


def test_embedded_image_data(tmp_path: Path) -> None:
    write_image(tmp_path / "src.png", 320, 200)
    data = base64.b64encode((tmp_path / "src.png").read_bytes()).decode()
    ann = Annotation(image=ImageRecord(path="gone.png", width=320, height=200), annotator="t",
                     fruits=[Fruit(box=Box(x1=10, y1=10, x2=100, y2=90), orientation="front",
                                   stem=Keypoint(x=20.5, y=50.25))])
    doc = to_labelme_dict(ann, "gone.png", data)
    res = read_labelme(_write(tmp_path / "a.json", doc))
    assert not res.image_exists and res.image_data == data
    assert (res.annotation.image.width, res.annotation.image.height) == (320, 200)
    same_fruits(ann.fruits, res.annotation.fruits, 0.0)
    # embed_image=True writes the file's bytes.
    write_labelme(tmp_path / "b.json", ann.model_copy(update={"image": ann.image.model_copy(update={"path": "src.png"})}),
                  "src.png", embed_image=True)
    assert json.loads((tmp_path / "b.json").read_text())["imageData"] == data
    # Embedded data that disagrees with imageWidth/imageHeight, or is not base64.
    with pytest.raises(FormatError, match=r"a\.json: imageWidth x imageHeight = 321x200 but the embedded imageData is 320x200"):
        read_labelme(_write(tmp_path / "a.json", {**doc, "imageWidth": 321}))
    with pytest.raises(FormatError, match="imageData is not valid base64"):
        read_labelme(_write(tmp_path / "a.json", {**doc, "imageData": "@@@"}))
    with pytest.raises(ImageError, match="embedded imageData: not an image"):
        read_labelme(_write(tmp_path / "a.json", {**doc, "imageData": base64.b64encode(b"hello").decode()}))


def test_missing_image_without_data_warns_and_uses_json_size(tmp_path: Path) -> None:
    res = read_labelme(_write(tmp_path / "a.json", _doc([_rect(1, 1, 50, 50)], image="absent.jpg")))
    assert not res.image_exists and res.annotation.image.width == 640
    assert any("absent.jpg not found and no imageData" in w for w in res.warnings)


def test_size_must_match_real_image_after_exif(tmp_path: Path) -> None:
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.new("RGB", (640, 480)).save(tmp_path / "rot.jpg", exif=exif)  # displayed 480 × 640
    ok = read_labelme(_write(tmp_path / "ok.json", _doc([_rect(1, 1, 50, 600)], w=480, h=640, image="rot.jpg")))
    assert (ok.annotation.image.width, ok.annotation.image.height) == (480, 640)
    with pytest.raises(FormatError, match=r"bad\.json: imageWidth x imageHeight = 640x480 .* 480x640 .*before EXIF rotation"):
        read_labelme(_write(tmp_path / "bad.json", _doc([], w=640, h=480, image="rot.jpg")))
    with pytest.raises(FormatError, match=r"imageWidth x imageHeight = 500x480"):
        read_labelme(_write(tmp_path / "bad2.json", _doc([], w=500, h=480, image="rot.jpg")))
    # check_image=False trusts the JSON (documented fast path).
    assert read_labelme(tmp_path / "bad2.json", check_image=False).annotation.image.width == 500


def test_broken_image_is_named(tmp_path: Path) -> None:
    (tmp_path / "img.jpg").write_text("not a jpeg")
    with pytest.raises(ImageError, match=r"img\.jpg: not an image.*imagePath of .*a\.json"):
        read_labelme(_write(tmp_path / "a.json", _doc([])))


def test_image_path_escapes(tmp_path: Path) -> None:
    proj = tmp_path / "proj"
    labels = proj / "labels"
    labels.mkdir(parents=True)
    write_image(proj / "images" / "x.jpg", 640, 480)
    outside = write_image(tmp_path / "secret.jpg", 640, 480)
    # ../ out of the JSON's folder: refused by default, fine when the project is a root.
    doc = _doc([], image="../images/x.jpg")
    with pytest.raises(FormatError, match=r"a\.json: imagePath '\.\./images/x\.jpg' resolves to .* outside"):
        read_labelme(_write(labels / "a.json", doc))
    assert read_labelme(labels / "a.json", roots=[proj]).annotation.image.path == "images/x.jpg"
    # Windows separators are understood.
    assert read_labelme(_write(labels / "w.json", _doc([], image="..\\images\\x.jpg")), roots=[proj]).image_exists
    for bad in ("../../secret.jpg", str(outside), "/etc/passwd"):
        with pytest.raises(FormatError, match="outside the allowed folder"):
            read_labelme(_write(labels / "b.json", _doc([], image=bad)), roots=[proj])
    # A symlink inside the project that points out of it is an escape too.
    os.symlink(outside, proj / "images" / "link.jpg")
    with pytest.raises(FormatError, match="outside the allowed folder"):
        read_labelme(_write(labels / "c.json", _doc([], image="../images/link.jpg")), roots=[proj])
    os.symlink(proj / "images" / "x.jpg", proj / "images" / "inner.jpg")
    assert read_labelme(_write(labels / "d.json", _doc([], image="../images/inner.jpg")), roots=[proj]).image_exists


HOSTILE: list[tuple[str, str, str]] = [
    ("array", "[1, 2, 3]", "top level is a JSON list"),
    ("nan", '{"shapes": [], "imagePath": "img.jpg", "imageWidth": NaN}', "non-finite number NaN"),
    ("infinity", '{"shapes": [{"label": "stem", "points": [[Infinity, 1]], "shape_type": "point"}]}', "Infinity"),
    ("overflow", json.dumps(_doc([_pt("stem", 1, 1)])).replace("[[1, 1]]", "[[1e999, 1]]"), "out of range or not finite"),
    ("huge int", json.dumps(_doc([_pt("stem", 1, 1)])).replace("[[1, 1]]", "[[" + "9" * 30 + ", 1]]"), "out of range"),
    ("giant literal", '{"x": ' + "9" * 5000 + "}", "invalid JSON value"),
    ("syntax", '{"shapes": [', "not valid JSON"),
    ("not utf8", b'{"shapes": "\xff\xfe"}'.decode("latin-1"), "not UTF-8"),
    ("deep", "[" * 100_000 + "]" * 100_000, "nested too deeply"),
    ("no shapes", json.dumps({"imagePath": "img.jpg"}), "missing key 'shapes'"),
    ("no imagePath", json.dumps({"shapes": []}), "missing key 'imagePath'"),
    ("shapes dict", json.dumps(_doc({})), "shapes is a dict"),
    ("shape str", json.dumps(_doc(["rect"])), r"shapes\[0\] is a str"),
    ("label int", json.dumps(_doc([{**_rect(1, 1, 9, 9), "label": 3}])), r"shapes\[0\].label = 3"),
    ("points str", json.dumps(_doc([{**_rect(1, 1, 9, 9), "points": "1,2"}])), "points is str"),
    ("point triple", json.dumps(_doc([{**_pt("stem", 1, 1), "points": [[1, 2, 3]]}])), r"points\[0\] = \[1, 2, 3\]"),
    ("point bool", json.dumps(_doc([{**_pt("stem", 1, 1), "points": [[True, 2]]}])), "is not a number"),
    ("two stems in one", json.dumps(_doc([{**_pt("stem", 1, 1), "points": [[1, 2], [3, 4]]}])), "exactly 1 point"),
    ("rect 3 points", json.dumps(_doc([{**_rect(1, 1, 9, 9), "points": [[1, 1], [2, 2], [3, 3]]}])), "2 \\(or 4\\)"),
    ("empty rect", json.dumps(_doc([_rect(5, 5, 5, 9)])), "empty rectangle"),
    ("group str", json.dumps(_doc([_rect(1, 1, 9, 9, gid="0")])), "group_id = '0'"),  # type: ignore[arg-type]
    ("group missing", json.dumps(_doc([_rect(1, 1, 9, 9, gid=None)])), "group_id None"),
    ("group 7", json.dumps(_doc([_rect(1, 1, 9, 9), _pt("navel", 5, 5, 7)])), "group_id 7"),
    ("width str", json.dumps(_doc([], w="640")), "imageWidth = '640'"),  # type: ignore[arg-type]
    ("width negative", json.dumps(_doc([], w=-5)), "imageWidth = -5"),
    ("box outside", json.dumps(_doc([_rect(600, 400, 700, 470)])), "lies outside the 640x480 image"),
    ("imageData int", json.dumps({**_doc([]), "imageData": 5}), "imageData is a int"),
    ("imagePath empty", json.dumps(_doc([], image="")), "imagePath = '' is not"),
    ("imagePath nul", json.dumps(_doc([], image="a\u0000b")), "NUL"),
]


@pytest.mark.parametrize("name,text,message", HOSTILE, ids=[h[0] for h in HOSTILE])
def test_hostile_json(tmp_path: Path, img: Path, name: str, text: str, message: str) -> None:
    p = tmp_path / "hostile.json"
    p.write_bytes(text.encode("latin-1") if name == "not utf8" else text.encode())
    with pytest.raises(FormatError, match=message) as exc:
        read_labelme(p)
    assert str(p) in str(exc.value)


def test_too_many_shapes_and_too_big(tmp_path: Path, img: Path) -> None:
    shapes = [_pt("stem", 1, 1)] * 100_001
    with pytest.raises(FormatError, match="100,001 shapes"):
        read_labelme(_write(tmp_path / "many.json", _doc(shapes)))
    big = tmp_path / "big.json"
    with open(big, "wb") as fh:  # sparse: costs nothing to make
        fh.truncate(51 * 1024 * 1024)
    with pytest.raises(FormatError, match=r"big\.json: file is 53,477,376 bytes"):
        read_labelme(big)
    with pytest.raises(FormatError, match="file not found"):
        read_labelme(tmp_path / "none.json")


def test_write_is_atomic_and_leaves_no_temp(tmp_path: Path) -> None:
    ann = scene()
    target = tmp_path / "out.json"
    target.write_text("previous content")
    bad = ann.model_copy(update={"fruits": [object()]})  # not serialisable: the write fails
    with pytest.raises(Exception):
        write_labelme(target, bad, "x.jpg")  # type: ignore[arg-type]
    assert target.read_text() == "previous content"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]
    write_labelme(target, ann, "x.jpg")
    assert json.loads(target.read_text())["imagePath"] == "x.jpg"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_subpixel_floats_survive_exactly(tmp_path: Path, img: Path) -> None:
    rng = np.random.default_rng(3)
    xs = rng.uniform(100, 200, 6)
    ann = Annotation(image=ImageRecord(path="img.jpg", width=640, height=480), annotator="t", fruits=[
        Fruit(box=Box(x1=xs[0], y1=xs[1], x2=xs[0] + 150.123456789012, y2=xs[1] + 101.5), orientation="back",
              stem=Keypoint(x=xs[2], y=xs[3], visible=False), navel=Keypoint(x=xs[4], y=xs[5]))])
    write_labelme(tmp_path / "img.json", ann, "img.jpg")
    same_fruits(ann.fruits, read_labelme(tmp_path / "img.json").annotation.fruits, 0.0)


def test_close_calls_are_reported(tmp_path: Path, img: Path) -> None:
    # Two identical boxes and two pairs symmetric about their common centre: both pairings are
    # equally good, so the reader must say it could not tell.
    shapes = [_rect(100, 100, 300, 300, 0), _rect(100, 100, 300, 300, 1),
              _pt("stem", 150, 200), _pt("navel", 250, 200), _pt("stem", 200, 150), _pt("navel", 200, 250)]
    res = read_labelme(_write(tmp_path / "a.json", _doc(shapes)))
    assert any("close call" in w and "shapes[0], shapes[1]" in w for w in res.warnings)
    assert all(f.stem is not None and f.navel is not None for f in res.annotation.fruits)


def test_keypoint_rule_stray_point_refused_or_given_to_the_nearest_box(tmp_path: Path, img: Path) -> None:
    shapes = [_rect(100, 100, 200, 200), _pt("stem", 150, 120), _pt("navel", 600, 20)]
    f = _write(tmp_path / "a.json", _doc(shapes))
    with pytest.raises(FormatError, match=r"a\.json: shapes\[2\] navel at \(600, 20\) lies outside every "
                                          r"dragon_fruit box: 400 px outside the nearest, shapes\[0\], where at "
                                          r"most 2\.83 px is allowed"):
        read_labelme(f)
    (fruit,) = read_labelme(f, outside_box="nearest").annotation.fruits
    assert (fruit.navel.x, fruit.navel.y) == (600, 20)


def test_keypoint_rule_tolerance_scales_with_the_box(tmp_path: Path, img: Path) -> None:
    # A 300x400 box: diagonal 500, tolerance 10 px; 9.5 px above the top is kept, 10.5 px refused.
    for dy, ok in ((9.5, True), (10.5, False)):
        shapes = [_rect(100, 50, 400, 450), _pt("stem", 250, 50 - dy), _pt("navel", 250, 400)]
        f = _write(tmp_path / f"b{dy}.json", _doc(shapes))
        if ok:
            (fruit,) = read_labelme(f).annotation.fruits
            assert fruit.stem.y == 50 - dy  # kept as labelled; only exports clamp it
        else:
            with pytest.raises(FormatError, match="10.5 px outside the nearest"):
                read_labelme(f)
