"""The fruit verifier (issue 14, "one fruit, one box"): mining labels, the score it gives,
training that learns, and the weights file that carries it."""

from __future__ import annotations

import numpy as np
import torch

from dfpe.model import crops
from dfpe.model.decode import Detections
from dfpe.model.verifier import FruitVerifier, VerifySettings, combine, fruit_probability, verify
from dfpe.model.verify_train import (
    VerifierBank,
    VerifierTrainConfig,
    camera_views,
    evaluate_bank,
    label_detections,
    make_batch,
    mined,
    save_with_verifier,
    train_verifier,
)


def dets(boxes: list[list[float]], scores: list[float]) -> Detections:
    n = len(boxes)
    return Detections(
        np.array(boxes, float).reshape(-1, 4), np.array(scores, float), np.zeros(n, bool), np.zeros(n),
        np.zeros((n, 2, 2)), np.ones((n, 2)), np.ones((n, 2)), np.zeros((n, 2)),
    )


def constant(logit: float) -> FruitVerifier:
    """A verifier that says the same of every crop."""
    v = FruitVerifier()
    with torch.no_grad():
        v.logit.weight.zero_()
        v.logit.bias.fill_(logit)
    return v.eval()


def test_mined_labels_one_positive_per_fruit() -> None:
    labels = np.array([[0, 0, 100, 100], [200, 200, 260, 260]], float)
    boxes = np.array([[2, 2, 100, 98], [5, 0, 98, 100], [400, 400, 450, 450], [200, 210, 262, 258], [0, 0, 40, 40]], float)
    scores = np.array([0.6, 0.9, 0.8, 0.5, 0.95])
    # the more confident of the two boxes on fruit 0 is its positive, the other neither;
    # a box on nothing and a part of fruit 0 (IoU 0.16) are negatives
    assert label_detections(boxes, scores, labels).tolist() == [-1, 1, 0, 1, 0]
    assert label_detections(boxes, scores, np.zeros((0, 4))).tolist() == [0] * 5
    assert label_detections(np.zeros((0, 4)), np.zeros(0), labels).tolist() == []


def test_combined_score_is_a_weighted_geometric_mean() -> None:
    s, p = np.array([0.81, 0.5, 0.2]), np.array([0.01, 0.5, 0.8])
    assert np.allclose(combine(s, p, 0.5), np.sqrt(s * p))
    assert np.allclose(combine(s, p, 0.0), s) and np.allclose(combine(s, p, 1.0), p)


def test_verify_rescores_only_candidates() -> None:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    d = dets([[10, 10, 60, 70], [80, 20, 150, 90], [5, 5, 15, 15]], [0.9, 0.4, 0.05])
    d.pose_scores = np.array([0.45, 0.2, 0.05])
    p_low = 1 / (1 + np.exp(2.0))  # logit -2
    out = verify(constant(-2.0), image, d, VerifySettings(min_score=0.1))
    assert np.allclose(out.scores[:2], np.sqrt(np.array([0.9, 0.4]) * p_low))
    assert out.scores[2] == 0.05  # below min_score: not looked at
    assert np.allclose(out.pose_scores[:2], np.array([0.45, 0.2]) * out.scores[:2] / np.array([0.9, 0.4]))
    assert np.array_equal(d.scores, [0.9, 0.4, 0.05])  # the input is left alone
    assert np.allclose(fruit_probability(constant(3.0), image, d.boxes), 1 / (1 + np.exp(-3.0)))
    assert len(verify(constant(0.0), image, Detections.empty())) == 0


def _toy_bank(n: int, seed: int) -> VerifierBank:
    """Positives are reddish discs, negatives greenish ones: a difference a verifier must learn."""
    rng = np.random.default_rng(seed)
    s = crops.STORED
    yy, xx = np.mgrid[:s, :s]
    disc = (xx - s / 2) ** 2 + (yy - s / 2) ** 2 < (s / 4) ** 2
    images = np.empty((n, s, s, 3), np.uint8)
    positive = rng.random(n) < 0.5
    for i in range(n):
        img = rng.integers(60, 120, (s, s, 3))
        colour = np.array([200, 60, 90]) if positive[i] else np.array([70, 170, 60])
        img[disc] = colour + rng.integers(-25, 25, 3)
        images[i] = img
    h = s / (crops.MARGIN * crops.CONTEXT) / 2
    boxes = torch.tensor([[s / 2 - h, s / 2 - h, s / 2 + h, s / 2 + h]], dtype=torch.float32).repeat(n, 1)
    return VerifierBank(torch.from_numpy(images).permute(0, 3, 1, 2).contiguous(), boxes, torch.from_numpy(positive))


def test_training_learns_and_is_deterministic() -> None:
    train, val = _toy_bank(96, 1), _toy_bank(64, 2)
    cfg = VerifierTrainConfig(batch=16, max_steps=60, time_limit_s=300, val_every_s=1e9, threads=1)
    before = evaluate_bank(FruitVerifier(), val)
    model, history = train_verifier(train, val, cfg, progress=False)
    after = evaluate_bank(model, val)
    assert before["balanced_acc"] < 0.9 <= after["balanced_acc"]
    assert after["val_loss"] < before["val_loss"]
    assert history[-1]["step"] == 60
    # Same seed, same run (a few steps, as for the refiner).
    short = VerifierTrainConfig(batch=16, max_steps=5, time_limit_s=300, threads=1)
    runs = [train_verifier(train, None, short, progress=False)[0] for _ in range(2)]
    for a, b in zip(runs[0].state_dict().values(), runs[1].state_dict().values()):
        assert torch.equal(a, b)


def test_the_weights_file_carries_the_verifier(tmp_path) -> None:
    from dfpe.model.io import load_refiner, load_verifier
    from dfpe.model.predict import Predictor

    v = constant(-4.0)
    out = tmp_path / "with_verifier.pt"
    save_with_verifier("default-v1", v, out, {"note": "test"})
    loaded = load_verifier(out)
    assert loaded is not None and loaded[1] == {"note": "test"}
    assert torch.equal(loaded[0].logit.bias, v.logit.bias)
    assert load_refiner(out) is not None  # the refiner travels with it
    assert Predictor(out).verifier is not None
    assert Predictor(out, verify=False).verifier is None
    assert Predictor("default-v1").verifier is None  # shipped without one
    assert Predictor("default").verifier is not None  # the default's third stage


def test_a_verifier_that_rejects_everything_empties_the_proposals(tmp_path) -> None:
    from dfpe.model.predict import Predictor
    from dfpe.synth import render_sample

    sample = render_sample(20261400, 3, (640, 640), "ortho", 60.0, "closeup")
    out = tmp_path / "sceptic.pt"
    save_with_verifier("default-v1", constant(-12.0), out, {})
    plain = Predictor(out, verify=False).predict([sample.image])[0]
    judged = Predictor(out).predict([sample.image])[0]
    assert (plain.scores >= 0.3).sum() >= 1  # the test can fail: without it the fruit is proposed
    assert (judged.scores >= 0.3).sum() == 0


def test_camera_faults_blur_flatten_and_add_noise() -> None:
    """Each fault does what it says on a sharp edge, and p = 0 leaves every view alone."""
    x = torch.zeros(64, 3, 64, 64)
    x[..., 32:] = 1.0
    assert torch.equal(camera_views(x, torch.Generator().manual_seed(0), (0.0, 0.0, 0.0)), x)
    y = camera_views(x, torch.Generator().manual_seed(0), (1.0, 1.0, 1.0))
    assert y.shape == x.shape and float(y.min()) >= 0 and float(y.max()) <= 1
    edge = (y[:, 0, 32, 33] - y[:, 0, 32, 30]).abs()  # every view defocused: the step is softened
    assert float(edge.max()) < 1.0
    span = y.amax((1, 2, 3)) - y.amin((1, 2, 3))
    assert float(span.median()) < 1.0  # flattened (noise alone would keep the full range)
    flat_left = y[:, :, :, :20]
    assert float(flat_left.std((1, 2, 3)).min()) > 0.005  # noise on a region that was uniform
    # Some views, not all, at p = 0.3; the same draws under the same seed.
    a = camera_views(x, torch.Generator().manual_seed(3), (0.3, 0.3, 0.3))
    b = camera_views(x, torch.Generator().manual_seed(3), (0.3, 0.3, 0.3))
    assert torch.equal(a, b)
    untouched = (a == x).flatten(1).all(1)
    assert 0 < int(untouched.sum()) < 64


def test_training_views_with_camera_faults_differ_only_by_them() -> None:
    bank = _toy_bank(16, 4)
    idx = torch.arange(16)
    plain, t0 = make_batch(bank, idx, torch.Generator().manual_seed(5))
    faulty, t1 = make_batch(bank, idx, torch.Generator().manual_seed(5), camera=(1.0, 0.0, 0.0))
    assert torch.equal(t0, t1) and not torch.allclose(plain, faulty)


def test_mined_crops_are_kept_and_reused_only_for_the_same_inputs(tmp_path) -> None:
    from dfpe.model.data import Sample
    from dfpe.model.io import DEFAULT_WEIGHTS
    from dfpe.model.predict import Predictor
    from dfpe.model.sources import load_samples
    from dfpe.synth import write_dataset

    data = tmp_path / "renders"
    write_dataset(data, 3, seed=20261401)
    samples = [s for s, _ in load_samples(data)]
    weights = tmp_path / "w.pt"
    weights.write_bytes(DEFAULT_WEIGHTS.read_bytes())
    calls: list[int] = []
    predictor = Predictor(weights, verify=False, suppress=None)

    def predict(images: list[np.ndarray]) -> list[Detections]:
        calls.append(len(images))
        return predictor.predict(images)

    keep = tmp_path / "kept" / "train.pt"
    first, reused = mined(predict, samples, weights, keep, progress=False)
    assert not reused and keep.is_file() and len(calls) == len(samples)
    again, reused = mined(predict, samples, weights, keep, progress=False)
    assert reused and len(calls) == len(samples)  # no prediction the second time
    assert torch.equal(first.images, again.images) and torch.equal(first.positive, again.positive)
    # Other labels, or other weights: mined afresh.
    moved = [Sample(s.image, s.boxes + 1.0, s.kps, s.kp_state, s.back) for s in samples]
    assert not mined(predict, moved, weights, keep, progress=False)[1]
    weights.write_bytes(weights.read_bytes() + b"\0")
    assert not mined(predict, moved, weights, keep, progress=False)[1]
    keep.write_bytes(b"not a bank")  # a damaged file is mined over, not trusted
    assert not mined(predict, moved, weights, keep, progress=False)[1] and mined(predict, moved, weights, keep, progress=False)[1]



def test_mining_on_degraded_images_is_reproducible_and_kept_apart() -> None:
    """``--mine-camera``: image i gets the same faults every time (drawn from the seed and i),
    none at probability 0, and a noisy one arrives smoothed as the Predictor would pass it on."""
    from dfpe.model.condition import ConditionSettings, measure
    from dfpe.model.verify_train import degraded_images, mining_key

    rng = np.random.default_rng(0)
    img = np.full((96, 128, 3), 120, np.uint8)
    img[:, 64:] = 200
    img[30:60, 20:50] = rng.integers(0, 255, (30, 30, 3))
    assert np.array_equal(degraded_images(0.0, 1, 1920)(img, 3), img)
    every = degraded_images(1.0, 1, 1920)
    a, b = every(img, 3), every(img, 3)
    assert np.array_equal(a, b) and not np.array_equal(a, img) and not np.array_equal(a, every(img, 4))
    noisy = np.clip(img + rng.normal(0, 40, img.shape), 0, 255).astype(np.uint8)
    smoothed = degraded_images(0.0, 1, 1920, ConditionSettings())(noisy, 0)
    assert measure(smoothed).noise < measure(noisy).noise / 2
    from dfpe.model.io import DEFAULT_WEIGHTS

    assert mining_key(DEFAULT_WEIGHTS, [], "camera=0.3,seed=0") != mining_key(DEFAULT_WEIGHTS, [])
