"""The pole refiner: its crops put every label on its pixels (mirrors included), training
a few steps reduces the loss, one checkpoint file carries both stages and reloads to the
same predictions, and refined detections are valid fruits."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dfpe.model import crops
from dfpe.model.data import Sample
from dfpe.model.decode import Detections, to_fruits
from dfpe.model.io import load_refiner, save_checkpoint
from dfpe.model.network import FruitNet, NetConfig
from dfpe.model.refine import RefineSettings, refine
from dfpe.model.refine_train import (
    RefinerTrainConfig,
    build_bank,
    evaluate_bank,
    make_batch,
    refiner_loss,
    save_with_refiner,
    train_refiner,
)
from dfpe.model.refiner import PoleRefiner, RefinerConfig
from dfpe.schema import Annotation, ImageRecord

sys.path.insert(0, str(Path(__file__).parent))
from model_standin import one_torch_thread, write_standin  # noqa: E402, F401 (the fixture applies to this module)

TINY_NET = NetConfig(widths=(8, 16, 24, 32, 48), blocks=(1, 1, 1), neck=24, neck4=16)
TINY = RefinerConfig(widths=(8, 16, 24, 32), blocks=(1, 1), head=16)


@pytest.fixture(scope="module")
def standin(tmp_path_factory: pytest.TempPathFactory) -> list[Sample]:
    return write_standin(tmp_path_factory.mktemp("standin"), 10, seed=4, size=192)


def _dotted(tmp_path: Path) -> tuple[Sample, np.ndarray]:
    """An image with each fruit's stem painted red and navel blue, as discs of 4 % of the
    box (fruits of 20–240 px; the third runs off the image's right edge)."""
    import cv2

    img = np.full((400, 600, 3), 60, np.uint8)
    boxes = np.array([[30.0, 40.0, 50.0, 70.0], [100.0, 80.0, 340.0, 260.0], [560.0, 300.0, 640.0, 420.0]])
    kps = np.array([[[35.0, 45.0], [45.0, 65.0]], [[130.0, 100.0], [310.0, 240.0]], [[570.0, 320.0], [590.0, 390.0]]])
    for b, ((sx, sy), (nx, ny)) in zip(boxes, kps):
        r = max(1, int(0.04 * max(b[2] - b[0], b[3] - b[1])))
        cv2.circle(img, (int(sx), int(sy)), r, (255, 0, 0), -1)
        cv2.circle(img, (int(nx), int(ny)), r, (0, 0, 255), -1)

    path = tmp_path / "dots.png"
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    s = Sample(path, boxes, kps, np.full((3, 2), 2), np.array([False, True, False]))
    return s, img


def _colour_at(view: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The most saturated pixel of a 3×3 patch around view point ``p`` (H×W×3 in [0, 1])."""
    x, y = int(np.floor(p[0])), int(np.floor(p[1]))
    patch = view[max(y - 1, 0) : y + 2, max(x - 1, 0) : x + 2].reshape(-1, 3)
    return patch[np.argmax(patch.max(1) - patch.min(1))]


def test_views_and_labels_agree_whatever_the_jitter_and_mirror(tmp_path: Path) -> None:
    s, _ = _dotted(tmp_path)
    bank = build_bank([s], progress=False)
    assert len(bank) == 3 and bank.images.dtype == torch.uint8
    gen = torch.Generator().manual_seed(0)
    mirrored = 0
    for _ in range(8):
        b = make_batch(bank, torch.arange(3), gen)
        x = b["x"][:, :3].permute(0, 2, 3, 1).numpy()
        for i in range(3):
            stem, navel = _colour_at(x[i], b["kps"][i, 0].numpy()), _colour_at(x[i], b["kps"][i, 1].numpy())
            assert stem[0] > stem[2] + 0.1 and navel[2] > navel[0] + 0.1, (i, stem, navel)
        assert (b["box"][:, 0] < b["box"][:, 2]).all() and (b["box"][:, 1] < b["box"][:, 3]).all()
        # The prior planes sit at the simulated detection.
        for i in range(3):
            q = b["prior_kps"][i, 0]
            assert b["x"][i, 3, int(q[1].clamp(0, 63)), int(q[0].clamp(0, 63))] > 0.5
        mirrored += int(b["flip"].sum())
    assert 0 < mirrored < 24  # both plain and mirrored views were checked


def test_crop_round_trip_and_centre_window() -> None:
    rng = np.random.default_rng(0)
    boxes = np.array([[10.0, 20.0, 60.0, 90.0], [-30.0, 5.0, 400.0, 300.0]])
    origin = rng.uniform(-50, 50, (2, 2))
    scale = np.array([0.7, 0.2])
    centre, side = crops.centre_windows(boxes, origin, scale)
    p = rng.uniform(0, 300, (2, 2, 2))
    q = crops.to_view(p, centre, side)
    np.testing.assert_allclose(crops.from_view(q, centre, side), p, atol=1e-9)
    c = np.stack([(boxes[:, :2] + boxes[:, 2:]) / 2], axis=1)
    np.testing.assert_allclose(crops.to_view((c - origin[:, None]) * scale[:, None, None], centre, side), crops.SIZE / 2)


def test_training_a_few_steps_reduces_the_loss(standin: list[Sample]) -> None:
    bank = build_bank(standin, progress=False)
    torch.manual_seed(0)
    model = PoleRefiner(TINY)
    gen = torch.Generator().manual_seed(1)
    fixed = make_batch(bank, torch.arange(min(len(bank), 16)), gen, augment=False)
    with torch.no_grad():
        before = float(refiner_loss(model(fixed["x"]), fixed)[0])
    model, hist = train_refiner(bank, bank, RefinerTrainConfig(batch=16, lr=5e-3, max_steps=200, time_limit_s=600, val_every_s=1e9), init=model, progress=False)
    with torch.no_grad():
        after = float(refiner_loss(model(fixed["x"]), fixed)[0])
    assert after < before * 0.7, (before, after)
    assert hist[-1]["step"] == 200 and 0 <= hist[-1]["oks50"] <= 1
    # Same seed, same run.
    runs = [train_refiner(bank, None, RefinerTrainConfig(batch=16, max_steps=5, time_limit_s=600), init=_seeded(TINY), progress=False)[0] for _ in range(2)]
    for a, b in zip(runs[0].state_dict().values(), runs[1].state_dict().values()):
        assert torch.equal(a, b)


def test_bfloat16_training_learns_and_keeps_float32_coordinates(standin: list[Sample]) -> None:
    from dfpe.model.precision import autocast

    bank = build_bank(standin, progress=False)
    gen = torch.Generator().manual_seed(1)
    fixed = make_batch(bank, torch.arange(min(len(bank), 16)), gen, augment=False)
    model = _seeded(TINY).eval()
    with torch.no_grad():
        before = float(refiner_loss(model(fixed["x"]), fixed)[0])
        full = model(fixed["x"])
        with autocast("bf16", "cpu"):
            half = model(fixed["x"])
    # The convolutions ran in bfloat16, the soft-argmaxes in float32: coordinates stay float32
    # and within a small fraction of a view pixel of the float32 pass.
    assert half["kps"].dtype == torch.float32 and half["box"].dtype == torch.float32
    assert not torch.equal(half["kps"], full["kps"])
    assert (half["kps"] - full["kps"]).abs().max() < 0.5 and (half["box"] - full["box"]).abs().max() < 0.5
    cfg = RefinerTrainConfig(batch=16, lr=5e-3, max_steps=200, time_limit_s=600, val_every_s=1e9, precision="bf16")
    model, hist = train_refiner(bank, bank, cfg, init=model.train(), progress=False)
    with torch.no_grad():
        after = float(refiner_loss(model(fixed["x"]), fixed)[0])
    assert after < before * 0.7, (before, after)
    assert np.isfinite(hist[-1]["loss"]) and 0 <= hist[-1]["oks50"] <= 1
    with pytest.raises(ValueError, match="precision must be one of fp32, bf16"):
        autocast("fp16", "cpu")  # type: ignore[arg-type]


def _seeded(cfg: RefinerConfig) -> PoleRefiner:
    torch.manual_seed(7)
    return PoleRefiner(cfg)


def _detections(s: Sample, rng: np.random.Generator) -> Detections:
    n = len(s)
    noise = rng.normal(0, 2.0, (n, 2, 2))
    return Detections(
        boxes=s.boxes + rng.normal(0, 1.0, (n, 4)), scores=np.linspace(0.9, 0.5, n), back=s.back.copy(),
        p_back=np.where(s.back, 0.8, 0.2), kps=s.kps + noise, kp_visible=np.full((n, 2), 0.7),
        kp_confidence=np.full((n, 2), 0.5), kp_spread=np.full((n, 2), 0.02),
    )


def test_one_file_carries_both_stages_and_reloads_to_the_same_predictions(standin: list[Sample], tmp_path: Path) -> None:
    from dfpe.imageio import read_image
    from dfpe.model.predict import Predictor

    torch.manual_seed(0)
    det_path = tmp_path / "det.pt"
    save_checkpoint(det_path, FruitNet(TINY_NET), {"fruit_px": [40.0, 110.0]})
    assert load_refiner(det_path) is None
    ref = _seeded(TINY)
    both = tmp_path / "both.pt"
    save_with_refiner(det_path, ref, both, {"settings": {"rescore": 0.5, "min_score": 0.0}})
    loaded = load_refiner(both)
    assert loaded is not None and loaded[1]["settings"] == {"rescore": 0.5, "min_score": 0.0}
    # suppress=None: this is about the refiner alone (the untrained one collapses the boxes,
    # which the boxes-in-boxes step after it would then drop)
    p1 = Predictor(both, device="cpu", score_threshold=0.0, suppress=None)
    p0 = Predictor(both, device="cpu", refine=False, score_threshold=0.0, suppress=None)
    assert p1.refiner is not None and p0.refiner is None and p1.refine_settings.rescore == 0.5
    img = read_image(standin[0].image)
    d1, d1b, d0 = p1.predict([img])[0], p1.predict([img])[0], p0.predict([img])[0]
    assert len(d1) == len(d0) > 0
    np.testing.assert_array_equal(d1.kps, d1b.kps)
    np.testing.assert_array_equal(d1.scores, d0.scores)  # the refiner never reorders or drops
    refined = d0.scores >= p1.refine_settings.min_score
    assert refined.any() and not np.allclose(d1.kps[refined], d0.kps[refined])
    np.testing.assert_array_equal(d1.kps[~refined], d0.kps[~refined])


def test_refined_detections_are_valid_fruits(standin: list[Sample]) -> None:
    from dfpe.imageio import read_image

    rng = np.random.default_rng(0)
    model = _seeded(TINY)
    for s in standin[:4]:
        img = read_image(s.image)
        det = refine(model, img, _detections(s, rng), RefineSettings(min_score=0.0))
        assert np.isfinite(det.kps).all() and np.isfinite(det.boxes).all()
        assert ((det.p_back >= 0) & (det.p_back <= 1)).all() and (det.back == (det.p_back > 0.5)).all()
        assert ((det.kp_confidence >= 0) & (det.kp_confidence <= 1 + 1e-9)).all()
        h, w = img.shape[:2]
        ann = Annotation(image=ImageRecord(path="a.png", width=w, height=h), annotator="m", fruits=to_fruits(det, "m"))
        assert len(ann.fruits) == len(s)


def test_a_trained_refiner_beats_its_prior_on_crops(standin: list[Sample], monkeypatch: pytest.MonkeyPatch) -> None:
    """Trained briefly on the stand-in's crops, the refiner's poles are closer to the labels
    than the noisy guesses it was given (on held-out fruits; guesses 6 % of the diagonal off)."""
    import dfpe.model.refine_train as rt

    monkeypatch.setattr(rt, "PRIOR_NOISE", 0.06)
    monkeypatch.setattr(rt, "PRIOR_OUTLIER", 0.0)
    bank = build_bank(standin[:8], progress=False)
    held = build_bank(standin[8:], progress=False)
    model, _ = train_refiner(bank, None, RefinerTrainConfig(batch=32, lr=3e-3, max_steps=150, time_limit_s=600), init=_seeded(TINY), progress=False)
    r = evaluate_bank(model, held)
    assert r["kp_err_median"] < r["prior_err_median"], r


def test_fine_tuning_the_detector_keeps_its_refiner(standin: list[Sample], tmp_path: Path) -> None:
    from dfpe.model.train import TrainConfig, train

    det_path, both = tmp_path / "det.pt", tmp_path / "both.pt"
    save_checkpoint(det_path, FruitNet(TINY_NET), {})
    ref = _seeded(TINY)
    save_with_refiner(det_path, ref, both, {"command": "x"})
    cfg = TrainConfig(epochs=1, batch=4, size=128, workers=0, warmup_iters=2, seed=1)
    train(standin[:4], [], tmp_path / "run", cfg, init=both, progress=False)
    for name in ("best.pt", "last.pt"):
        loaded = load_refiner(tmp_path / "run" / name)
        assert loaded is not None and loaded[1] == {"command": "x"}, name
        for a, b in zip(loaded[0].state_dict().values(), ref.state_dict().values()):
            assert torch.equal(a, b)


def test_a_hidden_pole_is_the_visible_one_mirrored_about_the_body_centre() -> None:
    from dfpe.model.refine import mirror_hidden

    kps = np.array([[[10.0, 50.0], [90.0, 40.0]], [[10.0, 50.0], [90.0, 40.0]], [[10.0, 50.0], [90.0, 40.0]], [[10.0, 50.0], [90.0, 40.0]]])
    body = np.tile([0.0, 20.0, 100.0, 80.0], (4, 1))  # centre (50, 50)
    visible = np.array([[True, False], [False, True], [True, True], [False, False]])
    out = mirror_hidden(kps, body, visible)
    assert np.allclose(out[0], [[10.0, 50.0], [90.0, 50.0]])  # navel hidden: the stem mirrored
    assert np.allclose(out[1], [[10.0, 60.0], [90.0, 40.0]])  # stem hidden: the navel mirrored
    assert np.allclose(out[2:], kps[2:])  # both seen or both hidden: left alone
    assert np.allclose(kps[0, 1], [90.0, 40.0])  # the input is not written to
    both = mirror_hidden(kps, body, visible, symmetric_unseen=True)
    assert np.allclose(both[:3], out[:3])  # only the pair with both hidden changes
    # (10, 50), (90, 40) → each halfway to the other's mirror (10, 60), (90, 50)
    assert np.allclose(both[3], [[10.0, 55.0], [90.0, 45.0]])
    assert np.allclose(both[3].mean(axis=0), [50.0, 50.0])  # symmetric about the centre


def test_fine_tuning_on_labels_without_body_boxes_drops_the_body_head(standin: list[Sample], tmp_path: Path) -> None:
    """A project's labels carry no body box: the head that reads one would go on reading the
    starting weights' domain, so the fine-tuned refiner leaves it out and the pose is read
    from the box. Data that know the body box keep it."""
    from dataclasses import replace

    from dfpe.model.refiner import without_body_head

    start = _seeded(replace(TINY, body=True))
    bank = build_bank(standin, progress=False)
    assert not bank.has_body.any()
    cut = without_body_head(start)
    assert cut.body_edges is None and not cut.config.body and start.body_edges is not None
    kept = start.state_dict()
    for k, v in cut.state_dict().items():
        assert torch.equal(v, kept[k]), k
    cfg = RefinerTrainConfig(batch=8, max_steps=2, time_limit_s=600)
    tuned, _ = train_refiner(bank, None, cfg, init=_seeded(replace(TINY, body=True)), progress=False)
    assert tuned.body_edges is None and not tuned.config.body
    bank.has_body[:] = True  # the same crops, now as if their body boxes were known
    tuned_body, _ = train_refiner(bank, None, cfg, init=_seeded(replace(TINY, body=True)), progress=False)
    assert tuned_body.body_edges is not None
    # Saved and reloaded, the refiner without the head gives the refined box as the body box
    # (the one the pose is read from); with the head, a box of its own.
    from dfpe.imageio import read_image

    det_path, both = tmp_path / "det.pt", tmp_path / "both.pt"
    save_checkpoint(det_path, FruitNet(TINY_NET), {})
    save_with_refiner(det_path, tuned, both, {})
    loaded = load_refiner(both)
    assert loaded is not None and loaded[0].body_edges is None
    img = read_image(standin[0].image)
    det = _detections(standin[0], np.random.default_rng(0))
    plain = refine(loaded[0], img, det, RefineSettings(min_score=0.0))
    np.testing.assert_array_equal(plain.body_boxes, plain.boxes)
    with_head = refine(tuned_body, img, det, RefineSettings(min_score=0.0))
    assert not np.allclose(with_head.body_boxes, with_head.boxes)
