"""Training on several processes (``torchrun``): who this process is, and the process group.

torchrun tells every process its place through RANK, WORLD_SIZE and LOCAL_RANK; without them
(a plain ``dfpe train``) nothing here does anything and training runs as one process.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist

from dfpe.errors import DfpeError

ENV_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK")


@dataclass(frozen=True)
class Place:
    """This process's place in the run (rank 0 of 1 when not distributed)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0 alone writes checkpoints, logs and progress bars."""
        return self.rank == 0


def from_env(env: dict[str, str] | None = None) -> Place | None:
    """The place torchrun gave this process, or None when not started by torchrun."""
    env = dict(os.environ) if env is None else env
    present = [k for k in ENV_VARS if k in env]
    if not present:
        return None
    if len(present) != len(ENV_VARS):
        missing = sorted(set(ENV_VARS) - set(present))
        raise DfpeError(f"torchrun environment incomplete: {', '.join(present)} set but not {', '.join(missing)}")
    try:
        place = Place(int(env["RANK"]), int(env["WORLD_SIZE"]), int(env["LOCAL_RANK"]))
    except ValueError as exc:
        raise DfpeError(f"torchrun environment: RANK, WORLD_SIZE and LOCAL_RANK must be integers ({exc})") from exc
    if not 0 <= place.rank < place.world:
        raise DfpeError(f"torchrun environment: RANK {place.rank} outside WORLD_SIZE {place.world}")
    return place


def current() -> Place:
    """This process's place in an initialised process group (rank 0 of 1 without one)."""
    if dist.is_available() and dist.is_initialized():
        return Place(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))
    return Place()


def device_for(place: Place, device: str | None) -> str:
    """Each process its own GPU (``cuda:LOCAL_RANK``); the CPU is shared."""
    want = device or ("cuda" if torch.cuda.is_available() else "cpu")
    if want == "cuda":
        if torch.cuda.device_count() <= place.local_rank:
            raise DfpeError(f"LOCAL_RANK {place.local_rank} has no GPU: {torch.cuda.device_count()} visible")
        return f"cuda:{place.local_rank}"
    return want


@contextmanager
def process_group(place: Place, device: str) -> Iterator[Place]:
    """The process group for a torchrun run (NCCL on GPUs, gloo on the CPU), torn down after.

    The long timeout covers rank 0's validation, which the others wait out at a barrier."""
    backend = "nccl" if device.startswith("cuda") else "gloo"
    if device.startswith("cuda"):
        torch.cuda.set_device(torch.device(device))
    dist.init_process_group(backend, timeout=timedelta(hours=2))
    try:
        yield place
    finally:
        dist.destroy_process_group()


def all_mean(values: dict[str, float], device: torch.device | str) -> dict[str, float]:
    """The mean of each value over the processes (the epoch's losses as all of them saw them)."""
    if not dist.is_initialized() or dist.get_world_size() == 1 or not values:
        return values
    keys = list(values)  # the same order on every process (the same code made them)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    t /= dist.get_world_size()
    return dict(zip(keys, t.tolist()))


def mean_count(x: torch.Tensor) -> torch.Tensor:
    """A count's mean over the processes of this step (the loss's normalisers, see compute_loss)."""
    t = x.detach().to(torch.float32).clone()
    dist.all_reduce(t)
    return t / dist.get_world_size()


def any_true(flag: bool, device: torch.device | str) -> bool:
    """Whether any process says so (a time limit every process must stop at together)."""
    if not dist.is_initialized() or dist.get_world_size() == 1:
        return flag
    t = torch.tensor([1 if flag else 0], dtype=torch.int32, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item())


def barrier() -> None:
    if dist.is_initialized() and dist.get_world_size() > 1:
        dist.barrier()
