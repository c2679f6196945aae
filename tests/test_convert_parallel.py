"""``dfpe convert``'s parallel LabelMe reader: the same bytes as main's serial converter,
and a bad file in the middle of a parallel run named with nothing left behind."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dfpe.cli import app
from dfpe.formats.convert import PARALLEL_MIN_FILES, convert, worker_count

from .convert_reference import FIXTURE, make_folder, run

REFERENCE = json.loads(FIXTURE.read_text(encoding="utf-8"))


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_output_is_byte_identical_to_mains_serial_converter(tmp_path: Path, workers: int) -> None:
    got = run(tmp_path, workers=workers)
    assert got["files"] == REFERENCE["files"]
    assert got["warnings"] == REFERENCE["warnings"]
    assert got["skipped"] == REFERENCE["skipped"]


def test_default_worker_count_follows_the_affinity_mask() -> None:
    cpus = len(os.sched_getaffinity(0))
    assert worker_count(PARALLEL_MIN_FILES - 1) == 1
    assert worker_count(PARALLEL_MIN_FILES) == (cpus if cpus > 1 else 1)
    assert worker_count(10, workers=2) == 2


@pytest.mark.parametrize("bad", ["{not json", json.dumps({"version": "5.2.1", "shapes": [], "imageWidth": 320,
                                                              "imageHeight": 240, "imagePath": "../../etc/passwd"})])
def test_bad_file_in_a_parallel_run_is_named_and_nothing_is_left(tmp_path: Path, bad: str) -> None:
    src = make_folder(tmp_path / "src")
    (src / "img_00024.json").write_text(bad)  # the middle of 48 files, in another chunk than the first
    out = tmp_path / "deep" / "out"
    s = convert(src, out, "yolo", progress=False, workers=2)
    assert not s.written
    reasons = {Path(f).name: why for f, why in s.skipped}
    # The bad file, and the image that dup.json (make_folder's clash) exported first.
    assert sorted(reasons) == ["img_00002.jpg", "img_00024.json"]
    assert ("not valid JSON" if bad.startswith("{") and "version" not in bad else "outside the allowed") \
        in reasons["img_00024.json"]
    assert not (tmp_path / "deep").exists()  # not even the folder made for it
    assert [p.name for p in tmp_path.iterdir()] == ["src"]


def test_cli_refusal_names_the_file_with_workers(tmp_path: Path) -> None:
    src = make_folder(tmp_path / "src")
    (src / "img_00030.json").write_text('{"shapes": [], "imagePath": "img_00030.jpg", "imageWidth": 999, '
                                        '"imageHeight": 240}')
    r = CliRunner().invoke(app, ["convert", str(src), str(tmp_path / "out"), "--to", "yolo", "--workers", "2", "-q"])
    assert r.exit_code == 1, r.output
    assert "img_00030.json" in r.output and "999x240" in r.output
    assert not (tmp_path / "out").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]
