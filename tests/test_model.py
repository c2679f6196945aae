"""The detector: training reduces the loss, checkpoints round-trip, decoding gives valid
fruits, evaluation of perfect predictions is perfect, augmentation keeps the labels exact,
and the shipped weights load within the parameter/FLOP budget."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dfpe.model.data import AugmentConfig, Sample, TrainDataset, augment, collate, letterbox
from dfpe.model.decode import Detections, decode_batch, to_fruits
from dfpe.model.evaluate import evaluate_detections
from dfpe.model.io import DEFAULT_WEIGHTS, load_model, save_checkpoint
from dfpe.model.loss import compute_loss
from dfpe.model.network import FruitNet, NetConfig, count_flops, count_params
from dfpe.model.targets import encode
from dfpe.schema import Annotation, Fruit, ImageRecord

sys.path.insert(0, str(Path(__file__).parent))
from model_standin import one_torch_thread, write_standin  # noqa: E402, F401 (the fixture applies to this module)

TINY = NetConfig(widths=(8, 16, 24, 32, 48), blocks=(1, 1, 1), neck=24, neck4=16)


@pytest.fixture(scope="module")
def standin(tmp_path_factory: pytest.TempPathFactory) -> list[Sample]:
    return write_standin(tmp_path_factory.mktemp("standin"), 12, seed=3, size=192)


def _rendered(tmp_path: Path, count: int) -> list[Sample]:
    """A few real renders (dfpe.synth) at 320×320, read back through the training sources."""
    synth = pytest.importorskip("dfpe.synth")
    from dfpe.model.sources import load_samples

    synth.write_dataset(tmp_path / "synth", count, seed=5, size=(320, 320), progress=False)
    return [s for s, _ in load_samples(tmp_path / "synth", progress=False)]


def _perfect(s: Sample) -> Detections:
    n = len(s)
    return Detections(
        boxes=s.boxes.copy(), scores=np.linspace(0.99, 0.9, n), back=s.back.copy(), p_back=s.back.astype(float),
        kps=s.kps.copy(), kp_visible=(s.kp_state == 2).astype(float), kp_confidence=np.ones((n, 2)), kp_spread=np.full((n, 2), 1e-3),
    )


def test_training_a_few_steps_reduces_the_loss(tmp_path: Path) -> None:
    samples = _rendered(tmp_path, 6)
    torch.manual_seed(0)
    model = FruitNet(TINY)
    ds = TrainDataset(samples, 192, seed=0, cfg=AugmentConfig(flip=0, rot90=0, hsv=(0, 0, 0), blur=0, scale=(0.5, 0.5)))
    batch = collate([ds[i] for i in range(len(ds))])  # the same batch every step: the loss must fall
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(25):
        loss, _ = compute_loss(model(batch["image"]), batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.isfinite(losses).all()
    assert np.mean(losses[-3:]) < 0.7 * np.mean(losses[:3])


def test_train_loop_checkpoints_resume_and_determinism(tmp_path: Path, standin: list[Sample]) -> None:
    from dfpe.model.train import TrainConfig, train

    cfg = TrainConfig(epochs=2, batch=4, size=128, workers=0, warmup_iters=2, seed=7)
    r1 = train(standin, [], tmp_path / "a", cfg, net=TINY, progress=False)
    r2 = train(standin, [], tmp_path / "b", cfg, net=TINY, progress=False)
    assert [h["loss"] for h in r1["history"]] == [h["loss"] for h in r2["history"]]  # deterministic under the seed
    assert (tmp_path / "a" / "last.pt").is_file() and (tmp_path / "a" / "best.pt").is_file()
    # Resume a 2-epoch run to 3 epochs = the history so far plus one.
    cfg3 = TrainConfig(epochs=3, batch=4, size=128, workers=0, warmup_iters=2, seed=7)
    r3 = train(standin, [], tmp_path / "a", cfg3, net=TINY, resume=True, progress=False)
    assert [h["epoch"] for h in r3["history"]] == [1, 2, 3]
    assert r3["history"][:2] == r1["history"]


def test_decoded_cache_and_throttled_checkpoints_change_nothing_but_the_work(tmp_path: Path, standin: list[Sample],
                                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """A fine-tune keeps decoded images in memory and writes ``last.pt`` at most every so
    often: the same losses, the same final checkpoint, fewer writes."""
    import dfpe.model.train as train_mod
    from dfpe.model.data import DecodedCache
    from dfpe.model.train import TrainConfig, train

    writes: list[str] = []
    real = train_mod.save_checkpoint
    monkeypatch.setattr(train_mod, "save_checkpoint", lambda path, *a, **k: (writes.append(Path(path).name), real(path, *a, **k))[1])
    plain = TrainConfig(epochs=4, batch=4, size=128, workers=0, warmup_iters=2, seed=5)
    lean = TrainConfig(epochs=4, batch=4, size=128, workers=0, warmup_iters=2, seed=5, cache_mb=64, save_every_s=1e9)
    r_plain = train(standin[:8], [], tmp_path / "plain", plain, net=TINY, progress=False)
    n_plain = writes.count("last.pt")
    writes.clear()
    r_lean = train(standin[:8], [], tmp_path / "lean", lean, net=TINY, progress=False)
    assert [h["loss"] for h in r_lean["history"]] == [h["loss"] for h in r_plain["history"]]
    assert n_plain == 4 and writes.count("last.pt") == 2  # the first epoch and the last
    a, b = (torch.load(tmp_path / d / "last.pt", weights_only=False) for d in ("plain", "lean"))
    assert a["epoch"] == b["epoch"] == 3
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert (tmp_path / "lean" / "best.pt").is_file()

    cache = DecodedCache(limit_mb=1.0)
    img = cache.load(standin[0].image)
    assert img is cache.load(standin[0].image) and not img.flags.writeable  # decoded once, never written into
    assert cache.used <= cache.limit
    while cache.used + img.nbytes <= cache.limit:  # fill it up with copies of the same size
        cache.images[("x", len(cache.images))] = img
        cache.used += img.nbytes
    other = cache.load(standin[1].image)
    assert other is not cache.load(standin[1].image)  # full: decoded each time, nothing more kept


def test_bfloat16_training_is_finite_deterministic_and_differs_from_float32(tmp_path: Path, standin: list[Sample]) -> None:
    from dfpe.model.train import TrainConfig, train

    runs = {}
    for name, precision in (("a", "bf16"), ("b", "bf16"), ("c", "fp32")):
        cfg = TrainConfig(epochs=2, batch=4, size=128, workers=0, warmup_iters=2, seed=7, precision=precision)
        runs[name] = [h["loss"] for h in train(standin, [], tmp_path / name, cfg, net=TINY, progress=False)["history"]]
    assert np.isfinite(runs["a"]).all() and runs["a"] == runs["b"]
    assert runs["a"] != runs["c"]  # the autocast really ran
    assert runs["a"][-1] < runs["a"][0]


def test_same_run_with_a_loader_worker(tmp_path: Path, standin: list[Sample]) -> None:
    """Augmentation draws come from (seed, epoch, image): a worker process changes nothing."""
    from dfpe.model.train import TrainConfig, train

    runs = []
    for workers in (0, 1):
        cfg = TrainConfig(epochs=2, batch=4, size=128, workers=workers, warmup_iters=2, seed=3)
        runs.append([h["loss"] for h in train(standin[:8], [], tmp_path / str(workers), cfg, net=TINY, progress=False)["history"]])
    assert runs[0] == runs[1]


def test_saved_model_reloads_to_identical_outputs(tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = FruitNet(TINY).eval()
    with torch.no_grad():  # make the batch-norm statistics non-trivial
        for mod in model.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.uniform_(-0.1, 0.1)
                mod.running_var.uniform_(0.5, 1.5)
    save_checkpoint(tmp_path / "m.pt", model, {"note": "test"})
    again, meta = load_model(tmp_path / "m.pt")
    x = torch.rand(2, 3, 96, 128)
    with torch.no_grad():
        a, b = model(x), again(x)
    assert meta["note"] == "test"
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_bad_checkpoint_names_the_file(tmp_path: Path) -> None:
    from dfpe.errors import FormatError

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(FormatError, match="bad.pt"):
        load_model(bad)
    with pytest.raises(FormatError, match="not found"):
        load_model(tmp_path / "missing.pt")


@pytest.mark.parametrize("snap", [False, True])
def test_targets_decode_back_to_the_labels(standin: list[Sample], snap: bool) -> None:
    """Encoding then decoding the targets as if they were the network's output is exact,
    through the keypoint regression alone or through the keypoint heatmaps (regression
    perturbed, the snap to the heatmap peak must restore the exact point)."""
    s = standin[0]
    t = encode(s.boxes, s.kps, s.kp_state, s.back, (192, 192))
    half = np.stack([(t.box[0] + t.box[2]) / 2, (t.box[1] + t.box[3]) / 2])
    kps_raw = t.kps / np.concatenate([half, half]).clip(1e-3) * (1.03 if snap else 1.0)
    box_raw = torch.log(torch.from_numpy(np.maximum(t.box, 1e-3)) / 16.0)
    out = {
        "heat": torch.logit(torch.from_numpy(t.heat).clamp(1e-4, 1 - 1e-4))[None],
        "box": box_raw[None],
        "kps": torch.from_numpy(kps_raw.astype(np.float32))[None],
        "kp_logb": torch.full((1, 2, 48, 48), -5.0),
        "orient": torch.from_numpy(np.where(t.orient > 0.5, 9.0, -9.0).astype(np.float32))[None, None],
        "pol": torch.from_numpy(t.pol)[None],
        "vis": torch.from_numpy(np.where(t.vis > 0.5, 9.0, -9.0).astype(np.float32))[None],
        "near": torch.from_numpy(np.where(t.near > 0.5, 9.0, -9.0).astype(np.float32))[None],
    }
    if snap:
        out["kp_heat"] = torch.logit(torch.from_numpy(t.kp_heat).clamp(1e-4, 1 - 1e-4))[None]
        out["kp_off"] = torch.from_numpy(t.kp_off)[None]
    det = decode_batch(out, 4, score_threshold=0.5)[0]
    assert len(det) == len(s)
    order = [int(np.argmin(np.abs(det.boxes - b).sum(1))) for b in s.boxes]
    assert np.allclose(det.boxes[order], s.boxes, atol=1e-3)
    assert np.allclose(det.kps[order], s.kps, atol=1e-3)
    assert (det.back[order] == s.back).all()


def test_polarity_names_the_stem_whatever_order_the_poles_are_regressed_in(standin: list[Sample]) -> None:
    """The regression's poles are an unordered pair: with stem and navel swapped in the
    regression, the pooled polarity (and the nearness) still give the labelled stem,
    navel and orientation back."""
    s = standin[0]
    t = encode(s.boxes, s.kps, s.kp_state, s.back, (192, 192))
    half = np.stack([(t.box[0] + t.box[2]) / 2, (t.box[1] + t.box[3]) / 2])
    kps_raw = (t.kps / np.concatenate([half, half]).clip(1e-3))[[2, 3, 0, 1]]  # navel first
    out = {
        "heat": torch.logit(torch.from_numpy(t.heat).clamp(1e-4, 1 - 1e-4))[None],
        "box": torch.log(torch.from_numpy(np.maximum(t.box, 1e-3)) / 16.0)[None],
        "kps": torch.from_numpy(kps_raw.astype(np.float32))[None],
        "kp_logb": torch.full((1, 2, 48, 48), -5.0),
        "orient": torch.zeros((1, 1, 48, 48)),  # no help from the core: nearness decides
        "pol": torch.from_numpy(t.pol)[None],
        "vis": torch.from_numpy(np.where(t.vis > 0.5, 9.0, -9.0).astype(np.float32))[None],
        "near": torch.from_numpy(np.where(t.near > 0.5, 9.0, -9.0).astype(np.float32))[None],
    }
    det = decode_batch(out, 4, score_threshold=0.5)[0]
    order = [int(np.argmin(np.abs(det.boxes - b).sum(1))) for b in s.boxes]
    assert np.allclose(det.kps[order], s.kps, atol=1e-3)
    assert (det.back[order] == s.back).all()
    assert ((det.kp_visible[order] >= 0.5) == (s.kp_state == 2)).all()


def test_pole_loss_takes_the_better_assignment(standin: list[Sample]) -> None:
    """Swapping the two regressed poles leaves the keypoint loss unchanged, and a perfect
    regression in either order costs nothing."""
    items = [TrainDataset(standin, 192, 0, AugmentConfig(flip=0, rot90=0, hsv=(0, 0, 0), blur=0))[i] for i in range(2)]
    batch = collate(items)
    torch.manual_seed(0)
    out = {k: v.detach() for k, v in FruitNet(TINY)(batch["image"]).items()}
    _, parts = compute_loss(out, batch)
    swapped = dict(out, kps=out["kps"][:, [2, 3, 0, 1]])
    _, parts_s = compute_loss(swapped, batch)
    assert parts["kp"] == pytest.approx(parts_s["kp"], rel=1e-6)
    ltrb = torch.exp(out["box"].clamp(-6, 6)) * 16.0
    half = torch.stack([(ltrb[:, 0] + ltrb[:, 2]) / 2, (ltrb[:, 1] + ltrb[:, 3]) / 2], 1)
    exact = batch["kps"] / torch.cat([half, half], 1)
    for raw in (exact, exact[:, [2, 3, 0, 1]]):
        _, p = compute_loss(dict(out, kps=raw), batch)
        assert p["kp"] < 1e-5


def test_fruit_centred_views_hold_one_fruit_at_the_asked_size() -> None:
    img = np.zeros((640, 640, 3), np.uint8)
    boxes = np.array([[10.0, 10.0, 410.0, 330.0], [500.0, 500.0, 540.0, 560.0]])
    kps = np.array([[[20.0, 20.0], [400.0, 320.0]], [[505.0, 505.0], [535.0, 555.0]]])
    s = Sample(Path(), boxes, kps, np.full((2, 2), 2), np.array([False, True]))
    cfg = AugmentConfig(fruit_centred=1.0, fruit_px=(40.0, 110.0), flip=0.5, rot90=0.5)
    seen = set()
    for seed in range(40):
        _, b, _, _, back, _ = augment(img, s, np.random.default_rng(seed), 128, cfg)
        diag = np.hypot(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1])
        whole = (b[:, 0] > 0) & (b[:, 1] > 0) & (b[:, 2] < 128) & (b[:, 3] < 128)
        hit = whole & (diag >= 40 - 1e-6) & (diag <= 110 + 1e-6)
        assert hit.any(), seed  # the focus fruit: whole, and at the asked size
        seen.update(back[hit].tolist())
    assert seen == {False, True}  # both fruits get their turn


def test_pyramid_levels_cover_every_fruit_size_once_merged() -> None:
    from dfpe.model.predict import Predictor

    pred = Predictor(FruitNet(TINY), fruit_px=(40.0, 110.0))
    for shape in ((640, 640), (1080, 1920), (3000, 4000), (100, 90)):
        lv = pred.levels(shape)
        assert lv[0][1] == 0.0 and lv[-1][2] == np.inf
        assert max(shape) * lv[0][0] <= 1920 + 1e-9
        for (s1, _, hi1), (s2, lo2, _) in zip(lv, lv[1:]):
            assert s2 == pytest.approx(s1 / 2)
            assert lo2 / s2 < hi1 / s1  # the bands, in image pixels, overlap
        if min(shape) >= 640:  # a close-up's fruit (85 % of the short side) meets the band at the coarsest level
            assert 0.85 * min(shape) * np.sqrt(2) * lv[-1][0] <= 110.0
    torch.manual_seed(2)
    model = FruitNet(TINY)
    with torch.no_grad():
        model.out_det.bias[0] = 2.0  # fires everywhere: every level contributes
    img = (np.random.default_rng(0).random((300, 500, 3)) * 255).astype(np.uint8)
    det = Predictor(model, fruit_px=(40.0, 110.0), score_threshold=0.0).predict([img])[0]
    assert len(det) > 0
    assert (det.boxes[:, [0, 2]] >= 0).all() and (det.boxes[:, [0, 2]] <= 500).all()
    assert (det.boxes[:, [1, 3]] >= 0).all() and (det.boxes[:, [1, 3]] <= 300).all()


def test_predictions_decode_into_valid_fruits(standin: list[Sample]) -> None:
    from dfpe.model.predict import Predictor

    torch.manual_seed(2)
    model = FruitNet(TINY)
    with torch.no_grad():
        model.out_det.bias[0] = 2.0  # an untrained net that fires everywhere: worst case for decoding
    pred = Predictor(model, size=192, score_threshold=0.0)
    img = (np.random.default_rng(0).random((150, 220, 3)) * 255).astype(np.uint8)
    det = pred.predict([img])[0]
    assert len(det) > 0
    fruits = to_fruits(det, annotator="model-x")
    ann = Annotation(image=ImageRecord(path="a.jpg", width=220, height=150), annotator="model-x", fruits=fruits)
    for f in ann.fruits:
        assert isinstance(f, Fruit) and f.provenance.value == "model"
        assert 0.0 <= f.confidence <= 1.0
        assert f.box.contains(f.stem) and f.box.contains(f.navel)
        assert 0.0 <= f.stem.confidence <= 1.0


def test_eval_of_ground_truth_is_perfect(tmp_path: Path) -> None:
    samples = _rendered(tmp_path, 5)
    assert sum(len(s) for s in samples) > 0 and all(s.truth is not None for s in samples if len(s))
    r = evaluate_detections(samples, [_perfect(s) for s in samples])
    for key in ("box", "box_class_agnostic", "pose_tight", "pose_yolo_sigma"):
        assert r[key]["mAP50-95"] == pytest.approx(1.0), key
    assert r["matched"]["orientation_accuracy"] == 1.0
    assert r["matched"]["stem_error_frac_diag"]["max"] == 0.0
    # The labels' own pose against the rendered truth: the geometry is exact under ortho,
    # labels are rounded to 0.01 px, so the error is ~0 (a 45°-band fit falls back, hence a
    # small tolerance on the max).
    assert r["angles"]["roll_deg"]["max"] == pytest.approx(0.0, abs=0.05)
    assert r["angles"]["yaw_deg"]["median"] == pytest.approx(0.0, abs=0.05)
    # Orientation per true-yaw bin is perfect too, and the binned errors plot.
    assert all(b["orientation_accuracy"] == 1.0 for b in r["angles"]["by_true_yaw"] if b["count"])
    from dfpe.model.plots import plot_errors_by_yaw

    assert plot_errors_by_yaw(r, tmp_path / "by_yaw.png").read_bytes()[:4] == b"\x89PNG"


def test_eval_counts_a_flipped_orientation_as_a_miss(standin: list[Sample]) -> None:
    dets = []
    for s in standin:
        d = _perfect(s)
        d.back = ~d.back
        dets.append(d)
    r = evaluate_detections(standin, dets)
    assert r["box"]["mAP50"] == pytest.approx(0.0)
    assert r["box_class_agnostic"]["mAP50"] == pytest.approx(1.0)
    assert r["matched"]["orientation_accuracy"] == 0.0


def test_augmentation_keeps_labels_on_the_pixels() -> None:
    """Paint each keypoint and box corner a unique colour, augment, and find them again."""
    img = np.zeros((200, 300, 3), np.uint8)
    boxes = np.array([[40.0, 30.0, 120.0, 150.0], [150.0, 60.0, 260.0, 140.0]])
    kps = np.array([[[60.0, 40.0], [100.0, 140.0]], [[160.0, 100.0], [250.0, 70.0]]])
    colours = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0)]
    for (x, y), c in zip(kps.reshape(-1, 2), colours):
        img[int(y) - 2 : int(y) + 2, int(x) - 2 : int(x) + 2] = c
    s = Sample(Path(), boxes, kps, np.full((2, 2), 2), np.array([False, True]))
    cfg = AugmentConfig(scale=(1.0, 1.0), flip=0.5, rot90=0.75, hsv=(0, 0, 0), blur=0)
    for seed in range(12):
        out, b, k, st, back, _ = augment(img, s, np.random.default_rng(seed), 320, cfg, base_size=300)
        assert len(b) == 2 and (back == s.back).all()
        for (x, y), c in zip(k.reshape(-1, 2), colours):
            patch = out[int(np.floor(y)) - 1 : int(np.floor(y)) + 1, int(np.floor(x)) - 1 : int(np.floor(x)) + 1].reshape(-1, 3)
            assert (np.abs(patch.astype(int) - c).sum(1) < 60).any(), (seed, x, y, c)
        # Stem and navel stay inside their box whatever the turn.
        assert ((k[..., 0] >= b[:, None, 0] - 1e-6) & (k[..., 0] <= b[:, None, 2] + 1e-6)).all()
        assert ((k[..., 1] >= b[:, None, 1] - 1e-6) & (k[..., 1] <= b[:, None, 3] + 1e-6)).all()


def test_letterbox_scale_and_padding() -> None:
    img = np.zeros((1080, 1920, 3), np.uint8)
    out, scale = letterbox(img, 640)
    assert out.shape == (384, 640, 3) and scale == pytest.approx(1 / 3)


def test_network_budget() -> None:
    model = FruitNet()
    assert count_params(model) <= 2_650_000
    assert count_flops(model, (640, 640)) <= 6.6e9


@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="the shipped weights are not trained yet")
def test_shipped_weights_load_and_meet_the_budget() -> None:
    model, meta = load_model("default")
    assert DEFAULT_WEIGHTS.stat().st_size <= 10 * 1024 * 1024
    assert count_params(model) <= 2_650_000
    assert count_flops(model, (640, 640)) <= 6.6e9
    assert meta.get("trained_on")
    from dfpe.model.info import refiner_flops
    from dfpe.model.io import load_refiner

    found = load_refiner("default")  # the shipped weights carry the pole refiner
    assert found is not None and found[1].get("command", "").startswith("dfpe train-refiner")
    assert count_params(model) + count_params(found[0]) <= 2_650_000
    assert refiner_flops(found[0]) <= 0.2e9  # per fruit and reading


def test_bfloat16_prediction_finds_the_same_fruits_at_nearly_the_same_places() -> None:
    from dfpe.model.evaluate import match
    from dfpe.model.info import TYPICAL_IMAGE, probe_image
    from dfpe.model.predict import Predictor

    img = probe_image((640, 640), TYPICAL_IMAGE)
    full, half = (Predictor("default", device="cpu", precision=p).predict([img])[0] for p in ("fp32", "bf16"))
    full, half = full.select(full.scores >= 0.3), half.select(half.scores >= 0.3)
    assert len(full) == len(half) > 0
    gi, di = match(full.boxes, half.boxes, min_iou=0.9)
    assert len(gi) == len(full)
    diag = np.hypot(*(full.boxes[gi, 2:] - full.boxes[gi, :2]).T)
    assert (np.linalg.norm(full.kps[gi] - half.kps[di], axis=-1) / diag[:, None]).max() < 0.02
    assert (full.back[gi] == half.back[di]).all()
    assert not np.array_equal(full.kps[gi], half.kps[di])  # bfloat16 really ran
    with pytest.raises(ValueError, match="precision must be one of"):
        Predictor("default", device="cpu", precision="fp16")  # type: ignore[arg-type]


def test_auto_precision_is_bf16_only_where_the_cpu_computes_it() -> None:
    from dfpe.model.precision import _cpu_bf16, cpu_flags_have_bf16, resolve_precision as resolve
    from dfpe.model.predict import Predictor

    sapphire = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512_bf16 amx_tile\n"
    haswell = "processor\t: 0\nflags\t\t: fpu sse2 avx2 fma\nbugs\t\t: avx512_bf16_is_not_a_flag_here\n"
    assert cpu_flags_have_bf16(sapphire) and not cpu_flags_have_bf16(haswell) and not cpu_flags_have_bf16("")
    assert resolve("fp32", "cpu") == "fp32" and resolve("bf16", "cpu") == "bf16"
    native = cpu_flags_have_bf16(Path("/proc/cpuinfo").read_text()) if Path("/proc/cpuinfo").exists() else False
    assert _cpu_bf16() is native
    assert resolve("auto", "cpu") == ("bf16" if native else "fp32")
    assert Predictor(FruitNet(TINY), device="cpu").precision == resolve("auto", "cpu")
    with pytest.raises(ValueError, match="precision must be one of auto, fp32, bf16"):
        resolve("fp16", "cpu")
