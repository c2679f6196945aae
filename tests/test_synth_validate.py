"""``dfpe synth`` and ``dfpe validate-pose`` through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dfpe.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def sets(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("validate")
    out = {"ortho": root / "ortho", "pinhole": root / "pinhole"}
    r = runner.invoke(app, ["synth", str(out["ortho"]), "--count", "8", "--seed", "3", "--quiet"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["synth", str(out["pinhole"]), "-n", "8", "-s", "3", "--camera", "pinhole", "--fov", "90", "--size", "1920x1080", "-q"])
    assert r.exit_code == 0, r.output
    return out


def _json(args: list[str]) -> list[dict]:
    r = runner.invoke(app, ["validate-pose", *args, "--json"])
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout)


def test_ortho_truth_is_recovered_exactly(sets) -> None:
    [res] = _json([str(sets["ortho"])])
    assert res["camera"] == "ortho" and res["status"]["ok"] >= 10
    v = res["without_correction"]
    assert "with_correction" not in res
    assert v["yaw"]["max"] < 1e-6 and v["roll"]["max"] < 1e-6 and v["axis"]["max"] < 1e-5
    assert sum(b["n"] for b in v["yaw_by_true_yaw"]) == v["yaw"]["n"]
    # rounding the labels to whole pixels costs accuracy, most of it near yaw 0
    [rounded] = _json([str(sets["ortho"]), "--grid", "1"])
    assert rounded["without_correction"]["yaw"]["max"] > 0.05


def test_perspective_correction_helps(sets, tmp_path: Path) -> None:
    png = tmp_path / "plot.png"
    [res] = _json([str(sets["pinhole"]), "--plot", str(png)])
    assert res["camera"] == "pinhole 90°"
    with_c, without = res["with_correction"], res["without_correction"]
    assert with_c["axis"]["median"] < without["axis"]["median"]
    assert with_c["yaw"]["median"] < without["yaw"]["median"]
    assert res["yaw_ray"]["median"] < without["yaw"]["median"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size < 300_000


def test_markdown_report_and_bad_input(sets, tmp_path: Path) -> None:
    r = runner.invoke(app, ["validate-pose", str(sets["pinhole"]), "--m", "1.4"])
    assert r.exit_code == 0 and "| pinhole 90° | with |" in r.stdout and "| pinhole 90° | without |" in r.stdout
    empty = tmp_path / "empty"
    empty.mkdir()
    r = runner.invoke(app, ["validate-pose", str(empty)])
    assert r.exit_code == 1 and "no ground-truth JSON" in r.output
    (empty / "x.json").write_text("{not json")
    r = runner.invoke(app, ["validate-pose", str(empty)])
    assert r.exit_code == 1 and "x.json" in r.output
    r = runner.invoke(app, ["synth", str(tmp_path / "bad"), "--size", "big"])
    assert r.exit_code != 0 and not (tmp_path / "bad").exists()
