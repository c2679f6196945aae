"""Cost of one training view: the whole image resampled against only the window shown.

    python -m bench.augment --data out/train [--views 64] [--runs 15]

DATA is a ``dfpe synth`` folder (the shipped weights learnt on 640×640 renders). Each
candidate makes the same views, drawn by ``plan_view`` at the shipped weights' settings
(128 px crops, fruit-centred at 40–110 px), and they are timed in alternation, one thread
each, as the training loader runs:

- *whole image*: decode the JPEG, resample the whole image to the view's scale, then mirror,
  turn and cut (how views were made before);
- *window*: decode the JPEG, resample only the source pixels that land on the canvas;
- *window, shrunk decode*: the same, with the JPEG decoder shrinking the image 2, 4 or 8×
  where the view shrinks it by as much (what ``dfpe train`` does);
- *whole item*: ``TrainDataset[i]``, the last with its labels and dense targets.

Writes the section "augment" of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from bench.report import update_section
from bench.timing import alternate

SHIPPED = {"fruit_centred": 1.0, "fruit_px": (40.0, 110.0)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--views", type=int, default=64)
    ap.add_argument("--runs", type=int, default=15)
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()

    import torch

    from dfpe.model.data import (
        PAD_VALUE,
        AugmentConfig,
        TrainDataset,
        View,
        load_rgb,
        plan_view,
        render_view,
    )
    from dfpe.model.sources import load_samples

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    samples = [s for s, _ in load_samples(args.data, progress=False) if len(s)][: args.views]
    cfg = AugmentConfig(**SHIPPED)  # type: ignore[arg-type]
    views = []
    for i, s in enumerate(samples):
        h, w = s.extra["size"]  # type: ignore[misc]
        views.append(plan_view(s, (w, h), np.random.default_rng([0, 0, i]), 128, cfg))

    def whole(s_view: tuple[object, View]) -> None:
        s, v = s_view
        img = load_rgb(s.image)  # type: ignore[attr-defined]
        img = cv2.resize(img, v.scaled, interpolation=cv2.INTER_AREA if max(v.scale) < 1 else cv2.INTER_LINEAR)
        if v.flip:
            img = img[:, ::-1]
        img = np.rot90(img, v.turns)
        canvas = np.full((128, 128, 3), PAD_VALUE, np.uint8)
        ox, oy = v.origin
        x0, y0 = max(ox, 0), max(oy, 0)
        x1, y1 = min(ox + 128, img.shape[1]), min(oy + 128, img.shape[0])
        canvas[y0 - oy : y1 - oy, x0 - ox : x1 - ox] = img[y0:y1, x0:x1]

    def window(s_view: tuple[object, View], shrink: bool) -> None:
        s, v = s_view
        r = v.reduction() if shrink else 1
        render_view(load_rgb(s.image, r), v, r)  # type: ignore[attr-defined]

    ds = TrainDataset(samples, 128, 0, cfg, 4)
    pairs = list(zip(samples, views))
    fns = {
        "whole image": lambda: [whole(p) for p in pairs],
        "window": lambda: [window(p, False) for p in pairs],
        "window, shrunk decode": lambda: [window(p, True) for p in pairs],
        "whole item (TrainDataset)": lambda: [ds[i] for i in range(len(samples))],
    }
    timed = alternate(fns, args.runs, warmup=1)
    per_view = {k: {q: v[q] / len(samples) for q in ("median", "p95")} for k, v in timed.items()}
    shrunk = sum(v.reduction() > 1 for v in views)
    print(json.dumps(per_view, indent=1))
    if args.no_report:
        return
    base = per_view["whole image"]["median"]
    lines = [
        "## augment — making one training view",
        "",
        f"`python -m bench.augment --data {args.data} --views {args.views} --runs {args.runs}`: the same "
        f"{len(samples)} views of 640×640 renders (128 px crops, fruit-centred at 40–110 px, as the shipped "
        f"weights were trained; {shrunk} of them shrink the image by half or more), made each way in turn, "
        "one thread. Milliseconds per view, median / p95 over the rounds.",
        "",
        "| pixels of a view | ms per view | whole image ÷ this (medians) |",
        "| --- | --- | --- |",
    ]
    for name, r in per_view.items():
        lines.append(f"| {name} | {r['median']:.2f} / {r['p95']:.2f} | {base / r['median']:.2f}× |")
    lines += [
        "",
        "The whole item adds the labels and the dense targets to the shrunk-decode window. Labels follow "
        "the pixels exactly either way (`tests/test_augment_views.py`).",
    ]
    update_section("augment", "\n".join(lines))


if __name__ == "__main__":
    main()
