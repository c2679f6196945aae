"""The model loop in a new domain, simulated: how many labelled images, and how many CPU
minutes of ``dfpe train PROJECT --register``, until pre-annotation is good there; and whether
labelling the most doubtful images first (``dfpe rank``) gets there with fewer labels.

    python -m bench.model_loop [--init default] [--renderer v1] [--hue 0] [--sizes 20 50 100]
                               [--minutes 10] [--orders random uncertainty] [--seeds S1 S2 S3]

The domain: renders of fresh seeds (a labelled pool and a held-out set, never used for any
choice) whose look the starting weights (``--init``) never trained on: renderer v1 for
weights trained on v2 (the issue's "v1 renders for a v2 model"), and/or the hue turned by
``--hue`` degrees. For each order and size, a fresh project holds that many labelled pool
images; the starting weights are fine-tuned on them (both stages, the whole budget, nothing
held out of the pool) and measured on the held-out set against the rendered truth. Orders:
``random`` (a seeded shuffle of the pool), ``uncertainty`` (the pool ranked once by the
starting weights' doubt, :func:`dfpe.model.uncertainty.image_doubt`, as the app's Rank
images does) and ``rerank`` (the loop as the app runs it: the smallest size's images are
uncertainty's, and each larger size adds the images that the model fine-tuned at the size
before doubts most: label, train, rank again, label; each cell's own fine-tune still starts
from ``--init``, so only the choice of images differs). The full grid runs on the first seed
(pool seed S, held-out S + 1); further seeds rerun the goal cell (random order, 50 images)
for the spread. Writes the section
"model_loop" of BENCHMARKS.md and bench/plots/model_loop.png.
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
ORDER_NAMES = {"uncertainty": "uncertainty first", "rerank": "uncertainty first, ranked again after each size"}


def shift_hue(folder: Path, degrees: float) -> None:
    """Turn every image's hue in place (labels and truth stay as rendered)."""
    import cv2

    steps = int(round(degrees / 2))  # OpenCV's hue runs 0-180
    for p in sorted((folder / "images").glob("*.jpg")):
        hsv = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2HSV)
        hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + steps) % 180).astype(np.uint8)
        cv2.imwrite(str(p), cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])


def render(out: Path, count: int, seed: int, hue: float, renderer: str = "v1") -> Path:
    from dfpe.synth import write_dataset

    write_dataset(out, count, seed, size=(640, 640), progress=False, renderer=renderer)
    if hue:
        shift_hue(out, hue)
    return out


def project_of(pool: Path, names: list[str], dst: Path) -> Path:
    """A plain project folder (images/, labels/truth/) holding just these pool images (made
    afresh when ``--work`` is reused)."""
    shutil.rmtree(dst, ignore_errors=True)
    (dst / "images").mkdir(parents=True)
    (dst / "labels" / "truth").mkdir(parents=True)
    for n in names:
        shutil.copy2(pool / "images" / f"{n}.jpg", dst / "images" / f"{n}.jpg")
        label = json.loads((pool / "labels" / f"{n}.json").read_text())
        label["imagePath"] = f"../../images/{n}.jpg"
        (dst / "labels" / "truth" / f"{n}.json").write_text(json.dumps(label))
    return dst


def doubt_order(pool: Path, init: str | Path = "default", among: set[str] | None = None) -> list[str]:
    """The pool's images (those in ``among``, when given), most doubtful to ``init`` first."""
    from dfpe.model.predict import Predictor
    from dfpe.model.uncertainty import image_doubt

    pred = Predictor(init, score_threshold=0.01, precision="fp32")
    paths = [p for p in sorted((pool / "images").glob("*.jpg")) if among is None or p.stem in among]
    doubts = [image_doubt(d)[0] for _, _, d in pred.predict_paths(paths)]
    return [paths[i].stem for i in np.argsort(-np.array(doubts), kind="stable")]


def measure(model: str | Path, heldout: list[Any]) -> dict[str, float]:
    from dfpe.model.evaluate import evaluate_model
    from dfpe.model.finetune import heldout_figures
    from dfpe.model.predict import Predictor

    return heldout_figures(evaluate_model(Predictor(model, score_threshold=0.001, precision="fp32"), heldout, progress=False))


def _cell(runs: list[dict[str, Any]], key: str) -> str:
    v = [r[key] for r in runs]
    fmt = "{:.1f}°" if key.endswith("_deg") else "{:.3f}"
    return fmt.format(float(np.mean(v))) + (f" ± {fmt.format(float(np.std(v, ddof=1)))}" if len(v) > 1 else "")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--init", default="default", help="the starting weights (a MODEL reference)")
    ap.add_argument("--renderer", default="v1", choices=("v1", "v2"), help="the domain's renderer")
    ap.add_argument("--sizes", type=int, nargs="+", default=[20, 50, 100])
    ap.add_argument("--orders", nargs="+", default=["random", "uncertainty"], choices=("random", "uncertainty", "rerank"))
    ap.add_argument("--minutes", type=float, default=10.0, help="fine-tuning budget per run (CPU minutes, wall clock)")
    ap.add_argument("--hue", type=float, default=40.0)
    ap.add_argument("--pool", type=int, default=120)
    ap.add_argument("--heldout", type=int, default=60)
    ap.add_argument("--seeds", type=int, nargs="+", default=[20261401],
                    help="pool seeds (held-out: seed + 1); the grid runs on the first, the goal cell on all")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()

    import torch

    from dfpe.model.finetune import FinetuneConfig, finetune_project
    from dfpe.model.sources import load_labelme_folder
    from dfpe.store import Project

    torch.set_num_threads(args.threads)
    t_all = time.perf_counter()
    work = args.work or Path(tempfile.mkdtemp(prefix="dfpe_loop_"))
    runs: list[dict[str, Any]] = []
    befores: list[dict[str, float]] = []
    heldout_fruits = heldout_images = 0
    for si, seed in enumerate(args.seeds):
        pool, held = work / f"pool_{seed}", work / f"heldout_{seed}"
        if not (pool / "manifest.json").exists():
            render(pool, max(args.pool, max(args.sizes)), seed, args.hue, args.renderer)
        if not (held / "manifest.json").exists():
            render(held, args.heldout, seed + 1, args.hue, args.renderer)
        heldout = [s for s, _ in load_labelme_folder(held, progress=False)]
        heldout_images += len(heldout)
        heldout_fruits += sum(len(s) for s in heldout)
        names = sorted(p.stem for p in (pool / "images").glob("*.jpg"))
        orders = {"random": [names[i] for i in np.random.default_rng(0).permutation(len(names))]}
        grid = si == 0
        cells = [(o, k) for o in args.orders for k in sorted(args.sizes)] if grid else [("random", GOAL_IMAGES)]
        if any(o in ("uncertainty", "rerank") for o, _ in cells):
            orders["uncertainty"] = doubt_order(pool, args.init)
        last: tuple[list[str], Path] | None = None  # rerank: the images and model of the size before
        befores.append({**measure(args.init, heldout), "seed": seed})
        print(f"{args.init} on the held-out set of seed {seed}:", befores[-1], flush=True)
        for order, k in cells:
            if order != "rerank":
                chosen = orders[order][:k]
            elif last is None:
                chosen = orders["uncertainty"][:k]
            else:
                rest = doubt_order(pool, last[1], among=set(names) - set(last[0]))
                chosen = last[0] + rest[: k - len(last[0])]
            proj_dir = project_of(pool, chosen, work / f"proj_{seed}_{order}_{k}")
            project = Project.open(proj_dir)
            cfg = FinetuneConfig(init=args.init, time_limit_s=args.minutes * 60, heldout_fraction=0.0, min_heldout=0,
                                 threads=args.threads)
            t0 = time.perf_counter()
            shutil.rmtree(work / f"run_{seed}_{order}_{k}", ignore_errors=True)
            summary = finetune_project(project, work / f"run_{seed}_{order}_{k}", cfg)
            wall = time.perf_counter() - t0
            project.close()
            after = measure(summary["model_path"], heldout)
            if order == "rerank":
                last = (chosen, Path(summary["model_path"]))
            runs.append({"seed": seed, "order": order, "labelled": k, "wall_s": wall, "epochs": summary["detector_epochs"],
                         "refiner_steps": summary["refiner_steps"], **after})
            print(runs[-1], flush=True)

    def reached(r: dict[str, Any]) -> bool:
        return all(r[key] >= bar for key, bar in GOAL.items())

    first = args.seeds[0]
    grid_runs = [r for r in runs if r["seed"] == first]
    needed = {o: min((r["labelled"] for r in grid_runs if r["order"] == o and reached(r)), default=None) for o in args.orders}
    domain = f"renderer {args.renderer}" + (f", hue turned {args.hue:g}°" if args.hue else "")
    lines = [
        f"Fine-tuning `{args.init}` on a domain it never trained on ({domain}; pool seeds "
        f"{', '.join(map(str, args.seeds))}, held-out seed + 1, never used for any choice): {args.minutes:g} CPU minutes per "
        f"run on {args.threads} threads, {args.heldout} held-out images per seed ({heldout_fruits} fruits over "
        f"{len(args.seeds)} seed(s)), figures against the rendered truth. The full grid ran on seed {first}; "
        + ("the goal cell (random order, 50 images) on every seed, mean ± sd over seeds. " if len(args.seeds) > 1 else "")
        + f"Measured in {(time.perf_counter() - t_all) / 60:.0f} min.",
        "",
        "| order | labelled images | seeds | wall | detector epochs | refiner steps | box recall | box mAP50 | kp mAP50 (tight) | orientation | yaw median | yaw p95 |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        f"| `{args.init}`, no labels | 0 | {len(befores)} | – | – | – | {_cell(befores, 'box_recall')} | {_cell(befores, 'box_mAP50')} | "
        f"{_cell(befores, 'kp_mAP50_tight')} | {_cell(befores, 'orientation_accuracy')} | {_cell(befores, 'yaw_median_deg')} | "
        f"{_cell(befores, 'yaw_p95_deg')} |",
    ]
    for order in args.orders:
        for k in sorted(args.sizes):
            rs = [r for r in runs if r["order"] == order and r["labelled"] == k]
            if not rs:
                continue
            lines.append(
                f"| {order} | {k} | {len(rs)} | {np.mean([r['wall_s'] for r in rs]) / 60:.1f} min | {np.mean([r['epochs'] for r in rs]):.0f} | "
                f"{np.mean([r['refiner_steps'] for r in rs]):.0f} | {_cell(rs, 'box_recall')} | {_cell(rs, 'box_mAP50')} | "
                f"{_cell(rs, 'kp_mAP50_tight')} | {_cell(rs, 'orientation_accuracy')} | {_cell(rs, 'yaw_median_deg')} | {_cell(rs, 'yaw_p95_deg')} |")
    goal_runs = [r for r in runs if r["order"] == "random" and r["labelled"] == GOAL_IMAGES]
    if goal_runs:
        mean = {key: float(np.mean([r[key] for r in goal_runs])) for key in GOAL}
        ok = all(mean[key] >= bar for key, bar in GOAL.items()) and args.minutes <= 10
        verdict = (f"{'**met**' if ok else '**not met**'} (random order, mean over {len(goal_runs)} seed(s): recall "
                   f"{mean['box_recall']:.3f}, kp mAP50 {mean['kp_mAP50_tight']:.3f}, in {args.minutes:g} min; seeds reaching it: "
                   f"{sum(map(reached, goal_runs))}/{len(goal_runs)}).")
    else:
        verdict = "not measured in this run."
    lines += ["", f"Goal: with {GOAL_IMAGES} labelled images and ≤ 10 CPU minutes, box recall ≥ {GOAL['box_recall']} and tight "
              f"keypoint mAP50 ≥ {GOAL['kp_mAP50_tight']}: " + verdict]
    for other in [o for o in args.orders if o != "random" and "random" in needed]:
        r, u = needed["random"], needed[other]
        ratio = f"{u / r:.2f}×" if r and u else "not computable on this grid"
        lines.append(f"Labelled images needed to reach that on seed {first} (smallest size on the grid {sorted(args.sizes)}): random "
                     f"{r or 'not reached'}, {ORDER_NAMES[other]} {u or 'not reached'}: {ratio} (goal ≤ 0.7×).")
    lines += ["", "![recall and keypoint mAP against labelled images](bench/plots/model_loop.png)", "",
              f"Command: `python -m bench.model_loop --init {args.init} --renderer {args.renderer} --hue {args.hue:g} --sizes "
              f"{' '.join(map(str, args.sizes))} --minutes {args.minutes:g} --orders {' '.join(args.orders)} --seeds "
              f"{' '.join(map(str, args.seeds))}`"]
    text = "\n".join(lines)
    print(text)
    if not args.no_report:
        plot(grid_runs, befores[0], ROOT / "bench" / "plots" / "model_loop.png")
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
