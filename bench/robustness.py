"""Robustness of the shipped detector: one box per fruit on close-ups, and a corruption suite.

    python -m bench.robustness [--weights default [NEW ...]] [--renderer v1|v2] [--count 60]
                               [--closeup-seeds 20261301 20261302 20261303]
                               [--corrupt-count 40] [--seed 20261311] [--severities 1 2 3 4 5]

Renders into a temporary folder (seeds no choice was tuned on: the suppression's constants
came from seed 7): single-fruit close-ups (``dfpe synth --layout closeup``) of three seeds,
and orchard renders of one held-out seed, which are then corrupted (:mod:`dfpe.corruptions`)
at every severity. The detector runs once per image with the suppression off; the default
prediction path's suppression (:func:`dfpe.model.suppress.apply`, the last step of
``Predictor.predict``) is then applied to the same detections, so "with" and "without" are
side by side in one run; so are several ``--weights`` (old next to new, the same images).
Writes the section "robustness" of BENCHMARKS.md and bench/plots/robustness.png.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.report import update_section
from bench.weights import add_weight_args, make_predictors, mean_sd, weight_names, weights_command

CONF = 0.3
RECALL_GOAL = 0.9


def _false_of(s: Any, d: Any, conf: float) -> tuple[int, int, np.ndarray]:
    """One image's boxes at ``conf``, how many matched a labelled fruit one-to-one (IoU ≥ 0.5),
    and the false boxes: the rest, less those on an ignored (> 50 % hidden) fruit."""
    from dfpe.metrics import iou_matrix
    from dfpe.model.evaluate import match

    d = d.select(d.scores >= conf)
    gi, di = match(s.boxes.reshape(-1, 4), d.boxes)
    rest = d.boxes[np.setdiff1d(np.arange(len(d)), di)]
    ign = np.asarray(s.extra.get("ignore_boxes", np.zeros((0, 4))), np.float64).reshape(-1, 4)
    if len(ign) and len(rest):
        rest = rest[iou_matrix(rest, ign).max(1) < 0.5]
    return len(d), len(gi), rest


def _on_fruit(b: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Per box of ``b``: on one of the fruits ``g`` (IoU ≥ 0.1 with it or half inside it)."""
    from dfpe.metrics import iou_matrix
    from dfpe.model.suppress import containment_matrix

    if not len(b) or not len(g):
        return np.zeros(len(b), bool)
    return ((iou_matrix(b, g) >= 0.1) | (containment_matrix(g, b).T >= 0.5)).any(1)


def false_boxes(samples: Sequence[Any], dets: Sequence[Any], conf: float = CONF) -> tuple[int, int, int, int]:
    """(boxes at ``conf``, of which matched one-to-one to a labelled fruit at IoU ≥ 0.5, false
    boxes, of which duplicates: on a labelled fruit that has its own box already — IoU ≥ 0.1
    with it or half inside it): a box on an ignored (> 50 % hidden) fruit is neither matched
    nor false."""
    n = matched = false = dup = 0
    for s, d in zip(samples, dets):
        k, m, b = _false_of(s, d, conf)
        n, matched, false = n + k, matched + m, false + len(b)
        dup += int(_on_fruit(b, s.boxes.reshape(-1, 4)).sum())
    return n, matched, false, dup


#: What a false box sits on, in the order it is asked (the first that holds).
SITS_ON = ("unlabelled fruit", "part of an unlabelled fruit", "part of a labelled fruit", "background")


def false_box_places(samples: Sequence[Any], dets: Sequence[Any], conf: float = CONF) -> dict[str, int]:
    """The false boxes of :func:`false_boxes` by what they sit on: a fruit of a stage that
    carries no label (IoU ≥ 0.5 with it; renderer v2's unripe and turning fruit), a part of
    one (half inside it), a part of a labelled fruit (a duplicate), or neither."""
    from dfpe.metrics import iou_matrix
    from dfpe.model.suppress import containment_matrix

    out = dict.fromkeys(SITS_ON, 0)
    for s, d in zip(samples, dets):
        b = _false_of(s, d, conf)[2]
        if not len(b):
            continue
        unl = np.asarray(s.extra.get("unlabelled_boxes", np.zeros((0, 4))), np.float64).reshape(-1, 4)
        whole = iou_matrix(b, unl).max(1) >= 0.5 if len(unl) else np.zeros(len(b), bool)
        part_u = ~whole & ((containment_matrix(unl, b).T >= 0.5).any(1) if len(unl) else False)
        part_l = ~whole & ~part_u & _on_fruit(b, s.boxes.reshape(-1, 4))
        for key, mask in zip(SITS_ON, (whole, part_u, part_l, ~(whole | part_u | part_l))):
            out[key] += int(np.sum(mask))
    return out


def predict_all(predictor: Any, images: Sequence[np.ndarray], batch: int = 4) -> list[Any]:
    out: list[Any] = []
    for i in range(0, len(images), batch):
        out.extend(predictor.predict(list(images[i : i + batch])))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    add_weight_args(ap)
    ap.add_argument("--renderer", default="v1", choices=("v1", "v2"))
    ap.add_argument("--count", type=int, default=60, help="close-up renders per seed")
    ap.add_argument("--corrupt-count", type=int, default=40, help="held-out renders, each corrupted at every level")
    ap.add_argument("--closeup-seeds", type=int, nargs="+", default=[20261301, 20261302, 20261303])
    ap.add_argument("--seed", type=int, default=20261311, help="held-out orchard renders for the corruption suite")
    ap.add_argument("--severities", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--precision", default="fp32", choices=("auto", "fp32", "bf16"))
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()
    names = weight_names(ap, args)

    import torch

    from dfpe.corruptions import CORRUPTIONS, corrupt
    from dfpe.imageio import read_image
    from dfpe.model import suppress
    from dfpe.model.evaluate import evaluate_detections
    from dfpe.model.sources import load_samples
    from dfpe.synth import write_dataset

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    predictors = dict(zip(names, make_predictors(ap, args, score_threshold=0.001, precision=args.precision, suppress=None)))
    settings = suppress.SuppressSettings()
    tmp = tempfile.TemporaryDirectory(prefix="dfpe_bench_robust_")
    root = Path(tmp.name)

    # 1. Close-ups: one fruit filling 40-90 % of the frame.
    per_seed: dict[str, list[dict[str, float]]] = {n: [] for n in names}
    for seed in args.closeup_seeds:
        folder = root / f"closeup_{seed}"
        write_dataset(folder, args.count, seed=seed, size=(640, 640), progress=False, layout="closeup", renderer=args.renderer)
        samples = [s for s, _ in load_samples(folder)]
        images = [read_image(s.image) for s in samples]
        fruits = sum(len(s) for s in samples)
        for name, predictor in predictors.items():
            raw = predict_all(predictor, images)
            row: dict[str, float] = {"seed": seed, "images": len(samples), "fruits": fruits}
            for tag, dets in (("off", raw), ("on", [suppress.apply(d, settings) for d in raw])):
                n, matched, false, dup = false_boxes(samples, dets)
                one = sum(int((d.scores >= CONF).sum()) == len(s) for s, d in zip(samples, dets))
                places = false_box_places(samples, dets)
                row |= {f"sits_{tag}_{k}": v / len(samples) for k, v in places.items()}
                row |= {f"false_{tag}": false / len(samples), f"per_fruit_{tag}": n / max(fruits, 1),
                        f"on_fruit_{tag}": (matched + dup) / max(matched, 1),
                        f"recall_{tag}": matched / max(fruits, 1), f"exact_{tag}": one / len(samples)}
            per_seed[name].append(row)
            print(name, row, flush=True)

    # 2. Corruptions of held-out orchard renders.
    folder = root / f"heldout_{args.seed}"
    write_dataset(folder, args.corrupt_count, seed=args.seed, size=(640, 640), progress=False, renderer=args.renderer)
    samples = [s for s, _ in load_samples(folder)]
    clean = [read_image(s.image) for s in samples]

    def measure(predictor: Any, images: Sequence[np.ndarray]) -> dict[str, float]:
        raw = predict_all(predictor, images)
        on = [suppress.apply(d, settings) for d in raw]
        rep = evaluate_detections(samples, on, conf=CONF)
        f_off = false_boxes(samples, raw)[2]
        f_on = false_boxes(samples, on)[2]
        return {"recall": rep["matched"]["recall"], "box_map50": rep["box"]["mAP50"], "kp_map50": rep["pose_tight"]["mAP50"],
                "false_on": f_on / len(samples), "false_off": f_off / len(samples)}

    results: dict[str, dict[str, dict[int, dict[str, float]]]] = {n: {"clean": {0: measure(p, clean)}} for n, p in predictors.items()}
    for cname in CORRUPTIONS:
        for sev in args.severities:
            imgs = [corrupt(im, cname, sev, seed=args.seed * 100 + i) for i, im in enumerate(clean)]
            for name, predictor in predictors.items():
                results[name].setdefault(cname, {})[sev] = measure(predictor, imgs)
                print(name, cname, sev, results[name][cname][sev], flush=True)
    wall = time.perf_counter() - t0

    if args.no_report:  # a trial run leaves the committed figures alone
        return
    _plot(results, args.severities, Path(__file__).resolve().parent / "plots" / "robustness.png")
    update_section("robustness", _markdown(args, names, per_seed, results, samples, wall, next(iter(predictors.values())).precision))


def _plot(results: dict[str, dict[str, dict[int, dict[str, float]]]], severities: Sequence[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    fig, axes = plt.subplots(len(names), 3, figsize=(14, 4.0 * len(names)), squeeze=False)
    fig.suptitle("held-out renders under corruption (suppression on)")
    for row, name in zip(axes, names):
        for key, ax, title in (("recall", row[0], "box recall at conf 0.3"), ("kp_map50", row[1], "tight keypoint mAP50"),
                               ("false_on", row[2], "false boxes per image at conf 0.3")):
            for cname, by_sev in results[name].items():
                if cname == "clean":
                    continue
                xs = [0, *severities]
                ys = [results[name]["clean"][0][key], *(by_sev[s][key] for s in severities)]
                ax.plot(xs, ys, marker="o", label=cname)
            if key == "recall":
                ax.axhline(RECALL_GOAL, color="k", ls="--", lw=0.8, label=f"goal {RECALL_GOAL}")
                ax.set_ylim(0, 1.02)
            if key == "kp_map50":
                ax.set_ylim(0, 1.02)
            if key == "false_on":
                ax.set_yscale("symlog", linthresh=1.0)
            ax.set_xlabel("severity (0 = clean)")
            ax.set_title(f"{name}: {title}", fontsize=10)
            ax.grid(alpha=0.3)
        row[0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _markdown(args: argparse.Namespace, names: list[str], per_seed: dict[str, list[dict[str, float]]],
              results: dict[str, dict[str, dict[int, dict[str, float]]]], samples: Sequence[Any], wall: float, precision: str) -> str:
    seeds = ", ".join(str(s) for s in args.closeup_seeds)
    cmd = weights_command("bench.robustness", args)
    cmd += (f" --renderer {args.renderer} --count {args.count} --closeup-seeds {' '.join(map(str, args.closeup_seeds))}"
            f" --corrupt-count {args.corrupt_count} --seed {args.seed}")
    first = per_seed[names[0]]
    lines = [
        "## Robustness (`python -m bench.robustness`)",
        "",
        f"Weights {', '.join(f'`{n}`' for n in names)} on the same images in one run; renderer {args.renderer}; precision "
        f"{precision}, 1 thread (on a machine shared with other work); measured in {wall / 60:.1f} min, rendering included. "
        "Suppression: the default prediction path's last step (`dfpe.model.suppress`: small boxes on parts of a bigger "
        "confident box rescored, then a box ≥ 70 % inside a box that outranks it — more confident, or bigger and "
        "scoring ≥ 0.3 — dropped), applied to the same detections "
        "as \"without\". Its constants were chosen on seed 7; every seed here is fresh.",
        "",
        f"### Single-fruit close-ups ({args.count} renders of `dfpe synth --layout closeup` per seed, seeds {seeds}; "
        f"{sum(r['fruits'] for r in first):.0f} labelled fruits; mean ± sd over seeds), conf {CONF}",
        "",
        "| | " + " | ".join(f"{n}: without suppression | {n}: with (default)" for n in names) + " |",
        "| --- |" + " --- | --- |" * len(names),
    ]
    for label, key, fmt in (("false boxes per image", "false", "{:.2f}"), ("boxes per fruit: all boxes ÷ labelled fruits (goal ≤ 1.1)", "per_fruit", "{:.2f}"),
                            ("boxes on a found fruit: its own + duplicates on it ÷ fruits found", "on_fruit", "{:.2f}"),
                            ("images with exactly one box per fruit", "exact", "{:.1%}"), ("box recall (IoU ≥ 0.5)", "recall", "{:.3f}")):
        cells = [f"{mean_sd([r[f'{key}_off'] for r in per_seed[n]], fmt)} | {mean_sd([r[f'{key}_on'] for r in per_seed[n]], fmt)}" for n in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
        if key == "false":  # where they sit (renderer v2 records the unlabelled fruit)
            for place in SITS_ON:
                cells = [" | ".join(mean_sd([r.get(f"sits_{tag}_{place}", float("nan")) for r in per_seed[n]], fmt)
                                    for tag in ("off", "on")) for n in names]
                lines.append(f"| … on {place} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"### Corruptions ({len(samples)} held-out orchard renders of seed {args.seed} at 640×640, "
        f"{sum(len(s) for s in samples)} labelled fruits; `dfpe.corruptions`, ImageNet-C style)",
        "",
        f"Box recall at conf {CONF} / tight keypoint mAP50 / false boxes per image with suppression, "
        + (" → ".join(names) + " in each cell" if len(names) > 1 else names[0]) + ". Clean: "
        + " → ".join(f"{results[n]['clean'][0]['recall']:.3f} / {results[n]['clean'][0]['kp_map50']:.3f} / {results[n]['clean'][0]['false_on']:.2f}" for n in names)
        + ".",
        "",
        "| corruption | " + " | ".join(f"severity {s}" for s in args.severities) + " |",
        "| --- |" + " --- |" * len(args.severities),
    ]
    for cname in results[names[0]]:
        if cname == "clean":
            continue
        cells = [" → ".join(f"{results[n][cname][s]['recall']:.3f} / {results[n][cname][s]['kp_map50']:.3f} / {results[n][cname][s]['false_on']:.2f}"
                            for n in names) for s in args.severities]
        lines.append(f"| {cname} | " + " | ".join(cells) + " |")
    lines += ["", "![recall, keypoint mAP50 and false boxes vs severity](bench/plots/robustness.png)", "", "Goals of issue 14 measured here:", ""]
    for n in names:
        on_pf = float(np.mean([r["per_fruit_on"] for r in per_seed[n]]))
        on_fruit = float(np.mean([r["on_fruit_on"] for r in per_seed[n]]))
        lines.append(f"- `{n}`: boxes per fruit on close-ups ≤ 1.1: {'**met**' if on_pf <= 1.1 else '**not met**'} ({on_pf:.2f} with suppression, "
                     f"every box counted, those on background and on unlabelled turning or unripe fruit included; "
                     f"boxes on each found fruit: {on_fruit:.2f}).")
        if 3 in args.severities:
            res = results[n]
            met = [c for c, b in res.items() if c != "clean" and b[3]["recall"] >= RECALL_GOAL]
            missed = [f"{c} ({b[3]['recall']:.3f})" for c, b in res.items() if c != "clean" and b[3]["recall"] < RECALL_GOAL]
            lines.append(f"- `{n}`: box recall ≥ {RECALL_GOAL} at severity 3: **met** for {', '.join(met) or 'none'}; "
                         f"**not met** for {', '.join(missed) or 'none'}.")
    lines += ["", f"Command: `{cmd}`"]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
