"""``dfpe model-info``, ``dfpe train``, ``dfpe predict``, ``dfpe eval``: the pre-annotation model."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    from dfpe.model.precision import InferencePrecision, Precision

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
ModelArg = Annotated[str, typer.Argument(help=(
    "'default' (the shipped weights, trained on renderer v2; 'default-v1': the earlier ones, trained on v1), "
    "a model registered in the project (dfpe models), a DFPE checkpoint (.pt), "
    "or an Ultralytics YOLO-pose model (.onnx; .pt with the ultralytics extra)."))]


PRECISION_HELP = "fp32, or bf16: bfloat16 autocast, about twice as fast passes on a CPU with AVX-512 BF16."
INFER_PRECISION_HELP = (
    "auto: bf16 where the CPU or GPU computes it natively, else fp32; fp32; or bf16: both networks under bfloat16 "
    "autocast (1.3-1.5x faster here, within 0.002 tight mAP; BENCHMARKS.md)."
)
MIRROR_HELP = (
    "Read front/back from the image and its mirror image, averaged (DFPE weights; --no-mirror: one "
    "reading, about 1.5× faster on the CPU; README \"Front/back from the photo and its mirror image\")."
)
VERIFY_HELP = (
    "Judge each detection's crop with the weights' fruit verifier, when they have one, and combine its "
    "judgement with the detector's score (--no-verify: the detector's scores; README \"The fruit verifier\")."
)
CONDITION_HELP = (
    "Smooth a noisy image before the model reads it (DFPE weights; the image itself is never changed; "
    "BENCHMARKS.md \"robustness\")."
)


def _fail(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)
    raise typer.Exit(code=1)


def _precision(value: str, allowed: tuple[str, ...] | None = None) -> Precision:
    """``--precision`` checked before any work (training's choices unless ``allowed``)."""
    from dfpe.model.precision import PRECISIONS

    allowed = allowed or PRECISIONS
    if value not in allowed:
        _fail(f"--precision must be one of {', '.join(allowed)}, got {value!r}")
    return value  # type: ignore[return-value]


def _inference_precision(value: str) -> InferencePrecision:
    from dfpe.model.precision import INFERENCE_PRECISIONS

    return _precision(value, INFERENCE_PRECISIONS)  # type: ignore[return-value]


def model_info(
    model: Annotated[str, typer.Argument(help="A checkpoint, 'default', 'default-v1' (the shipped weights), or 'new' (an untrained network).")] = "default",
    size: Annotated[int, typer.Option(help="Square input size for FLOPs and latency.")] = 640,
    latency: Annotated[bool, typer.Option(help="Measure CPU latency (batch 1).")] = True,
    runs: Annotated[int, typer.Option(help="Timed forward passes.")] = 30,
    threads: Annotated[int | None, typer.Option(help="torch CPU threads (default: torch's).")] = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Parameters, FLOPs (= 2 × multiply-accumulates, the convention of YOLO's 'GFLOPs') and CPU latency."""
    from dfpe.errors import DfpeError
    from dfpe.model.info import model_info as info

    try:
        out = info(model, size=size, latency_runs=runs if latency else 0, threads=threads)
    except DfpeError as exc:
        _fail(str(exc))
    if as_json:
        json.dump(out, sys.stdout, indent=1)
        sys.stdout.write("\n")
        return
    print(f"model:       {out['model']}")
    if "shipped" in out:
        print(f"shipped:     {out['shipped']}")
    print(f"parameters:  {out['params']:,} ({out['params'] / 1e6:.3f} M; budget 2.65 M)")
    print(f"GFLOPs:      {out['gflops']:.3f} at {size}x{size} (FLOPs = 2 x MACs = {out['gmacs']:.3f} GMACs; budget 6.6)")
    if "refiner" in out:
        r = out["refiner"]
        print(
            f"refiner:     {r['params']:,} parameters (with the detector {out['params'] + r['params']:,}), "
            f"{r['gflops_per_fruit']:.3f} GFLOPs per fruit per reading (it reads each crop and its mirror: twice)"
        )
    if "verifier" in out:
        v = out["verifier"]
        print(
            f"verifier:    {v['params']:,} parameters, {v['gflops_per_fruit']:.3f} GFLOPs per candidate per reading "
            "(each candidate's crop and its mirror: twice)"
        )
    if latency:
        lat = out["latency_ms"]
        print(f"CPU latency: median {lat['median']:.1f} ms, p95 {lat['p95']:.1f} ms (batch 1, {size}x{size}, {out['threads']} threads)")
        if "latency_ms_at_infer_size" in out:
            li, s_ = out["latency_ms_at_infer_size"], out["infer_size"]
            print(f"             median {li['median']:.1f} ms, p95 {li['p95']:.1f} ms at {s_}x{s_}, the size these weights predict at")
        if "predict_latency_ms" in out:
            lp = out["predict_latency_ms"]
            print(
                f"             median {lp['median']:.1f} ms, p95 {lp['p95']:.1f} ms for a whole prediction of a {size}x{size} image "
                f"(image pyramid for fruits of {out['fruit_px'][0]:g}-{out['fruit_px'][1]:g} px, decoding included"
                + (f", the refiner on its {lp['fruits']} detections" if "refiner" in out else "") + f", a rendered image, {lp['precision']})"
            )
    for k, v in out.get("trained", {}).items():
        print(f"{k + ':':<13}{v}")


def train(
    data: Annotated[list[Path], typer.Argument(help="Projects, YOLO datasets (data.yaml) or LabelMe/synth folders; several are merged.")],
    out: Annotated[Path, typer.Option(help="Run folder: last.pt (resume), best.pt, history.json.")] = Path("runs/train"),
    epochs: Annotated[int, typer.Option(help="Epochs at --size.")] = 30,
    batch: Annotated[int, typer.Option()] = 16,
    size: Annotated[int, typer.Option(help="Training crop (px, multiple of 32).")] = 416,
    final_size: Annotated[int, typer.Option(help="Crop of a last phase (e.g. 640), 0 = none.")] = 0,
    final_epochs: Annotated[int, typer.Option(help="Epochs of that last phase.")] = 0,
    lr: Annotated[float, typer.Option()] = 3e-3,
    seed: Annotated[int, typer.Option(help="Everything random derives from it.")] = 0,
    workers: Annotated[int, typer.Option(help="Data-loader worker processes.")] = 1,
    device: Annotated[str | None, typer.Option(help="cpu or cuda (default: cuda when present).")] = None,
    init: Annotated[str | None, typer.Option(help="Start from these weights ('default' to fine-tune the shipped ones, 'default-v1' the earlier v1-trained ones).")] = None,
    resume: Annotated[bool, typer.Option(help="Continue OUT/last.pt where it stopped.")] = False,
    val_data: Annotated[list[Path] | None, typer.Option(help="Validation data (default: the val split of DATA).")] = None,
    val_images: Annotated[int, typer.Option(help="At most this many validation images per epoch.")] = 100,
    val_every: Annotated[int, typer.Option(help="Validate every this many epochs (and after the last).")] = 1,
    time_limit: Annotated[float | None, typer.Option(help="Stop cleanly after this many minutes of training.")] = None,
    threads: Annotated[int | None, typer.Option(help="torch CPU threads (1 is fastest on a busy machine).")] = None,
    zoom: Annotated[tuple[float, float], typer.Option(help="Content zoom range relative to a 640 letterbox.")] = (0.3, 0.9),
    infer_size: Annotated[int, typer.Option(help="Inference size stored with the weights (and used to validate); unused with --fruit-px.")] = 416,
    fruit_px: Annotated[tuple[float, float] | None, typer.Option(help="Fruit-centred views: box diagonals LO HI (px) one fruit per view is scaled to; the weights then predict over an image pyramid.")] = None,
    fruit_centred: Annotated[float, typer.Option(help="Share of fruit-centred views when --fruit-px is given (the rest use --zoom).")] = 1.0,
    camera: Annotated[float, typer.Option(help="Probability of each camera degradation of a view (defocus, flat exposure, sensor noise); 0: none.")] = 0.0,
    precision: Annotated[str, typer.Option(help=PRECISION_HELP)] = "fp32",
    register: Annotated[str | None, typer.Option(help="With one PROJECT: fine-tune both stages (detector and refiner) on its labels "
                                                 "within --time-limit (default 10 min), measure them on a held-out split, and "
                                                 "register the result in the project under this name.")] = None,
    progress_json: Annotated[bool, typer.Option("--progress-json", help="Progress as JSON lines on stdout (for the app).")] = False,
    by: Annotated[str | None, typer.Option("--by", help="Who registers the model (the audit log's actor).")] = None,
) -> None:
    """Train the detector (from scratch, or fine-tune with --init default) on labelled images;
    with --register, fine-tune detector and refiner on a project and register the model."""
    if register is not None:
        if any(k in os.environ for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK")):
            _fail("--register fine-tunes in one process: run it without torchrun")
        _train_project(data, register, init or "default", out, time_limit or 10.0, batch, 1e-3 if lr == 3e-3 else lr,  # fine-tuning: gentler
                       seed, threads, _precision(precision), progress_json, by)
        return

    from contextlib import nullcontext

    from dfpe.errors import DfpeError
    from dfpe.model import distributed

    prec = _precision(precision)
    try:
        place = distributed.from_env()  # started by torchrun: one process of several
        if place is not None:
            device = distributed.device_for(place, device)
    except DfpeError as exc:
        _fail(str(exc))
    if place is not None and batch % place.world:
        _fail(f"--batch {batch} is the global batch and must divide among the {place.world} processes")
    main = place is None or place.main
    with distributed.process_group(place, device) if place is not None else nullcontext():
        _train_detector(data, out, epochs, batch, size, final_size, final_epochs, lr, seed, workers, device, init, resume,
                        val_data, val_images, val_every, time_limit, threads, zoom, infer_size, fruit_px, fruit_centred,
                        camera, prec, main)


def _train_detector(data: list[Path], out: Path, epochs: int, batch: int, size: int, final_size: int, final_epochs: int,
                    lr: float, seed: int, workers: int, device: str | None, init: str | None, resume: bool,
                    val_data: list[Path] | None, val_images: int, val_every: int, time_limit: float | None,
                    threads: int | None, zoom: tuple[float, float], infer_size: int,
                    fruit_px: tuple[float, float] | None, fruit_centred: float, camera: float, prec: Precision,
                    main: bool) -> None:
    """The detector's training run; ``main``: this process reports and writes (rank 0, or alone)."""
    import numpy as np

    from dfpe.errors import DfpeError
    from dfpe.model.data import AugmentConfig
    from dfpe.model.sources import load_samples, split
    from dfpe.model.train import TrainConfig
    from dfpe.model.train import train as run_train
    from dfpe.model.validate import make_validator

    try:
        if init is not None and fruit_px is None:  # fine-tuning keeps the views (and pyramid) of its weights
            from dfpe.model.io import load_model

            band = load_model(init)[1].get("fruit_px")
            fruit_px = (float(band[0]), float(band[1])) if band else None
        items = [it for d in data for it in load_samples(d, progress=main)]
        tr, va = split(items)
        if val_data:  # a separate validation set: all of DATA trains
            tr = [s for s, _ in items]
            va = [s for d in val_data for s, _ in load_samples(d, progress=main)]
    except DfpeError as exc:
        _fail(str(exc))
    if not tr:
        _fail("no labelled training images in " + ", ".join(map(str, data)))
    if va and len(va) > val_images:
        pick = np.random.default_rng(seed).choice(len(va), val_images, replace=False)
        va = [va[i] for i in sorted(pick)]
    if main:
        print(f"training on {len(tr)} images ({sum(len(s) for s in tr)} fruits), validating on {len(va)}", file=sys.stderr)
    cfg = TrainConfig(
        epochs=epochs, batch=batch, size=size, lr=lr, seed=seed, workers=workers, device=device,
        final_size=final_size, final_epochs=final_epochs, threads=threads, val_every=val_every,
        precision=prec, time_limit_s=time_limit * 60 if time_limit else None, augment=AugmentConfig(
            scale=zoom, camera=camera, **({"fruit_centred": fruit_centred, "fruit_px": fruit_px} if fruit_px else {})
        ),
    )
    meta = {
        "trained_on": [str(d) for d in data], "train_images": len(tr), "val_images": len(va),
        "command": " ".join(["dfpe", *sys.argv[1:]]),
        **({"fruit_px": list(fruit_px)} if fruit_px else {"infer_size": infer_size}),
    }
    try:
        result = run_train(tr, va, out, cfg, init=init, resume=resume, meta=meta, validate=make_validator(size=infer_size, fruit_px=fruit_px))
    except DfpeError as exc:
        _fail(str(exc))
    if not main:
        return
    (out / "history.json").write_text(json.dumps(result, indent=1, default=float) + "\n")
    if result["history"]:
        from dfpe.model.plots import plot_history

        plot_history(result["history"], out / "history.png")
    print(f"done in {result['wall_s'] / 60:.1f} min: {out / 'best.pt'} (best), {out / 'last.pt'} (last), curves in {out / 'history.png'}", file=sys.stderr)


def _train_project(data: list[Path], name: str, init: str, out: Path, minutes: float, batch: int, lr: float, seed: int,
                   threads: int | None, precision: Precision, progress_json: bool, by: str | None = None) -> None:
    """``dfpe train PROJECT --register NAME``: :func:`dfpe.model.finetune.finetune_project`."""
    from dfpe.errors import DfpeError
    from dfpe.model.finetune import FinetuneConfig, finetune_project
    from dfpe.model.sources import kind_of

    try:
        if len(data) != 1 or kind_of(data[0]) != "project":
            _fail("--register trains on exactly one project (give its folder)")
    except DfpeError as exc:
        _fail(str(exc))
    from dfpe.commands.common import open_project

    project = open_project(data[0])
    if out == Path("runs/train"):
        out = project.root / "runs" / name
    cfg = FinetuneConfig(init=init, time_limit_s=minutes * 60, batch=batch, lr=lr, seed=seed, threads=threads, precision=precision)
    bar: Any = None
    if progress_json:
        def report(e: dict[str, Any]) -> None:
            sys.stdout.write(json.dumps(e, default=float) + "\n")
            sys.stdout.flush()
    else:
        from tqdm import tqdm

        bar = tqdm(total=1000, desc="train", bar_format="{l_bar}{bar}| {elapsed}<{remaining} {postfix}", mininterval=1.0)

        def report(e: dict[str, Any]) -> None:
            bar.set_postfix_str(f"{e['stage']}" + (f" epoch {e['epoch']}" if "epoch" in e else "")
                                + (f" loss {e['loss']:.3f}" if "loss" in e else ""), refresh=False)
            bar.update(int(1000 * e.get("fraction", 0.0)) - bar.n)
    try:
        summary = finetune_project(project, out, cfg, register=name, actor=by, on_progress=report,
                                   command=" ".join(["dfpe", *sys.argv[1:]]))
    except DfpeError as exc:
        _fail(str(exc))
    finally:
        if bar is not None:
            bar.close()
    if not progress_json:
        from dfpe.model.finetune import format_before_after

        print(format_before_after(summary), file=sys.stderr)
        print(f"registered {name!r} in {project.root} ({summary['model_path']}); use it with: dfpe annotate {project.root} --model {name}",
              file=sys.stderr)


def train_refiner(
    data: Annotated[list[Path], typer.Argument(help="Projects, YOLO datasets (data.yaml) or LabelMe/synth folders; several are merged.")],
    detector: Annotated[str, typer.Option(help="The detector the refiner is added to ('default': the shipped one).")] = "default",
    out: Annotated[Path, typer.Option(help="Run folder: model.pt (detector + refiner), history.json, history.png.")] = Path("runs/refiner"),
    time_limit: Annotated[float, typer.Option(help="Minutes of training.")] = 9.0,
    steps: Annotated[int | None, typer.Option(help="Stop after this many steps (default: the time limit alone).")] = None,
    batch: Annotated[int, typer.Option()] = 64,
    lr: Annotated[float, typer.Option()] = 3e-3,
    seed: Annotated[int, typer.Option(help="Everything random derives from it.")] = 0,
    val_data: Annotated[list[Path] | None, typer.Option(help="Validation data (default: the val split of DATA).")] = None,
    val_every: Annotated[float, typer.Option(help="Validate every this many minutes.")] = 1.5,
    threads: Annotated[int | None, typer.Option(help="torch CPU threads.")] = None,
    init: Annotated[bool, typer.Option(help="Start from the detector file's own refiner, if it has one (fine-tuning).")] = False,
    precision: Annotated[str, typer.Option(help=PRECISION_HELP)] = "fp32",
) -> None:
    """Train the pole refiner, the second stage that re-reads each detected fruit from its crop."""
    from dfpe.errors import DfpeError
    from dfpe.model.io import load_refiner
    from dfpe.model.refine_train import RefinerTrainConfig, build_bank, save_with_refiner
    from dfpe.model.refine_train import train_refiner as run
    from dfpe.model.sources import load_samples, split

    from dfpe.model.io import load_model

    prec = _precision(precision)
    try:
        load_model(detector)  # a bad detector file is named before any training, not after
        start = load_refiner(detector) if init else None
        items = [it for d in data for it in load_samples(d)]
        tr, va = split(items)
        if val_data:
            tr = [s for s, _ in items]
            va = [s for d in val_data for s, _ in load_samples(d)]
        train_bank = build_bank(tr)
        val_bank = build_bank(va) if va else None
    except (DfpeError, ValueError) as exc:
        _fail(str(exc))
    print(f"refiner: {len(train_bank)} training fruits, {len(val_bank) if val_bank else 0} validation fruits", file=sys.stderr)
    cfg = RefinerTrainConfig(batch=batch, lr=lr, seed=seed, time_limit_s=time_limit * 60, max_steps=steps, val_every_s=val_every * 60, threads=threads,
                             precision=prec)
    model, history = run(train_bank, val_bank, cfg, init=start[0] if start else None)
    meta = {"trained_on": [str(d) for d in data], "train_fruits": len(train_bank), "command": " ".join(["dfpe", *sys.argv[1:]]),
            "train_config": cfg.to_dict(), "history": history}
    try:
        save_with_refiner(detector, model, out / "model.pt", meta)
    except DfpeError as exc:
        _fail(str(exc))
    (out / "history.json").write_text(json.dumps(history, indent=1) + "\n")
    from dfpe.model.plots import plot_refiner_history

    plot_refiner_history(history, out / "history.png")
    print(f"done in {history[-1]['elapsed_s'] / 60:.1f} min: {out / 'model.pt'} (the detector with this refiner)", file=sys.stderr)


def train_verifier(
    data: Annotated[list[Path], typer.Argument(help="Projects, YOLO datasets (data.yaml) or LabelMe/synth folders; several are merged.")],
    weights: Annotated[str, typer.Option(help="The weights (detector and refiner) whose detections are mined and to which the verifier is added.")] = "default",
    out: Annotated[Path, typer.Option(help="Run folder: model.pt (the weights with this verifier), history.json.")] = Path("runs/verifier"),
    time_limit: Annotated[float, typer.Option(help="Minutes of training (mining the detections comes before).")] = 8.0,
    steps: Annotated[int | None, typer.Option(help="Stop after this many steps (default: the time limit alone).")] = None,
    images: Annotated[int | None, typer.Option(help="Mine at most this many training images (spread over DATA).")] = None,
    batch: Annotated[int, typer.Option()] = 64,
    lr: Annotated[float, typer.Option()] = 3e-3,
    seed: Annotated[int, typer.Option(help="Everything random derives from it.")] = 0,
    val_data: Annotated[list[Path] | None, typer.Option(help="Validation data (default: the val split of DATA).")] = None,
    val_every: Annotated[float, typer.Option(help="Validate every this many minutes.")] = 1.0,
    threads: Annotated[int | None, typer.Option(help="torch CPU threads.")] = None,
    precision: Annotated[str, typer.Option(help=PRECISION_HELP)] = "fp32",
    camera: Annotated[tuple[float, float, float], typer.Option(help="Probabilities of the camera faults on a training view: defocus, a flat exposure, sensor noise (README: they lift blurred fruit and let in more false boxes).")] = (0.0, 0.0, 0.0),
    keep_mined: Annotated[Path | None, typer.Option(help="Folder that keeps the mined crops (train.pt, val.pt); a rerun on the same weights and data reuses them instead of mining again.")] = None,
    mine_camera: Annotated[float, typer.Option(help="Mine the training images with the detector's camera faults drawn on them (each with this probability), as the detector then sees them.")] = 0.0,
) -> None:
    """Train the fruit verifier, the third stage that judges each detection's crop (a labelled
    fruit or not) on the weights' own detections of labelled images."""
    from dfpe.errors import DfpeError
    from dfpe.model.predict import Predictor
    from dfpe.model.sources import load_samples, split
    from dfpe.model.io import resolve
    from dfpe.model.verify_train import VerifierTrainConfig, degraded_images, mined, save_with_verifier
    from dfpe.model.verify_train import train_verifier as run

    prec = _precision(precision)
    if threads:
        import torch

        torch.set_num_threads(threads)
    try:
        # The verifier judges the candidates before suppression, so it is mined on them.
        predictor = Predictor(weights, verify=False, suppress=None, precision=prec)
        items = [it for d in data for it in load_samples(d)]
        tr, va = split(items)
        if val_data:
            tr = [s for s, _ in items]
            va = [s for d in val_data for s, _ in load_samples(d)]
        if images is not None and len(tr) > images:
            tr = [tr[round(i * (len(tr) - 1) / max(images - 1, 1))] for i in range(images)]
        path = resolve(weights)
        degrade = degraded_images(mine_camera, seed, predictor.max_side, predictor.condition) if mine_camera > 0 else None
        train_bank, reused = mined(predictor.predict, tr, path, keep_mined / "train.pt" if keep_mined else None,
                                   degrade=degrade, degrade_key=f"camera={mine_camera},seed={seed}" if degrade else "")
        val_bank = mined(predictor.predict, va, path, keep_mined / "val.pt" if keep_mined else None)[0] if va else None
        if reused:
            print(f"verifier: reusing the crops mined before ({keep_mined})", file=sys.stderr)
    except (DfpeError, ValueError) as exc:
        _fail(str(exc))
    pos, neg = train_bank.counts()
    print(f"verifier: {pos} positive and {neg} negative training crops, {len(val_bank) if val_bank else 0} validation crops", file=sys.stderr)
    cfg = VerifierTrainConfig(batch=batch, lr=lr, seed=seed, time_limit_s=time_limit * 60, max_steps=steps, val_every_s=val_every * 60,
                              threads=threads, precision=prec, camera=camera)
    model, history = run(train_bank, val_bank, cfg)
    meta = {"trained_on": [str(d) for d in data], "train_crops": [pos, neg], "command": " ".join(["dfpe", *sys.argv[1:]]),
            "train_config": cfg.to_dict(), "history": history}
    try:
        save_with_verifier(weights, model, out / "model.pt", meta)
    except DfpeError as exc:
        _fail(str(exc))
    (out / "history.json").write_text(json.dumps(history, indent=1) + "\n")
    print(f"done in {history[-1]['elapsed_s'] / 60:.1f} min: {out / 'model.pt'} (the weights with this verifier)", file=sys.stderr)


def _expand(images: list[Path]) -> list[Path]:
    out: list[Path] = []
    for p in images:
        if p.is_dir():
            out += sorted(q for q in p.rglob("*") if q.suffix.lower() in IMAGE_SUFFIXES)
        else:
            out.append(p)
    return out


def predict(
    model: ModelArg,
    images: Annotated[list[Path] | None, typer.Argument(help="Image files or folders (with --into: default all project images).")] = None,
    into: Annotated[Path | None, typer.Option(help="Store the predictions as model proposals in this project.")] = None,
    out: Annotated[Path | None, typer.Option(help="Write one LabelMe JSON per image into this folder.")] = None,
    conf: Annotated[float, typer.Option(help="Keep fruits at least this confident.")] = 0.3,
    size: Annotated[int | None, typer.Option(help="One inference size (long side); default: the weights' image pyramid, or the size stored with them.")] = None,
    batch: Annotated[int, typer.Option(help="Images per forward pass.")] = 4,
    device: Annotated[str | None, typer.Option()] = None,
    name: Annotated[str | None, typer.Option(help="Model name recorded with proposals (default: the file name).")] = None,
    refine: Annotated[bool, typer.Option(help="Re-read each fruit with the weights' pole refiner, when they have one.")] = True,
    verify: Annotated[bool, typer.Option(help=VERIFY_HELP)] = True,
    condition: Annotated[bool, typer.Option(help=CONDITION_HELP)] = True,
    mirror: Annotated[bool, typer.Option(help=MIRROR_HELP)] = True,
    precision: Annotated[str, typer.Option(help=INFER_PRECISION_HELP)] = "auto",
    commit_every: Annotated[int, typer.Option(help="With --into: images per write transaction (each a few ms; annotators' saves go in between).")] = 64,
    redo: Annotated[bool, typer.Option(help="With --into: predict again the images that already have proposals from this model.")] = False,
) -> None:
    """Pre-annotate: detect fruits (box, orientation, stem, navel) and write LabelMe JSON or store proposals.

    With --into, a backlog is streamed: images that already have proposals from the model are
    skipped (a rerun continues), proposals are committed in short transactions, and Ctrl-C or
    SIGTERM stops after committing the images already predicted."""
    from tqdm import tqdm

    from dfpe.errors import DfpeError
    from dfpe.model.registry import load

    if into is None and out is None:
        _fail("say where the predictions go: --out DIR (LabelMe JSON) and/or --into PROJECT (proposals)")
    if batch < 1 or commit_every < 1:
        _fail("--batch and --commit-every must be at least 1")
    project = None
    if into is not None:
        from dfpe.store import Project

        try:
            project = Project.open(into)
        except DfpeError as exc:
            _fail(str(exc))
    try:
        loaded = load(model, project, size=size, device=device, score_threshold=conf, refine=refine, condition=condition,
                      mirror=mirror, verify=verify, precision=_inference_precision(precision))
    except DfpeError as exc:
        _fail(str(exc))
    predictor = loaded.detector
    model_name = name or loaded.name
    ids: dict[Path, int] = {}
    todo: Any
    if project is not None:
        done = set() if redo else project.images_with_proposals_from(model_name)
        if images:
            by_path = {r.abs_path.resolve(): r.id for r in project.iter_images()}
            paths = list(dict.fromkeys(_expand(images)))  # an image named twice is predicted once
            missing = [p for p in paths if p.resolve() not in by_path]
            if missing:
                _fail(f"{missing[0]} is not an image of project {into} (add it first: dfpe add-images)")
            ids = {p: by_path[p.resolve()] for p in paths}
            todo = [p for p in paths if ids[p] not in done]
            skipped = len(paths) - len(todo)
            total = len(todo)
        else:  # the whole project, streamed in id order: constant memory for a million images
            count = project.image_count()
            skipped = len(done)  # proposals exist only for registered images
            total = max(count - skipped, 0)

            def stream():  # noqa: ANN202
                for r in project.iter_images():
                    if r.id not in done:
                        ids[r.abs_path] = r.id
                        yield r.abs_path

            todo = stream()
            if count == 0:
                _fail("no images to predict")
        if skipped:
            print(f"skipping {skipped} images that already have proposals from {model_name!r} (--redo predicts them again)",
                  file=sys.stderr)
        if total == 0:
            print(f"nothing to do: every image has proposals from {model_name!r}", file=sys.stderr)
            return
    else:
        todo = _expand(images or [])
        total = len(todo)
        if not todo:
            _fail("no images to predict")
    pending: list[tuple[int, list[Any]]] = []
    predicted = failed = fruits = committed = 0
    bar = tqdm(total=total, desc="predict", unit="img")

    def unreadable(_path: Path, exc: DfpeError) -> None:  # one unreadable image: report, go on
        nonlocal failed
        print(f"error: {exc}", file=sys.stderr)
        failed += 1
        bar.update(1)

    def commit() -> None:
        nonlocal committed
        if project is not None and pending:
            project.put_proposals_many(pending, model_name)
            committed += len(pending)
            pending.clear()

    with _stop_on_signals() as stop:
        stream_ = predictor.predict_paths(todo, batch=batch, on_error=unreadable)
        try:
            for path, (h, w), det in stream_:
                fr = loaded.fruits(det, (h, w))
                fruits += len(fr)
                predicted += 1
                if out is not None:
                    _write_labelme(out, path, w, h, fr, model_name)
                if project is not None:
                    pending.append((ids.pop(path), fr))
                    if len(pending) >= commit_every:
                        commit()
                bar.update(1)
                if stop:
                    break
            getattr(stream_, "close", lambda: None)()
            commit()  # the images already predicted: each one whole, in one transaction
        except KeyboardInterrupt:  # the second signal: at once (an open transaction rolled back)
            bar.close()
            print(f"interrupted at once: {committed} images committed; run the same command again to continue", file=sys.stderr)
            raise typer.Exit(code=130) from None
    bar.close()
    print(f"{predicted} images, {fruits} fruits" + (f", LabelMe JSON in {out}" if out else "")
          + (f", proposals in {into}" if into else ""), file=sys.stderr)
    if stop:
        print(f"interrupted ({stop[0].name}): {committed} images committed; run the same command again to continue", file=sys.stderr)
        raise typer.Exit(code=128 + int(stop[0]))
    if failed:
        raise typer.Exit(code=1)


def _stop_on_signals() -> Any:
    """A list that gets the signal when Ctrl-C or SIGTERM arrives, so the loop stops between
    images; a second one interrupts at once (an open write transaction rolls back)."""
    import signal
    import threading
    from contextlib import contextmanager

    @contextmanager
    def handlers():  # noqa: ANN202
        stop: list[signal.Signals] = []
        if threading.current_thread() is not threading.main_thread():
            yield stop
            return

        def on_signal(signum: int, _frame: Any) -> None:
            if stop:
                raise KeyboardInterrupt
            stop.append(signal.Signals(signum))

        before = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield stop
        finally:
            for s, h in before.items():
                signal.signal(s, h)

    return handlers()


def _write_labelme(out: Path, image: Path, w: int, h: int, fruits: list[Any], annotator: str) -> None:
    import os

    from dfpe.formats.labelme import write_labelme
    from dfpe.schema import Annotation, ImageRecord, Provenance

    out.mkdir(parents=True, exist_ok=True)
    rel = os.path.relpath(image.resolve(), out.resolve())
    ann = Annotation(
        image=ImageRecord(path=image.name, width=w, height=h), annotator=annotator, fruits=fruits, provenance=Provenance.model
    )
    write_labelme(out / (image.stem + ".json"), ann, Path(rel).as_posix())


def evaluate(
    model: ModelArg,
    data: Annotated[Path, typer.Argument(help="A project, a YOLO dataset or a LabelMe/synth folder.")],
    as_json: Annotated[bool, typer.Option("--json", help="The full report as JSON on stdout.")] = False,
    conf: Annotated[float, typer.Option(help="Confidence for the per-fruit errors (mAP uses every detection).")] = 0.3,
    size: Annotated[int | None, typer.Option(help="One inference size (long side); default: the weights' image pyramid, or the size stored with them.")] = None,
    m: Annotated[float | None, typer.Option("--m", help="Axis ratio for poses (default: true per fruit where known, else 1.4).")] = None,
    split_name: Annotated[str, typer.Option("--split", help="all, train or val.")] = "all",
    batch: Annotated[int, typer.Option()] = 4,
    device: Annotated[str | None, typer.Option()] = None,
    refine: Annotated[bool, typer.Option(help="Use the weights' pole refiner, when they have one (--no-refine: the detector alone).")] = True,
    verify: Annotated[bool, typer.Option(help=VERIFY_HELP)] = True,
    condition: Annotated[bool, typer.Option(help=CONDITION_HELP)] = True,
    mirror: Annotated[bool, typer.Option(help=MIRROR_HELP)] = True,
    precision: Annotated[str, typer.Option(help=INFER_PRECISION_HELP)] = "auto",
) -> None:
    """P, R, mAP50, mAP50-95 for boxes (B) and keypoints (P), keypoint errors, orientation, roll/yaw errors."""
    from dfpe.errors import DfpeError
    from dfpe.model.evaluate import evaluate_model
    from dfpe.model.registry import load
    from dfpe.model.report import format_report
    from dfpe.model.sources import kind_of, load_samples

    try:
        items = load_samples(data, progress=not as_json)
        project = None
        if kind_of(data) == "project":  # its registered models are names here
            from dfpe.store import Project

            project = Project.open(data)
        predictor = load(model, project, size=size, device=device, score_threshold=0.001, refine=refine, condition=condition,
                         mirror=mirror, verify=verify, precision=_inference_precision(precision)).detector
    except DfpeError as exc:
        _fail(str(exc))
    samples = [s for s, sp in items if split_name == "all" or sp == split_name]
    if not samples:
        _fail(f"no labelled images in {data} (split {split_name})")
    report = evaluate_model(predictor, samples, batch=batch, progress=not as_json, conf=conf, m=m)
    report["model"] = model
    report["data"] = str(data)
    report["precision"] = predictor.precision
    #: Whether the pole refiner ran (the weights have one and --refine): reports compare apart.
    report["refined"] = getattr(predictor, "refiner", None) is not None
    report["verified"] = getattr(predictor, "verifier", None) is not None
    if as_json:
        json.dump(report, sys.stdout, indent=1, default=float)
        sys.stdout.write("\n")
    else:
        print(f"precision: {predictor.precision} (--precision {precision}); "
              f"pole refiner: {'used' if report['refined'] else 'not used'}; "
              f"fruit verifier: {'used' if report['verified'] else 'not used'}")
        print(format_report(report))


def register(app: typer.Typer) -> None:
    app.command("model-info")(model_info)
    app.command("train")(train)
    app.command("train-refiner")(train_refiner)
    app.command("train-verifier")(train_verifier)
    app.command("predict")(predict)
    app.command("eval")(evaluate)
