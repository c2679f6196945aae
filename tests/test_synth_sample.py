"""sample_data/: loads without a single warning, matches its ground truth, and is what the
documented command makes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dfpe.formats.labelme import read_labelme
from dfpe.synth import read_truth
from dfpe.synth.fruit_v2 import MATURE, STAGES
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


def test_sample_data_is_rendered_with_v2_and_labels_the_mature_fruit(tmp_path: Path) -> None:
    """v2 truth: every fruit's stage and body box; alice labels exactly the mature ones that
    are not too occluded, and the unripe ones are in the images unlabelled."""
    stages: dict[str, int] = {}
    for path in sorted((SAMPLE / "truth").glob("*.json")):
        truth = read_truth(path)
        assert truth.renderer == "v2" and truth.label_stages == list(MATURE)
        for f in truth.fruits:
            assert f.ripeness in STAGES and f.body_box is not None and f.label_box is not None
            bx, lb = f.body_box, f.label_box  # the labeller's box (bracts included) holds the body's
            assert lb[0] <= bx[0] + 1e-6 and lb[1] <= bx[1] + 1e-6 and lb[2] >= bx[2] - 1e-6 and lb[3] >= bx[3] - 1e-6
            labelled = f.label_index is not None
            assert labelled == (f.ripeness in MATURE and not f.ignored), (path.name, f.index)
            stages[f.ripeness] = stages.get(f.ripeness, 0) + 1
    assert set(stages) >= {"unripe", "ripe"}, stages  # look-alikes to leave alone are in the sample


def test_the_documented_command_makes_sample_data(tmp_path: Path) -> None:
    out = tmp_path / "sample_data"
    make_sample_project(out, seed=7, progress=False)
    committed = sorted(p.relative_to(SAMPLE) for p in SAMPLE.rglob("*.json"))
    made = sorted(p.relative_to(out) for p in out.rglob("*.json"))
    assert made == committed
    for rel in made:
        assert (out / rel).read_bytes() == (SAMPLE / rel).read_bytes(), f"{rel} differs from a fresh run"
    assert (out / "README.md").read_text() == (SAMPLE / "README.md").read_text()


#: sha256 of the labels, truth and README of the sample_data/ that renderer v1 made with
#: seed 7 (shipped until sample_data moved to v2): ``--renderer v1 --seed 7`` must still
#: remake them byte for byte. (The JPEGs were identical too when v2 replaced them; their
#: bytes also depend on the JPEG encoder's build, so they are not pinned here.)
V1_SAMPLE_SHA256 = Path(__file__).with_name("fixtures") / "sample_v1_seed7.sha256"


def test_renderer_v1_remakes_the_earlier_sample_byte_for_byte(tmp_path: Path) -> None:
    import hashlib

    out = tmp_path / "v1"
    make_sample_project(out, seed=7, progress=False, renderer="v1")
    want = dict(line.split("  ./")[::-1] for line in V1_SAMPLE_SHA256.read_text().splitlines())
    got = {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
           for p in sorted(out.rglob("*")) if p.is_file() and p.suffix != ".jpg"}
    assert got == want
    assert len(list((out / "images").glob("*.jpg"))) == 24


def test_an_unknown_renderer_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="renderer = 'v3'"):
        make_sample_project(tmp_path / "x", renderer="v3", progress=False)
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("seed", [7])
def test_remaking_replaces_the_folder_whole(tmp_path: Path, seed: int) -> None:
    out = tmp_path / "proj"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    make_sample_project(out, seed=seed, progress=False)
    assert not (out / "stale.txt").exists()
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())
