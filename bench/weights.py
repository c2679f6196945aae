"""What the benches that put several weight files side by side share: the ``--weights`` /
``--names`` options, the command line that reproduces a run, and mean ± sd over seeds."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import numpy as np


def add_weight_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--weights", nargs="+", default=["default"])
    ap.add_argument("--names", nargs="+", default=None, help="a name per weight for the tables")


def weight_names(ap: argparse.ArgumentParser, args: argparse.Namespace) -> list[str]:
    """The tables' name of each weight (its reference when ``--names`` is not given)."""
    names = args.names or args.weights
    if len(names) != len(args.weights):
        ap.error("--names needs one name per weight")
    return list(names)


def weights_command(module: str, args: argparse.Namespace) -> str:
    """``python -m MODULE --weights … [--names …]``: the rest of the options follow."""
    cmd = f"python -m {module} --weights " + " ".join(args.weights)
    return cmd + (" --names " + " ".join(args.names) if args.names else "")


def mean_sd(values: Sequence[float], fmt: str = "{:.2f}") -> str:
    """``mean ± sd`` (sample sd; 0 for one value), or — when no value is finite."""
    v = np.asarray(values, float)
    if not np.isfinite(v).any():
        return "—"
    return f"{fmt.format(v.mean())} ± {fmt.format(v.std(ddof=1) if len(v) > 1 else 0.0)}"
