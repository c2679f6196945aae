"""The fast LabelMe → YOLO path (dfpe.formats.labelme_yolo, dfpe.jpeghead) answers exactly
as the general reader does, or not at all."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from bench.convert import generate
from dfpe import imageio, jpeghead
from dfpe.formats.labelme import read_labelme
from dfpe.formats.labelme_yolo import FastReader
from dfpe.formats.yolo import _row_text, fruits_to_array, plain_rows, prepare_label
from dfpe.formats.yolo_write import _all_valid, rows_and_proof
from dfpe.imageio import image_size
from dfpe.schema import Box, Fruit, Keypoint


def test_max_pixels_is_imageios() -> None:
    assert jpeghead.MAX_PIXELS == imageio.MAX_PIXELS


def test_fast_path_numbers_are_the_libraries() -> None:
    """The fast path copies these instead of importing numpy and pydantic with them."""
    from dfpe import keypoints, schema
    from dfpe.formats import labelme, labelme_base, labelme_yolo

    assert labelme_yolo.EDGE_TOLERANCE_PX == schema.EDGE_TOLERANCE_PX
    assert labelme_yolo.MAX_FRUITS_PER_IMAGE == schema.MAX_FRUITS_PER_IMAGE
    assert (labelme_yolo.FRACTION, labelme_yolo.MIN_PX) == (keypoints.FRACTION, keypoints.MIN_PX)
    assert labelme_base.ORIENTATION_FRONT == {k: v is schema.Orientation.front
                                              for k, v in labelme.ORIENTATION_LABELS.items()}


def test_convert_on_fast_path_files_loads_neither_numpy_nor_our_models(tmp_path: Path) -> None:
    """Their imports were most of a small conversion's time; the CLI as a user runs it (typer
    loads pydantic itself, for its parameters)."""
    import subprocess
    import sys

    src = tmp_path / "src"
    generate(src, 3, embed=False, beside=True)
    probe = ("import sys, runpy; sys.argv = ['dfpe', 'convert', sys.argv[1], sys.argv[2], '--to', 'yolo', '-q']\n"
             "try:\n    runpy.run_module('dfpe.cli', run_name='__main__')\nexcept SystemExit:\n    pass\n"
             "print(sorted(m for m in ('numpy', 'dfpe.schema', 'PIL', 'tqdm', 'rich') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", probe, str(src), str(tmp_path / "out")], capture_output=True,
                          text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])})
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[-1] == "[]", done.stdout
    assert len(list((tmp_path / "out" / "labels").rglob("*.txt"))) == 3


@pytest.mark.parametrize("orientation", [None, 1, 2, 3, 4, 5, 6, 7, 8])
@pytest.mark.parametrize("mode,progressive", [("RGB", False), ("RGB", True), ("L", False), ("CMYK", False)])
def test_jpeg_header_gives_pillows_displayed_size(tmp_path: Path, orientation: int | None, mode: str,
                                                  progressive: bool) -> None:
    p = tmp_path / "a.jpg"
    kw: dict[str, object] = {"progressive": progressive}
    if orientation is not None:
        exif = Image.Exif()
        exif[0x0112] = orientation
        exif[0x010F] = "a camera maker whose name is long enough to sit outside the entry"
        kw["exif"] = exif
    Image.new(mode, (64, 40)).save(p, **kw)
    got = jpeghead.jpeg_size(str(p))
    assert got is not None  # the plain case is answered, not handed back
    assert got == image_size(p)
    assert got == ((40, 64) if orientation in (5, 6, 7, 8) else (64, 40))


@pytest.mark.parametrize("maker", [8000, 8150, 30_000])
def test_jpeg_header_past_the_first_read_is_read_on(tmp_path: Path, maker: int) -> None:
    """An EXIF block longer than the first read (a thumbnail, a long maker note) is read on."""
    p = tmp_path / "a.jpg"
    exif = Image.Exif()
    exif[0x0112] = 6
    exif[0x010F] = "m" * maker
    Image.new("RGB", (64, 40)).save(p, exif=exif)
    assert p.stat().st_size > jpeghead.FIRST_BYTES
    assert jpeghead.jpeg_size(str(p)) == image_size(p) == (40, 64)
    assert jpeghead.read_size(str(p), follow_symlinks=False) == (True, (40, 64))
    (tmp_path / "link.jpg").symlink_to(p)
    assert jpeghead.read_size(str(tmp_path / "link.jpg"), follow_symlinks=False) == (False, None)
    assert jpeghead.jpeg_size(str(tmp_path / "link.jpg")) == (40, 64)


def test_jpeg_header_hands_back_what_it_cannot_vouch_for(tmp_path: Path) -> None:
    png = tmp_path / "a.png"
    Image.new("RGB", (20, 10)).save(png)
    xmp = tmp_path / "xmp.jpg"
    Image.new("RGB", (20, 10)).save(xmp, xmp=b'<x:xmpmeta><tiff:Orientation>6</tiff:Orientation></x:xmpmeta>')
    good = tmp_path / "good.jpg"
    Image.new("RGB", (20, 10)).save(good)
    truncated = tmp_path / "cut.jpg"
    truncated.write_bytes(good.read_bytes()[:40])
    for p in (png, xmp, truncated, tmp_path):
        assert jpeghead.jpeg_size(str(p)) is None, p
    assert image_size(xmp) == (10, 20)  # Pillow reads the XMP orientation: the fallback is needed
    assert jpeghead.jpeg_size(str(tmp_path / "missing.jpg")) is None
    os.mkfifo(tmp_path / "fifo.jpg")
    assert jpeghead.jpeg_size(str(tmp_path / "fifo.jpg")) is None  # does not block


def _general(path: Path, roots: list[Path], check_image: bool, single_class: bool) -> tuple[object, str, list[str]]:
    r = read_labelme(path, roots=roots, check_image=check_image, path_cache={})
    return prepare_label(r.annotation, os.path.abspath(r.image_path), single_class, 0.2), str(r.image_path), r.warnings


def _variants(src: Path) -> list[Path]:
    """The generator's files plus the shapes the fast path must handle the same way."""
    generate(src, 40, embed=False, beside=True)
    base = json.loads((src / "img_00001.json").read_text())
    out = sorted(src.glob("*.json"))

    def add(name: str, doc: dict, image: str = "img_00001.jpg") -> None:
        (src / f"{name}.json").write_text(json.dumps(dict(doc, imagePath=image)))
        out.append(src / f"{name}.json")

    four = dict(base, shapes=[dict(s, points=[s["points"][0], [s["points"][1][0], s["points"][0][1]], s["points"][1],
                                              [s["points"][0][0], s["points"][1][1]]])
                              if s["shape_type"] == "rectangle" else s for s in base["shapes"]])
    add("four_corners", four)
    named = dict(base, shapes=[dict(s, label="fruit_back" if s["group_id"] else "fruit_front", group_id=None)
                               if s["shape_type"] == "rectangle" else s for s in base["shapes"]])
    add("named", named)
    ints = dict(base, shapes=[dict(s, points=[[int(x), int(y)] for x, y in s["points"]]) for s in base["shapes"]])
    add("ints", ints)
    reversed_corners = dict(base, shapes=[dict(s, points=s["points"][::-1]) for s in base["shapes"]])
    add("reversed", reversed_corners)
    edge = {"version": "5.2.1", "flags": {"x": True}, "imageData": None, "imageWidth": 320, "imageHeight": 240,
            "shapes": [{"label": "dragon_fruit", "points": [[-1.5, -0.0], [320.0, 241.0]], "group_id": 1,
                        "shape_type": "rectangle", "flags": {}, "description": ""},
                       {"label": "stem", "points": [[-0.5, 120.0]], "group_id": 1, "shape_type": "point"},
                       {"label": "navel", "points": [[320.0, 240.0]], "group_id": 0, "shape_type": "point"}]}
    add("edge", edge)
    twin = dict(edge, shapes=[*edge["shapes"], *edge["shapes"]])  # a duplicate fruit is dropped
    add("twin", twin)
    add("nested", base, image="sub/../img_00002.jpg")
    add("empty", dict(base, shapes=[]))
    return out


@pytest.mark.parametrize("check_image,single_class", [(True, False), (False, False), (True, True)])
def test_fast_path_answers_as_the_general_reader(tmp_path: Path, check_image: bool, single_class: bool) -> None:
    src = tmp_path / "src"
    files = _variants(src)
    (src / "sub").mkdir()
    reader = FastReader([str(src)], "imported", check_image, single_class, 0.2, {})
    answered = 0
    for f in files:
        fast = reader.read(str(f))
        if fast is None:
            continue
        answered += 1
        assert fast[0].verified  # it opened the image itself: the writer need not stat it again
        assert (fast[0]._replace(verified=False), *fast[1:]) == _general(f, [src], check_image, single_class), f
    assert answered == len(files)  # every one of these is a plain file the fast path takes


def test_fast_path_hands_back_everything_else(tmp_path: Path) -> None:
    """Each of these must reach the general reader (which refuses or warns in its own words)."""
    src = tmp_path / "src"
    generate(src, 2, embed=False, beside=True)
    raw = (src / "img_00001.json").read_text()
    doc = json.loads(raw)
    cases = {
        "dup_key": raw.replace('"version": "5.2.1",', '"version": "5.2.1", "version": "5.2.1",'),
        "dup_in_flags": raw.replace('"flags": {}', '"flags": {"a": true, "a": false}', 1),
        "old_version": json.dumps(dict(doc, version="4.0")),
        "colon_in_label": json.dumps(dict(doc, shapes=[*doc["shapes"], dict(doc["shapes"][0], label="x:y")])),
        "ignored_shape": json.dumps(dict(doc, shapes=[*doc["shapes"], {"label": "leaf", "points": [[1, 2]],
                                                                         "shape_type": "point", "group_id": 0}])),
        "no_group_id": json.dumps(dict(doc, shapes=[dict(s, group_id=None) if s["shape_type"] == "point" else s
                                                    for s in doc["shapes"]])),
        "unknown_key": json.dumps(dict(doc, extra=1)),
        "missing_image": json.dumps(dict(doc, imagePath="nowhere.jpg")),
        "escape": json.dumps(dict(doc, imagePath="../../etc/passwd")),
        "size_mismatch": json.dumps(dict(doc, imageWidth=321)),
        "outside": json.dumps(dict(doc, shapes=[*doc["shapes"], {"label": "stem", "points": [[1.0, 239.0]],
                                                                   "group_id": 0, "shape_type": "point"}])),
        "bool_coord": json.dumps(dict(doc, shapes=[dict(doc["shapes"][0], points=[[True, 1.0]]), *doc["shapes"][1:]])),
        "huge": json.dumps(dict(doc, imageWidth=10**7)),
        "not_json": "{",
        "utf16": "",
    }
    reader = FastReader([str(src)], "imported", True, False, 0.2, {})
    for name, text in cases.items():
        p = src / f"{name}.json"
        if name == "utf16":
            p.write_bytes(raw.encode("utf-16"))
        else:
            p.write_text(text)
        assert reader.read(str(p)) is None, name
    assert reader.read(str(src / "img_00001.json")) is not None
    assert FastReader([str(src)], "", True, False, 0.2, {}).read(str(src / "img_00001.json")) is None


@pytest.mark.parametrize("check_image", [True, False])
def test_fast_path_hands_a_symlinked_image_back(tmp_path: Path, check_image: bool) -> None:
    """A link is for the general reader to resolve and contain (one inside SRC, one out)."""
    src = tmp_path / "src"
    generate(src, 2, embed=False, beside=True)
    outside = tmp_path / "outside.jpg"
    outside.write_bytes((src / "img_00001.jpg").read_bytes())
    doc = json.loads((src / "img_00001.json").read_text())
    (src / "in.jpg").symlink_to(src / "img_00001.jpg")
    (src / "out.jpg").symlink_to(outside)
    reader = FastReader([str(src)], "imported", check_image, False, 0.2, {})
    for name in ("in", "out"):
        (src / f"{name}.json").write_text(json.dumps(dict(doc, imagePath=f"{name}.jpg")))
        assert reader.read(str(src / f"{name}.json")) is None, name
    assert reader.read(str(src / "img_00001.json")) is not None


def test_plain_rows_are_numpys_bytes() -> None:
    rng = np.random.default_rng(7)
    w, h = 640, 480
    specials = [0.0, -0.0, -1.999, float(w), w + 1.999, 1e-9, 123.4567891234]
    for trial in range(300):
        n = int(rng.integers(1, 6))
        fruits = []
        for _ in range(n):
            x1 = float(rng.choice(specials)) if trial % 3 == 0 else float(rng.uniform(-2, w - 20))
            y1 = float(rng.uniform(-2, h - 20))
            x2 = min(w + 1.5, x1 + float(rng.uniform(1, 200)))
            y2 = min(h + 1.5, y1 + float(rng.uniform(1, 200)))
            if not x1 < x2:
                x1, x2 = 0.0, 10.0
            box = Box(x1=x1, y1=y1, x2=x2, y2=y2)

            def kp() -> Keypoint | None:
                if rng.random() < 0.2:
                    return None
                return Keypoint(x=float(rng.uniform(x1 - 1, x2 + 1)), y=float(rng.uniform(y1 - 1, y2 + 1)),
                                visible=bool(rng.random() < 0.7))
            fruits.append(Fruit(box=box, orientation="front" if rng.random() < 0.5 else "back", stem=kp(), navel=kp()))
        for single in (False, True):
            want = [_row_text(r) for r in fruits_to_array(fruits, w, h, single)]
            got = plain_rows([f.box.as_tuple() for f in fruits], [f.orientation.value == "front" for f in fruits],
                             [tuple(None if k is None else (k.x, k.y, 2.0 if k.visible else 1.0)
                                    for k in (f.stem, f.navel)) for f in fruits],  # type: ignore[misc]
                             w, h, single)
            assert got == want


_W, _H = 64, 48
_coord = st.floats(min_value=-2.0, max_value=_W + 2.0, allow_nan=False)
#: Boxes as the fast reader hands them over: finite, within the 2 px edge tolerance, down to
#: 1e-12 px wide (the test keeps those with x1 < x2 and y1 < y2).
_box = st.tuples(_coord, _coord, st.floats(1e-12, 30.0), st.floats(1e-12, 30.0)).map(
    lambda t: (t[0], t[1], min(t[0] + t[2], _W + 2.0), min(t[1] + t[3], _H + 2.0)))
_kp = st.one_of(st.none(), st.tuples(_coord, _coord, st.sampled_from([1.0, 2.0])))


def _with_twins(fruits: list) -> list:
    """Some lists get a copy of their first fruit, or one moved by 1e-7 px (a different
    text, the same float32 row)."""
    if len(fruits) == 4:
        return fruits + fruits[:1]
    if len(fruits) == 3:
        (x1, y1, x2, y2), *rest = fruits[0]
        return [*fruits, ((x1 + 1e-7, y1, x2 + 1e-7, y2), *rest)]
    return fruits


@settings(max_examples=400, deadline=None)
@given(st.lists(st.tuples(_box, st.booleans(), _kp, _kp), min_size=1, max_size=5).map(_with_twins), st.booleans())
def test_rows_proved_valid_pass_the_validator(fruits: list, single_class: bool) -> None:
    fruits = [f for f in fruits if f[0][0] < f[0][2] and f[0][1] < f[0][3]]
    rows, proved = rows_and_proof([f[0] for f in fruits], [f[1] for f in fruits], [(f[2], f[3]) for f in fruits],
                                  _W, _H, single_class)
    unique = list(dict.fromkeys(rows))
    text = "\n".join(unique) + ("\n" if unique else "")
    if proved:
        assert _all_valid(text, 1 if single_class else 2), text


def test_the_proof_holds_on_ordinary_rows_and_not_on_doubtful_ones() -> None:
    kps = [((10.0, 10.0, 2.0), (20.0, 20.0, 1.0)), (None, (40.0, 30.0, 2.0))]
    assert rows_and_proof([(5.0, 5.0, 25.0, 25.0), (30.0, 20.0, 50.0, 40.0)], [True, False], kps, _W, _H)[1]
    # a box wholly past the right edge (within the tolerance): its width clips to zero
    rows, proved = rows_and_proof([(float(_W), 5.0, _W + 1.5, 25.0)], [True], kps[:1], _W, _H)
    assert not proved and not _all_valid(rows[0] + "\n", 2)
    # two boxes 2e-7 px apart: two texts, but the same row once read back as float32
    rows, proved = rows_and_proof([(5.0, 5.0, 25.0, 25.0), (5.0 + 2e-7, 5.0, 25.0, 25.0)], [True, True],
                                  [kps[0], kps[0]], _W, _H)
    assert rows[0] != rows[1] and not proved and not _all_valid("\n".join(rows) + "\n", 2)
