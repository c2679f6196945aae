"""Size, cost and speed of a model: what ``dfpe model-info`` and the benchmark print."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from .network import FruitNet, count_flops, count_params
from .precision import InferencePrecision
from .refiner import PoleRefiner
from .verifier import FruitVerifier


def crop_stage_flops(stage: torch.nn.Module, channels: int) -> int:
    """FLOPs of a crop stage (the refiner, the verifier) on one fruit (2 × MACs, as for the detector)."""
    from torch.utils.flop_counter import FlopCounterMode

    from . import crops

    was_training = stage.training
    stage.eval()
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        stage(torch.zeros(1, channels, crops.SIZE, crops.SIZE))
    stage.train(was_training)
    return int(fc.get_total_flops())


def refiner_flops(refiner: PoleRefiner) -> int:
    """FLOPs of the refiner on one fruit."""
    from .refiner import IN_CHANNELS

    return crop_stage_flops(refiner, IN_CHANNELS)


def latency_ms(model: FruitNet, size: int = 640, runs: int = 30, warmup: int = 5) -> dict[str, float]:
    """Median and p95 wall time of one batch-1 forward pass on the CPU (network only)."""
    model = model.cpu().eval()
    x = torch.rand(1, 3, size, size)
    times = []
    with torch.inference_mode():
        for _ in range(warmup):
            model(x)
        for _ in range(runs):
            t = time.perf_counter()
            model(x)
            times.append((time.perf_counter() - t) * 1000)
    return {"median": float(np.median(times)), "p95": float(np.percentile(times, 95)), "runs": runs}


#: Render 5 of seed 20261212 holds five fruits (a busy image: renders average 2.6, and the
#: second stage costs per fruit); render 1 holds two.
BUSY_IMAGE, TYPICAL_IMAGE = 5, 1


def probe_image(shape: tuple[int, int] = (640, 640), index: int = BUSY_IMAGE) -> NDArray[np.uint8]:
    """A rendered orchard image (render ``index`` of seed 20261212), else noise."""
    try:
        from dfpe.synth.render import render_sample

        return render_sample(20261212, index, (shape[1], shape[0])).image
    except ImportError:  # pragma: no cover - the renderer ships with the library
        return (np.random.default_rng(0).random((*shape, 3)) * 255).astype(np.uint8)


def predict_latency_ms(
    model: FruitNet, meta: dict[str, Any], shape: tuple[int, int] = (640, 640), runs: int = 30, warmup: int = 3,
    refiner: PoleRefiner | None = None, image_index: int = BUSY_IMAGE, precision: InferencePrecision = "auto",
    verifier: FruitVerifier | None = None,
) -> dict[str, Any]:
    """Median and p95 wall time of a whole ``Predictor.predict`` of one rendered image
    (letterbox, every pyramid level the weights use, decoding, NMS, the refiner on every
    fruit it finds, the verifier on every candidate): what a user waits for."""
    from .predict import Predictor

    pred = Predictor(model.cpu(), device="cpu", fruit_px=meta.get("fruit_px"), refiner=refiner, precision=precision, verifier=verifier)
    img = probe_image(shape, image_index)
    fruits = int((pred.predict([img])[0].scores >= 0.3).sum())
    times = []
    for i in range(warmup + runs):
        t = time.perf_counter()
        pred.predict([img])
        if i >= warmup:
            times.append((time.perf_counter() - t) * 1000)
    return {"median": float(np.median(times)), "p95": float(np.percentile(times, 95)), "runs": runs, "fruits": fruits, "precision": pred.precision}


def model_info(model: str = "default", size: int = 640, latency_runs: int = 30, threads: int | None = None) -> dict[str, Any]:
    if threads:
        torch.set_num_threads(threads)
    refiner: PoleRefiner | None = None
    verifier: FruitVerifier | None = None
    shipped: str | None = None
    if model == "new":
        net, meta = FruitNet(), {}
    else:
        from .io import BUILTIN_NOTES, BUILTIN_WEIGHTS, load_model, load_refiner, load_verifier, resolve

        net, meta = load_model(model)
        found = load_refiner(model)
        refiner = found[0] if found else None
        judge = load_verifier(model)
        verifier = judge[0] if judge else None
        shipped = BUILTIN_NOTES.get(resolve(model).name) if model in BUILTIN_WEIGHTS else None
        model = str(resolve(model))
    flops = count_flops(net, (size, size))
    out: dict[str, Any] = {
        "model": model,
        **({"shipped": shipped} if shipped else {}),
        "params": count_params(net),
        "gflops": flops / 1e9,
        "gmacs": flops / 2e9,
        "flops_convention": "FLOPs = 2 x multiply-accumulates (torch.utils.flop_counter; same as Ultralytics' GFLOPs)",
        "size": size,
        "threads": torch.get_num_threads(),
        "config": net.config.to_dict(),
    }
    if refiner is not None:
        out["refiner"] = {
            "params": count_params(refiner),
            "gflops_per_fruit": refiner_flops(refiner) / 1e9,
            "config": refiner.config.to_dict(),
        }
    if verifier is not None:
        out["verifier"] = {
            "params": count_params(verifier),
            "gflops_per_fruit": crop_stage_flops(verifier, 3) / 1e9,
            "config": verifier.config.to_dict(),
        }
    if latency_runs:
        out["latency_ms"] = latency_ms(net, size, latency_runs)
    if meta.get("fruit_px"):
        out["fruit_px"] = [float(v) for v in meta["fruit_px"]]
        if latency_runs:
            out["predict_latency_ms"] = predict_latency_ms(net, meta, (size, size), latency_runs, refiner=refiner, verifier=verifier)
    infer = meta.get("infer_size")
    if infer:
        out["infer_size"] = int(infer)
        if latency_runs and int(infer) != size:
            out["latency_ms_at_infer_size"] = latency_ms(net, int(infer), latency_runs)
    trained: dict[str, Any] = {}
    for key in ("trained_on", "train_images", "command"):
        if key in meta:
            trained[key] = meta[key]
    hist = meta.get("history") or []
    if hist:
        trained["epochs"] = hist[-1].get("epoch")
        trained["train_wall_min"] = round(float(hist[-1].get("elapsed_s", 0)) / 60, 1)
    out["trained"] = trained
    return out
