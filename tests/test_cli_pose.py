"""``dfpe pose`` end to end: real LabelMe files in, the library's numbers out."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from dfpe.formats.labelme import write_labelme
from dfpe.geometry import pose_of_fruits
from dfpe.schema import Annotation, Box, Fruit, ImageRecord, Keypoint

from .spheroids import render


def _annotation(count: int = 4) -> Annotation:
    s = render(count, seed=21, length_px=(100, 200))
    # one fruit per 400 px cell, so that no keypoint lies in two boxes
    shift = np.stack([200 + 400 * np.arange(count) % 1600, 200 + 400 * (np.arange(count) // 4)], 1) - (
        s.boxes[:, :2] + s.boxes[:, 2:]) / 2
    s = type(s)(s.boxes + np.tile(shift, 2), s.stems + shift, s.navels + shift, *list(vars(s).values())[3:])
    fruits = [
        Fruit(
            box=Box(x1=b[0], y1=b[1], x2=b[2], y2=b[3]),
            orientation="front" if f else "back",
            stem=Keypoint(x=st[0], y=st[1]),
            navel=Keypoint(x=nv[0], y=nv[1], visible=bool(i % 2)),
        )
        for i, (b, st, nv, f) in enumerate(zip(s.boxes, s.stems, s.navels, s.front))
    ]
    return Annotation(image=ImageRecord(path="img.jpg", width=1920, height=1080), annotator="t", fruits=fruits)


def _run(*args: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dfpe.cli", *args], cwd=cwd, capture_output=True, text=True)


def test_pose_json_matches_library(tmp_path):
    ann = _annotation()
    write_labelme(tmp_path / "img.json", ann, "img.jpg")
    proc = _run("pose", "--json", "--m", "1.5", "img.json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    expected = pose_of_fruits(ann.fruits, m=1.5)
    assert len(doc["fruits"]) == 4
    for i, row in enumerate(doc["fruits"]):
        assert row["orientation"] == ann.fruits[i].orientation.value
        assert row["status"] == expected.status_names[i]
        np.testing.assert_allclose(row["yaw_deg"], expected.yaw_deg[i], atol=1e-9)
        np.testing.assert_allclose(row["roll_deg"], expected.roll_deg[i], atol=1e-9)


def test_pose_table_and_bad_file(tmp_path):
    write_labelme(tmp_path / "good.json", _annotation(2), "img.jpg")
    (tmp_path / "bad.json").write_text("{not json")
    proc = _run("pose", "good.json", "bad.json", cwd=tmp_path)
    assert proc.returncode == 1
    assert "bad.json" in proc.stderr
    assert "roll" in proc.stdout and "ok" in proc.stdout
    assert _run("pose", "--m", "0.9", "good.json", cwd=tmp_path).returncode != 0
