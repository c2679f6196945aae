"""Renderer v2 (issue 14): versioned, deterministic, valid labels, the labeller's box around
the body box, ripeness stages labelled by setting, geometry still exact on the body box;
v1 renders unchanged."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dfpe.cli import app
from dfpe.formats.labelme import read_labelme
from dfpe.formats.yolo import fruits_to_yolo_lines, validate_yolo_labels
from dfpe.geometry import OK, estimate_pose
from dfpe.schema import Annotation
from dfpe.synth import read_truth, render_sample, write_dataset
from dfpe.synth.backdrop_v2 import FAMILIES
from dfpe.synth.fruit_v2 import MATURE, STAGES, parse_label_stages
from dfpe.synth.render import MAX_OCCLUSION, OCCLUDER

runner = CliRunner()
CASES = [((640, 640), "ortho"), ((1920, 1080), "ortho"), ((640, 640), "pinhole")]

#: Image 0 of seed 31 as renderer v1 has always drawn it (pixels and truth file, sha256).
V1_PIN = ("364422604e41a45f884db6df77d5daed95bce5c37845cb0ccd88ac442bd9fb92", "5adbcbf52fac129484128587dafd8a42514c5955bd6f17f6c73d94b2ed0c0e16")


@pytest.fixture(scope="module")
def renders():
    return [render_sample(41, i, size, cam, 70.0, renderer="v2") for size, cam in CASES for i in range(10)]


def test_v1_is_still_the_default_and_unchanged() -> None:
    s = render_sample(31, 0, (640, 640))
    assert (hashlib.sha256(s.image.tobytes()).hexdigest(), hashlib.sha256(s.truth.dumps().encode()).hexdigest()) == V1_PIN
    assert s.truth.renderer is None and '"renderer"' not in s.truth.dumps() and '"ripeness"' not in s.truth.dumps()
    assert render_sample(31, 0, (640, 640), renderer="v1").truth == s.truth
    with pytest.raises(ValueError, match="renderer"):
        render_sample(31, 0, renderer="v3")


def test_v2_is_deterministic_and_records_its_version(renders) -> None:
    again = render_sample(41, 3, (640, 640), "ortho", 70.0, renderer="v2")
    assert np.array_equal(again.image, renders[3].image) and again.truth == renders[3].truth
    assert not np.array_equal(render_sample(42, 3, renderer="v2").image, again.image)
    assert not np.array_equal(render_sample(41, 3).image, again.image)
    for s in renders:
        assert s.truth.renderer == "v2" and s.truth.label_stages == list(MATURE) and s.truth.effects
        assert read_truth_roundtrip(s) == s.truth


def read_truth_roundtrip(s):
    from dfpe.synth.truth import ImageTruth

    return ImageTruth.model_validate(json.loads(s.truth.dumps()))


def test_labels_pass_the_schema_and_yolo_validators(renders) -> None:
    n = 0
    for s in renders:
        Annotation.model_validate(s.annotation.model_dump())
        img = s.annotation.image
        text = "\n".join(fruits_to_yolo_lines(s.annotation.fruits, img.width, img.height)) + "\n"
        assert validate_yolo_labels(text, nc=2, path=s.name) == []
        n += len(s.annotation.fruits)
    assert n > 30


def test_labeller_box_contains_the_body_box_and_bracts_protrude(renders) -> None:
    grow = []
    for s in renders:
        w, h = s.truth.camera.width, s.truth.camera.height
        for f in s.truth.fruits:
            b, lab = np.array(f.body_box), np.array(f.label_box)
            assert (lab[:2] <= b[:2] + 1e-9).all() and (lab[2:] >= b[2:] - 1e-9).all(), (s.name, f.index)
            assert f.box == pytest.approx((max(0, lab[0]), max(0, lab[1]), min(w, lab[2]), min(h, lab[3])))
            width = min(b[2] - b[0], b[3] - b[1])
            grow.append(max(b[0] - lab[0], b[1] - lab[1], lab[2] - b[2], lab[3] - b[3]) / width)
            for kp in (f.stem, f.navel):
                assert 0 <= kp.x <= w and 0 <= kp.y <= h
    grow = np.array(grow)
    # bracts stick out of the outline, by up to about a fifth of the fruit's width
    assert np.median(grow) > 0.05 and np.percentile(grow, 90) < 0.3 and grow.max() < 0.45


def test_truncated_fruits_keep_the_unclipped_boxes(renders) -> None:
    cut = 0
    for s in renders:
        w, h = s.truth.camera.width, s.truth.camera.height
        for f in s.truth.fruits:
            lab = f.label_box
            if lab[0] < 0 or lab[1] < 0 or lab[2] > w or lab[3] > h:
                cut += 1
                assert f.box != tuple(lab)
    assert cut > 0


def test_ripeness_stages_and_what_gets_labelled(renders) -> None:
    stages = {f.ripeness for s in renders for f in s.truth.fruits}
    assert stages == set(STAGES)
    for s in renders:
        for f in s.truth.fruits:
            assert f.ignored == (f.occlusion > MAX_OCCLUSION)
            if f.ripeness in MATURE and not f.ignored:
                assert f.label_index is not None and f.unlabelled_reason is None
            else:
                assert f.label_index is None
                assert f.ignored or "not a label stage" in f.unlabelled_reason
        assert len(s.annotation.fruits) == len(s.truth.labelled)
    every = render_sample(41, 2, renderer="v2", label_stages="all")
    assert all(f.label_index is not None for f in every.truth.fruits if not f.ignored)
    assert parse_label_stages("turning,ripe") == ("turning", "ripe")
    with pytest.raises(ValueError, match="label stages"):
        parse_label_stages("purple")


def test_scenes_vary(renders) -> None:
    more = [render_sample(43, i, renderer="v2") for i in range(40)]
    assert len({s.truth.background for s in renders + more}) >= 6 and {s.truth.background for s in more} <= set(FAMILIES)
    fx = [s.truth.effects for s in renders + more]
    assert any(e["defocus_px"] > 0 for e in fx) and any(e["jpeg_quality"] > 0 for e in fx) and any(e["vignette"] > 0 for e in fx)
    assert any(f.remnant for s in renders + more for f in s.truth.fruits)
    assert any((s.mask == OCCLUDER).any() for s in renders)


def test_keypoints_lie_on_their_fruit(renders) -> None:
    on = total = 0
    for s in renders:
        for t in s.truth.labelled:
            for kp in (t.stem, t.navel):
                x, y = min(s.mask.shape[1] - 1, int(kp.x)), min(s.mask.shape[0] - 1, int(kp.y))
                total += 1
                win = s.mask[max(0, y - 1) : y + 2, max(0, x - 1) : x + 2]
                on += bool((win == t.index + 1).any() or s.mask[y, x] != 0)
    assert total > 40 and on / total > 0.97


#: as in test_synth: exact labels give yaw within these bounds on the body box
YAW_BOUND = ((10.0, 2.0), (20.0, 0.3), (90.0, 0.15))


def test_geometry_recovers_the_truth_from_the_body_box(renders) -> None:
    checked = 0
    bract_yaw = []
    for s in renders:
        if s.truth.camera.model != "ortho" or not s.truth.labelled:
            continue
        truth = s.truth.labelled
        stems = np.array([(t.stem.x, t.stem.y) for t in truth])
        navels = np.array([(t.navel.x, t.navel.y) for t in truth])
        front = np.array([t.orientation.value == "front" for t in truth])
        m = np.array([t.m for t in truth])
        body = estimate_pose(np.array([t.body_box for t in truth]), stems, navels, front, m)
        lab = estimate_pose(np.array([t.box for t in truth]), stems, navels, front, m)
        for j, t in enumerate(truth):
            if body.status[j] == OK:
                checked += 1
                bound = next(b for lim, b in YAW_BOUND if abs(t.yaw_deg) < lim)
                assert abs(body.yaw_deg[j] - t.yaw_deg) <= bound, (s.name, t.index, t.yaw_deg, body.yaw_deg[j])
                assert abs((body.roll_deg[j] - t.roll_deg + 90) % 180 - 90) <= 0.1
            if lab.status[j] == OK:
                bract_yaw.append(abs(lab.yaw_deg[j] - t.yaw_deg))
    assert checked >= 15
    # the labeller's box is wider than the body's: the geometry reads it as more yaw
    assert np.median(bract_yaw) > 1.0


def test_dataset_and_cli(tmp_path: Path) -> None:
    out = tmp_path / "v2"
    r = runner.invoke(app, ["synth", str(out), "-n", "4", "-s", "5", "--renderer", "v2", "--label-stages", "all", "-q"])
    assert r.exit_code == 0, r.output
    man = json.loads((out / "manifest.json").read_text())
    assert man["renderer"] == "v2" and man["label_stages"] == list(STAGES) and man["unlabelled_fruits"] == 0
    assert "rendered unlabelled" in r.output
    for name in man["images"]:
        truth = read_truth(out / "truth" / f"{name}.json")
        res = read_labelme(out / "labels" / f"{name}.json", roots=[out])
        assert truth.renderer == "v2" and len(res.annotation.fruits) == len(truth.labelled)
    # v1 manifests carry no renderer (byte-identical to earlier versions)
    assert "renderer" not in write_dataset(tmp_path / "v1", 1, 5, progress=False)
    for bad in (["--renderer", "v9"], ["--renderer", "v2", "--label-stages", "purple"]):
        r = runner.invoke(app, ["synth", str(tmp_path / "bad"), "-n", "1", *bad])
        assert r.exit_code != 0 and not (tmp_path / "bad").exists()


def test_unripe_fruit_are_background_for_training(tmp_path: Path) -> None:
    """Unlabelled stages are not ignore regions: a model is taught to leave them alone."""
    from dfpe.model.sources import load_samples

    out = tmp_path / "set"
    man = write_dataset(out, 6, seed=41, renderer="v2", progress=False)
    unlabelled = 0
    for s, _ in load_samples(out, progress=False):
        truth = read_truth(out / "truth" / f"{s.image.stem}.json")
        unlabelled += sum(1 for f in truth.fruits if f.unlabelled_reason)
        assert len(s) == len(truth.labelled)
        assert len(s.extra.get("ignore_boxes", [])) == sum(f.ignored for f in truth.fruits)
        assert np.allclose(s.boxes.reshape(-1, 4), np.array([f.box for f in truth.labelled]).reshape(-1, 4), atol=0.01)
    assert unlabelled > 0 and man["unlabelled_fruits"] == unlabelled


def test_closeup_layout_with_v2() -> None:
    for i in range(4):
        s = render_sample(11, i, (640, 480), "pinhole", 60.0, "closeup", renderer="v2")
        assert len(s.truth.fruits) == 1
        f = s.truth.fruits[0]
        x1, y1, x2, y2 = f.box
        fill = max((x2 - x1) / 640, (y2 - y1) / 480)
        assert 0.4 - 1e-9 <= fill <= 0.9 + 1e-9


def test_validate_pose_box_option(tmp_path: Path) -> None:
    out = tmp_path / "gt"
    write_dataset(out, 10, seed=8, renderer="v2", progress=False)
    r = runner.invoke(app, ["validate-pose", str(out), "--json"])
    assert r.exit_code == 0, r.output
    [body] = json.loads(r.stdout)
    assert body["box"] == "body" and body["without_correction"]["yaw"]["max"] < 1e-6
    r = runner.invoke(app, ["validate-pose", str(out), "--json", "--box", "labeller"])
    [lab] = json.loads(r.stdout)
    assert lab["box"] == "labeller" and lab["without_correction"]["yaw"]["median"] > 1.0
    assert lab["without_correction"]["roll"]["median"] < 1.0
    r = runner.invoke(app, ["validate-pose", str(out), "--box", "bracts"])
    assert r.exit_code != 0
    assert not math.isnan(lab["without_correction"]["yaw"]["mean"])


def test_camera_effects_do_what_they_say() -> None:
    from dataclasses import replace

    from dfpe.synth.effects import Effects, apply_effects

    yy, xx = np.mgrid[0:128, 0:128]
    img = np.where(((yy // 8) + (xx // 8)) % 2 == 0, 200, 60).astype(np.uint8)[..., None].repeat(3, axis=2)
    img[..., 0] = 220  # a reddish checkerboard
    none = Effects(0.0, 0.0, 0.0, 0.0, 1.0, (1.0, 1.0, 1.0), 0.0, 0.0, 0, 0.0, 1.0)
    rng = np.random.default_rng(0)

    def sharpness(x):
        return float((np.diff(x[..., 1].astype(float), axis=1) ** 2).mean())  # edge energy

    assert np.array_equal(apply_effects(img, none, rng), img)
    assert sharpness(apply_effects(img, replace(none, defocus_px=3.0), rng)) < 0.6 * sharpness(img)
    assert sharpness(apply_effects(img, replace(none, motion_px=7.0, motion_angle=0.0), rng)) < 0.6 * sharpness(img)
    dark = apply_effects(img, replace(none, vignette=0.5), rng)
    assert dark[0, 0].mean() < 0.7 * img[0, 0].mean() and abs(int(dark[64, 64, 1]) - int(img[64, 64, 1])) <= 1
    assert apply_effects(img, replace(none, exposure=0.5), rng).mean() < 0.55 * img.mean()
    warm = apply_effects(img, replace(none, white_balance=(1.1, 1.0, 0.9)), rng)
    assert warm[..., 2].mean() < img[..., 2].mean() and warm[..., 1].mean() == pytest.approx(img[..., 1].mean(), abs=0.5)
    noisy = apply_effects(img, replace(none, noise=10.0), rng)
    assert 6 < float((noisy.astype(float) - img).std()) < 14
    jpg = apply_effects(img, replace(none, jpeg_quality=30), rng)
    assert not np.array_equal(jpg, img) and abs(float(jpg[..., 0].mean()) - 220) < 8  # colours survive the round trip
    shifted = apply_effects(img, replace(none, hue_shift=10.0), rng)
    assert not np.array_equal(shifted, img)


def test_v2_workers_write_the_same_files(tmp_path: Path) -> None:
    one, two = tmp_path / "one", tmp_path / "two"
    m1 = write_dataset(one, 4, seed=9, size="mixed", renderer="v2", progress=False)
    m2 = write_dataset(two, 4, seed=9, size="mixed", renderer="v2", progress=False, workers=2)
    assert m1 == m2
    for sub in ("images", "labels", "truth"):
        for p in sorted((one / sub).iterdir()):
            assert p.read_bytes() == (two / sub / p.name).read_bytes(), f"{sub}/{p.name}"


def test_backdrop_families_can_be_held_out(tmp_path: Path) -> None:
    only = [render_sample(5, i, renderer="v2", backdrops="lab,table") for i in range(6)]
    assert {s.truth.background for s in only} <= {"lab", "table"}
    man = write_dataset(tmp_path / "sky", 2, 5, renderer="v2", backdrops="sky", progress=False)
    assert man["backdrops"] == ["sky"] and all(read_truth(p).background == "sky" for p in (tmp_path / "sky" / "truth").iterdir())
    with pytest.raises(ValueError, match="backdrops"):
        render_sample(5, 0, renderer="v2", backdrops="moon")
    r = runner.invoke(app, ["synth", str(tmp_path / "bad"), "-n", "1", "--backdrops", "sky"])  # v1 has no families
    assert r.exit_code != 0 and not (tmp_path / "bad").exists()
