"""sample_data/: loads without a single warning, matches its ground truth, and is what the
documented command makes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dfpe.formats.labelme import read_labelme
from dfpe.synth import read_truth
from dfpe.synth.sample import make_sample_project

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_data"


def _match(box: tuple, candidates: list, tol: float):
    """The candidate fruit whose box is within ``tol`` px of ``box`` on every side, or None."""
    for c in candidates:
        if max(abs(a - b) for a, b in zip(box, c.box.as_tuple())) <= tol:
            return c
    return None


def test_sample_data_loads_without_warnings() -> None:
    files = sorted(SAMPLE.glob("labels/*/*.json"))
    assert files, "sample_data/labels is empty"
    for path in files:
        res = read_labelme(path, roots=[SAMPLE])
        assert res.warnings == [], res.warnings
        assert res.image_exists and res.image_path.parent == (SAMPLE / "images").resolve()
        assert json.loads(path.read_text())["imagePath"] == f"../../images/{path.stem}.jpg"


def test_sample_data_layout_and_size() -> None:
    images = sorted(p.stem for p in (SAMPLE / "images").glob("*.jpg"))
    alice = sorted(p.stem for p in (SAMPLE / "labels" / "alice").glob("*.json"))
    bob = sorted(p.stem for p in (SAMPLE / "labels" / "bob").glob("*.json"))
    truth = sorted(p.stem for p in (SAMPLE / "truth").glob("*.json"))
    assert 20 <= len(images) <= 30 and truth == images
    assert set(bob) <= set(alice) <= set(images)
    assert 6 <= len(bob) <= 10
    assert 3 <= len(set(images) - set(alice)) <= 5, "a few images are left unlabelled"
    sizes = {(read_truth(SAMPLE / "truth" / f"{n}.json").camera.width) for n in images}
    assert sizes == {640, 1920}
    total = sum(p.stat().st_size for p in SAMPLE.rglob("*") if p.is_file())
    assert total <= 10 * 1024 * 1024
    assert "dfpe synth-sample sample_data" in (SAMPLE / "README.md").read_text()


def test_alice_is_the_truth_and_bob_disagrees_where_planned() -> None:
    kinds: dict[str, int] = {}
    for path in sorted((SAMPLE / "labels" / "alice").glob("*.json")):
        alice = read_labelme(path, roots=[SAMPLE]).annotation
        truth = read_truth(SAMPLE / "truth" / path.name)
        assert len(alice.fruits) == len(truth.labelled)
        for t in truth.labelled:
            assert _match(t.box, alice.fruits, 0.006) is not None
        bob_path = SAMPLE / "labels" / "bob" / path.name
        if not bob_path.exists():
            continue
        bob = read_labelme(bob_path, roots=[SAMPLE]).annotation
        if len(bob.fruits) < len(alice.fruits):
            kinds["missed"] = kinds.get("missed", 0) + 1
        for a in alice.fruits:
            b = _match(a.box.as_tuple(), bob.fruits, 4.0)
            if b is None:
                continue
            if a.orientation != b.orientation:
                kinds["orientation"] = kinds.get("orientation", 0) + 1
            for name in ("stem", "navel"):
                ka, kb = getattr(a, name), getattr(b, name)
                if ka.visible != kb.visible:
                    kinds["visibility"] = kinds.get("visibility", 0) + 1
                    assert not ka.visible, "bob's flips concern alice's occluded points"
                d = ((ka.x - kb.x) ** 2 + (ka.y - kb.y) ** 2) ** 0.5
                if d > 5:
                    kinds["moved"] = kinds.get("moved", 0) + 1
                    assert not ka.visible, "moved points are occluded ones"
                else:
                    assert d < 4, "otherwise bob only adds a second person's noise"
    assert kinds.get("missed") == 1 and kinds.get("orientation") == 1
    assert kinds.get("visibility", 0) >= 2 and kinds.get("moved", 0) >= 2


def test_the_documented_command_makes_sample_data(tmp_path: Path) -> None:
    out = tmp_path / "sample_data"
    make_sample_project(out, seed=7, progress=False)
    committed = sorted(p.relative_to(SAMPLE) for p in SAMPLE.rglob("*.json"))
    made = sorted(p.relative_to(out) for p in out.rglob("*.json"))
    assert made == committed
    for rel in made:
        assert (out / rel).read_bytes() == (SAMPLE / rel).read_bytes(), f"{rel} differs from a fresh run"
    assert (out / "README.md").read_text() == (SAMPLE / "README.md").read_text()


@pytest.mark.parametrize("seed", [7])
def test_remaking_replaces_the_folder_whole(tmp_path: Path, seed: int) -> None:
    out = tmp_path / "proj"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    make_sample_project(out, seed=seed, progress=False)
    assert not (out / "stale.txt").exists()
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())
