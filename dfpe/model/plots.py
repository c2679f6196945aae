"""Pictures of a training run and of an evaluation: curves read better than tables of epochs."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def _pyplot():  # noqa: ANN202
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(fig: Any, axes: Any, out: str | Path) -> Path:
    """Grid and legend on every panel, then the PNG (its folder made)."""
    plt = _pyplot()
    for a in axes:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def _losses(ax: Any, history: Sequence[dict[str, Any]], minutes: Any, keys: Sequence[str], title: str) -> None:
    """The loss terms every record has, on a log scale."""
    for key in keys:
        if all(key in h for h in history):
            ax.plot(minutes, [h[key] for h in history], label=key)
    ax.set_yscale("log")
    ax.set_title(title)


def plot_history(history: Sequence[dict[str, Any]], out: str | Path) -> Path:
    """Training losses (left), validation keypoint mAP and orientation accuracy (middle),
    validation roll and yaw medians (right), against training minutes."""
    plt = _pyplot()
    minutes = np.array([h["elapsed_s"] for h in history]) / 60
    fig, ax = plt.subplots(1, 3, figsize=(14, 3.8))
    _losses(ax[0], history, minutes, ("loss", "kp", "orient", "pol", "near", "vis"), "training loss (per epoch)")
    val = [h for h in history if "score" in h]
    vm = np.array([h["elapsed_s"] for h in val]) / 60
    for key, label in (("mAP50_P", "keypoint mAP50 (tight σ)"), ("mAP50_B", "box mAP50 (front/back classes)"), ("orient_acc", "orientation accuracy")):
        ax[1].plot(vm, [h[key] for h in val], marker=".", label=label)
    ax[1].set_ylim(0, 1)
    ax[1].set_title("validation")
    for key, label in (("roll_med", "roll median"), ("yaw_med", "yaw median"), ("yaw_p95", "yaw p95")):
        ax[2].plot(vm, [h[key] for h in val], marker=".", label=label)
    ax[2].set_yscale("log")
    ax[2].set_title("validation angle errors (degrees)")
    for a in ax:
        a.set_xlabel("training minutes")
    return _finish(fig, ax, out)


def plot_errors_by_yaw(report: dict[str, Any], out: str | Path, bars: tuple[float, float] = (8.0, 15.0)) -> Path:
    """Roll and yaw error (median and p95) per bin of true |yaw|, with the issue's bars."""
    plt = _pyplot()
    rows = report["angles"]["by_true_yaw"]
    mid = [(r["true_abs_yaw_deg"][0] + r["true_abs_yaw_deg"][1]) / 2 for r in rows]
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for key, colour in (("roll", "tab:blue"), ("yaw", "tab:orange")):
        ax.plot(mid, [r[key]["median"] for r in rows], marker="o", color=colour, label=f"{key} median")
        ax.plot(mid, [r[key]["p95"] for r in rows], marker="^", ls="--", color=colour, label=f"{key} p95")
    ax.axhline(bars[0], color="grey", lw=0.8, ls=":", label=f"yaw median bar {bars[0]:g}°")
    ax.axhline(bars[1], color="black", lw=0.8, ls=":", label=f"p95 bar {bars[1]:g}°")
    ax.set_yscale("log")
    ax.set_xlabel("true |yaw| (degrees)")
    ax.set_ylabel("error (degrees)")
    ax.set_title("detector pose errors by true |yaw|")
    return _finish(fig, [ax], out)


def plot_refiner_history(history: Sequence[dict[str, Any]], out: str | Path) -> Path:
    """The refiner's training losses (left) and its crop-level validation (right: pole error
    against the detector-like guess it was given, box IoU), by training minutes."""
    plt = _pyplot()
    minutes = np.array([h["elapsed_s"] for h in history]) / 60
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    _losses(ax[0], history, minutes, ("loss", "kp", "heat", "box"), "training loss")
    val = [h for h in history if "oks50" in h]
    vm = np.array([h["elapsed_s"] for h in val]) / 60
    for key, label in (("oks50", "share at tight OKS ≥ 0.5"), ("box_iou", "box IoU"), ("prior_box_iou", "IoU of the guessed boxes")):
        ax[1].plot(vm, [h[key] for h in val], marker=".", label=label)
    ax[1].plot(vm, [1 - 10 * h["kp_err_median"] for h in val], marker=".", label="1 − 10 × median pole error (fraction of diagonal)")
    ax[1].plot(vm, [1 - 10 * h["prior_err_median"] for h in val], ls=":", color="grey", label="the same for the guesses it is given")
    ax[1].set_title("validation on crops")
    for a in ax:
        a.set_xlabel("training minutes")
    return _finish(fig, ax, out)


def plot_before_after(before: dict[str, float], after: dict[str, float], out: str | Path, title: str = "held-out") -> Path:
    """The held-out figures of the initial and the fine-tuned model side by side: shares
    (recall, mAP, orientation; higher is better) left, angle errors (lower is better) right."""
    plt = _pyplot()
    shares = [k for k in ("box_recall", "box_mAP50", "kp_mAP50_tight", "orientation_accuracy") if k in before]
    angles = [k for k in ("roll_median_deg", "yaw_median_deg", "yaw_p95_deg") if k in before]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6), gridspec_kw={"width_ratios": [len(shares), len(angles)]})
    for a, keys, label in ((ax[0], shares, "share (higher is better)"), (ax[1], angles, "degrees (lower is better)")):
        x = np.arange(len(keys))
        for dx, vals, name in ((-0.2, before, "before"), (0.2, after, "after")):
            v = np.nan_to_num(np.array([vals[k] for k in keys], float), nan=0.0)
            bars = a.bar(x + dx, v, 0.4, label=name)
            a.bar_label(bars, fmt="%.2f", fontsize=7)
        a.set_xticks(x, [k.replace("_deg", "").replace("_", " ") for k in keys], fontsize=8)
        a.set_ylabel(label)
    ax[0].set_ylim(0, 1.1)
    fig.suptitle(title)
    return _finish(fig, ax, out)
