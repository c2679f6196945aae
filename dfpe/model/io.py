"""Saving and loading models: a checkpoint is the state dict, the network config and metadata."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from dfpe.errors import FormatError

from .network import FruitNet, NetConfig

if TYPE_CHECKING:
    from .refiner import PoleRefiner
    from .verifier import FruitVerifier

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
#: Trained on renderer v2 (bracts, ripeness stages, camera effects; its refiner reads the
#: body box, its verifier judges each candidate) by scripts/train_orchard.
DEFAULT_WEIGHTS = WEIGHTS_DIR / "default.pt"
#: The earlier default, trained on renderer v1's bract-less spheroids.
V1_WEIGHTS = WEIGHTS_DIR / "default-v1.pt"
#: Weights shipped in the package, by the name a MODEL reference gives them: ``default``,
#: ``default-v1``, and ``orchard``, the name the v2 weights shipped under before they became
#: the default (an alias, so earlier references keep working). README "The shipped weights".
BUILTIN_WEIGHTS = {"default": DEFAULT_WEIGHTS, "default-v1": V1_WEIGHTS, "orchard": DEFAULT_WEIGHTS}
#: Names that mean the same file as an earlier name: the app's picker leaves them out.
BUILTIN_ALIASES = frozenset({"orchard"})
#: What each shipped file is, for ``dfpe model-info``.
BUILTIN_NOTES = {
    DEFAULT_WEIGHTS.name: "the shipped default: trained on renderer v2 (bracts, every ripeness stage, mature ones "
    "labelled, camera effects) by scripts/train_orchard, with a fruit verifier; also known as 'orchard'",
    V1_WEIGHTS.name: "the shipped 'default-v1': trained on renderer v1 (the default until sample_data moved to v2); "
    "best on v1's bract-less renders",
}
FORMAT = "dfpe-fruitnet-1"


def builtin_names() -> str:
    """The shipped names, for messages: 'default', 'default-v1' or 'orchard'."""
    names = [f"'{n}'" for n in BUILTIN_WEIGHTS]
    return ", ".join(names[:-1]) + " or " + names[-1]


def resolve(model: str | Path) -> Path:
    """A name of :data:`BUILTIN_WEIGHTS` means the shipped weights of that name."""
    if (path := BUILTIN_WEIGHTS.get(str(model))) is not None:
        if not path.exists():
            raise FormatError(path, f"the shipped {model!r} weights are missing from this installation")
        return path
    return Path(model)


def save_checkpoint(path: Path, model: FruitNet, meta: dict[str, Any], extra: dict[str, Any] | None = None) -> None:
    """Atomic: a crash mid-write leaves the previous checkpoint intact."""
    blob = {"format": FORMAT, "config": model.config.to_dict(), "model": model.state_dict(), "meta": meta}
    if extra:
        blob.update(extra)
    buf = io.BytesIO()
    torch.save(blob, buf)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(buf.getvalue())
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    path = resolve(path)
    if not path.is_file():
        raise FormatError(path, "model file not found")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise FormatError(path, f"not a readable torch checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise FormatError(path, f"not a DFPE FruitNet checkpoint (expected format {FORMAT!r})")
    return blob


def _build(blob: dict[str, Any], make: Any, path: str | Path, what: str) -> tuple[Any, dict[str, Any]]:
    """``make(config dict)`` → a module loaded with the blob's state, in eval mode, and its meta."""
    try:
        model = make(blob["config"])
        model.load_state_dict(blob["model"])
    except (TypeError, RuntimeError, KeyError) as exc:
        raise FormatError(resolve(path), f"{what}: {exc}") from None
    model.eval()
    return model, dict(blob.get("meta", {}))


def load_refiner(path: str | Path) -> tuple["PoleRefiner", dict[str, Any]] | None:
    """The checkpoint's pole refiner (eval mode) and its metadata, or None if it has none."""
    from .refiner import PoleRefiner, RefinerConfig

    blob = load_checkpoint(path).get("refiner")
    if blob is None:
        return None
    return _build(blob, lambda c: PoleRefiner(RefinerConfig.from_dict(c)), path, "refiner weights do not fit the refiner")


def load_verifier(path: str | Path) -> tuple["FruitVerifier", dict[str, Any]] | None:
    """The checkpoint's fruit verifier (eval mode) and its metadata, or None if it has none."""
    from .verifier import FruitVerifier, VerifierConfig

    blob = load_checkpoint(path).get("verifier")
    if blob is None:
        return None
    return _build(blob, lambda c: FruitVerifier(VerifierConfig.from_dict(c)), path, "verifier weights do not fit the verifier")


def load_model(path: str | Path) -> tuple[FruitNet, dict[str, Any]]:
    """The network in eval mode and its metadata."""
    return _build(load_checkpoint(path), lambda c: FruitNet(NetConfig.from_dict(c)), path, "weights do not fit the network")
