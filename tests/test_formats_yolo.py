"""YOLO pseudo four-keypoint: Algorithm 1 layout, lossless round trips, the validator, the
stable split, and a dataset in exactly the layout Ultralytics trains on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from dfpe.errors import DfpeError, FormatError
from dfpe.formats.labelme import read_labelme, write_labelme
from dfpe.formats.yolo import (
    export_yolo_dataset,
    fruits_to_yolo_lines,
    parse_yolo_labels,
    read_yolo_dataset,
    split_of,
    validate_yolo_labels,
)
from dfpe.schema import Annotation, Box, Fruit, ImageRecord, Keypoint, Orientation

from .formats_data import same_fruits, scene, write_image


def _ultralytics_strict(text: str, nc: int) -> None:
    """The checks of ultralytics.data.utils.verify_image_label, in their strictest form."""
    rows = [line.split() for line in text.strip().splitlines() if line]
    if not rows:
        return
    lb = np.array(rows, dtype=np.float32)
    assert lb.shape[1] == 5 + 4 * 3
    points = lb[:, 5:].reshape(-1, 3)[:, :2]
    assert points.max() <= 1 and lb.min() >= 0 and lb[:, 0].max() < nc
    assert len(np.unique(lb, axis=0)) == len(lb)


def test_algorithm_1_slots() -> None:
    front = Fruit(box=Box(x1=100, y1=50, x2=300, y2=250), orientation="front",
                  stem=Keypoint(x=150, y=100), navel=Keypoint(x=250, y=200, visible=False))
    back = front.model_copy(update={"orientation": Orientation.back, "navel": None})
    f, b = (line.split() for line in fruits_to_yolo_lines([front, back], 400, 300))
    assert len(f) == len(b) == 17
    assert f[0] == "0" and f[1:5] == ["0.5", "0.5", "0.5", "0.666666667"]
    assert f[5:11] == ["0.375", "0.333333333", "2", "0.625", "0.666666667", "1"] and f[11:] == ["0"] * 6
    assert b[0] == "1" and b[5:11] == ["0"] * 6 and b[11:14] == ["0.375", "0.333333333", "2"] and b[14:] == ["0"] * 3
    s_f, s_b = (line.split() for line in fruits_to_yolo_lines([front, back], 400, 300, single_class=True))
    assert s_f[0] == s_b[0] == "0" and s_b[11:14] == b[11:14]


@pytest.mark.parametrize("size", [(640, 480), (6000, 4000), (20000, 15000)])
@pytest.mark.parametrize("single_class", [False, True])
def test_round_trip_within_1e6_of_image(size: tuple[int, int], single_class: bool) -> None:
    w, h = size
    for seed in range(5):
        ann = scene(w, h, seed=seed)
        text = "\n".join(fruits_to_yolo_lines(ann.fruits, w, h, single_class))
        assert validate_yolo_labels(text, 1 if single_class else 2, "x.txt") == []
        _ultralytics_strict(text, 1 if single_class else 2)
        back = parse_yolo_labels(text, w, h, "x.txt", nc=1 if single_class else 2)
        same_fruits(ann.fruits, back, tol=1e-6 * max(w, h))


def test_labelme_to_yolo_to_model_on_real_files(tmp_path: Path) -> None:
    src = tmp_path / "src"
    anns = []
    for i, (w, h) in enumerate([(640, 480), (1920, 1080), (4000, 3000)]):
        ann = scene(w, h, seed=i, path=f"images/s{i}.png")
        write_image(src / "images" / f"s{i}.png", w, h)
        write_labelme(src / "labels" / f"s{i}.json", ann, f"../images/s{i}.png")
        anns.append(ann)
    items = []
    for i in range(3):
        r = read_labelme(src / "labels" / f"s{i}.json", roots=[src])
        same_fruits(anns[i].fruits, r.annotation.fruits, 0.0)
        items.append((r.annotation, r.image_path))
    summary = export_yolo_dataset(items, tmp_path / "ds", val_fraction=0.5, progress=False)
    assert summary.exported == 3 and not summary.skipped
    back = {img.name: a for a, img in read_yolo_dataset(tmp_path / "ds")}
    assert len(back) == 3
    for i, ann in enumerate(anns):
        got = back[f"s{i}.png"]
        assert (got.image.width, got.image.height) == (ann.image.width, ann.image.height)
        same_fruits(ann.fruits, got.fruits, tol=1e-6 * max(ann.image.width, ann.image.height))


BAD_LINES: list[tuple[str, str]] = [
    ("0 0.5 0.5 0.2 0.2", "5 values, expected 17"),
    ("0 " + "0.5 " * 17, "18 values"),
    ("0 0.5 0.5 0.2 0.2 0.5 0.5 2 0 0 0 0 0 0 0 0 zero", "'zero' is not a number"),
    ("0 nan 0.5 0.2 0.2 0 0 0 0 0 0 0 0 0 0 0 0", "non-finite"),
    ("0 0.5 0.5 0.2 0.2 inf 0 2 0 0 0 0 0 0 0 0 0", "non-finite"),
    ("2 0.5 0.5 0.2 0.2 0 0 0 0 0 0 0 0 0 0 0 0", "class 2 is not an integer in \\[0, 1\\]"),
    ("0.5 0.5 0.5 0.2 0.2 0 0 0 0 0 0 0 0 0 0 0 0", "class 0.5"),
    ("0 0.5 0.5 0.2 0.2 1.02 0.5 2 0 0 0 0 0 0 0 0 0", "keypoint coordinate 1.02 > 1.01"),
    ("0 0.5 0.5 0.2 0.2 0.5 -0.02 2 0 0 0 0 0 0 0 0 0", "negative value -0.02"),
    ("0 0.5 0.5 0 0.2 0 0 0 0 0 0 0 0 0 0 0 0", "must be > 0"),
    ("0 0.95 0.5 0.2 0.2 0 0 0 0 0 0 0 0 0 0 0 0", "extends outside the image"),
    ("0 0.5 0.5 0.2 0.2 0.5 0.5 3 0 0 0 0 0 0 0 0 0", "visibility"),
]


@pytest.mark.parametrize("line,message", BAD_LINES)
def test_validator_rejects(line: str, message: str) -> None:
    good = "1 0.5 0.5 0.2 0.2 0 0 0 0 0 0 0.5 0.5 2 0.55 0.55 1"
    assert validate_yolo_labels(good, 2, "f.txt") == []
    problems = validate_yolo_labels(good + "\n" + line + "\n", 2, "f.txt")
    assert len(problems) >= 1 and any(p.startswith("f.txt:2: ") for p in problems)
    assert any(__import__("re").search(message, p) for p in problems), problems
    with pytest.raises(FormatError, match="f.txt"):
        parse_yolo_labels(good + "\n" + line, 640, 480, "f.txt")


def test_validator_duplicates_and_nc() -> None:
    row = "0 0.5 0.5 0.2 0.2 0.5 0.5 2 0 0 0 0 0 0 0 0 0"
    assert validate_yolo_labels(f"{row}\n{row}", 2, "d.txt") == ["d.txt:2: duplicates line 1"]
    assert validate_yolo_labels("1" + row[1:], 1, "d.txt")[0].startswith("d.txt:1: class 1")
    assert validate_yolo_labels("\n\n   \n", 2) == []  # empty label file = background image


@pytest.mark.parametrize("line,message", [
    ("0 0.5 0.5 0.2 0.2 0 0 0 0 0 0 0.5 0.5 2 0 0 0", "class 0 \\(fruit_front\\) but keypoints in the back slots"),
    ("1 0.5 0.5 0.2 0.2 0.5 0.5 2 0 0 0 0 0 0 0 0 0", "class 1 \\(fruit_back\\) but keypoints in the front slots"),
    ("0 0.5 0.5 0.2 0.2 0.5 0.5 2 0 0 0 0.5 0.5 2 0 0 0", "both slot pairs"),
    ("0 0.5 0.5 0.2 0.2 0.9 0.5 2 0 0 0 0 0 0 0 0 0", "stem \\(576, 240\\) lies 192 px outside its box"),
])
def test_parse_rejects_inconsistent_lines(line: str, message: str) -> None:
    with pytest.raises(FormatError, match=r"lab\.txt: line 1: " + message):
        parse_yolo_labels(line, 640, 480, "lab.txt")


def test_single_class_decodes_orientation_from_slots() -> None:
    lines = ["0 0.5 0.5 0.2 0.2 0 0 0 0 0 0 0.5 0.5 2 0.55 0.55 1", "0 0.2 0.2 0.1 0.1 0.2 0.2 1 0 0 0 0 0 0 0 0 0",
             "0 0.8 0.8 0.1 0.1 0 0 0 0 0 0 0 0 0 0 0 0"]
    f = parse_yolo_labels("\n".join(lines), 100, 100, "s.txt", nc=1)
    assert [x.orientation.value for x in f] == ["back", "front", "front"]
    assert f[0].navel is not None and not f[0].navel.visible and f[1].stem is not None and not f[1].stem.visible


def test_split_is_deterministic_stable_and_honours_fraction() -> None:
    keys = [f"images/orchard_{i:05d}.jpg" for i in range(4000)]
    first = {k: split_of(k, 0.2) for k in keys}
    assert first == {k: split_of(k, 0.2) for k in reversed(keys)}  # order and other images do not matter
    frac = sum(v == "val" for v in first.values()) / len(keys)
    assert 0.18 < frac < 0.22
    assert all(split_of(k, 0.0) == "train" for k in keys[:100]) and all(split_of(k, 1.0) == "val" for k in keys[:100])
    # Growing the fraction only moves images train → val, never back.
    assert all(split_of(k, 0.3) == "val" for k, v in first.items() if v == "val")
    with pytest.raises(ValueError):
        split_of("x", 1.5)


def _items(tmp_path: Path, n: int, start: int = 0, group: bool = False) -> list[tuple[Annotation, Path]]:
    out = []
    for i in range(start, start + n):
        img = write_image(tmp_path / "src" / "images" / f"im{i:03d}.jpg", 64, 48, seed=i)
        ann = scene(64, 48, seed=i, path=f"images/im{i:03d}.jpg")
        if group:
            ann = ann.model_copy(update={"image": ann.image.model_copy(update={"group": f"tree{i // 4}"})})
        out.append((ann, img))
    return out


def _splits(ds: Path) -> dict[str, str]:
    return {p.stem: p.parent.name for p in (ds / "images").glob("*/*")}


def test_dataset_layout_and_data_yaml(tmp_path: Path) -> None:
    items = _items(tmp_path, 20)
    s = export_yolo_dataset(items, tmp_path / "ds", val_fraction=0.3, progress=False)
    ds = tmp_path / "ds"
    assert s.exported == 20 and s.train + s.val == 20 and s.val > 0 and s.train > 0
    data = yaml.safe_load((ds / "data.yaml").read_text())
    assert data["path"] == str(ds.absolute())
    assert data["train"] == "images/train" and data["val"] == "images/val"
    assert data["kpt_shape"] == [4, 3] and data["flip_idx"] == [0, 1, 2, 3]
    assert data["names"] == {0: "fruit_front", 1: "fruit_back"} and data["nc"] == 2
    assert sorted(p.name for p in ds.iterdir()) == ["data.yaml", "images", "labels"]
    for split in ("train", "val"):
        imgs = sorted((ds / "images" / split).iterdir())
        labels = sorted((ds / "labels" / split).iterdir())
        assert [p.stem for p in imgs] == [p.stem for p in labels]  # Ultralytics pairs by stem
        for img, lab in zip(imgs, labels):
            assert img.is_symlink() and img.resolve().is_file()  # images="link"
            text = lab.read_text()
            assert validate_yolo_labels(text, 2, lab) == []  # every export passes the validator
            _ultralytics_strict(text, 2)
    # No temp folders left beside the dataset.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "src"]


def test_copy_single_class_and_group_split(tmp_path: Path) -> None:
    items = _items(tmp_path, 16, group=True)
    export_yolo_dataset(items, tmp_path / "ds", val_fraction=0.5, single_class=True, images="copy", progress=False)
    ds = tmp_path / "ds"
    data = yaml.safe_load((ds / "data.yaml").read_text())
    assert data["names"] == {0: "dragon_fruit"} and data["nc"] == 1
    for img in (ds / "images").glob("*/*"):
        assert not img.is_symlink() and img.stat().st_size > 0
    for lab in (ds / "labels").glob("*/*.txt"):
        assert validate_yolo_labels(lab.read_text(), 1, lab) == []
        assert {line.split()[0] for line in lab.read_text().splitlines()} <= {"0"}
    splits = _splits(ds)
    for i in range(0, 16, 4):  # a group (one tree) never straddles train and val
        assert len({splits[f"im{j:03d}"] for j in range(i, i + 4)}) == 1
    back = list(read_yolo_dataset(ds))
    assert len(back) == 16
    by_name = {img.stem: a for a, img in back}
    for ann, img in items:
        same_fruits(ann.fruits, by_name[img.stem].fruits, 1e-6 * 64)


def test_same_image_same_split_across_exports(tmp_path: Path) -> None:
    small = _items(tmp_path, 30)
    export_yolo_dataset(small, tmp_path / "a", progress=False)
    export_yolo_dataset(small + _items(tmp_path, 30, start=30), tmp_path / "b", progress=False)
    a, b = _splits(tmp_path / "a"), _splits(tmp_path / "b")
    assert all(b[k] == v for k, v in a.items())


def test_export_skips_with_reasons_and_dedupes(tmp_path: Path) -> None:
    items = _items(tmp_path, 3)
    ann0, img0 = items[0]
    tiny = write_image(tmp_path / "src" / "tiny.jpg", 8, 8)
    gif = tmp_path / "src" / "x.gif"
    gif.write_bytes(b"GIF89a")
    other_dir = write_image(tmp_path / "src" / "other" / "im000.jpg", 64, 48)  # same stem, other folder
    dup = ann0.model_copy(update={"fruits": ann0.fruits + ann0.fruits[:1]})
    extra = [
        (Annotation(image=ImageRecord(path="tiny.jpg", width=8, height=8), annotator="t"), tiny),
        (ann0, gif),
        (ann0, tmp_path / "src" / "missing.jpg"),
        (ann0, img0),  # the same image again
        (dup, other_dir),
    ]
    s = export_yolo_dataset(items + extra, tmp_path / "ds", val_fraction=0.0, progress=False)
    reasons = dict(s.skipped)
    assert "under 10 px" in reasons[str(tiny)] and "Ultralytics" in reasons[str(gif)]
    assert reasons[str(tmp_path / "src" / "missing.jpg")] == "image file not found"
    assert "already exported" in reasons[str(img0)]
    assert s.exported == 4 and any("1 duplicate fruit(s) dropped" in w for w in s.warnings)
    stems = sorted(p.stem for p in (tmp_path / "ds" / "images" / "train").iterdir())
    assert stems[0] == "im000" and stems[1].startswith("im000-") and len(stems) == 4
    assert yaml.safe_load((tmp_path / "ds" / "data.yaml").read_text())["val"] == "images/train"


def test_export_is_all_or_nothing(tmp_path: Path) -> None:
    items = _items(tmp_path, 5)

    def failing():
        yield from items[:3]
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError):
        export_yolo_dataset(failing(), tmp_path / "ds", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]  # nothing half-written, no temp
    export_yolo_dataset(items, tmp_path / "ds", progress=False)
    before = (tmp_path / "ds" / "data.yaml").read_text()
    with pytest.raises(RuntimeError):
        export_yolo_dataset(failing(), tmp_path / "ds", progress=False)
    assert (tmp_path / "ds" / "data.yaml").read_text() == before and len(_splits(tmp_path / "ds")) == 5
    export_yolo_dataset(items[:2], tmp_path / "ds", progress=False)  # a re-export replaces the old one
    assert len(_splits(tmp_path / "ds")) == 2
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "thesis.tex").write_text("x")
    with pytest.raises(DfpeError, match="not a YOLO export"):
        export_yolo_dataset(items, tmp_path / "precious", progress=False)
    assert (tmp_path / "precious" / "thesis.tex").read_text() == "x"


def test_read_dataset_bad_inputs(tmp_path: Path) -> None:
    items = _items(tmp_path, 4)
    export_yolo_dataset(items, tmp_path / "ds", val_fraction=0.0, progress=False)
    ds = tmp_path / "ds"
    labels = sorted((ds / "labels" / "train").iterdir())
    labels[0].write_text("0 0.5 0.5 0.2\n")
    labels[1].write_text("0 nan 0.5 0.2 0.2 0 0 0 0 0 0 0 0 0 0 0 0\n")
    (ds / "images" / "train" / "broken.jpg").write_text("not an image")
    errors: list[tuple[str, str]] = []
    got = list(read_yolo_dataset(ds, errors=errors))
    assert len(got) == 2
    msgs = dict(errors)
    assert "line 1: 4 values, expected 17" in msgs[str(labels[0])] and "non-finite" in msgs[str(labels[1])]
    assert "not an image" in msgs[str(ds / "images" / "train" / "broken.jpg")]
    with pytest.raises(FormatError):
        list(read_yolo_dataset(ds))
    data = yaml.safe_load((ds / "data.yaml").read_text())
    for key, value, message in [("train", "../../etc", "outside the dataset folder"),
                                ("kpt_shape", [17, 3], "needs \\[4, 3\\]"),
                                ("names", {0: "a", 1: "b", 2: "c"}, "3 classes")]:
        (ds / "data.yaml").write_text(yaml.safe_dump({**data, key: value}))
        with pytest.raises(FormatError, match=message):
            list(read_yolo_dataset(ds))
    (ds / "data.yaml").write_text("a: [unclosed")
    with pytest.raises(FormatError, match="not valid YAML"):
        list(read_yolo_dataset(ds))


def test_labels_never_use_too_few_digits() -> None:
    # 1e-6 of a 20000 px image is 0.02 px; %.6f would be off by up to 0.01 px, fine, but %.4f
    # would not; assert the written precision keeps 9 decimals.
    f = Fruit(box=Box(x1=1.0, y1=1.0, x2=12345.678901, y2=200.5), orientation="front", stem=Keypoint(x=3.3, y=4.4))
    line = fruits_to_yolo_lines([f], 20000, 15000)[0]
    assert max(len(t.split(".")[1]) for t in line.split() if "." in t) == 9
    json.dumps(line)


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_EDGE = st.sampled_from([0.0, -0.0, 1.0, 2.0, 3.0, 0.5, 1.01, 1.0100001, -0.01, -0.0100001, 1e-9, 0.999,
                         float("nan"), float("inf"), -float("inf")])
_VALUE = st.one_of(_EDGE, st.floats(-0.5, 2.5, allow_nan=False))


@settings(max_examples=400, deadline=None)
@given(st.lists(st.lists(_VALUE, min_size=16, max_size=18), min_size=0, max_size=4), st.sampled_from([1, 2]),
       st.booleans())
def test_validator_fast_path_agrees_with_the_worded_one(rows: list[list[float]], nc: int, dup: bool) -> None:
    from dfpe.formats.yolo import _all_valid, _problems

    lines = [" ".join(repr(v) for v in r) for r in rows]
    if dup and lines:
        lines.append(lines[0])
    text = "\n".join(lines)
    assert _all_valid(text, nc) == (not _problems(text, nc, "h.txt"))


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 16), _EDGE, st.sampled_from([1, 2]), st.booleans())
def test_validator_paths_agree_near_valid_rows(seed: int, index: int, value: float, nc: int, perturb: bool) -> None:
    from dfpe.formats.yolo import _all_valid, _problems

    ann = scene(640, 480, seed=seed % 50)
    lines = fruits_to_yolo_lines(ann.fruits, 640, 480, single_class=nc == 1)
    if perturb:
        parts = lines[seed % len(lines)].split()
        parts[index] = repr(value)
        lines[seed % len(lines)] = " ".join(parts)
    text = "\n".join(lines)
    assert _all_valid(text, nc) == (not _problems(text, nc, "h.txt"))
    if not perturb:
        assert _all_valid(text, nc)


def test_reexport_over_itself_keeps_images(tmp_path: Path) -> None:
    items = _items(tmp_path, 4)
    export_yolo_dataset(items, tmp_path / "ds", progress=False)
    again = list(read_yolo_dataset(tmp_path / "ds"))
    export_yolo_dataset(again, tmp_path / "ds", progress=False)  # links must point at the sources, not the old links
    for img in (tmp_path / "ds" / "images").glob("*/*"):
        assert img.resolve().is_file() and img.resolve().parent == (tmp_path / "src" / "images").resolve()
