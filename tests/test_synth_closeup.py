"""``dfpe synth --layout closeup``: one fruit filling most of the frame, deterministic per
seed, valid labels; the default layout still renders what it always rendered."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from dfpe.formats.yolo import fruits_to_yolo_lines, validate_yolo_labels
from dfpe.synth import render_sample, write_dataset
from dfpe.synth.scene import CLOSEUP_FILL

CASES = [((640, 640), "ortho"), ((640, 480), "pinhole"), ((1920, 1080), "ortho")]


@pytest.fixture(scope="module")
def closeups():
    return [render_sample(11, i, size, cam, 60.0, "closeup") for size, cam in CASES for i in range(4)]


def test_one_fruit_filling_most_of_the_frame(closeups) -> None:
    cut = 0
    for s in closeups:
        assert len(s.truth.fruits) == 1, s.name
        f = s.truth.fruits[0]
        w, h = s.truth.camera.width, s.truth.camera.height
        x1, y1, x2, y2 = f.box
        assert 0 <= x1 < x2 <= w and 0 <= y1 < y2 <= h
        fill = max((x2 - x1) / w, (y2 - y1) / h)
        assert CLOSEUP_FILL[0] - 1e-9 <= fill <= CLOSEUP_FILL[1] + 1e-9, (s.name, fill)
        cut += x1 == 0 or y1 == 0 or x2 == w or y2 == h
        for kp in (f.stem, f.navel):  # both poles are in the frame
            assert 0 <= kp.x <= w and 0 <= kp.y <= h
        # the fruit is what is seen in its box: most pixels there are the fruit's
        assert (s.mask[int(y1) : int(y2), int(x1) : int(x2)] == 1).mean() > 0.4
    assert cut > 0  # some close-ups are cut by the border


def test_closeup_is_deterministic_per_seed(closeups) -> None:
    again = render_sample(11, 2, (640, 640), "ortho", 60.0, "closeup")
    assert np.array_equal(again.image, closeups[2].image) and again.truth == closeups[2].truth
    other = render_sample(12, 2, (640, 640), "ortho", 60.0, "closeup")
    assert not np.array_equal(other.image, closeups[2].image)
    plain = render_sample(11, 2, (640, 640))
    assert not np.array_equal(plain.image, closeups[2].image)


def test_closeup_labels_pass_the_yolo_validator(closeups) -> None:
    for s in closeups:
        img = s.annotation.image
        text = "\n".join(fruits_to_yolo_lines(s.annotation.fruits, img.width, img.height)) + "\n"
        assert validate_yolo_labels(text, nc=2, path=s.name) == []


def test_closeup_dataset_reads_back_for_training_and_eval(tmp_path: Path) -> None:
    from dfpe.model.sources import load_samples

    out = tmp_path / "cu"
    manifest = write_dataset(out, 3, seed=5, layout="closeup", progress=False)
    assert manifest["layout"] == "closeup" and json.loads((out / "manifest.json").read_text()) == manifest
    samples = [s for s, _ in load_samples(out)]  # the truth matches its labels
    assert len(samples) == 3 and all(len(s) + len(s.extra.get("ignore_boxes", [])) == 1 for s in samples)
    with pytest.raises(ValueError, match="layout"):
        write_dataset(tmp_path / "bad", 1, seed=5, layout="portrait", progress=False)


def test_default_layout_renders_what_it_always_rendered() -> None:
    # Pinned before the close-up layout existed (seed 31, images 0-1 of three cameras/sizes).
    h = hashlib.sha256()
    for size, cam in [((640, 640), "ortho"), ((1920, 1080), "pinhole"), ((640, 640), "pinhole")]:
        for i in range(2):
            s = render_sample(31, i, size, cam, 75.0)
            h.update(s.image.tobytes())
            h.update(s.truth.dumps().encode())
    assert h.hexdigest() == PINNED


PINNED = "0cc49dff008410ddaf7f6a7f94423e1d3563d2757d9e0ed7294e67b441ad3b03"


def test_the_cli_option(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from dfpe.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["synth", str(tmp_path / "cu"), "--count", "2", "--seed", "3", "--layout", "closeup", "--quiet"])
    assert res.exit_code == 0, res.output
    manifest = json.loads((tmp_path / "cu" / "manifest.json").read_text())
    assert manifest["layout"] == "closeup" and len(manifest["images"]) == 2
    direct = render_sample(3, 1, (640, 640), "ortho", 60.0, "closeup")
    assert json.loads((tmp_path / "cu" / "truth" / f"{direct.name}.json").read_text()) == json.loads(direct.truth.dumps())
    bad = runner.invoke(app, ["synth", str(tmp_path / "bad"), "--count", "1", "--layout", "portrait", "--quiet"])
    assert bad.exit_code != 0 and "--layout" in bad.output and not (tmp_path / "bad").exists()
    plain = runner.invoke(app, ["synth", str(tmp_path / "plain"), "--count", "1", "--seed", "3", "--quiet"])
    assert plain.exit_code == 0 and "layout" not in json.loads((tmp_path / "plain" / "manifest.json").read_text())
