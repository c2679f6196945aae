"""What the benches that put several weight files side by side share: the ``--weights`` /
``--names`` options, the command line that reproduces a run, and mean ± sd over seeds."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import numpy as np


def add_weight_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--weights", nargs="+", default=["default"])
    ap.add_argument("--names", nargs="+", default=None, help="a name per weight for the tables")
    ap.add_argument("--options", nargs="+", default=None,
                    help="per weight, how it predicts: '-' (the defaults) or KEY=VALUE,… with keys "
                         f"{', '.join(sorted(OPTION_KEYS))} (e.g. flip_orientation=0,symmetric_unseen=0: the prediction path before the mirror-image orientation and the symmetric hidden pair)")


#: Prediction options a bench can set per weight: Predictor arguments and refiner settings.
OPTION_KEYS = {"min_side": int, "mirror_hidden": bool, "condition": bool, "flip_orientation": bool, "symmetric_unseen": bool, "verify": bool}


def _parse(text: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in filter(None, text.split(",")) if text != "-" else ():
        key, _, value = item.partition("=")
        if key not in OPTION_KEYS:
            raise SystemExit(f"--options: unknown key {key!r} (known: {', '.join(sorted(OPTION_KEYS))})")
        out[key] = value.lower() in ("1", "true", "yes") if OPTION_KEYS[key] is bool else OPTION_KEYS[key](value)
    return out


def make_predictors(ap: argparse.ArgumentParser, args: argparse.Namespace, **kw: Any) -> list[Any]:
    """One :class:`~dfpe.model.predict.Predictor` per ``--weights``, with its ``--options``."""
    from dataclasses import replace

    from dfpe.model.predict import Predictor

    opts = args.options or ["-"] * len(args.weights)
    if len(opts) != len(args.weights):
        ap.error("--options needs one entry per weight ('-' for the defaults)")
    out = []
    for w, o in zip(args.weights, opts):
        o = _parse(o)
        extra: dict[str, Any] = {k: o[k] for k in ("min_side", "flip_orientation", "verify") if k in o}
        if o.get("condition", True) is False:
            extra["condition"] = None
        p = Predictor(w, **kw, **extra)
        if refined := {k: o[k] for k in ("mirror_hidden", "symmetric_unseen") if k in o}:
            p.refine_settings = replace(p.refine_settings, **refined)
        out.append(p)
    return out


def weight_names(ap: argparse.ArgumentParser, args: argparse.Namespace) -> list[str]:
    """The tables' name of each weight (its reference when ``--names`` is not given)."""
    names = args.names or args.weights
    if len(names) != len(args.weights):
        ap.error("--names needs one name per weight")
    return list(names)


def weights_command(module: str, args: argparse.Namespace) -> str:
    """``python -m MODULE --weights … [--names …]``: the rest of the options follow."""
    cmd = f"python -m {module} --weights " + " ".join(args.weights)
    cmd += " --names " + " ".join(args.names) if args.names else ""
    return cmd + (" --options " + " ".join(args.options) if args.options else "")


def mean_sd(values: Sequence[float], fmt: str = "{:.2f}") -> str:
    """``mean ± sd`` (sample sd; 0 for one value), or — when no value is finite."""
    v = np.asarray(values, float)
    if not np.isfinite(v).any():
        return "—"
    return f"{fmt.format(v.mean())} ± {fmt.format(v.std(ddof=1) if len(v) > 1 else 0.0)}"
