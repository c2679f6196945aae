"""The synthetic renderer: determinism, labels, keypoints on the fruit, visibility, geometry."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from dfpe.formats.labelme import read_labelme
from dfpe.formats.yolo import fruits_to_yolo_lines, validate_yolo_labels
from dfpe.geometry import OK, estimate_pose
from dfpe.synth import read_truth, render_sample, write_dataset
from dfpe.synth.render import MAX_OCCLUSION, OCCLUDER

CASES = [((640, 640), "ortho"), ((1920, 1080), "ortho"), ((640, 640), "pinhole"), ((1920, 1080), "pinhole")]


@pytest.fixture(scope="module")
def renders():
    """A few renders of every size × camera (module-scoped: rendered once)."""
    return [render_sample(31, i, size, cam, 75.0) for size, cam in CASES for i in range(6)]


def test_same_seed_same_files_and_order_free(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    write_dataset(a, 5, seed=4, size="mixed", progress=False)
    write_dataset(b, 5, seed=4, size="mixed", progress=False)
    write_dataset(c, 5, seed=5, size="mixed", progress=False)
    names = sorted(p.name for p in (a / "labels").iterdir())
    assert len(names) == 5
    for sub in ("labels", "truth"):
        for n in names:
            assert (a / sub / n).read_bytes() == (b / sub / n).read_bytes(), f"{sub}/{n} differs between runs"
    assert (a / "manifest.json").read_bytes() == (b / "manifest.json").read_bytes()
    # another seed gives other scenes
    other = sorted(p.name for p in (c / "labels").iterdir())
    assert [(a / "truth" / n).read_bytes() for n in names] != [(c / "truth" / o).read_bytes() for o in other]
    # image 3 rendered alone equals image 3 of the set: images are independent of each other
    truth3 = read_truth(a / "truth" / names[3])
    alone = render_sample(4, 3, (truth3.camera.width, truth3.camera.height))
    assert alone.truth == truth3


def test_layout_labels_read_back_exactly(tmp_path: Path) -> None:
    out = tmp_path / "set"
    manifest = write_dataset(out, 4, seed=2, size="640x640", camera="pinhole", fov_deg=60, progress=False)
    assert json.loads((out / "manifest.json").read_text()) == manifest
    for name in manifest["images"]:
        doc = json.loads((out / "labels" / f"{name}.json").read_text())
        assert doc["version"] == "5.2.1" and doc["imagePath"] == f"../images/{name}.jpg" and doc["imageData"] is None
        img = cv2.imread(str(out / "images" / f"{name}.jpg"))
        assert img.shape == (640, 640, 3)
        res = read_labelme(out / "labels" / f"{name}.json", roots=[out])
        truth = read_truth(out / "truth" / f"{name}.json")
        assert truth.camera.model == "pinhole" and truth.camera.fx == pytest.approx(320 / math.tan(math.radians(30)))
        assert len(res.annotation.fruits) == len(truth.labelled)
        # whatever order the reader returns, every labelled fruit comes back with its own points
        got = {tuple(round(v, 2) for v in f.box.as_tuple()): f for f in res.annotation.fruits}
        for t in truth.labelled:
            f = got[tuple(round(v, 2) for v in t.box)]
            assert f.orientation == t.orientation
            assert (f.stem.x, f.stem.y, f.stem.visible) == (round(t.stem.x, 2), round(t.stem.y, 2), t.stem.visible)
            assert (f.navel.x, f.navel.y, f.navel.visible) == (round(t.navel.x, 2), round(t.navel.y, 2), t.navel.visible)


def test_labels_pass_the_yolo_validator(renders) -> None:
    for s in renders:
        img = s.annotation.image
        text = "\n".join(fruits_to_yolo_lines(s.annotation.fruits, img.width, img.height)) + "\n"
        assert validate_yolo_labels(text, nc=2, path=s.name) == []


def test_every_keypoint_lies_on_the_rendered_fruit(renders) -> None:
    """The pixel under each labelled keypoint shows this fruit, an occluder or a nearer fruit,
    never background; keypoints on the limb (yaw near 0) may fall in the next pixel over."""
    on_pixel = total = 0
    for s in renders:
        h, w = s.mask.shape
        for t in s.truth.labelled:
            for kp in (t.stem, t.navel):
                x, y = int(math.floor(kp.x)), int(math.floor(kp.y))
                assert 0 <= x < w and 0 <= y < h
                total += 1
                if s.mask[y, x] != 0:
                    on_pixel += 1
                    continue
                win = s.mask[max(0, y - 1) : y + 2, max(0, x - 1) : x + 2]
                assert (win == t.index + 1).any(), f"{s.name} fruit {t.index}: keypoint ({kp.x:.2f}, {kp.y:.2f}) is on background"
                assert abs(t.yaw_ray_deg) < 25, "only a limb keypoint may sit between pixels"
    assert total > 60 and on_pixel / total > 0.9


def test_visibility_follows_cover_and_pose(renders) -> None:
    seen = {"covered": 0, "self_hidden": 0, "visible": 0}
    for s in renders:
        for t in s.truth.fruits:
            for name in ("stem", "navel"):
                kp = getattr(t, name)
                x, y = int(math.floor(kp.x)), int(math.floor(kp.y))
                m = int(s.mask[y, x])
                if kp.visible:
                    seen["visible"] += 1
                    assert m in (0, t.index + 1), f"{s.name}: a visible {name} is covered (mask {m})"
                    # the far pole is seen only near the limb
                    far = (name == "stem") == (t.orientation.value == "front")
                    assert not far or abs(t.yaw_ray_deg) < 25
                if m == OCCLUDER or (m > 0 and m != t.index + 1):
                    seen["covered"] += 1
                    assert not kp.visible and kp.covered_by is not None
                if kp.self_hidden:
                    seen["self_hidden"] += 1
                    assert not kp.visible
                    far = (name == "stem") == (t.orientation.value == "front")
                    assert far, "only the pole facing away can hide behind the fruit"
            assert t.ignored == (t.occlusion > MAX_OCCLUSION)
            assert (t.label_index is None) == t.ignored
    assert all(v > 0 for v in seen.values()), seen
    # the label files carry the truth's visibility as group ids
    for s in renders:
        for t, f in zip(s.truth.labelled, s.annotation.fruits):
            assert f.stem.visible == t.stem.visible and f.navel.visible == t.navel.visible


def test_ground_truth_pose_is_consistent(renders) -> None:
    for s in renders:
        for t in s.truth.fruits:
            d = np.asarray(t.axis)
            assert np.linalg.norm(d) == pytest.approx(1.0)
            assert t.yaw_deg == pytest.approx(math.degrees(math.asin(-d[2])))
            assert -90 < t.roll_deg <= 90 and -180 < t.direction_deg <= 180
            assert abs(t.yaw_ray_deg) <= 80 + 1e-9 and (t.yaw_ray_deg > 0) == (t.orientation.value == "front")
            assert t.semi_axes[0] / t.semi_axes[1] == pytest.approx(t.m) and 1.25 <= t.m <= 1.6
            if s.truth.camera.model == "ortho":
                assert t.yaw_deg == pytest.approx(t.yaw_ray_deg) and t.roll_deg == pytest.approx(t.roll_ray_deg)
    lengths = [t.length_px for s in renders for t in s.truth.fruits]
    assert min(lengths) < 80 and max(lengths) > 300, "fruit sizes should span distant fruits to close-ups"


#: Measured (seeds 21 and 31, 1,000+ fruits): with labels written to 0.01 px, yaw errors stay
#: below 1.3° for |yaw| < 10°, 0.1° for 10–20°, 0.05° beyond; roll below 0.04°.
YAW_BOUND = ((10.0, 2.0), (20.0, 0.3), (90.0, 0.15))
ROLL_BOUND = 0.1


def test_geometry_on_ortho_labels_recovers_roll_and_yaw(renders) -> None:
    checked = 0
    for s in renders:
        if s.truth.camera.model != "ortho" or not s.annotation.fruits:
            continue
        fr = s.annotation.fruits
        truth = s.truth.labelled
        boxes = np.array([f.box.as_tuple() for f in fr])
        stems = np.array([(f.stem.x, f.stem.y) for f in fr])
        navels = np.array([(f.navel.x, f.navel.y) for f in fr])
        front = np.array([f.orientation.value == "front" for f in fr])
        r = estimate_pose(boxes, stems, navels, front, np.array([t.m for t in truth]))
        for j, t in enumerate(truth):
            if r.status[j] != OK:
                continue
            checked += 1
            bound = next(b for lim, b in YAW_BOUND if abs(t.yaw_deg) < lim)
            assert abs(r.yaw_deg[j] - t.yaw_deg) <= bound, (s.name, t.index, t.yaw_deg, r.yaw_deg[j])
            assert abs((r.roll_deg[j] - t.roll_deg + 90) % 180 - 90) <= ROLL_BOUND
            assert abs(((r.direction_deg[j] - t.direction_deg) + 180) % 360 - 180) <= ROLL_BOUND
    assert checked >= 20


def test_scenes_vary(renders) -> None:
    lights = {(s.truth.light.direction, s.truth.light.strength) for s in renders}
    backgrounds = {s.truth.background for s in renders}
    assert len(lights) >= 4 and len(backgrounds) == 3
    assert {t.orientation.value for s in renders for t in s.truth.fruits} == {"front", "back"}
    covers = {kp.covered_by for s in renders for t in s.truth.fruits for kp in (t.stem, t.navel)}
    assert {"leaf", None} <= covers
    for s in renders:
        assert s.image.dtype == np.uint8 and s.image.shape == (*s.mask.shape, 3)
        assert s.image.std() > 10


def test_bad_arguments_fail_before_writing(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="camera"):
        write_dataset(tmp_path / "x", 2, 0, camera="fisheye", progress=False)
    with pytest.raises(ValueError, match="size"):
        write_dataset(tmp_path / "x", 2, 0, size="640", progress=False)
    assert not (tmp_path / "x").exists()


def test_interrupted_run_leaves_only_whole_files(tmp_path: Path) -> None:
    out = tmp_path / "set"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dfpe.cli", "synth", str(out), "--count", "400", "--seed", "1", "--quiet"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        # A shell's background job (CI started with `&`) ignores SIGINT, and a child inherits
        # that: give it the default, as an interactive Ctrl-C would find it.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        def written() -> int:
            return len(list((out / "labels").glob("*.json"))) if (out / "labels").exists() else 0

        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and written() < 5 and proc.poll() is None:
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be interrupted"
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0, "the run should have been interrupted"
    assert not (out / "manifest.json").exists()
    leftovers = [p for p in out.rglob("*") if p.is_file() and p.name.startswith(".")]
    assert leftovers == []
    for p in (out / "labels").glob("*.json"):
        json.loads(p.read_text())
        assert (out / "images" / (p.stem + ".jpg")).exists()
    for p in (out / "images").glob("*.jpg"):
        assert cv2.imread(str(p)) is not None
    for p in (out / "truth").glob("*.json"):
        read_truth(p)
    assert os.path.isdir(out / "images")


def test_heavily_occluded_fruits_are_ignored_not_labelled() -> None:
    s = render_sample(31, 8, (640, 640))
    ignored = [t for t in s.truth.fruits if t.ignored]
    assert ignored and all(t.occlusion > MAX_OCCLUSION and t.label_index is None for t in ignored)
    assert len(s.annotation.fruits) == len(s.truth.fruits) - len(ignored)
    boxes = {f.box.as_tuple() for f in s.annotation.fruits}
    for t in ignored:
        assert tuple(round(v, 2) for v in t.box) not in boxes
        # most of its silhouette is indeed something else in the mask
        x1, y1, x2, y2 = (int(v) for v in t.box)
        assert (s.mask[y1:y2, x1:x2] == t.index + 1).sum() < 0.5 * (math.pi / 4) * (x2 - x1 + 1) * (y2 - y1 + 1)


def test_sizes() -> None:
    from dfpe.synth.dataset import parse_size, size_for

    assert parse_size("1920x1080") == (1920, 1080) and parse_size("mixed") == "mixed"
    for bad in ("640", "0x640", "axb", "99999x10"):
        with pytest.raises(ValueError):
            parse_size(bad)
    picks = {size_for("mixed", 1, i) for i in range(40)}
    assert picks == {(640, 640), (1920, 1080)}
    assert [size_for("mixed", 1, i) for i in range(10)] == [size_for("mixed", 1, i) for i in range(10)]


def test_parallel_workers_write_the_same_files(tmp_path: Path) -> None:
    one, two = tmp_path / "one", tmp_path / "two"
    m1 = write_dataset(one, 4, seed=9, size="mixed", progress=False)
    m2 = write_dataset(two, 4, seed=9, size="mixed", progress=False, workers=2)
    assert m1 == m2 and m1["size"] == "mixed"
    for sub in ("labels", "truth"):
        for p in sorted((one / sub).iterdir()):
            assert p.read_bytes() == (two / sub / p.name).read_bytes()
