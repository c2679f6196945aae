"""The model loop in a new domain, simulated: how many labelled images, and how many CPU
minutes of ``dfpe train PROJECT --register``, until pre-annotation is good there; and whether
labelling the most doubtful images first (``dfpe rank``) gets there with fewer labels.

    python -m bench.model_loop [--sizes 20 50 100] [--minutes 10] [--orders random uncertainty]

The domain: renders of fresh seeds (a labelled pool and a held-out set, never used for any
choice) whose hue is turned by ``--hue`` degrees (default 40: magenta skin turns red / hot
pink, the foliage teal — a look the shipped weights never trained on, where their box
recall falls from 1.0 to about 0.7). For each order and size, a fresh project holds that
many labelled pool images; the shipped weights are fine-tuned on them (both stages, the
whole budget, nothing held out of the pool) and measured on the held-out set against the
rendered truth. Orders: ``random`` (a seeded shuffle of the pool) and ``uncertainty`` (the
pool ranked once by the shipped weights' doubt, :func:`dfpe.model.uncertainty.image_doubt`,
as the app's Rank images does). Writes the section "model_loop" of BENCHMARKS.md and
bench/plots/model_loop.png.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.report import ROOT, update_section

GOAL_IMAGES = 50
GOAL = {"box_recall": 0.95, "kp_mAP50_tight": 0.8}


def shift_hue(folder: Path, degrees: float) -> None:
    """Turn every image's hue in place (labels and truth stay as rendered)."""
    import cv2

    steps = int(round(degrees / 2))  # OpenCV's hue runs 0-180
    for p in sorted((folder / "images").glob("*.jpg")):
        hsv = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2HSV)
        hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + steps) % 180).astype(np.uint8)
        cv2.imwrite(str(p), cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])


def render(out: Path, count: int, seed: int, hue: float) -> Path:
    from dfpe.synth import write_dataset

    write_dataset(out, count, seed, size=(640, 640), progress=False)
    shift_hue(out, hue)
    return out


def project_of(pool: Path, names: list[str], dst: Path) -> Path:
    """A plain project folder (images/, labels/truth/) holding just these pool images."""
    (dst / "images").mkdir(parents=True)
    (dst / "labels" / "truth").mkdir(parents=True)
    for n in names:
        shutil.copy2(pool / "images" / f"{n}.jpg", dst / "images" / f"{n}.jpg")
        label = json.loads((pool / "labels" / f"{n}.json").read_text())
        label["imagePath"] = f"../../images/{n}.jpg"
        (dst / "labels" / "truth" / f"{n}.json").write_text(json.dumps(label))
    return dst


def doubt_order(pool: Path) -> list[str]:
    from dfpe.model.predict import Predictor
    from dfpe.model.uncertainty import image_doubt

    pred = Predictor("default", score_threshold=0.01, precision="fp32")
    paths = sorted((pool / "images").glob("*.jpg"))
    doubts = [image_doubt(d)[0] for _, _, d in pred.predict_paths(paths)]
    return [paths[i].stem for i in np.argsort(-np.array(doubts), kind="stable")]


def measure(model: str | Path, heldout: list[Any]) -> dict[str, float]:
    from dfpe.model.evaluate import evaluate_model
    from dfpe.model.finetune import heldout_figures
    from dfpe.model.predict import Predictor

    return heldout_figures(evaluate_model(Predictor(model, score_threshold=0.001, precision="fp32"), heldout, progress=False))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 50, 100])
    ap.add_argument("--orders", nargs="+", default=["random", "uncertainty"], choices=("random", "uncertainty"))
    ap.add_argument("--minutes", type=float, default=10.0, help="fine-tuning budget per run (CPU minutes, wall clock)")
    ap.add_argument("--hue", type=float, default=40.0)
    ap.add_argument("--pool", type=int, default=120)
    ap.add_argument("--heldout", type=int, default=60)
    ap.add_argument("--seed", type=int, default=20261401, help="the pool's seed; the held-out set renders seed + 1")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()

    import torch

    from dfpe.model.finetune import FinetuneConfig, finetune_project
    from dfpe.model.sources import load_labelme_folder
    from dfpe.store import Project

    torch.set_num_threads(args.threads)
    work = args.work or Path(tempfile.mkdtemp(prefix="dfpe_loop_"))
    pool = work / "pool"
    held = work / "heldout"
    if not (pool / "manifest.json").exists():
        render(pool, max(args.pool, max(args.sizes)), args.seed, args.hue)
    if not (held / "manifest.json").exists():
        render(held, args.heldout, args.seed + 1, args.hue)
    heldout = [s for s, _ in load_labelme_folder(held, progress=False)]
    names = sorted(p.stem for p in (pool / "images").glob("*.jpg"))
    orders = {"random": [names[i] for i in np.random.default_rng(0).permutation(len(names))]}
    if "uncertainty" in args.orders:
        orders["uncertainty"] = doubt_order(pool)
    before = measure("default", heldout)
    print("default on the held-out set:", before, flush=True)
    runs: list[dict[str, Any]] = []
    for order in args.orders:
        for k in sorted(args.sizes):
            proj_dir = project_of(pool, orders[order][:k], work / f"proj_{order}_{k}")
            project = Project.open(proj_dir)
            cfg = FinetuneConfig(init="default", time_limit_s=args.minutes * 60, heldout_fraction=0.0, min_heldout=0,
                                 threads=args.threads)
            t0 = time.perf_counter()
            summary = finetune_project(project, work / f"run_{order}_{k}", cfg)
            wall = time.perf_counter() - t0
            project.close()
            after = measure(summary["model_path"], heldout)
            runs.append({"order": order, "labelled": k, "wall_s": wall, "epochs": summary["detector_epochs"],
                         "refiner_steps": summary["refiner_steps"], **after})
            print(runs[-1], flush=True)

    def reached(r: dict[str, Any]) -> bool:
        return all(r[key] >= bar for key, bar in GOAL.items())

    needed = {o: min((r["labelled"] for r in runs if r["order"] == o and reached(r)), default=None) for o in args.orders}
    lines = [
        "Fine-tuning the shipped weights on a new domain (renders with their hue turned "
        f"{args.hue:g}°, seeds {args.seed} pool / {args.seed + 1} held-out, never used for any choice): "
        f"{args.minutes:g} CPU minutes per run on {args.threads} threads, held-out set {len(heldout)} images "
        f"({sum(len(s) for s in heldout)} fruits), figures against the rendered truth.",
        "",
        "| order | labelled images | wall | detector epochs | refiner steps | box recall | box mAP50 | kp mAP50 (tight) | orientation | yaw median | yaw p95 |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        f"| shipped weights | 0 | – | – | – | {before['box_recall']:.3f} | {before['box_mAP50']:.3f} | {before['kp_mAP50_tight']:.3f} | "
        f"{before['orientation_accuracy']:.3f} | {before['yaw_median_deg']:.1f}° | {before['yaw_p95_deg']:.1f}° |",
    ]
    for r in runs:
        lines.append(
            f"| {r['order']} | {r['labelled']} | {r['wall_s'] / 60:.1f} min | {r['epochs']} | {r['refiner_steps']} | "
            f"{r['box_recall']:.3f} | {r['box_mAP50']:.3f} | {r['kp_mAP50_tight']:.3f} | {r['orientation_accuracy']:.3f} | "
            f"{r['yaw_median_deg']:.1f}° | {r['yaw_p95_deg']:.1f}° |")
    goal_run = next((r for r in runs if r["order"] == "random" and r["labelled"] == GOAL_IMAGES), None)
    lines += ["", f"Goal: with {GOAL_IMAGES} labelled images and ≤ 10 CPU minutes, box recall ≥ {GOAL['box_recall']} and tight "
              f"keypoint mAP50 ≥ {GOAL['kp_mAP50_tight']}: "
              + ("not measured in this run." if goal_run is None else
                 f"{'**met**' if reached(goal_run) and args.minutes <= 10 else '**not met**'} (random order: recall "
                 f"{goal_run['box_recall']:.3f}, kp mAP50 {goal_run['kp_mAP50_tight']:.3f}, in {args.minutes:g} min).")]
    if len(needed) == 2:
        r, u = needed["random"], needed["uncertainty"]
        ratio = f"{u / r:.2f}×" if r and u else "not computable on this grid"
        lines.append(f"Labelled images needed to reach that (smallest size on the grid {sorted(args.sizes)}): random {r or 'not reached'}, "
                     f"uncertainty first {u or 'not reached'}: {ratio} (goal ≤ 0.7×).")
    lines += ["", "![recall and keypoint mAP against labelled images](bench/plots/model_loop.png)", "",
              f"Command: `python -m bench.model_loop --sizes {' '.join(map(str, args.sizes))} --minutes {args.minutes:g} "
              f"--orders {' '.join(args.orders)} --hue {args.hue:g}`"]
    text = "\n".join(lines)
    print(text)
    plot(runs, before, ROOT / "bench" / "plots" / "model_loop.png")
    if not args.no_report:
        update_section("model_loop", "## model_loop\n\n" + text)


def plot(runs: list[dict[str, Any]], before: dict[str, float], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    for a, key, bar in ((ax[0], "box_recall", GOAL["box_recall"]), (ax[1], "kp_mAP50_tight", GOAL["kp_mAP50_tight"])):
        for order in sorted({r["order"] for r in runs}):
            rs = sorted((r for r in runs if r["order"] == order), key=lambda r: r["labelled"])
            a.plot([0] + [r["labelled"] for r in rs], [before[key]] + [r[key] for r in rs], marker="o", label=order)
        a.axhline(bar, color="grey", ls="--", lw=1, label="goal")
        a.set_xlabel("labelled images")
        a.set_ylabel(key.replace("_", " "))
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
