"""Which images get a second pass, and who may give it (DESIGN §7).

Selection is a pure function of (seed, image key): each image gets a uniform number in
[0, 1) from a keyed hash and is selected when it falls below the fraction. Adding images
never reshuffles the ones already there, and raising the fraction only adds images.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from dfpe.errors import DfpeError
from dfpe.schema import ProjectSettings

_SCALE = float(1 << 64)


class ReviewError(DfpeError):
    """A review action that the project's settings or state do not allow."""


def second_pass_draw(keys: Iterable[str], seed: int) -> NDArray[np.float64]:
    """The uniform [0, 1) draw of each image key under ``seed``."""
    salt = str(int(seed)).encode()
    out = [
        int.from_bytes(hashlib.blake2b(k.encode(), digest_size=8, key=salt[:64]).digest(), "big") / _SCALE
        for k in keys
    ]
    return np.asarray(out, dtype=np.float64)


def select_second_pass(keys: Iterable[str], fraction: float, seed: int) -> NDArray[np.bool_]:
    """True for the images (by stable key: sha256, else path) that need a second pass."""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"second-pass fraction {fraction!r} must lie in [0, 1]")
    draw = second_pass_draw(keys, seed)
    if fraction >= 1.0:
        return np.ones(draw.shape, bool)
    return draw < fraction


def image_key(path: str, sha256: str | None) -> str:
    """Content first: the same photo keeps its draw if it is moved or re-registered."""
    return sha256 or path


def check_reviewer(settings: ProjectSettings, reviewer: str, annotator: str) -> None:
    """Raise unless ``reviewer`` may review ``annotator``'s work."""
    if not reviewer:
        raise ReviewError("a review needs the reviewer's name")
    if reviewer == annotator:
        raise ReviewError(f"{reviewer!r} cannot review their own annotation: a second pass needs a second person")
    if settings.reviewers and reviewer not in settings.reviewers:
        allowed = ", ".join(settings.reviewers)
        raise ReviewError(f"{reviewer!r} is not a reviewer of this project (reviewers: {allowed})")
