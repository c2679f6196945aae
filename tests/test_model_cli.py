"""The model commands end to end: predict to LabelMe and into a project, eval --json, model-info."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from dfpe.cli import app
from dfpe.model.io import save_checkpoint
from dfpe.model.network import FruitNet, NetConfig

TINY = NetConfig(widths=(8, 16, 24, 32, 48), blocks=(1, 1, 1), neck=24, neck4=16)
runner = CliRunner()


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    """An untrained net that fires everywhere (decoding's worst case) and three renders."""
    synth = pytest.importorskip("dfpe.synth")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # two threads on a busy 2-core machine wait on each other
    root = tmp_path_factory.mktemp("modelcli")
    torch.manual_seed(0)
    net = FruitNet(TINY)
    with torch.no_grad():
        net.out_det.bias[0] = 1.0
    save_checkpoint(root / "m.pt", net.eval(), {"trained_on": ["nothing"]})
    synth.write_dataset(root / "synth", 3, seed=11, size=(256, 256), progress=False)
    yield root / "m.pt", root / "synth"
    torch.set_num_threads(threads)


def test_predict_writes_labelme_that_reads_back(setup: tuple[Path, Path], tmp_path: Path) -> None:
    from dfpe.formats.labelme import read_labelme

    model, synth = setup
    res = runner.invoke(app, ["predict", str(model), str(synth / "images"), "--out", str(tmp_path / "pred"), "--conf", "0.2"])
    assert res.exit_code == 0, res.output
    files = sorted((tmp_path / "pred").glob("*.json"))
    assert len(files) == 3
    total = 0
    for f in files:
        r = read_labelme(f, roots=[tmp_path, synth], check_image=True)
        assert r.image_exists
        total += len(r.annotation.fruits)
    assert total > 0


def test_predict_into_project_stores_proposals(setup: tuple[Path, Path], tmp_path: Path) -> None:
    from dfpe.store import Project

    model, synth = setup
    proj = tmp_path / "proj"
    shutil.copytree(synth / "images", proj / "images")
    Project.init(proj, [proj / "images"], progress=False)
    res = runner.invoke(app, ["predict", str(model), "--into", str(proj), "--conf", "0.2", "--name", "tiny"])
    assert res.exit_code == 0, res.output
    p = Project.open(proj)
    rows = p.page("all", limit=10)
    assert len(rows) == 3
    props = [p.proposals(r.id, "tiny") for r in rows]
    assert all(len(x) == 1 for x in props)
    fruits = [f for x in props for f in x[0].fruits]
    assert fruits and all(f.provenance.value == "model" and f.confidence is not None for f in fruits)


def test_predict_refuses_without_a_destination(setup: tuple[Path, Path]) -> None:
    model, synth = setup
    res = runner.invoke(app, ["predict", str(model), str(synth / "images")])
    assert res.exit_code == 1 and "--out" in res.output


def test_eval_json_reports_every_figure(setup: tuple[Path, Path]) -> None:
    model, synth = setup
    res = runner.invoke(app, ["eval", str(model), str(synth), "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    for key in ("box", "pose_tight", "pose_yolo_sigma"):
        assert {"P", "R", "mAP50", "mAP50-95"} <= set(r[key])
    assert r["oks"]["sigma_tight"] == 0.025 and r["oks"]["sigma_yolo_default"] == 0.25
    assert r["angles"]["reference"] == "rendered ground truth"
    assert {"mean", "median", "p95", "max"} <= set(r["angles"]["yaw_deg"])
    from dfpe.model.precision import resolve_precision as resolve

    assert r["precision"] == resolve("auto", "cpu")  # the default, resolved, is stated
    res = runner.invoke(app, ["eval", str(model), str(synth), "--json", "--precision", "fp32"])
    assert res.exit_code == 0 and json.loads(res.stdout)["precision"] == "fp32"


def test_eval_names_a_bad_model_file(setup: tuple[Path, Path], tmp_path: Path) -> None:
    _, synth = setup
    bad = tmp_path / "broken.pt"
    bad.write_text("nope")
    res = runner.invoke(app, ["eval", str(bad), str(synth)])
    assert res.exit_code == 1 and "broken.pt" in res.output


def test_model_info_prints_the_budget(setup: tuple[Path, Path]) -> None:
    model, _ = setup
    res = runner.invoke(app, ["model-info", str(model), "--json", "--runs", "2", "--size", "256"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    assert info["params"] > 0 and info["gflops"] == pytest.approx(2 * info["gmacs"])
    assert info["latency_ms"]["median"] > 0


def test_train_on_a_project_then_resume(setup: tuple[Path, Path], tmp_path: Path) -> None:
    """``dfpe train PROJECT``: the project's latest annotations train; --resume continues."""
    from dfpe.model.io import load_model
    from dfpe.model.predict import Predictor
    from dfpe.model.sources import load_samples
    from dfpe.store import Project

    _, synth = setup
    proj = tmp_path / "proj"
    shutil.copytree(synth / "images", proj / "images")
    shutil.copytree(synth / "labels", proj / "labels")
    p = Project.init(proj, [proj / "images"], progress=False)
    p.import_labelme(proj / "labels", annotator="alice", progress=False)
    items = load_samples(proj)
    assert len(items) == 3 and sum(len(s) for s, _ in items) > 0
    out = tmp_path / "run"
    common = ["--out", str(out), "--size", "128", "--batch", "2", "--workers", "0", "--threads", "1", "--val-images", "2", "--fruit-px", "30", "90"]
    res = runner.invoke(app, ["train", str(proj), "--epochs", "1", *common])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["train", str(proj), "--epochs", "2", "--resume", *common])
    assert res.exit_code == 0, res.output
    hist = json.loads((out / "history.json").read_text())["history"]
    assert [h["epoch"] for h in hist] == [1, 2]
    model, meta = load_model(out / "last.pt")
    assert meta["trained_on"] == [str(proj)]
    assert meta["fruit_px"] == [30.0, 90.0]  # fruit-centred views: the weights predict over a pyramid
    assert Predictor(out / "last.pt").fruit_px == (30.0, 90.0)
    assert (out / "history.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Fine-tuning those weights keeps their fruit-centred views without being told.
    tuned = tmp_path / "tuned"
    plain = [a for a in common if a not in ("--fruit-px", "30", "90")]
    plain[plain.index(str(out))] = str(tuned)
    res = runner.invoke(app, ["train", str(proj), "--epochs", "1", "--init", str(out / "last.pt"), *plain])
    assert res.exit_code == 0, res.output
    assert load_model(tuned / "last.pt")[1]["fruit_px"] == [30.0, 90.0]


def test_yolo_dataset_reads_with_its_split_and_the_same_fruits(setup: tuple[Path, Path], tmp_path: Path) -> None:
    """Our YOLO export (pseudo four-keypoint) read back for training: same boxes, keypoints,
    orientation and visibility as the LabelMe source; the dataset's own val split is kept."""
    import numpy as np

    from dfpe.formats.yolo import export_yolo_dataset
    from dfpe.model.sources import load_samples

    _, synth = setup
    src = load_samples(synth, progress=False)
    from dfpe.formats.labelme import read_labelme

    items = []
    for jp in sorted((synth / "labels").glob("*.json")):
        r = read_labelme(jp, roots=[synth])
        items.append((r.annotation, r.image_path))
    summary = export_yolo_dataset(items, tmp_path / "yolo", val_fraction=0.5, images="copy", progress=False)
    got = load_samples(tmp_path / "yolo" / "data.yaml")
    assert len(got) == 3
    assert sum(sp == "val" for _, sp in got) == summary.val
    by_name = {Path(s.image).name: s for s, _ in src}
    for s, _ in got:
        ref = by_name[Path(s.image).name]
        order = np.lexsort(ref.boxes.T[::-1])
        order2 = np.lexsort(s.boxes.T[::-1])
        assert np.allclose(s.boxes[order2], ref.boxes[order], atol=0.05)
        assert np.allclose(s.kps[order2], ref.kps[order], atol=0.05)
        assert (s.back[order2] == ref.back[order]).all()
        assert (s.kp_state[order2] == ref.kp_state[order]).all()


def test_train_refiner_then_eval_with_and_without_it(setup: tuple[Path, Path], tmp_path: Path) -> None:
    """``dfpe train-refiner`` adds a second stage to a detector file; eval and model-info
    see it, ``--no-refine`` reads the detector alone, and ``--init`` fine-tunes it."""
    from dfpe.model.io import load_refiner

    model, synth = setup
    out = tmp_path / "ref"
    common = ["--detector", str(model), "--steps", "4", "--batch", "8", "--threads", "1", "--val-every", "0.001"]
    res = runner.invoke(app, ["train-refiner", str(synth), "--out", str(out), *common])
    assert res.exit_code == 0, res.output
    found = load_refiner(out / "model.pt")
    assert found is not None and found[1]["history"][-1]["step"] == 4
    assert found[1]["train_fruits"] > 0 and found[1]["trained_on"] == [str(synth)]
    assert (out / "history.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    reports = {}
    for flag in ("--refine", "--no-refine"):
        res = runner.invoke(app, ["eval", str(out / "model.pt"), str(synth), "--json", flag])
        assert res.exit_code == 0, res.output
        reports[flag] = json.loads(res.stdout)
    assert reports["--refine"]["refined"] is True and reports["--no-refine"]["refined"] is False
    assert reports["--refine"]["fruits"] == reports["--no-refine"]["fruits"] > 0
    from dfpe.imageio import read_image
    from dfpe.model.predict import Predictor

    # The refiner moves poles and boxes, never the detections themselves or their orientation
    # (the boxes-inside-boxes suppression after it may then drop a different few: off here).
    img = read_image(sorted((synth / "images").iterdir())[0])
    with_it, alone = (Predictor(out / "model.pt", refine=r, device="cpu", suppress=None).predict([img])[0]
                      for r in (True, False))
    assert len(with_it) == len(alone) > 0 and (with_it.back == alone.back).all()
    assert not (with_it.kps == alone.kps).all()
    res = runner.invoke(app, ["model-info", str(out / "model.pt"), "--json", "--runs", "1", "--size", "256"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["refiner"]["params"] > 0
    res = runner.invoke(app, ["train-refiner", str(synth), "--out", str(tmp_path / "tuned"), "--init", *common[:1], str(out / "model.pt"), *common[2:]])
    assert res.exit_code == 0, res.output
    assert load_refiner(tmp_path / "tuned" / "model.pt") is not None


def test_train_refiner_names_a_missing_detector(setup: tuple[Path, Path], tmp_path: Path) -> None:
    _, synth = setup
    res = runner.invoke(app, ["train-refiner", str(synth), "--detector", str(tmp_path / "nope.pt"), "--steps", "1", "--out", str(tmp_path / "o")])
    assert res.exit_code == 1 and "nope.pt" in res.output


def test_an_unknown_precision_is_refused_before_any_work(setup: tuple[Path, Path], tmp_path: Path) -> None:
    model, synth = setup
    for cmd in (["train-refiner", str(synth), "--detector", str(model)], ["train", str(synth)]):
        res = runner.invoke(app, [*cmd, "--precision", "fp16", "--out", str(tmp_path / "o")])
        assert res.exit_code == 1 and "--precision must be one of fp32, bf16, got 'fp16'" in res.output
    res = runner.invoke(app, ["predict", str(model), str(synth), "--precision", "fp16", "--out", str(tmp_path / "o")])
    assert res.exit_code == 1 and "--precision must be one of auto, fp32, bf16, got 'fp16'" in res.output
    assert not (tmp_path / "o").exists()


def test_train_verifier_then_eval_with_and_without_it(setup: tuple[Path, Path], tmp_path: Path) -> None:
    """``dfpe train-verifier`` mines the weights' detections, adds a third stage to the file
    (the refiner kept), and eval, predict and model-info see it; ``--no-verify`` leaves it out."""
    from dfpe.model.io import load_refiner, load_verifier

    model, synth = setup
    refined = tmp_path / "ref"
    res = runner.invoke(app, ["train-refiner", str(synth), "--out", str(refined), "--detector", str(model), "--steps", "2",
                              "--batch", "8", "--threads", "1"])
    assert res.exit_code == 0, res.output
    out = tmp_path / "ver"
    kept = tmp_path / "mined"
    args = ["train-verifier", str(synth), "--weights", str(refined / "model.pt"), "--out", str(out),
            "--steps", "3", "--batch", "8", "--threads", "1", "--images", "3", "--keep-mined", str(kept)]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert (kept / "train.pt").is_file() and "reusing" not in res.output
    res = runner.invoke(app, [*args, "--camera", "0.5", "0.5", "0.5"])  # the same crops, trained with camera faults
    assert res.exit_code == 0, res.output
    assert "reusing the crops mined before" in res.output
    assert tuple(load_verifier(out / "model.pt")[1]["train_config"]["camera"]) == (0.5, 0.5, 0.5)
    res = runner.invoke(app, [*args, "--mine-camera", "1.0"])  # faulty images are other crops: mined again
    assert res.exit_code == 0, res.output
    assert "reusing" not in res.output
    found = load_verifier(out / "model.pt")
    assert found is not None and found[1]["history"][-1]["step"] == 3
    pos, neg = found[1]["train_crops"]
    assert pos > 0 and pos + neg > 0 and found[1]["trained_on"] == [str(synth)]
    assert load_refiner(out / "model.pt") is not None
    reports = {}
    for flag in ("--verify", "--no-verify"):
        res = runner.invoke(app, ["eval", str(out / "model.pt"), str(synth), "--json", flag])
        assert res.exit_code == 0, res.output
        reports[flag] = json.loads(res.stdout)
    assert reports["--verify"]["verified"] is True and reports["--no-verify"]["verified"] is False
    res = runner.invoke(app, ["model-info", str(out / "model.pt"), "--json", "--runs", "1", "--size", "256"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["verifier"]["params"] > 0


def test_train_verifier_names_missing_weights(setup: tuple[Path, Path], tmp_path: Path) -> None:
    _, synth = setup
    res = runner.invoke(app, ["train-verifier", str(synth), "--weights", str(tmp_path / "nope.pt"), "--steps", "1", "--out", str(tmp_path / "o")])
    assert res.exit_code == 1 and "nope.pt" in res.output
    assert not (tmp_path / "o").exists()
