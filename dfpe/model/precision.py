"""Mixed precision: bfloat16 autocast for the convolutions, float32 for the rest.

On CPUs with AVX-512 BF16 (this project's machines) the forward and backward passes of
either network take about half the time in bfloat16 (``python -m bench.precision``). The
master weights, the optimiser, the losses, every soft-argmax and the decoding stay float32.
Training opts in with ``precision="bf16"``. Prediction defaults to ``"auto"``: bfloat16 where
the hardware computes it natively (a CPU with AVX-512 BF16 or AMX, a CUDA device that
supports it), float32 elsewhere, where emulated bfloat16 would be slower. The shipped
weights keep every accuracy bar either way (BENCHMARKS.md); ``"fp32"`` asks for the
reference readings.
"""

from __future__ import annotations

import functools
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Literal

import torch
from torch import Tensor

Precision = Literal["fp32", "bf16"]
PRECISIONS: tuple[Precision, ...] = ("fp32", "bf16")
#: What prediction accepts: a precision, or "auto" (see ``resolve_precision``).
InferencePrecision = Literal["auto", "fp32", "bf16"]
INFERENCE_PRECISIONS: tuple[InferencePrecision, ...] = ("auto", "fp32", "bf16")
#: /proc/cpuinfo flags of native bfloat16 arithmetic.
NATIVE_BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16"})


def cpu_flags_have_bf16(cpuinfo: str) -> bool:
    """Whether a /proc/cpuinfo text names a native bfloat16 instruction set."""
    for line in cpuinfo.splitlines():
        if line.startswith("flags") and NATIVE_BF16_FLAGS & set(line.partition(":")[2].split()):
            return True
    return False


@functools.cache
def _cpu_bf16() -> bool:
    try:
        return cpu_flags_have_bf16(Path("/proc/cpuinfo").read_text())
    except OSError:  # not Linux: no way to tell, so the safe choice
        return False


def resolve_precision(choice: str, device: torch.device | str) -> Precision:
    """The precision ``choice`` means on ``device``: "auto" is bf16 where it is native."""
    if choice not in INFERENCE_PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(INFERENCE_PRECISIONS)}, got {choice!r}")
    if choice != "auto":
        return choice  # type: ignore[return-value]
    dev = torch.device(device)
    if dev.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if dev.type == "cpu" and _cpu_bf16() else "fp32"


def autocast(precision: Precision, device: torch.device | str) -> AbstractContextManager[object]:
    """The forward pass's context: bfloat16 autocast for ``bf16``, a no-op for ``fp32``."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    kind = torch.device(device).type
    return torch.autocast(kind, dtype=torch.bfloat16, enabled=precision == "bf16")


def as_float(out: dict[str, Tensor] | Tensor) -> dict[str, Tensor] | Tensor:
    """Head outputs (a dict of them, or one) in float32, so that the losses never run in bfloat16."""
    if isinstance(out, Tensor):
        return out.float()
    return {k: v.float() if v.is_floating_point() else v for k, v in out.items()}
