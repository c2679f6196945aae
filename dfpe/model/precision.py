"""Mixed precision: bfloat16 autocast for the convolutions, float32 for the rest.

On CPUs with AVX-512 BF16 (this project's machines) the forward and backward passes of
either network take about half the time in bfloat16 (``python -m bench.precision``). The
master weights, the optimiser, the losses, every soft-argmax and the decoding stay float32.
Training opts in with ``precision="bf16"``; prediction too (``Predictor(precision=...)``),
where it costs a little accuracy (BENCHMARKS.md), so float32 is the default everywhere.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from typing import Literal

import torch
from torch import Tensor

Precision = Literal["fp32", "bf16"]
PRECISIONS: tuple[Precision, ...] = ("fp32", "bf16")


def autocast(precision: Precision, device: torch.device | str) -> AbstractContextManager[object]:
    """The forward pass's context: bfloat16 autocast for ``bf16``, a no-op for ``fp32``."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    kind = torch.device(device).type
    return torch.autocast(kind, dtype=torch.bfloat16, enabled=precision == "bf16")


def as_float(out: dict[str, Tensor]) -> dict[str, Tensor]:
    """Head outputs in float32, so that the losses never run in bfloat16."""
    return {k: v.float() if v.is_floating_point() else v for k, v in out.items()}
