"""Training the pole refiner on fruit crops of labelled images.

Every labelled fruit is cut once into a stored crop (:mod:`crops`), all held in memory as
uint8 (13,000 fruits ≈ 360 MB); batches are then made in torch, vectorised: a jittered box
plays the detector's box (the view is centred on it), the labels plus heavy-tailed noise
play the detector's stem and navel, a mirror keeps the slots, colour is jittered. The
noise is sized to the detector's measured errors (median ≈ 2 % of the box diagonal, a
tail to 8 % and beyond), so the refiner learns to correct the guesses it will be given.
Deterministic under a seed: every draw comes from one torch generator.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from . import crops
from .data import Sample, load_rgb
from .precision import Precision
from .refiner import PoleRefiner, RefinerConfig, without_body_head
from .train import ModelEMA, optimise, warmup_cosine

#: Detector-like errors drawn for the prior keypoints (per coordinate, fraction of the box
#: diagonal): Laplace of scale ``PRIOR_NOISE``, for a share ``PRIOR_OUTLIER`` of points
#: Laplace of scale ``PRIOR_OUTLIER_NOISE``.
PRIOR_NOISE = 0.013
PRIOR_OUTLIER = 0.3
PRIOR_OUTLIER_NOISE = 0.07
#: Box jitter: centre shift (fraction of the longer side, normal) and log-size (normal).
BOX_SHIFT = 0.03
BOX_LOG_SCALE = 0.06
LOSS_WEIGHTS = {"kp": 20.0, "heat": 0.2, "box": 40.0, "body": 40.0}
#: The heatmaps are also taught as distributions: cross-entropy against a Gaussian of this
#: standard deviation (heatmap cells) at the label, which gives every cell a gradient and
#: speeds up learning far beyond the coordinate loss alone (as DSNT's regulariser does).
HEAT_SIGMA_CELLS = 1.0


@dataclass
class CropBank:
    """Stored crops and their labels in stored-crop pixels."""

    images: Tensor  #: N×3×STORED×STORED uint8
    kps: Tensor  #: N×2×2
    state: Tensor  #: N×2 (2 visible, 1 occluded, 0 absent)
    boxes: Tensor  #: N×4
    #: N×4 the body box (bracts excluded; renders of v2 record it), the box where unknown
    body: Tensor | None = None
    has_body: Tensor | None = None  #: N bool: ``body`` is known

    def __post_init__(self) -> None:
        if self.body is None:
            self.body = self.boxes.clone()
        if self.has_body is None:
            self.has_body = torch.zeros(len(self.boxes), dtype=torch.bool)

    def __len__(self) -> int:
        return int(self.images.shape[0])


def build_bank(samples: Sequence[Sample], progress: bool = True, threads: int = 2) -> CropBank:
    """Cut every labelled fruit of ``samples`` (images read in a thread pool)."""
    from tqdm import tqdm

    def one(s: Sample) -> tuple[np.ndarray, ...]:
        img = load_rgb(s.image)
        st, origin, scale = crops.stored_crops(img, s.boxes)
        k = (np.nan_to_num(s.kps) - origin[:, None]) * scale[:, None, None]
        b = (s.boxes - np.tile(origin, 2)) * scale[:, None]
        body = s.extra.get("body_boxes")
        known = np.full(len(s), body is not None)
        body = b if body is None else (np.asarray(body, np.float64) - np.tile(origin, 2)) * scale[:, None]
        return st, k, s.kp_state, b, body, known

    with_fruit = [s for s in samples if len(s)]
    parts = []
    with ThreadPoolExecutor(max(threads, 1)) as pool:
        for p in tqdm(pool.map(one, with_fruit), total=len(with_fruit), desc="cutting fruit crops", unit="img", disable=not progress):
            parts.append(p)
    if not parts:
        raise ValueError("no labelled fruits to train the refiner on")
    cat = [np.concatenate([p[j] for p in parts]) for j in range(6)]
    return CropBank(
        torch.from_numpy(cat[0]).permute(0, 3, 1, 2).contiguous(),
        torch.from_numpy(cat[1]).float(),
        torch.from_numpy(cat[2].astype(np.int64)),
        torch.from_numpy(cat[3]).float(),
        torch.from_numpy(cat[4]).float(),
        torch.from_numpy(cat[5].astype(bool)),
    )


def _flip_boxes(b: Tensor, flip: Tensor) -> Tensor:
    """Corners mapped into a mirrored view have x1 > x2: they trade places."""
    swapped = torch.stack([b[:, 2], b[:, 1], b[:, 0], b[:, 3]], dim=1)
    return torch.where(flip[:, None], swapped, b)


def make_batch(bank: CropBank, idx: Tensor, gen: torch.Generator, augment: bool = True) -> dict[str, Tensor]:
    """Refiner inputs and targets for the fruits ``idx`` of ``bank``, in view pixels."""
    n = len(idx)
    box = bank.boxes[idx]
    wh = box[:, 2:] - box[:, :2]
    centre = (box[:, :2] + box[:, 2:]) / 2
    diag = wh.norm(dim=1)

    def randn(*shape: int) -> Tensor:
        return torch.randn(*shape, generator=gen)

    def laplace(*shape: int) -> Tensor:
        u = torch.rand(*shape, generator=gen) - 0.5
        return -torch.sign(u) * torch.log1p(-2 * u.abs().clamp(max=0.4999999))

    # The simulated detection: a jittered box and noisy poles.
    det_c = centre + randn(n, 2) * BOX_SHIFT * wh.max(1, keepdim=True).values
    det_wh = wh * torch.exp(randn(n, 2) * BOX_LOG_SCALE)
    det_box = torch.cat([det_c - det_wh / 2, det_c + det_wh / 2], dim=1)
    scale = torch.where(torch.rand(n, 2, 1, generator=gen) < PRIOR_OUTLIER, PRIOR_OUTLIER_NOISE, PRIOR_NOISE)
    det_kps = bank.kps[idx] + laplace(n, 2, 2) * scale * diag[:, None, None]
    flip = torch.rand(n, generator=gen) < 0.5 if augment else torch.zeros(n, dtype=torch.bool)
    side = crops.CONTEXT * det_wh.max(1).values

    img = crops.views(bank.images[idx].float().div_(255.0), det_c, side, flip)
    if augment:  # brightness, contrast, saturation
        gray = img.mean(1, keepdim=True)
        img = gray + (img - gray) * (0.6 + 0.8 * torch.rand(n, 1, 1, 1, generator=gen))
        mean = img.mean((1, 2, 3), keepdim=True)
        img = mean + (img - mean) * (0.75 + 0.5 * torch.rand(n, 1, 1, 1, generator=gen))
        img = (img * (0.75 + 0.5 * torch.rand(n, 1, 1, 1, generator=gen))).clamp_(0, 1)

    def view(p: Tensor) -> Tensor:
        q = crops.to_view(p.double().numpy(), det_c.double().numpy(), side.double().numpy(), flip.numpy())
        return torch.from_numpy(q).float()

    prior_kps = view(det_kps)
    prior_box = _flip_boxes(view(det_box.reshape(n, 2, 2)).reshape(n, 4), flip)
    gt_box = _flip_boxes(view(box.reshape(n, 2, 2)).reshape(n, 4), flip)
    gt_body = _flip_boxes(view(bank.body[idx].reshape(n, 2, 2)).reshape(n, 4), flip)
    x = torch.cat([img, crops.prior_maps(prior_kps, prior_box)], dim=1)
    return {
        "x": x,
        "kps": view(bank.kps[idx]),
        "state": bank.state[idx],
        "box": gt_box,
        "body": gt_body,
        "has_body": bank.has_body[idx],
        "prior_box": prior_box,
        "prior_kps": prior_kps,
        "flip": flip,
    }


def refiner_loss(out: dict[str, Tensor], b: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
    """L1 on poles and box (view pixels / SIZE), and the heatmaps' cross-entropy."""
    lab = (b["state"] > 0).float()
    kp = ((out["kps"] - b["kps"]).abs().sum(-1) * lab).sum() / lab.sum().clamp(min=1) / crops.SIZE
    prob = out["prob"]
    ww = prob.shape[3]
    cell = crops.SIZE / ww
    g = (torch.arange(ww, dtype=prob.dtype) + 0.5) * cell
    d2 = (g[None, None, None, :] - b["kps"][..., 0, None, None]) ** 2 + (g[None, None, :, None] - b["kps"][..., 1, None, None]) ** 2
    target = torch.softmax(-d2.reshape(*d2.shape[:2], -1) / (2 * (HEAT_SIGMA_CELLS * cell) ** 2), -1)
    ce = -(target * torch.log(prob.reshape(*prob.shape[:2], -1).clamp(min=1e-8))).sum(-1)
    heat = (ce * lab).sum() / lab.sum().clamp(min=1)
    box = (out["box"] - b["box"]).abs().mean() / crops.SIZE
    parts = {"kp": kp, "heat": heat, "box": box}
    if "body" in out:  # only where the body box is known (renders of v2)
        known = b["has_body"].float()
        parts["body"] = ((out["body"] - b["body"]).abs().mean(1) * known).sum() / known.sum().clamp(min=1) / crops.SIZE
    loss = sum(LOSS_WEIGHTS[k] * v for k, v in parts.items())
    return loss, {k: float(v.detach()) for k, v in parts.items()}


@torch.no_grad()
def evaluate_bank(model: PoleRefiner, bank: CropBank, seed: int = 0, batch: int = 256) -> dict[str, float]:
    """Crop-level validation on simulated detections (fixed draws): pole error as a fraction
    of the box diagonal (and the guesses' error), the share of fruits at tight OKS ≥ 0.5,
    box IoU (and the guessed boxes')."""
    from dfpe.metrics import TIGHT_SIGMA

    model.eval()
    gen = torch.Generator().manual_seed(seed)
    errs, oks, prior_errs, ious, prior_ious, body_ious = [], [], [], [], [], []
    for i in range(0, len(bank), batch):
        idx = torch.arange(i, min(i + batch, len(bank)))
        b = make_batch(bank, idx, gen, augment=False)
        out = model(b["x"])
        wh = b["box"][:, 2:] - b["box"][:, :2]
        diag = wh.norm(dim=1, keepdim=True)
        lab = b["state"] > 0
        d = (out["kps"] - b["kps"]).norm(dim=-1)
        errs.append((d / diag)[lab])
        prior_errs.append(((b["prior_kps"] - b["kps"]).norm(dim=-1) / diag)[lab])
        e = torch.exp(-(d**2) / (2 * (2 * TIGHT_SIGMA) ** 2 * wh.prod(1, keepdim=True)))
        oks.append((e * lab).sum(1) / lab.sum(1).clamp(min=1))
        ious.append(_iou(out["box"], b["box"]))
        prior_ious.append(_iou(b["prior_box"], b["box"]))
        if "body" in out and b["has_body"].any():
            body_ious.append(_iou(out["body"], b["body"])[b["has_body"]])
    err, prior = torch.cat(errs), torch.cat(prior_errs)
    extra = {"body_iou": float(torch.cat(body_ious).mean())} if body_ious else {}
    return {
        **extra,
        "kp_err_median": float(err.median()),
        "kp_err_p95": float(torch.quantile(err, 0.95)),
        "prior_err_median": float(prior.median()),
        "oks50": float((torch.cat(oks) >= 0.5).float().mean()),
        "box_iou": float(torch.cat(ious).mean()),
        "prior_box_iou": float(torch.cat(prior_ious).mean()),
    }


def _iou(a: Tensor, b: Tensor) -> Tensor:
    wh = (torch.minimum(a[:, 2:], b[:, 2:]) - torch.maximum(a[:, :2], b[:, :2])).clamp(min=0)
    inter = wh.prod(1)
    area = lambda x: (x[:, 2:] - x[:, :2]).clamp(min=0).prod(1)  # noqa: E731
    return inter / (area(a) + area(b) - inter).clamp(min=1e-9)


@dataclass(frozen=True)
class RefinerTrainConfig:
    batch: int = 64
    lr: float = 3e-3
    weight_decay: float = 5e-4
    seed: int = 0
    time_limit_s: float = 540.0
    max_steps: int | None = None
    val_every_s: float = 90.0
    ema_decay: float = 0.999
    threads: int | None = None
    precision: Precision = "fp32"  #: "bf16": bfloat16 autocast for the forward pass

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def train_refiner(
    train_bank: CropBank,
    val_bank: CropBank | None,
    cfg: RefinerTrainConfig,
    *,
    init: PoleRefiner | None = None,
    progress: bool = True,
    on_step: Callable[[dict[str, Any]], None] | None = None,
) -> tuple[PoleRefiner, list[dict[str, float]]]:
    """AdamW with warm-up and a cosine over the time limit; returns the best EMA weights
    (by validation tight-OKS share plus box IoU, else the last) and the history."""
    from tqdm import tqdm

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    # A body head only where the data know the body box (renders of v2). Fine-tuned on labels
    # without one (a project's, renders of v1), the starting weights' head would go on reading
    # the body of the domain it learnt, never corrected: on 50 labelled v1 renders (diagnostic
    # seed 20261821) it took the yaw median from 2.9° to 10.3° and, through the hidden pole
    # mirrored about its centre, tight keypoint mAP50 from 0.805 to 0.750. Without it the
    # pose is read from the box, the labels' own convention.
    knows_body = bool(train_bank.has_body.any())
    if init is None:
        model = PoleRefiner(RefinerConfig(body=knows_body))
    else:
        model = init if knows_body else without_body_head(init)
    model.train()
    ema = ModelEMA(model, cfg.ema_decay, ramp=200.0)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    history: list[dict[str, float]] = []
    best, best_state = -math.inf, copy.deepcopy(ema.ema.state_dict())
    t0 = time.perf_counter()
    last_val = t0
    step, sums, count = 0, {}, 0
    warmup = 100
    bar = tqdm(desc="refiner", unit="step", disable=not progress, total=cfg.max_steps)
    while True:
        elapsed = time.perf_counter() - t0
        done = elapsed >= cfg.time_limit_s or (cfg.max_steps is not None and step >= cfg.max_steps)
        if done or (val_bank is not None and time.perf_counter() - last_val >= cfg.val_every_s):
            rec: dict[str, float] = {"step": step, "elapsed_s": elapsed, **{k: v / max(count, 1) for k, v in sums.items()}}
            if val_bank is not None:
                rec.update(evaluate_bank(ema.ema, val_bank))
            history.append(rec)
            score = rec.get("oks50", -rec.get("loss", 0.0)) + rec.get("box_iou", 0.0) + rec.get("body_iou", 0.0)
            if score > best:
                best, best_state = score, copy.deepcopy(ema.ema.state_dict())
            if progress:
                tqdm.write("refiner " + ", ".join(f"{k} {v:.4g}" for k, v in rec.items()))
            sums, count, last_val = {}, 0, time.perf_counter()
            if done:
                break
        p = max(step / cfg.max_steps if cfg.max_steps else 0.0, elapsed / cfg.time_limit_s)
        lr = warmup_cosine(cfg.lr, step, p, warmup)
        for g in opt.param_groups:
            g["lr"] = lr
        idx = torch.randint(len(train_bank), (cfg.batch,), generator=gen)
        b = make_batch(train_bank, idx, gen)
        parts = optimise(model, opt, ema, b["x"], lambda out, b=b: refiner_loss(out, b), cfg.precision, "cpu")
        step += 1
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + v
        count += 1
        bar.update(1)
        bar.set_postfix(loss=f"{sums['loss'] / count:.3f}", kp=f"{sums['kp'] / count:.4f}")
        if on_step is not None:
            on_step({"step": step, "loss": sums["loss"] / count})
    bar.close()
    ema.ema.load_state_dict(best_state)
    return ema.ema, history


def save_with_refiner(detector: str | Path, refiner: PoleRefiner, path: Path, meta: dict[str, Any]) -> None:
    """A detector checkpoint with the refiner added: one file holds both stages."""
    from .io import load_model, save_checkpoint

    model, det_meta = load_model(detector)
    blob = {"config": refiner.config.to_dict(), "model": refiner.state_dict(), "meta": meta}
    save_checkpoint(path, model, det_meta, extra={"refiner": blob})
