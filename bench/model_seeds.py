"""The model's bars on fresh seeds, weights side by side: mean and spread over seeds.

    python -m bench.model_seeds --weights old.pt default --seeds 20261601 20261602 20261603
                                [--count 200] [--renderers v2 v1] [--style net] [--style-count 100]

Every seed is rendered once per renderer into a temporary folder and every weight file
predicts the same images in the same run, so the figures are comparable. ``--style``
renders extra v2 sets whose backdrops are only that family (one the new weights were
trained without: a *held-out style*). Nothing here chose a checkpoint, a band or a
threshold: pass seeds that no training or tuning used. Writes the section "model_seeds"
of BENCHMARKS.md and bench/plots/model_seeds.png.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.report import update_section
from bench.weights import add_weight_args, make_predictors, mean_sd, weight_names, weights_command

#: (label, getter, format, bar: (comparison, value) or None)
FIGURES: list[tuple[str, Any, str, tuple[str, float] | None]] = [
    ("box recall (conf 0.3)", lambda r: r["matched"]["recall"], "{:.3f}", None),
    ("box mAP50", lambda r: r["box"]["mAP50"], "{:.3f}", None),
    ("tight keypoint mAP50", lambda r: r["pose_tight"]["mAP50"], "{:.3f}", (">=", 0.90)),
    ("orientation accuracy", lambda r: r["matched"]["orientation_accuracy"], "{:.3f}", (">=", 0.95)),
    ("roll median (°)", lambda r: r["angles"]["roll_deg"]["median"], "{:.2f}", ("<=", 3.0)),
    ("roll p95 (°)", lambda r: r["angles"]["roll_deg"]["p95"], "{:.2f}", ("<=", 15.0)),
    ("yaw median (°)", lambda r: r["angles"]["yaw_deg"]["median"], "{:.2f}", ("<=", 8.0)),
    ("yaw p95 (°)", lambda r: r["angles"]["yaw_deg"]["p95"], "{:.2f}", ("<=", 15.0)),
    ("pose box IoU with the true body box", lambda r: r["matched"].get("mean_body_iou", float("nan")), "{:.3f}", None),
]


def _met(v: list[float], bar: tuple[str, float] | None) -> str:
    if bar is None:
        return ""
    op, b = bar
    ok = [(x >= b) if op == ">=" else (x <= b) for x in v]
    mean = float(np.mean(v))
    mean_ok = mean >= b if op == ">=" else mean <= b
    return f"{'met' if mean_ok else '**missed**'} (seeds met: {sum(ok)}/{len(ok)})"


def main() -> None:
    ap = argparse.ArgumentParser()
    add_weight_args(ap)
    ap.add_argument("--seeds", type=int, nargs="+", default=[20261601, 20261602, 20261603])
    ap.add_argument("--count", type=int, default=200)
    ap.add_argument("--renderers", nargs="+", default=["v2", "v1"])
    ap.add_argument("--style", default=None, help="a v2 backdrop family held out of training: also render sets of it alone")
    ap.add_argument("--style-count", type=int, default=100)
    ap.add_argument("--precision", default="fp32", choices=("auto", "fp32", "bf16"))
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()
    names = weight_names(ap, args)

    import torch

    from dfpe.model.evaluate import evaluate_model
    from dfpe.model.sources import load_samples
    from dfpe.synth import write_dataset

    torch.set_num_threads(2)
    t0 = time.perf_counter()
    predictors = make_predictors(ap, args, score_threshold=0.001, precision=args.precision)
    tmp = tempfile.TemporaryDirectory(prefix="dfpe_bench_seeds_")
    sets: list[tuple[str, int, dict[str, Any]]] = [(r, s, {"renderer": r}) for r in args.renderers for s in args.seeds]
    if args.style:
        sets += [(f"v2 {args.style} only", s, {"renderer": "v2", "backdrops": args.style, "count": args.style_count}) for s in args.seeds]
    results: dict[str, dict[str, list[dict[str, Any]]]] = {}
    fruits: dict[str, int] = {}
    for kind, seed, kw in sets:
        folder = Path(tmp.name) / f"{kind.replace(' ', '_')}_{seed}"
        count = kw.pop("count", args.count)
        write_dataset(folder, count, seed=seed, size=(640, 640), progress=False, **kw)
        samples = [s for s, _ in load_samples(folder, progress=False)]
        fruits[kind] = fruits.get(kind, 0) + sum(len(s) for s in samples)
        for name, p in zip(names, predictors):
            rep = evaluate_model(p, samples, progress=False)
            results.setdefault(kind, {}).setdefault(name, []).append(rep)
            print(kind, seed, name, {f[0]: round(float(f[1](rep)), 4) for f in FIGURES}, flush=True)
    wall = time.perf_counter() - t0
    if args.no_report:
        return
    _plot(results, Path(__file__).resolve().parent / "plots" / "model_seeds.png")
    update_section("model_seeds", _markdown(args, names, results, fruits, wall))


def _markdown(args: argparse.Namespace, names: list[str], results: dict[str, dict[str, list[dict[str, Any]]]],
              fruits: dict[str, int], wall: float) -> str:
    seeds = ", ".join(str(s) for s in args.seeds)
    cmd = weights_command("bench.model_seeds", args)
    cmd += f" --seeds {' '.join(str(s) for s in args.seeds)} --count {args.count} --renderers {' '.join(args.renderers)}"
    if args.style:
        cmd += f" --style {args.style} --style-count {args.style_count}"
    lines = [
        "## model_seeds — the bars on fresh seeds, weights side by side",
        "",
        f"Seeds {seeds}, never used for training or for any choice (checkpoint, band, threshold); each weight file "
        f"predicts the same renders (640×640) in one run, precision {args.precision}, the default prediction path "
        "(pyramid, refiner, suppression). Figures are the mean ± sd over the seeds; a bar is judged on the mean, and "
        f"the seeds that meet it are counted. Measured in {wall / 60:.1f} min, rendering included.",
        "",
    ]
    for kind, by_name in results.items():
        n_img = args.style_count if "only" in kind else args.count
        lines += [f"### {kind} renders ({n_img} images per seed, {fruits[kind]} labelled fruits over the seeds)", ""]
        lines.append("| figure | " + " | ".join(names) + " | bar |")
        lines.append("| --- | " + " | ".join("---" for _ in names) + " | --- |")
        for label, get, fmt, bar in FIGURES:
            cells = []
            for n in names:
                vals = [float(get(r)) for r in by_name[n]]
                cell = mean_sd(vals, fmt)
                if bar is not None:
                    cell += f" — {_met(vals, bar)}"
                cells.append(cell)
            goal = "" if bar is None else f"{bar[0]} {bar[1]:g}"
            lines.append(f"| {label} | " + " | ".join(cells) + f" | {goal} |")
        lines.append("")
    lines += [f"Command: `{cmd}`", "", "![bars per seed](bench/plots/model_seeds.png)"]
    return "\n".join(lines)


def _plot(results: dict[str, dict[str, list[dict[str, Any]]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    show = [f for f in FIGURES if f[3] is not None]
    fig, axes = plt.subplots(1, len(show), figsize=(3.2 * len(show), 3.6))
    kinds = list(results)
    for ax, (label, get, _, bar) in zip(axes, show):
        for j, kind in enumerate(kinds):
            for k, (name, reps) in enumerate(results[kind].items()):
                x = j + (k - (len(results[kind]) - 1) / 2) * 0.25
                vals = [float(get(r)) for r in reps]
                ax.scatter([x] * len(vals), vals, s=14, color=f"C{k}", label=name if j == 0 else None)
        if bar is not None:
            ax.axhline(bar[1], color="k", ls="--", lw=0.8)
        ax.set_xticks(range(len(kinds)), kinds, rotation=20, fontsize=7)
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
