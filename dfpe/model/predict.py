"""Batched inference: letterbox, forward, decode back to each image's own pixels."""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from .data import letterbox, to_tensor
from .decode import Detections, decode_batch
from .io import load_model
from .network import FruitNet

DEFAULT_SIZE = 640


class Predictor:
    def __init__(
        self,
        model: FruitNet | str | Path = "default",
        *,
        size: int | None = None,
        device: str | None = None,
        score_threshold: float = 0.05,
        nms_iou: float = 0.6,
    ) -> None:
        if isinstance(model, FruitNet):
            self.model, self.meta = model, {}
        else:
            self.model, self.meta = load_model(model)
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.model.to(self.device).eval()
        #: The weights say at which size they were validated (their training zoom).
        self.size = int(size or self.meta.get("infer_size", DEFAULT_SIZE))
        self.score_threshold = score_threshold
        self.nms_iou = nms_iou

    @torch.no_grad()
    def predict(self, images: Sequence[NDArray[np.uint8]]) -> list[Detections]:
        """One batch of H×W×3 RGB uint8 images (any sizes) → detections in their pixels."""
        if not images:
            return []
        boxed = [letterbox(im, self.size) for im in images]
        ph = max(b[0].shape[0] for b in boxed)
        pw = max(b[0].shape[1] for b in boxed)
        canvases = []
        for img, _ in boxed:
            c = np.full((ph, pw, 3), 114, np.uint8)
            c[: img.shape[0], : img.shape[1]] = img
            canvases.append(c)
        was_training = self.model.training
        self.model.eval()
        out = self.model(to_tensor(canvases).to(self.device))
        self.model.train(was_training)
        out = {k: v.float().cpu() for k, v in out.items()}
        return decode_batch(
            out,
            self.model.config.stride,
            score_threshold=self.score_threshold,
            nms_iou=self.nms_iou,
            scales=[b[1] for b in boxed],
            sizes=[im.shape[:2] for im in images],
        )

    def predict_paths(self, paths: Iterable[Path], batch: int = 4) -> Iterator[tuple[Path, tuple[int, int], Detections]]:
        """Streams (path, (H, W), detections); images are read ``batch`` at a time."""
        from dfpe.imageio import read_image

        chunk: list[tuple[Path, NDArray[np.uint8]]] = []

        def flush() -> Iterator[tuple[Path, tuple[int, int], Detections]]:
            dets = self.predict([im for _, im in chunk])
            for (p, im), d in zip(chunk, dets):
                yield p, (int(im.shape[0]), int(im.shape[1])), d
            chunk.clear()

        for p in paths:
            chunk.append((Path(p), read_image(p)))
            if len(chunk) >= batch:
                yield from flush()
        if chunk:
            yield from flush()
