"""The model loop without a browser: models registered in a project, one model reference
for every command, fine-tuning on a project's labels (both stages, held out by hash), and the
app's background training job as a real process."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dfpe.errors import FormatError
from dfpe.model.io import DEFAULT_WEIGHTS, V1_WEIGHTS
from dfpe.model.registry import kind_of_file, load, resolve_ref
from dfpe.store import ModelNameError, Project

from .app_harness import make_project, wait_for


@pytest.fixture()
def project(tmp_path):
    p = Project.open(make_project(tmp_path / "proj"))
    yield p
    p.close()


def dfpe(*args: str, cwd: Path | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dfpe.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=timeout)


def test_register_list_and_remove_keep_a_copy_and_refuse_bad_names(project, tmp_path):
    row = project.register_model("v1", DEFAULT_WEIGHTS, "dfpe", info={"note": "x"}, actor="alice")
    assert row.abs_path == project.root / "models" / "v1.pt" and row.abs_path.read_bytes() == DEFAULT_WEIGHTS.read_bytes()
    assert [m.name for m in project.models()] == ["v1"] and project.model("v1").info == {"note": "x"}
    for bad in ("default", "default-v1", "orchard", "none", "../x", "", "a b"):  # the shipped names too
        with pytest.raises(ModelNameError):
            project.register_model(bad, DEFAULT_WEIGHTS, "dfpe")
    with pytest.raises(ModelNameError, match="already registered"):
        project.register_model("v1", DEFAULT_WEIGHTS, "dfpe")
    with pytest.raises(ModelNameError, match="no such model file"):
        project.register_model("v2", tmp_path / "missing.pt", "dfpe")
    project.remove_model("v1")
    assert project.models() == [] and row.abs_path.exists()  # proposals may still name it
    actions = [e["action"] for e in project.audit_log()]
    assert "register_model" in actions and "remove_model" in actions


def test_references_resolve_default_names_and_files_and_refuse_the_rest(project, tmp_path):
    assert resolve_ref("default").kind == "dfpe" and resolve_ref("default").path == DEFAULT_WEIGHTS
    assert resolve_ref("orchard").path == DEFAULT_WEIGHTS  # the v2 weights' earlier name keeps working
    assert resolve_ref("default-v1").path == V1_WEIGHTS and V1_WEIGHTS.read_bytes() != DEFAULT_WEIGHTS.read_bytes()
    from app.model_runner import ModelRunner

    assert ModelRunner("default").choices() == ["default", "default-v1"]  # the app's picker: no alias twice
    project.register_model("mine", DEFAULT_WEIGHTS, "dfpe")
    ref = resolve_ref("mine", project)
    assert ref.name == "mine" and ref.path == project.root / "models" / "mine.pt"
    with pytest.raises(FormatError, match="nor a model registered"):
        resolve_ref("mine2", project)
    assert resolve_ref(str(DEFAULT_WEIGHTS)).name == "default"  # the file's stem
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a model at all")
    with pytest.raises(FormatError, match="junk.pt: neither a DFPE checkpoint nor an Ultralytics"):
        kind_of_file(junk)
    text = tmp_path / "notes.txt"
    text.write_text("hi")
    with pytest.raises(FormatError, match="not a model file"):
        kind_of_file(text)


def test_the_runner_turns_the_fruit_verifier_off_and_on_for_everybody(project, tmp_path):
    """Blurred photos want the verifier off (README): the runner reopens the model without it,
    and a model file that has gone bad since leaves the one in use."""
    from app.model_runner import ModelRunner, ModelUnavailable

    runner = ModelRunner("default", project=project)
    assert "fruit verifier" in runner.ensure_loaded()
    assert runner._loaded.detector.verifier is not None
    desc = runner.set_verify(False)
    assert "fruit verifier" not in desc and runner.verify is False and runner._loaded.detector.verifier is None
    assert runner.set_verify(True).endswith("fruit verifier)") and runner._loaded.detector.verifier is not None
    assert "fruit verifier" not in ModelRunner("default-v1").ensure_loaded()  # shipped without one
    assert ModelRunner("default", verify=False).ensure_loaded().count("verifier") == 0  # dfpe annotate --no-verify
    gone = tmp_path / "gone.pt"
    gone.write_bytes(DEFAULT_WEIGHTS.read_bytes())
    runner = ModelRunner(str(gone))
    runner.ensure_loaded()
    gone.write_bytes(b"broken since")
    with pytest.raises(ModelUnavailable, match="gone.pt"):
        runner.set_verify(False)
    assert runner.verify is True and runner._loaded.detector.verifier is not None


def test_loaded_model_proposals_are_clipped_and_named(project):
    from dfpe.imageio import read_image

    loaded = load("default", project, device="cpu", score_threshold=0.3)
    row = project.page("all", None, 0, 1)[0]
    rgb = read_image(row.abs_path)
    fruits = loaded.predict_fruits(rgb)
    assert fruits, "the shipped weights find the sample's fruits"
    h, w = rgb.shape[:2]
    assert all(0 <= f.box.x1 < f.box.x2 <= w and 0 <= f.box.y1 < f.box.y2 <= h for f in fruits)
    assert {f.annotator for f in fruits} == {"default"} and all(f.provenance.value == "model" for f in fruits)


def test_cli_models_add_list_remove_and_predict_by_registered_name(project, tmp_path):
    root = str(project.root)
    r = dfpe("models", root, "--add", str(DEFAULT_WEIGHTS), "--name", "shipped-copy")
    assert r.returncode == 0, r.stderr
    r = dfpe("models", root)
    assert r.returncode == 0 and "shipped-copy" in r.stdout and "added" in r.stdout
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x00" * 64)
    r = dfpe("models", root, "--add", str(junk))
    assert r.returncode == 1 and "junk.onnx" in r.stderr
    assert [m["name"] for m in json.loads(dfpe("models", root, "--json").stdout)] == ["shipped-copy"]
    row = project.page("all", None, 0, 1)[0]
    r = dfpe("predict", "shipped-copy", row.abs_path.as_posix(), "--into", root)
    assert r.returncode == 0, r.stderr
    props = project.proposals(row.id)
    assert [p.model_name for p in props] == ["shipped-copy"]
    assert all(f.annotator == "shipped-copy" for f in props[0].fruits)
    r = dfpe("predict", "nonesuch", "--into", root)
    assert r.returncode == 1 and "nonesuch" in r.stderr and "dfpe models" in r.stderr
    r = dfpe("models", root, "--remove", "shipped-copy")
    assert r.returncode == 0 and project.models() == []


def test_train_project_registers_both_stages_with_held_out_figures(project, tmp_path):
    """``dfpe train PROJECT --register``: a real, short fine-tune of the shipped weights."""
    from dfpe.model.finetune import FinetuneConfig, project_samples
    from dfpe.model.io import load_refiner

    root = str(project.root)
    r = dfpe("train", root, "--init", "default", "--register", "ft", "--time-limit", "0.6", "--threads", "1")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "held-out" in r.stderr and "registered 'ft'" in r.stderr
    m = project.model("ft")
    assert m is not None and m.source == "trained" and m.kind == "dfpe" and m.abs_path.is_file()
    assert load_refiner(m.abs_path) is not None, "one file holds the detector and the refiner"
    info = m.info
    for key in ("box_recall", "kp_mAP50_tight", "roll_median_deg", "yaw_p95_deg"):
        assert key in info["before"] and key in info["after"]
    assert info["train_images"] + info["heldout_images"] == len(list(project.export_items()))
    # The held-out images are decided by hash alone and none of them was trained on.
    data = project_samples(project, FinetuneConfig())
    held = {str(s.image) for s in data.heldout}
    assert held and not held & {str(s.image) for s in data.train}
    shas = {it.sha256 for it in project.export_items() if str(it.abs_path) in held}
    assert shas == set(info["heldout_sha256"])
    assert Path(info["plot"]).is_file()
    # A taken name is refused before any training.
    t0 = time.monotonic()
    r = dfpe("train", root, "--register", "ft", "--time-limit", "5")
    assert r.returncode == 1 and "already registered" in r.stderr and time.monotonic() - t0 < 60


def test_train_project_needs_labels_and_a_project(tmp_path):
    from .app_harness import write_jpeg

    write_jpeg(tmp_path / "bare" / "images" / "a.jpg", 320, 240, 0)
    r = dfpe("train", str(tmp_path / "bare"), "--register", "x", "--time-limit", "1")
    assert r.returncode == 1 and "labelled images" in r.stderr
    r = dfpe("train", str(tmp_path / "bare"), str(tmp_path / "bare"), "--register", "x")
    assert r.returncode == 1 and "exactly one project" in r.stderr


def test_training_job_runs_as_a_process_and_cancels_cleanly(project):
    from app.training import TrainingJob

    told = []
    job = TrainingJob(project.root, on_change=lambda: told.append(job.state.status), min_interval_s=0.0)
    job.start("bg", "default", 0.5, actor="alice")
    with pytest.raises(RuntimeError, match="already running"):
        job.start("bg2", "default", 0.5)
    wait_for(lambda: job.state.status != "running", timeout=300, what="the training process to finish")
    assert job.state.status == "finished", job.state.error
    assert job.state.summary["registered"] == "bg" and project.model("bg") is not None
    assert any(e == "running" for e in told) and told[-1] == "finished"
    # A cancelled job registers nothing and leaves no run folder.
    job.start("cancelled", "default", 5.0)
    wait_for(lambda: job.state.last.get("stage") in ("detector", "refiner"), timeout=120, what="training under way")
    assert job.cancel()
    wait_for(lambda: job.state.status == "cancelled" and not (project.root / "runs" / "cancelled").exists()
             and job._proc.poll() is not None, timeout=60, what="the cancelled process to go")
    assert project.model("cancelled") is None


def _dets(scores, p_back, kp_conf):
    from dfpe.model.decode import Detections

    n = len(scores)
    boxes = np.array([[10.0 + 50 * i, 10.0, 50.0 + 50 * i, 60.0] for i in range(n)]).reshape(-1, 4)
    kps = np.stack([boxes[:, [0, 1]] + 5, boxes[:, [2, 3]] - 5], axis=1)
    return Detections(boxes, np.array(scores, float), np.array(p_back) >= 0.5, np.array(p_back, float), kps,
                      np.ones((n, 2)), np.array(kp_conf, float).reshape(n, 2), np.zeros((n, 2)))


def test_image_doubt_ranks_undecided_fruits_above_sure_ones():
    from dfpe.model.uncertainty import image_doubt

    sure = image_doubt(_dets([0.97, 0.95], [0.02, 0.98], [[0.95, 0.9], [0.9, 0.92]]))[0]
    half = image_doubt(_dets([0.97, 0.5], [0.02, 0.98], [[0.95, 0.9], [0.9, 0.92]]))
    flip = image_doubt(_dets([0.97], [0.55], [[0.95, 0.9]]))
    kp = image_doubt(_dets([0.97], [0.02], [[0.2, 0.9]]))
    empty = image_doubt(_dets([0.08], [0.1], [[0.5, 0.5]]))
    assert sure < 0.2
    assert half[0] > 0.9 and half[1]["reason"] == "box"
    assert flip[0] > 0.8 and flip[1]["reason"] == "orientation"
    assert kp[0] > 0.7 and kp[1]["reason"] == "keypoint"
    assert empty[0] > 0.9 and empty[1]["reason"] == "no_confident_fruit"


def test_label_qc_finds_a_flipped_orientation_and_a_missing_fruit(project):
    """Real shipped weights on the sample's images: labels the model agrees with score ~0;
    a flipped front/back and a deleted fruit make those images the first to check."""
    from dfpe.model.uncertainty import score_project
    from dfpe.schema import Orientation

    # The detector and refiner's readings: the picks below (the image the model agrees with,
    # the fruit to flip) were made on them; the verifier moves scores across QC's thresholds.
    loaded = load("default", project, device="cpu", score_threshold=0.01, verify=False)
    items = {it.image_id: it for it in project.export_items()}
    rows = [project.image(i) for i in sorted(items)[:6]]
    score_project(project, "default", loaded.detector.predict, images=rows)
    calm = [r.image_id for r in project.image_scores("qc", "default", limit=50) if r.score < 0.05]
    multi = [i for i in calm if len(items[i].fruits) >= 2]
    assert len(calm) >= 2 and multi, "the model agrees with most of alice's labels"
    flip_id, drop_id = multi[0], next(i for i in calm if i != multi[0])
    fr = items[flip_id].fruits
    target = max(range(len(fr)), key=lambda j: (fr[j].box.x2 - fr[j].box.x1) * (fr[j].box.y2 - fr[j].box.y1))
    other = Orientation.back if fr[target].orientation is Orientation.front else Orientation.front
    fr[target] = fr[target].model_copy(update={"orientation": other})
    head = project.head(flip_id, items[flip_id].annotator)
    project.save(flip_id, items[flip_id].annotator, fr, base_revision_id=head.id)
    dr = items[drop_id].fruits
    head = project.head(drop_id, items[drop_id].annotator)
    project.save(drop_id, items[drop_id].annotator, dr[1:], base_revision_id=head.id)
    score_project(project, "default", loaded.detector.predict, images=[project.image(flip_id), project.image(drop_id)])
    top = project.image_scores("qc", "default", limit=2)
    assert {t.image_id for t in top} == {flip_id, drop_id}
    kinds = {t.image_id: {d["kind"] for d in t.detail["disagreements"]} for t in top}
    assert "front_back" in kinds[flip_id] and "missed_fruit" in kinds[drop_id]
    flipped = [d for d in next(t for t in top if t.image_id == flip_id).detail["disagreements"] if d["kind"] == "front_back"]
    assert flipped[0]["fruit"] == target
    # The unlabelled images are ranked by doubt, apart from the labelled ones.
    unl = project.page("unlabelled", None, 0, 2)
    score_project(project, "default", loaded.detector.predict, images=unl)
    ranked = project.image_scores("uncertainty", "default", state="unlabelled")
    assert {r.image_id for r in ranked} == {r.id for r in unl}
    assert all(0.0 <= r.score <= 1.0 and r.detail["reason"] for r in ranked)


YOLO_ONNX = Path(__file__).parent / "fixtures" / "yolo" / "dfpe_pose.onnx"
YOLO_PT = Path(__file__).parent / "fixtures" / "yolo" / "dfpe_pose.pt"


def test_a_yolo_model_goes_wherever_a_model_is_asked_for(project, tmp_path):
    """The real Ultralytics-trained fixture: registered by --add, then used by name."""
    root = str(project.root)
    assert kind_of_file(YOLO_ONNX) == "yolo-onnx" and kind_of_file(YOLO_PT) == "yolo-pt"
    r = dfpe("models", root, "--add", str(YOLO_ONNX), "--name", "yolo-v1")
    assert r.returncode == 0, r.stderr
    assert project.model("yolo-v1").kind == "yolo-onnx"
    loaded = load("yolo-v1", project, score_threshold=0.05)
    assert loaded.describe().startswith("yolo-v1 (YOLO-pose ONNX")
    rows = project.page("all", None, 0, 2)
    r = dfpe("predict", "yolo-v1", *[x.abs_path.as_posix() for x in rows], "--into", root, "--conf", "0.05")
    assert r.returncode == 0, r.stderr
    assert all([p.model_name for p in project.proposals(x.id)] == ["yolo-v1"] for x in rows)
    r = dfpe("eval", "yolo-v1", root, "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["images"] == len(list(project.export_items()))
    # Without ultralytics a YOLO .pt is named as such, with the extra to install.
    r = dfpe("models", root, "--add", str(YOLO_PT))
    assert r.returncode == 1 and "dfpe_pose.pt" in r.stderr and "ultralytics" in r.stderr
    # Fine-tuning is for DFPE weights; a YOLO model is trained with Ultralytics.
    r = dfpe("train", root, "--init", "yolo-v1", "--register", "nope", "--time-limit", "1")
    assert r.returncode == 1 and "yolo pose train" in r.stderr


def test_predict_reports_an_unreadable_image_and_goes_on_to_the_next(project, tmp_path):
    """A corrupt image in the middle of the list: named, counted, and the images after it are
    still predicted (a stream that raised would have stopped there)."""
    rows = project.page("all", None, 0, 2)
    bad = tmp_path / "imgs" / "b_corrupt.jpg"
    bad.parent.mkdir()
    bad.write_bytes(b"\xff\xd8 not a jpeg")
    import shutil

    a, c = tmp_path / "imgs" / "a.jpg", tmp_path / "imgs" / "c.jpg"
    shutil.copy(rows[0].abs_path, a)
    shutil.copy(rows[1].abs_path, c)
    r = dfpe("predict", "default", str(tmp_path / "imgs"), "--out", str(tmp_path / "pred"), "--batch", "1")
    assert r.returncode == 1 and "b_corrupt.jpg" in r.stderr
    assert sorted(p.name for p in (tmp_path / "pred").glob("*.json")) == ["a.json", "c.json"]
