"""Fine-tune on a project's own labels, both stages in one call, and register the result.

What ``dfpe train PROJECT --register NAME`` and the app's "Train on this project" run. The
labels are the project's consensus-else-latest annotations; a held-out split, decided by
each image's SHA-256 alone, is never trained on and gives the figures before and after, so
a team sees what its labels bought. The time budget is split between the detector and the
pole refiner; every step reports progress through ``on_progress``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dfpe.errors import DfpeError

from .data import Sample, sample_from_annotation

if TYPE_CHECKING:
    from dfpe.store import Project

Progress = Callable[[dict[str, Any]], None]


class FinetuneError(DfpeError):
    """Why a fine-tune cannot start: too few labelled images, or weights it cannot train."""


@dataclass(frozen=True)
class FinetuneConfig:
    init: str = "default"
    time_limit_s: float = 600.0
    #: Share of the budget for the refiner (the rest trains the detector).
    refiner_share: float = 0.3
    #: Share of the labelled images held out (by SHA-256), at least ``min_heldout``; 0 and 0
    #: train on every image (for a caller that measures on held-out data of its own).
    heldout_fraction: float = 0.2
    min_heldout: int = 2
    batch: int = 16
    size: int = 128
    lr: float = 1e-3
    seed: int = 0
    threads: int | None = None
    precision: str = "fp32"
    which: str = "consensus"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class ProjectSamples:
    train: list[Sample]
    heldout: list[Sample]
    heldout_sha256: list[str]


def _hash_rank(sha: str, seed: int) -> float:
    import hashlib

    return int.from_bytes(hashlib.sha256(f"{seed}:{sha}".encode()).digest()[:8], "big") / 2.0**64


def project_samples(project: Project, cfg: FinetuneConfig) -> ProjectSamples:
    """The project's labelled images, split by their SHA-256 (so moving or renaming an image
    never moves it across the split); a small project still holds ``min_heldout`` out."""
    items = []
    for it in project.export_items(which=cfg.which):
        s = sample_from_annotation(it.abs_path, it.annotation())
        s.extra["size"] = (it.height, it.width)  # lets a JPEG be decoded already shrunk
        items.append((it.sha256, s))
    if len(items) < cfg.min_heldout + 2:
        raise FinetuneError(
            f"{project.root}: {len(items)} labelled images; training needs at least {cfg.min_heldout + 2} "
            f"({cfg.min_heldout} are held out to measure the result)")
    ranked = sorted(items, key=lambda t: _hash_rank(t[0], cfg.seed))
    n_held = max(cfg.min_heldout, int(round(cfg.heldout_fraction * len(items))))
    held, train = ranked[:n_held], ranked[n_held:]
    return ProjectSamples([s for _, s in train], [s for _, s in held], sorted(sha for sha, _ in held))


def heldout_figures(report: dict[str, Any]) -> dict[str, float]:
    """The handful of numbers a labeller reads: box recall, tight keypoint mAP50, orientation,
    roll and yaw errors (against the labels' own pose)."""
    a, mt = report["angles"], report["matched"]
    return {
        "box_recall": float(mt["recall"]),
        "box_mAP50": float(report["box"]["mAP50"]),
        "kp_mAP50_tight": float(report["pose_tight"]["mAP50"]),
        "orientation_accuracy": float(mt["orientation_accuracy"]),
        "roll_median_deg": float(a["roll_deg"]["median"]),
        "yaw_median_deg": float(a["yaw_deg"]["median"]),
        "yaw_p95_deg": float(a["yaw_deg"]["p95"]),
    }


def evaluate_on(model: str | Path, samples: Sequence[Sample], conf: float = 0.3) -> dict[str, float]:
    from .evaluate import evaluate_model
    from .predict import Predictor

    pred = Predictor(model, score_threshold=0.001, precision="fp32")
    return heldout_figures(evaluate_model(pred, samples, progress=False, conf=conf))


def finetune_project(
    project: Project,
    out_dir: Path,
    cfg: FinetuneConfig,
    *,
    register: str | None = None,
    actor: str | None = None,
    on_progress: Progress | None = None,
    command: str | None = None,
) -> dict[str, Any]:
    """Fine-tune ``cfg.init`` on the project; write ``out_dir/model.pt`` (both stages) and the
    before/after plot; register it as ``register``. Returns the summary."""
    import torch

    from dfpe.store.modelstore import file_sha256

    from .data import AugmentConfig
    from .io import load_model, load_refiner
    from .refine_train import RefinerTrainConfig, build_bank, save_with_refiner, train_refiner
    from .registry import resolve_ref
    from .train import TrainConfig, train

    emit = on_progress or (lambda _e: None)
    t0 = time.perf_counter()
    init = resolve_ref(cfg.init, project)
    if init.kind != "dfpe":
        raise FinetuneError(f"{init.path}: only DFPE weights can be fine-tuned here (this is {init.kind}); "
                                "train a YOLO model with `dfpe export --to yolo` and `yolo pose train`")
    if register is not None and project.model(register) is not None:
        from dfpe.store import ModelNameError

        raise ModelNameError(f"a model named {register!r} is already registered in {project.root} (choose another name)")
    data = project_samples(project, cfg)
    emit({"stage": "evaluate", "what": "before", "fraction": 0.0, "elapsed_s": 0.0,
          "train_images": len(data.train), "heldout_images": len(data.heldout)})
    before = evaluate_on(init.path, data.heldout) if data.heldout else {}
    eval_s = time.perf_counter() - t0  # the closing evaluation will take about as long

    def left() -> float:
        return cfg.time_limit_s - (time.perf_counter() - t0) - eval_s

    _, meta = load_model(init.path)
    band = meta.get("fruit_px")
    fruit_px = (float(band[0]), float(band[1])) if band else None
    det_budget = max(5.0, left() * (1.0 - cfg.refiner_share))
    # No validation: the held-out images must not choose the checkpoint either, so the run
    # keeps its last EMA weights (the time budget, not a score, ends it).
    tcfg = TrainConfig(
        epochs=100_000, batch=cfg.batch, size=cfg.size, lr=cfg.lr, seed=cfg.seed, workers=0, threads=cfg.threads,
        warmup_iters=20, precision=cfg.precision, time_limit_s=det_budget,  # type: ignore[arg-type]
        cache_mb=1024.0, save_every_s=60.0,
        augment=AugmentConfig(**({"fruit_centred": 1.0, "fruit_px": fruit_px} if fruit_px else {})),
    )

    def step_event(stage: str) -> Progress:
        def on(e: dict[str, Any]) -> None:
            elapsed = time.perf_counter() - t0
            emit({"stage": stage, **e, "elapsed_s": elapsed, "fraction": min(1.0, elapsed / cfg.time_limit_s),
                  "eta_s": max(0.0, cfg.time_limit_s - elapsed)})

        return on

    info_meta = {"trained_on": [str(project.root)], "train_images": len(data.train), "command": command or "",
                 **({"fruit_px": list(fruit_px)} if fruit_px else {"infer_size": meta.get("infer_size", 416)})}
    det_run = out_dir / "detector"
    result = train(data.train, [], det_run, tcfg, init=init.path, meta=info_meta, progress=False, on_step=step_event("detector"))
    start = load_refiner(init.path)
    step_event("refiner")({"what": "crops"})
    train_bank = build_bank(data.train, progress=False, threads=cfg.threads or 2)
    rcfg = RefinerTrainConfig(batch=64, lr=cfg.lr, seed=cfg.seed, time_limit_s=max(5.0, left()), threads=cfg.threads,
                              precision=cfg.precision)  # type: ignore[arg-type]
    refiner, ref_history = train_refiner(train_bank, None, rcfg, init=start[0] if start else None, progress=False,
                                         on_step=step_event("refiner"))
    model_path = out_dir / "model.pt"
    save_with_refiner(det_run / "last.pt", refiner, model_path, {"trained_on": [str(project.root)], "train_fruits": len(train_bank),
                                                            "train_config": rcfg.to_dict(), "history": ref_history})
    step_event("evaluate")({"what": "after"})
    after = evaluate_on(model_path, data.heldout) if data.heldout else {}
    summary: dict[str, Any] = {
        "init": init.name,
        "init_sha256": file_sha256(init.path),
        "labels": cfg.which,
        "train_images": len(data.train),
        "heldout_images": len(data.heldout),
        "heldout_sha256": data.heldout_sha256,
        "before": before,
        "after": after,
        "detector_epochs": len(result["history"]),
        "refiner_steps": int(ref_history[-1]["step"]) if ref_history else 0,
        "wall_s": time.perf_counter() - t0,
        "config": cfg.to_dict(),
        "command": command or "",
        "threads": torch.get_num_threads(),
    }
    from .plots import plot_before_after

    if data.heldout:
        plot_before_after(before, after, out_dir / "before_after.png", title=f"held-out ({len(data.heldout)} images)")
        summary["plot"] = str(out_dir / "before_after.png")
    if register is not None:
        row = project.register_model(register, model_path, "dfpe", source="trained", info=summary, actor=actor)
        summary["registered"] = row.name
        summary["model_path"] = str(row.abs_path)
    else:
        summary["model_path"] = str(model_path)
    emit({"stage": "done", "fraction": 1.0, "elapsed_s": time.perf_counter() - t0, "summary": summary})
    return summary


def format_before_after(summary: dict[str, Any]) -> str:
    """A Markdown table of the held-out figures before and after."""
    b, a = summary["before"], summary["after"]
    lines = [f"held-out: {summary['heldout_images']} images (by SHA-256, never trained on); trained on {summary['train_images']} "
             f"in {summary['wall_s'] / 60:.1f} min ({summary['detector_epochs']} detector epochs, {summary['refiner_steps']} refiner steps)",
             "", f"| held-out | {summary['init']} (before) | after |", "| --- | --- | --- |"]
    lines += [f"| {k} | {b[k]:.3f} | {a[k]:.3f} |" for k in b]
    return "\n".join(lines)
