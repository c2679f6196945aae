"""Predicting over image files a batch at a time, for every model backend."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from dfpe.errors import DfpeError

from .decode import Detections


def predict_paths(
    predict: Callable[[Sequence[NDArray[np.uint8]]], list[Detections]],
    paths: Iterable[Path],
    batch: int = 4,
    on_error: Callable[[Path, DfpeError], None] | None = None,
) -> Iterator[tuple[Path, tuple[int, int], Detections]]:
    """Streams (path, (H, W), detections), reading ``batch`` images at a time. An unreadable
    image raises, unless ``on_error`` is given: then it hears of it and the stream goes on
    (a generator that raised cannot)."""
    from dfpe.imageio import read_image

    chunk: list[tuple[Path, NDArray[np.uint8]]] = []

    def flush() -> Iterator[tuple[Path, tuple[int, int], Detections]]:
        dets = predict([im for _, im in chunk])
        for (p, im), d in zip(chunk, dets):
            yield p, (int(im.shape[0]), int(im.shape[1])), d
        chunk.clear()

    for p in paths:
        try:
            chunk.append((Path(p), read_image(p)))
        except DfpeError as exc:
            if on_error is None:
                raise
            on_error(Path(p), exc)
            continue
        if len(chunk) >= batch:
            yield from flush()
    if chunk:
        yield from flush()
