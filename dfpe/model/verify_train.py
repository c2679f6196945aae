"""Training the fruit verifier on the detector's own detections of labelled images.

Mining: the detector (with its refiner) predicts every training image; a detection on a
labelled fruit (IoU ≥ 0.5, the most confident one per fruit) is a positive, one on no
labelled fruit a negative (an unripe fruit, a bract, a patch of background), a second box
on an already matched fruit neither (NMS and suppression decide those, not appearance).
Every labelled box is a positive too, so fruits the detector misses still teach. The crops
are cut once (:mod:`crops`) and held in memory as uint8 (and may be kept on disk, so that
a retrain skips the mining); batches are jittered views of them, as for the refiner, and
may have the camera's faults drawn on some (:func:`camera_views`), or the images may be mined
with the detector's faults on them (:func:`degraded_images`); the shipped verifier has
neither: each let blurred fruit through and smoothed grain too (BENCHMARKS.md). Deterministic
under a seed.
"""

from __future__ import annotations

import copy
import hashlib
import math
import pickle
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor
from torch.nn import functional as F

from dfpe.metrics import iou_matrix

from . import crops
from .data import Sample, load_rgb
from .refine_train import RefinerTrainConfig
from .train import ModelEMA, optimise, warmup_cosine
from .verifier import FruitVerifier, VerifierConfig

#: A detection is on a labelled fruit at this IoU (the box mAP's first threshold).
MATCH_IOU = 0.5
#: Detections below this score are not mined (the verifier never sees them at prediction).
MINE_SCORE = 0.1
#: View jitter: centre shift (fraction of the longer side, normal) and log-size (normal);
#: a little wider than the refiner's, the detector's boxes being the verifier's input.
BOX_SHIFT = 0.04
BOX_LOG_SCALE = 0.08
#: Camera faults on views, as fractions of the fruit's longer side in the view (defocus σ)
#: or of full scale: the ranges of the detector's own ``--camera`` draws (data.AugmentConfig),
#: the defocus carried over from the detector's view to the fruit's size.
DEFOCUS_FRAC = (0.01, 0.1)
CONTRAST_SPAN = (0.15, 1.0)
NOISE_SIGMA = (0.01, 0.08)
#: Widest defocus kernel (taps): ±3 σ at the largest σ in the 64-px view.
_KERNEL = 31


@dataclass
class VerifierBank:
    images: Tensor  #: N×3×STORED×STORED uint8
    boxes: Tensor  #: N×4 in stored-crop pixels
    positive: Tensor  #: N bool

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def counts(self) -> tuple[int, int]:
        pos = int(self.positive.sum())
        return pos, len(self) - pos


def label_detections(det_boxes: NDArray[np.float64], scores: NDArray[np.float64], labels: NDArray[np.float64]) -> NDArray[np.int8]:
    """Per detection: 1 on a labelled fruit (the most confident box of each), 0 on none,
    -1 a further box on a matched fruit."""
    out = np.zeros(len(det_boxes), np.int8)
    if len(det_boxes) == 0 or len(labels) == 0:
        return out
    m = iou_matrix(det_boxes, labels)
    taken = np.zeros(len(labels), bool)
    for j in np.argsort(-scores, kind="stable"):
        hits = np.flatnonzero(m[j] >= MATCH_IOU)
        free = hits[~taken[hits]]
        if len(free):
            taken[free[np.argmax(m[j, free])]] = True
            out[j] = 1
        elif len(hits):
            out[j] = -1
    return out


Degrade = Callable[[NDArray[np.uint8], int], NDArray[np.uint8]]


def degraded_images(p: float, seed: int, max_side: int, condition: Any = None) -> Degrade:
    """Image ``i`` with the detector's camera faults (:func:`data.camera_faults`, each with
    probability ``p``, drawn from ``seed`` and ``i``) and then conditioned as the Predictor
    conditions its input (``condition``: its ConditionSettings), which is what the verifier
    sees at prediction: a noisy photo arrives smoothed."""
    from .condition import condition as condition_image
    from .data import AugmentConfig, camera_faults

    cfg = AugmentConfig(camera=p)

    def degrade(img: NDArray[np.uint8], i: int) -> NDArray[np.uint8]:
        out = camera_faults(img, np.random.default_rng([seed, i]), cfg)
        return condition_image(out, condition, max_side) if condition is not None else out

    return degrade


def mine(predict: Callable[[list[NDArray[np.uint8]]], list[Any]], samples: Sequence[Sample], progress: bool = True,
         degrade: Degrade | None = None) -> VerifierBank:
    """Cut the crops of every mined detection and labelled box of ``samples`` (each image
    first passed through ``degrade`` with its index, when given)."""
    from tqdm import tqdm

    imgs, boxes, pos = [], [], []
    for i, s in enumerate(tqdm(samples, desc="mining detections", unit="img", disable=not progress)):
        img = load_rgb(s.image)
        if degrade is not None:
            img = degrade(img, i)
        det = predict([img])[0]
        keep = det.scores >= MINE_SCORE
        flags = label_detections(det.boxes[keep], det.scores[keep], s.boxes)
        use = flags >= 0
        cand = np.concatenate([det.boxes[keep][use], s.boxes])
        if len(cand) == 0:
            continue
        st, origin, scale = crops.stored_crops(img, cand)
        imgs.append(st)
        boxes.append((cand - np.tile(origin, 2)) * scale[:, None])
        pos.append(np.concatenate([flags[use] == 1, np.ones(len(s.boxes), bool)]))
    if not imgs:
        raise ValueError("no detections or labelled fruits to train the verifier on")
    return VerifierBank(
        torch.from_numpy(np.concatenate(imgs)).permute(0, 3, 1, 2).contiguous(),
        torch.from_numpy(np.concatenate(boxes)).float(),
        torch.from_numpy(np.concatenate(pos)),
    )


Faults = tuple[float, float, float]  #: probabilities of defocus, a flat exposure, sensor noise


def camera_views(img: Tensor, gen: torch.Generator, p: Faults) -> Tensor:
    """Defocus, a flat exposure and sensor noise on N×3×S×S views in [0, 1], each drawn
    with its probability in ``p`` per view (the draws are made whatever ``p``, so that the
    rest of a batch does not depend on it)."""
    n, _, side, _ = img.shape
    u = torch.rand(n, 3, generator=gen)
    fruit = side / crops.CONTEXT
    sigma = torch.empty(n).uniform_(*DEFOCUS_FRAC, generator=gen) * fruit
    span = torch.empty(n).uniform_(*CONTRAST_SPAN, generator=gen)
    low = torch.rand(n, generator=gen) * (1 - span)
    noise_sd = torch.empty(n).uniform_(*NOISE_SIGMA, generator=gen)
    noise = torch.randn(img.shape, generator=gen)
    blur = u[:, 0] < p[0]
    if blur.any():
        sel = img[blur]
        taps = torch.arange(_KERNEL, dtype=torch.float32) - _KERNEL // 2
        k = torch.exp(-0.5 * (taps[None] / sigma[blur, None]) ** 2)
        k = (k / k.sum(1, keepdim=True)).repeat_interleave(3, 0)  # one kernel per channel
        m = len(sel)
        x = sel.reshape(1, 3 * m, side, side)
        r = _KERNEL // 2
        x = F.conv2d(F.pad(x, (r, r, r, r), mode="replicate"), k[:, None, None, :], groups=3 * m)
        x = F.conv2d(x, k[:, None, :, None], groups=3 * m)
        img = img.clone()
        img[blur] = x.reshape(m, 3, side, side)
    flat = (u[:, 1] < p[1]).float()[:, None, None, None]
    img = img * (1 - flat + flat * span[:, None, None, None]) + flat * low[:, None, None, None]
    noisy = (u[:, 2] < p[2]).float()[:, None, None, None]
    return (img + noisy * noise_sd[:, None, None, None] * noise).clamp_(0, 1)


def mining_key(weights: Path, samples: Sequence[Sample], extra: str = "") -> str:
    """What a mined bank depends on: the weights' bytes, the images and their labelled boxes
    (and ``extra``: how the images were degraded)."""
    h = hashlib.sha256(extra.encode())
    with open(weights, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    h.update(repr(MINE_SCORE).encode())
    for s in samples:
        h.update(str(s.image).encode())
        h.update(np.ascontiguousarray(s.boxes, np.float64).tobytes())
    return h.hexdigest()


def save_bank(bank: VerifierBank, path: Path, key: str) -> None:
    """Written whole or not at all (a temporary file renamed into place)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"key": key, "images": bank.images, "boxes": bank.boxes, "positive": bank.positive}, tmp)
    tmp.replace(path)


def load_bank(path: Path, key: str) -> VerifierBank | None:
    """The bank kept at ``path`` if it was mined from the same weights and labelled images
    (None for another's, or for a file that cannot be read: it is mined again)."""
    if not path.is_file():
        return None
    try:
        blob = torch.load(path, weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError):
        return None
    if not isinstance(blob, dict) or blob.get("key") != key:
        return None
    return VerifierBank(blob["images"], blob["boxes"], blob["positive"])


def mined(predict: Callable[[list[NDArray[np.uint8]]], list[Any]], samples: Sequence[Sample], weights: Path,
          keep: Path | None, progress: bool = True, degrade: Degrade | None = None, degrade_key: str = "") -> tuple[VerifierBank, bool]:
    """:func:`mine`, or the bank kept at ``keep`` from the same inputs (``degrade_key`` names
    ``degrade``); True when reused."""
    if keep is None:
        return mine(predict, samples, progress, degrade), False
    key = mining_key(weights, samples, degrade_key)
    if (bank := load_bank(keep, key)) is not None:
        return bank, True
    bank = mine(predict, samples, progress, degrade)
    save_bank(bank, keep, key)
    return bank, False


def make_batch(bank: VerifierBank, idx: Tensor, gen: torch.Generator, augment: bool = True,
               camera: Faults = (0.0, 0.0, 0.0)) -> tuple[Tensor, Tensor]:
    """Views of the crops ``idx`` (jittered, mirrored, colour-shifted and, with the
    probabilities ``camera``, degraded where ``augment``) and their targets."""
    n = len(idx)
    box = bank.boxes[idx]
    wh = box[:, 2:] - box[:, :2]
    centre = (box[:, :2] + box[:, 2:]) / 2
    if augment:
        centre = centre + torch.randn(n, 2, generator=gen) * BOX_SHIFT * wh.max(1, keepdim=True).values
        wh = wh * torch.exp(torch.randn(n, 2, generator=gen) * BOX_LOG_SCALE)
    flip = torch.rand(n, generator=gen) < 0.5 if augment else torch.zeros(n, dtype=torch.bool)
    img = crops.views(bank.images[idx].float().div_(255.0), centre, crops.CONTEXT * wh.max(1).values, flip)
    if augment:
        gray = img.mean(1, keepdim=True)
        img = gray + (img - gray) * (0.6 + 0.8 * torch.rand(n, 1, 1, 1, generator=gen))
        mean = img.mean((1, 2, 3), keepdim=True)
        img = mean + (img - mean) * (0.6 + 0.7 * torch.rand(n, 1, 1, 1, generator=gen))
        img = (img * (0.7 + 0.6 * torch.rand(n, 1, 1, 1, generator=gen))).clamp_(0, 1)
        if any(q > 0 for q in camera):
            img = camera_views(img, gen, camera)
    return img, bank.positive[idx].float()


def _balanced_bce(logits: Tensor, target: Tensor) -> Tensor:
    """Positives and negatives weigh the same whatever their numbers in the batch."""
    w = torch.where(target > 0, 0.5 / target.sum().clamp(min=1), 0.5 / (1 - target).sum().clamp(min=1))
    return (F.binary_cross_entropy_with_logits(logits, target, reduction="none") * w).sum()


@torch.no_grad()
def evaluate_bank(model: FruitVerifier, bank: VerifierBank, batch: int = 256) -> dict[str, float]:
    """Balanced accuracy, balanced loss and the share of negatives left at 98 % of the
    positives (what matters: fewer false boxes for nearly every fruit kept)."""
    model.eval()
    gen = torch.Generator().manual_seed(0)
    logits, targets = [], []
    for i in range(0, len(bank), batch):
        x, t = make_batch(bank, torch.arange(i, min(i + batch, len(bank))), gen, augment=False)
        logits.append(model(x))
        targets.append(t)
    z, t = torch.cat(logits), torch.cat(targets)
    pos, neg = z[t > 0], z[t == 0]
    rec: dict[str, float] = {"val_loss": float(_balanced_bce(z, t))}
    if len(pos) and len(neg):
        rec["balanced_acc"] = float(((pos > 0).float().mean() + (neg <= 0).float().mean()) / 2)
        cut = torch.quantile(pos, 0.02)
        rec["neg_left_at_98"] = float((neg >= cut).float().mean())
    return rec


@dataclass(frozen=True)
class VerifierTrainConfig(RefinerTrainConfig):
    """The refiner's training settings (both are crop stages), with the verifier's budget."""

    time_limit_s: float = 480.0
    val_every_s: float = 60.0
    #: Probabilities of the camera faults on a training view: defocus, a flat exposure,
    #: sensor noise (see :func:`camera_views`).
    camera: Faults = (0.0, 0.0, 0.0)


def train_verifier(
    train_bank: VerifierBank, val_bank: VerifierBank | None, cfg: VerifierTrainConfig, *,
    init: FruitVerifier | None = None, progress: bool = True,
    on_step: Callable[[dict[str, Any]], None] | None = None,
) -> tuple[FruitVerifier, list[dict[str, float]]]:
    """AdamW, warm-up and a cosine over the time limit; the EMA weights with the fewest
    negatives left at 98 % of the positives on ``val_bank`` (else the last)."""
    from tqdm import tqdm

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    model = init if init is not None else FruitVerifier(VerifierConfig())
    model.train()
    ema = ModelEMA(model, cfg.ema_decay, ramp=200.0)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    history: list[dict[str, float]] = []
    best, best_state = math.inf, copy.deepcopy(ema.ema.state_dict())
    t0 = last_val = time.perf_counter()
    step, loss_sum, count = 0, 0.0, 0
    bar = tqdm(desc="verifier", unit="step", disable=not progress, total=cfg.max_steps)
    while True:
        elapsed = time.perf_counter() - t0
        done = elapsed >= cfg.time_limit_s or (cfg.max_steps is not None and step >= cfg.max_steps)
        if done or (val_bank is not None and time.perf_counter() - last_val >= cfg.val_every_s):
            rec: dict[str, float] = {"step": step, "elapsed_s": elapsed, "loss": loss_sum / max(count, 1)}
            if val_bank is not None:
                rec.update(evaluate_bank(ema.ema, val_bank))
            history.append(rec)
            key = rec.get("neg_left_at_98", rec.get("val_loss", rec["loss"]))
            if key <= best:
                best, best_state = key, copy.deepcopy(ema.ema.state_dict())
            if progress:
                tqdm.write("verifier " + ", ".join(f"{k} {v:.4g}" for k, v in rec.items()))
            loss_sum, count, last_val = 0.0, 0, time.perf_counter()
            if done:
                break
        p = max(step / cfg.max_steps if cfg.max_steps else 0.0, elapsed / cfg.time_limit_s)
        for g in opt.param_groups:
            g["lr"] = warmup_cosine(cfg.lr, step, p)
        # Half positives, half negatives in every batch, whatever the bank's balance.
        idx = _balanced_draw(train_bank, cfg.batch, gen)
        x, t = make_batch(train_bank, idx, gen, camera=cfg.camera)
        parts = optimise(model, opt, ema, x, lambda z, t=t: (_balanced_bce(z, t), {}), cfg.precision, "cpu")
        step += 1
        loss_sum += parts["loss"]
        count += 1
        bar.update(1)
        bar.set_postfix(loss=f"{loss_sum / count:.3f}")
        if on_step is not None:
            on_step({"step": step, "loss": loss_sum / count})
    bar.close()
    ema.ema.load_state_dict(best_state)
    return ema.ema, history


def _balanced_draw(bank: VerifierBank, n: int, gen: torch.Generator) -> Tensor:
    pos = torch.nonzero(bank.positive).flatten()
    neg = torch.nonzero(~bank.positive).flatten()
    if len(pos) == 0 or len(neg) == 0:
        return torch.randint(len(bank), (n,), generator=gen)
    half = n // 2
    return torch.cat([pos[torch.randint(len(pos), (half,), generator=gen)], neg[torch.randint(len(neg), (n - half,), generator=gen)]])


def save_with_verifier(weights: str | Path, verifier: FruitVerifier, path: Path, meta: dict[str, Any]) -> None:
    """``weights`` (a detector, with its refiner if it has one) with the verifier added."""
    from .io import load_checkpoint, save_checkpoint, load_model

    blob = load_checkpoint(weights)
    model, det_meta = load_model(weights)
    extra = {k: v for k, v in blob.items() if k not in ("format", "config", "model", "meta")}
    extra["verifier"] = {"config": verifier.config.to_dict(), "model": verifier.state_dict(), "meta": meta}
    save_checkpoint(path, model, det_meta, extra=extra)
