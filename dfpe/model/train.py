"""The training loop: AdamW, warm-up + cosine, weight EMA, per-epoch validation, checkpoints.

CPU by default, CUDA when present. Deterministic under ``seed`` on one device: the
augmentation draws come from ``(seed, epoch, index)`` and torch is seeded before the
network is built and before every epoch's shuffle.

Under ``torchrun`` (an initialised process group, :mod:`dfpe.model.distributed`) the same
loop runs as DistributedDataParallel: ``batch`` stays the global batch, each process takes
its share of every step's images, so the schedule, the iteration count and the checkpoint
do not depend on the number of processes (``resume`` works across a changed count).
"""

from __future__ import annotations

import copy
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from . import distributed
from .data import AugmentConfig, Sample, TrainDataset, collate
from .io import load_checkpoint, save_checkpoint
from .loss import compute_loss
from .network import FruitNet, NetConfig
from .precision import Precision, as_float, autocast


@dataclass
class TrainConfig:
    epochs: int = 30
    batch: int = 16
    size: int = 416  #: training crop (pixels, multiple of 32)
    lr: float = 3e-3
    weight_decay: float = 5e-4
    warmup_iters: int = 100
    ema_decay: float = 0.998
    seed: int = 0
    workers: int = 1
    device: str | None = None  #: None: CUDA if present, else CPU
    val_size: int = 640
    val_every: int = 1
    #: A last phase at a larger crop (e.g. 640 for the last epochs), 0 = none.
    final_size: int = 0
    final_epochs: int = 0
    threads: int | None = None  #: training threads; validation adds the loader workers' cores (idle then)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    time_limit_s: float | None = None  #: stop cleanly after this much training time
    precision: Precision = "fp32"  #: "bf16": bfloat16 autocast for the forward pass
    #: Keep decoded images in memory (MB, per loader process; 0 = decode every time).
    cache_mb: float = 0.0
    #: Write ``last.pt`` at most this often (seconds; 0 = every epoch) and at the end: a
    #: small project's epochs last a second, and a checkpoint per epoch cost a sixth of it.
    save_every_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return d


class EpochSampler(torch.utils.data.Sampler[int]):
    """A seeded shuffle per epoch whose indices carry the epoch (``epoch · n + i``), so that
    persistent workers draw that epoch's augmentation without being told.

    With ``world`` > 1 this process (``rank``) takes its slice of every global batch of
    ``batch`` images of the same shuffle: the processes' batches of one step together are the
    one process's batch. A short last batch is shared out in equal slices, the shortest
    padded from that batch (as DistributedSampler pads), so every process takes the same
    number of steps."""

    def __init__(self, n: int, seed: int, batch: int = 1, rank: int = 0, world: int = 1) -> None:
        if world > 1 and batch % world:
            raise ValueError(f"the batch ({batch}) must divide among the {world} processes")
        self.n, self.seed, self.epoch = n, seed, 0
        self.batch, self.rank, self.world = batch, rank, world

    def __len__(self) -> int:
        if self.world == 1:
            return self.n
        full, last = divmod(self.n, self.batch)
        return full * (self.batch // self.world) + -(-last // self.world)

    def __iter__(self):  # noqa: ANN204
        gen = torch.Generator().manual_seed(self.seed * 1000 + self.epoch)
        perm = torch.randperm(self.n, generator=gen)
        if self.world > 1:
            perm = self._share(perm)
        for i in perm.tolist():
            yield self.epoch * self.n + i

    def _share(self, perm: torch.Tensor) -> torch.Tensor:
        parts = []
        for start in range(0, self.n, self.batch):
            step = perm[start:start + self.batch]
            each = -(-len(step) // self.world)
            parts.append(step[torch.arange(self.rank * each, (self.rank + 1) * each) % len(step)])
        return torch.cat(parts) if parts else perm


def optimise(
    model: torch.nn.Module, opt: torch.optim.Optimizer, ema: ModelEMA, x: torch.Tensor,
    loss_fn: Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, dict[str, float]]],
    precision: Precision, device: torch.device | str,
) -> dict[str, float]:
    """One optimiser step (forward under ``precision``, float32 loss, clipped gradients, EMA
    update), shared by both stages' trainers; returns the loss parts and "loss"."""
    with autocast(precision, device):
        out = model(x.contiguous(memory_format=torch.channels_last))
    loss, parts = loss_fn(as_float(out))
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
    opt.step()
    ema.update(model)
    parts["loss"] = float(loss.detach())
    return parts


class ModelEMA:
    """Exponential moving average of weights (with Ultralytics' ramp-up of the decay)."""

    def __init__(self, model: torch.nn.Module, decay: float, updates: int = 0, ramp: float = 500.0) -> None:
        self.ema = copy.deepcopy(model).eval()
        for p in self.ema.parameters():
            p.requires_grad_(False)
        self.decay = decay
        self.updates = updates
        self.ramp = ramp  #: updates over which the decay rises to ``decay``

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / self.ramp))
        if isinstance(model, torch.nn.parallel.DistributedDataParallel):
            model = model.module  # the same weights on every process after the step
        msd = model.state_dict()
        for k, v in self.ema.state_dict().items():
            if v.dtype.is_floating_point:
                v.mul_(d).add_(msd[k].detach(), alpha=1 - d)
            else:
                v.copy_(msd[k])


def _lr_at(it: int, total: int, cfg: TrainConfig, elapsed_s: float = 0.0) -> float:
    """Linear warm-up, then cosine to 2 %. With a time limit, progress is whichever of
    iterations and time is further along, so the rate has annealed when time runs out."""
    if it < cfg.warmup_iters:
        return cfg.lr * (it + 1) / cfg.warmup_iters
    p = (it - cfg.warmup_iters) / max(total - cfg.warmup_iters, 1)
    if cfg.time_limit_s:
        p = max(p, elapsed_s / cfg.time_limit_s)
    return cfg.lr * cosine(p)


def cosine(p: float) -> float:
    """The schedule's factor at progress ``p`` (0 → 1): a half cosine from 1 down to 2 %."""
    return 0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(p, 1.0)))


def warmup_cosine(lr: float, step: int, p: float, warmup: int = 100) -> float:
    """Linear warm-up over ``warmup`` steps, then :func:`cosine` (the crop stages' schedule)."""
    return lr * min(1.0, (step + 1) / warmup) * cosine(p)


def train(
    train_samples: Sequence[Sample],
    val_samples: Sequence[Sample],
    out_dir: Path,
    cfg: TrainConfig,
    *,
    net: NetConfig | None = None,
    init: str | Path | None = None,
    resume: bool = False,
    meta: dict[str, Any] | None = None,
    validate: Callable[[FruitNet, Sequence[Sample]], dict[str, float]] | None = None,
    progress: bool = True,
    on_step: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Train and write ``last.pt`` (every epoch) and ``best.pt`` into ``out_dir``.

    ``init``: weights to start from (fine-tuning); ``resume``: continue ``out_dir/last.pt``;
    ``on_step`` hears every step (epoch, step, running loss) and every validation. Returns the history (per-epoch losses and validation metrics) and the wall time.
    Under a process group, rank 0 alone validates, reports and writes; the epoch's losses are
    the mean over the processes.
    """
    place = distributed.current()
    progress = progress and place.main
    if not place.main:
        on_step = None
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    model = FruitNet(net)
    #: A refiner stored with the initial weights travels on into every checkpoint of the run.
    carried: dict[str, Any] = {}
    if init is not None:
        blob = load_checkpoint(init)
        model = FruitNet(NetConfig.from_dict(blob["config"]))
        model.load_state_dict(blob["model"])
        if "refiner" in blob:
            carried["refiner"] = blob["refiner"]
    model.to(device, memory_format=torch.channels_last)  # ~15 % faster convolutions on CPU
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ema = ModelEMA(model, cfg.ema_decay)
    start_epoch, it, history, best = 0, 0, [], -math.inf
    last = out_dir / "last.pt"
    if resume:
        blob = load_checkpoint(last)
        model.load_state_dict(blob["train_model"])
        ema.ema.load_state_dict(blob["model"])
        ema.updates = blob["ema_updates"]
        opt.load_state_dict(blob["optimizer"])
        start_epoch, it, history, best = blob["epoch"] + 1, blob["iteration"], blob["history"], blob["best"]
        if "refiner" in blob:
            carried["refiner"] = blob["refiner"]
    net_step: torch.nn.Module = model
    if place.world > 1:  # after the weights are in place: DDP broadcasts rank 0's at the start
        net_step = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    across = distributed.mean_count if place.world > 1 else None  # the global batch's counts normalise the loss
    total_epochs = cfg.epochs + cfg.final_epochs
    sizes = [cfg.size] * cfg.epochs + [cfg.final_size or cfg.size] * cfg.final_epochs
    steps_per_epoch = {s: math.ceil(len(train_samples) / cfg.batch) for s in set(sizes)}
    total_iters = sum(steps_per_epoch[s] for s in sizes)
    t_start = time.perf_counter()
    elapsed_before = float(history[-1]["elapsed_s"]) if history else 0.0
    stopped_early = False
    last_saved = -math.inf
    loaders: dict[int, tuple[torch.utils.data.DataLoader, EpochSampler]] = {}
    for epoch in range(start_epoch, total_epochs):
        if sizes[epoch] not in loaders:
            # One loader per crop size, its workers kept for the whole run: re-forking workers
            # after the validation has started threads can deadlock, so workers are spawned.
            ds = TrainDataset(train_samples, sizes[epoch], cfg.seed, cfg.augment, model.config.stride, cfg.cache_mb)
            sampler = EpochSampler(len(ds), cfg.seed, cfg.batch, place.rank, place.world)
            loaders[sizes[epoch]] = (
                torch.utils.data.DataLoader(
                    ds, batch_size=cfg.batch // place.world, sampler=sampler, collate_fn=collate, num_workers=cfg.workers,
                    persistent_workers=cfg.workers > 0, multiprocessing_context="spawn" if cfg.workers > 0 else None,
                ),
                sampler,
            )
        loader, sampler = loaders[sizes[epoch]]
        sampler.epoch = epoch
        model.train()
        sums: dict[str, float] = {}
        n = 0
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{total_epochs} @{sizes[epoch]}", disable=not progress, leave=True)
        for batch in bar:
            batch = {k: v.to(device) for k, v in batch.items()}
            for g in opt.param_groups:
                g["lr"] = _lr_at(it, total_iters, cfg, elapsed_before + time.perf_counter() - t_start)
            parts = optimise(net_step, opt, ema, batch["image"], lambda out, b=batch: compute_loss(out, b, across), cfg.precision, device)
            it += 1
            n += 1
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
            bar.set_postfix(loss=f"{sums['loss'] / n:.3f}", heat=f"{sums['heat'] / n:.3f}", kp=f"{sums['kp'] / n:.4f}")
            if on_step is not None:
                on_step({"epoch": epoch + 1, "step": it, "loss": sums["loss"] / n})
            if cfg.time_limit_s and distributed.any_true(elapsed_before + time.perf_counter() - t_start > cfg.time_limit_s, device):
                stopped_early = True
                break
        means = {k: v / max(n, 1) for k, v in sums.items()}
        record: dict[str, Any] = {"epoch": epoch + 1, "size": sizes[epoch], **distributed.all_mean(means, device)}
        if validate is not None and val_samples and place.main and ((epoch + 1) % cfg.val_every == 0 or epoch + 1 == total_epochs or stopped_early):
            threads = torch.get_num_threads()
            torch.set_num_threads(min(threads + cfg.workers, os.cpu_count() or 1))
            try:
                record.update(validate(ema.ema, val_samples))
            finally:
                torch.set_num_threads(threads)
        record["elapsed_s"] = elapsed_before + time.perf_counter() - t_start
        history.append(record)
        if on_step is not None and "score" in record:
            on_step({"epoch": epoch + 1, "step": it, "loss": record["loss"], "validation": record})
        if progress:
            shown = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in record.items()}
            tqdm.write(f"epoch {epoch + 1}: {shown}")
        score = float(record.get("score", -record["loss"]))
        info = {**(meta or {}), "train_config": cfg.to_dict(), "history": history, **({"processes": place.world} if place.world > 1 else {})}
        train_state = {
            "train_model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "ema_updates": ema.updates,
            "epoch": epoch,
            "iteration": it,
            "history": history,
            "best": max(best, score),
        }
        final = stopped_early or epoch + 1 == total_epochs
        due = final or not cfg.save_every_s or time.perf_counter() - last_saved >= cfg.save_every_s
        if place.main and due:
            save_checkpoint(last, ema.ema, info, {**train_state, **carried})
            last_saved = time.perf_counter()
        if validate is None and cfg.save_every_s:
            # Throttled and unvalidated: no score worth keeping an epoch for, best is the last.
            best = max(best, score)
            if place.main and due:
                save_checkpoint(out_dir / "best.pt", ema.ema, info, carried or None)
        elif score > best:
            best = score
            if place.main:
                save_checkpoint(out_dir / "best.pt", ema.ema, info, carried or None)
        distributed.barrier()  # the others wait out rank 0's validation and writes
        if stopped_early:
            break
    return {"history": history, "wall_s": elapsed_before + time.perf_counter() - t_start, "stopped_early": stopped_early}
