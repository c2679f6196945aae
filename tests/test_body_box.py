"""The body box: renderer v2's truth carries it into training, the refiner's body head reads
it, and the pose of a prediction is computed on it (the labeller's box, bracts included,
reads as foreshortening: README "validate-pose")."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dfpe.model.data import Sample
from dfpe.model.decode import Detections
from dfpe.model.evaluate import evaluate_detections
from dfpe.model.io import load_refiner, save_checkpoint
from dfpe.model.network import FruitNet, NetConfig
from dfpe.model.refine import RefineSettings, refine
from dfpe.model.refine_train import RefinerTrainConfig, build_bank, make_batch, refiner_loss, save_with_refiner, train_refiner
from dfpe.model.refiner import PoleRefiner, RefinerConfig
from dfpe.model.sources import load_samples

sys.path.insert(0, str(Path(__file__).parent))
from model_standin import one_torch_thread  # noqa: E402, F401 (the fixture applies to this module)

TINY = RefinerConfig(widths=(8, 16, 24, 32), blocks=(1, 1), head=16)
TINY_BODY = RefinerConfig(widths=(8, 16, 24, 32), blocks=(1, 1), head=16, body=True)


@pytest.fixture(scope="module")
def v2(tmp_path_factory: pytest.TempPathFactory) -> list[Sample]:
    from dfpe.synth import write_dataset

    folder = tmp_path_factory.mktemp("v2")
    write_dataset(folder, 10, seed=11, size=(320, 320), progress=False, renderer="v2", label_stages="all")
    return [s for s, _ in load_samples(folder, progress=False) if len(s)]


def _inside(inner: np.ndarray, outer: np.ndarray, tol: float = 1.0) -> np.ndarray:
    return (inner[:, :2] >= outer[:, :2] - tol).all(1) & (inner[:, 2:] <= outer[:, 2:] + tol).all(1)


def test_v2_samples_carry_a_body_box_inside_the_labellers_box(v2: list[Sample]) -> None:
    n = 0
    for s in v2:
        body = s.extra["body_boxes"]
        assert body.shape == s.boxes.shape
        # the label's box is clipped to the frame, the body box is not: compare away from the border
        whole = (s.boxes[:, :2] > 1).all(1) & (s.boxes[:, 2:] < 319).all(1)
        assert _inside(body[whole], s.boxes[whole]).all()
        n += int(whole.sum())
        area = lambda b: (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])  # noqa: E731
        assert (area(body[whole]) < area(s.boxes[whole])).all()  # the bracts stick out
    assert n >= 5


def _whole(s: Sample) -> Sample:
    """``s`` with only the fruits clear of the border (there the label's box is clipped)."""
    k = (s.boxes[:, :2] > 1).all(1) & (s.boxes[:, 2:] < 319).all(1)
    out = Sample(s.image, s.boxes[k], s.kps[k], s.kp_state[k], s.back[k])
    out.extra["body_boxes"] = s.extra["body_boxes"][k]
    return out


def test_the_bank_keeps_the_body_box_through_jitter_and_mirror(v2: list[Sample]) -> None:
    assert bool(build_bank(v2, progress=False).has_body.all())
    bank = build_bank([_whole(s) for s in v2], progress=False)
    gen = torch.Generator().manual_seed(0)
    for _ in range(4):
        b = make_batch(bank, torch.arange(len(bank)), gen)
        assert (b["body"][:, 2:] > b["body"][:, :2]).all()  # mirrored corners trade places
        assert _inside(b["body"].numpy(), b["box"].numpy(), tol=0.5).all()
    # A bank without body boxes (v1, projects) teaches no body loss.
    plain = [Sample(s.image, s.boxes, s.kps, s.kp_state, s.back) for s in v2[:3]]
    bank0 = build_bank(plain, progress=False)
    assert not bool(bank0.has_body.any())
    torch.manual_seed(0)
    out = PoleRefiner(TINY_BODY)(make_batch(bank0, torch.arange(len(bank0)), gen)["x"])
    _, parts = refiner_loss(out, make_batch(bank0, torch.arange(len(bank0)), gen))
    assert parts["body"] == 0.0


def test_training_on_v2_gives_a_body_head_that_survives_the_checkpoint(v2: list[Sample], tmp_path: Path) -> None:
    bank = build_bank(v2, progress=False)
    model, history = train_refiner(bank, bank, RefinerTrainConfig(batch=8, max_steps=3, time_limit_s=60), progress=False)
    assert model.config.body and "body_iou" in history[-1]
    det = tmp_path / "det.pt"
    save_checkpoint(det, FruitNet(NetConfig(widths=(8, 16, 24, 32, 48), blocks=(1, 1, 1), neck=24, neck4=16)), {})
    both = tmp_path / "both.pt"
    save_with_refiner(det, model, both, {})
    loaded = load_refiner(both)
    assert loaded is not None and loaded[0].config.body
    x = make_batch(bank, torch.arange(4), torch.Generator().manual_seed(1), augment=False)["x"]
    torch.testing.assert_close(loaded[0](x)["body"], model.eval()(x)["body"])


def _truth_detections(s: Sample, body: np.ndarray) -> Detections:
    n = len(s)
    return Detections(
        boxes=s.boxes.copy(), scores=np.full(n, 0.9), back=s.back.copy(), p_back=s.back.astype(float),
        kps=np.nan_to_num(s.kps), kp_visible=np.ones((n, 2)), kp_confidence=np.ones((n, 2)),
        kp_spread=np.full((n, 2), 0.01), body_boxes=body,
    )


def test_the_pose_of_a_prediction_is_computed_on_its_body_box(v2: list[Sample]) -> None:
    """Perfect boxes and keypoints: with the true body box the yaw is the truth's; with the
    labeller's box in its place (what a model without a body head gives) it is not."""
    with_body = evaluate_detections(v2, [_truth_detections(s, s.extra["body_boxes"]) for s in v2])
    label_box = evaluate_detections(v2, [_truth_detections(s, s.boxes.copy()) for s in v2])
    assert with_body["angles"]["yaw_deg"]["median"] < 1.0, with_body["angles"]["yaw_deg"]
    assert label_box["angles"]["yaw_deg"]["median"] > 3.0, label_box["angles"]["yaw_deg"]
    assert with_body["matched"]["mean_body_iou"] > 0.99


def test_refine_reads_the_body_box_only_with_a_body_head(v2: list[Sample]) -> None:
    from dfpe.imageio import read_image

    s = v2[0]
    img = read_image(s.image)
    det = _truth_detections(s, None)  # type: ignore[arg-type]  # defaults to the boxes
    np.testing.assert_array_equal(det.body_boxes, det.boxes)
    torch.manual_seed(3)
    plain = refine(PoleRefiner(TINY), img, det, RefineSettings(min_score=0.0))
    np.testing.assert_array_equal(plain.body_boxes, plain.boxes)
    torch.manual_seed(3)
    bodied = refine(PoleRefiner(TINY_BODY), img, det, RefineSettings(min_score=0.0))
    assert not np.allclose(bodied.body_boxes, bodied.boxes)
    assert (bodied.body_boxes[:, 2:] >= bodied.body_boxes[:, :2]).all()
    low = refine(PoleRefiner(TINY_BODY), img, det, RefineSettings(min_score=0.95))  # nothing refined
    np.testing.assert_array_equal(low.body_boxes, det.boxes)


@pytest.fixture(scope="module")
def v2_mature(tmp_path_factory: pytest.TempPathFactory) -> list[Sample]:
    """v2 renders labelled as the paper labels: mature fruit only (the unripe are background)."""
    from dfpe.synth import write_dataset

    folder = tmp_path_factory.mktemp("v2m")
    write_dataset(folder, 12, seed=12, size=(480, 480), progress=False, renderer="v2")
    return [s for s, _ in load_samples(folder, progress=False) if len(s)]


def test_the_shipped_default_weights_read_the_body_box(v2_mature: list[Sample]) -> None:
    """The default (trained on renderer v2; ``orchard``, its earlier name, still resolves)
    carries a body head, and on v2 renders finds the fruit with a pose box nearer the true
    body than its box."""
    v2 = v2_mature
    from dfpe.imageio import read_image
    from dfpe.model.predict import Predictor
    from dfpe.model.registry import resolve_ref

    ref = resolve_ref("default")
    assert ref.kind == "dfpe" and ref.path.name == "default.pt" and resolve_ref("orchard").path == ref.path
    found = load_refiner(ref.path)
    assert found is not None and found[0].config.body
    p = Predictor("default", score_threshold=0.3)
    dets = p.predict([read_image(s.image) for s in v2])
    rep = evaluate_detections(v2, dets)
    assert rep["matched"]["recall"] >= 0.8, rep["matched"]
    from dfpe.metrics import iou_matrix
    from dfpe.model.evaluate import match

    body_iou, box_iou = [], []
    for s, d in zip(v2, dets):
        gi, di = match(s.boxes, d.boxes)
        truth = s.extra["body_boxes"][gi]
        body_iou += list(np.diag(iou_matrix(truth, d.body_boxes[di])))
        box_iou += list(np.diag(iou_matrix(truth, d.boxes[di])))
    assert np.mean(body_iou) > np.mean(box_iou) + 0.03, (np.mean(body_iou), np.mean(box_iou))


def test_a_pole_called_hidden_is_placed_by_the_symmetry_of_the_body(v2: list[Sample]) -> None:
    """With the shipped refiner (body head): a fruit whose stem is visible and navel hidden
    gets the stem mirrored about its body box's centre; switched off, the refiner's own
    guess stays."""
    from dfpe.imageio import read_image

    model = load_refiner("default")[0]
    s = v2[0]
    det = _truth_detections(s, None)  # type: ignore[arg-type]
    det.kp_visible = np.tile([0.9, 0.1], (len(s), 1))
    img = read_image(s.image)
    on = refine(model, img, det, RefineSettings(min_score=0.0, mirror_hidden=True))
    off = refine(model, img, det, RefineSettings(min_score=0.0, mirror_hidden=False))
    np.testing.assert_allclose(on.kps[:, 0], off.kps[:, 0])  # the visible stem is the refiner's either way
    np.testing.assert_allclose(on.body_boxes, off.body_boxes)
    c = (on.body_boxes[:, :2] + on.body_boxes[:, 2:]) / 2
    want = 2 * c - on.kps[:, 0]
    kept = ((want >= on.boxes[:, :2]) & (want <= on.boxes[:, 2:])).all(1)  # (a point beyond its box is clipped to it)
    assert kept.any()
    np.testing.assert_allclose(on.kps[kept, 1], want[kept], atol=1e-6)
    assert np.abs(off.kps[kept, 1] - want[kept]).max() > 0.5
