"""Which images get a second pass, and who may give it (DESIGN §7).

Selection is a pure function of (seed, image key): each image gets a uniform number in
[0, 1) from a hash and is selected when it falls below the fraction. Adding images never
reshuffles the ones already there, and raising the fraction only adds images. The rule
itself is the store's (``dfpe.store.state.second_pass_selected``, keyed by the image's
SHA-256), so the store's ``second_pass`` column and this function always agree.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from dfpe.errors import DfpeError
from dfpe.schema import ProjectSettings


class ReviewError(DfpeError):
    """A review action that the project's settings or state do not allow."""


def select_second_pass(keys: Iterable[str], fraction: float, seed: int) -> NDArray[np.bool_]:
    """True for the images (by stable key: their sha256) that need a second pass."""
    from dfpe.store.state import second_pass_selected

    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"second-pass fraction {fraction!r} must lie in [0, 1]")
    return np.fromiter((second_pass_selected(k, fraction, seed) for k in keys), dtype=bool)


def check_reviewer(settings: ProjectSettings, reviewer: str, annotator: str) -> None:
    """Raise unless ``reviewer`` may review ``annotator``'s work."""
    if not reviewer:
        raise ReviewError("a review needs the reviewer's name")
    if reviewer == annotator:
        raise ReviewError(f"{reviewer!r} cannot review their own annotation: a second pass needs a second person")
    if settings.reviewers and reviewer not in settings.reviewers:
        allowed = ", ".join(settings.reviewers)
        raise ReviewError(f"{reviewer!r} is not a reviewer of this project (reviewers: {allowed})")
