"""Training-step cost of both networks in float32 and under bfloat16 autocast, side by side.

    python -m bench.precision [--runs 20] [--threads 2]

Times forward + backward of the detector (batch 32 at 128×128, the shipped weights'
training crop) and of the pole refiner (batch 64 of 64×64 crops), alternating fp32 and bf16
round after round so that the shared machine's load falls on both alike. Writes the section
"precision" of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json

from bench.report import update_section
from bench.timing import alternate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-report", action="store_true")
    args = ap.parse_args()

    import torch

    from dfpe.model.network import FruitNet
    from dfpe.model.precision import as_float, autocast
    from dfpe.model.refiner import IN_CHANNELS, PoleRefiner

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    nets = {
        "detector (batch 32, 128×128)": (FruitNet(), torch.rand(32, 3, 128, 128)),
        "refiner (batch 64, 64×64 crops)": (PoleRefiner(), torch.rand(64, IN_CHANNELS, 64, 64)),
    }
    results: dict[str, dict[str, dict[str, float]]] = {}
    for name, (net, x) in nets.items():
        net.train().to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)

        def step(precision: str, net=net, x=x) -> None:  # noqa: ANN001
            with autocast(precision, "cpu"):  # type: ignore[arg-type]
                out = net(x)
            sum(v.abs().mean() for v in as_float(out).values()).backward()

        results[name] = alternate({p: (lambda p=p: step(p)) for p in ("fp32", "bf16")}, args.runs)
    print(json.dumps(results, indent=1))
    if args.no_report:
        return
    lines = [
        "## precision — training step in float32 and bfloat16",
        "",
        f"`python -m bench.precision --runs {args.runs} --threads {args.threads}`: forward + backward of each "
        "network (training mode, channels-last, as `dfpe train` and `dfpe train-refiner` run them), fp32 and "
        "bf16 timed in alternation. Milliseconds, median / p95.",
        "",
        "| network | fp32 | bf16 (autocast) | fp32 ÷ bf16 (medians) |",
        "| --- | --- | --- | --- |",
    ]
    for name, r in results.items():
        lines.append(
            f"| {name} | {r['fp32']['median']:.1f} / {r['fp32']['p95']:.1f} | {r['bf16']['median']:.1f} / "
            f"{r['bf16']['p95']:.1f} | {r['fp32']['median'] / r['bf16']['median']:.2f}× |"
        )
    lines += [
        "",
        "A whole training step also makes its batch (the detector's in a loader process), computes the "
        "losses and steps the optimiser in float32, so it gains less than the passes; README.md gives "
        "the whole-step rates measured for the shipped weights.",
    ]
    update_section("precision", "\n".join(lines))


if __name__ == "__main__":
    main()
