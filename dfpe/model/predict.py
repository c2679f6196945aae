"""Batched inference: letterbox, forward, decode back to each image's own pixels.

Weights trained on fruit-centred views (``fruit_px`` in their metadata: the band of box
diagonals they saw) predict over an image pyramid, SNIP-style: each level keeps the fruits
whose size there lies in the band, so every fruit is judged at the size the network knows
(the finest level keeps the small ones, the coarsest the large ones); the levels are
merged by NMS. Other weights predict at one letterbox size.

Weights with a pole refiner (a second stage, :mod:`refiner`) then re-read every confident
fruit from its own crop: its poles and its box. Weights with a fruit verifier (a third
stage, :mod:`verifier`) have every candidate's crop judged, and its score combined with
that judgement. Last, boxes on parts of a bigger confident
box are rescored and a box mostly inside one that outranks it (a bract or a part of a
fruit that a finer level took for a fruit) is dropped (:mod:`suppress`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from dfpe.errors import DfpeError

from .condition import ConditionSettings
from .condition import condition as condition_image
from .data import letterbox, to_tensor
from .decode import Detections, decode_batch, nms
from .io import load_model, load_refiner, load_verifier
from .network import FruitNet
from .precision import InferencePrecision, Precision, autocast, resolve_precision
from .refine import RefineSettings, refine
from .refiner import PoleRefiner
from .suppress import SuppressSettings
from .suppress import apply as apply_suppression
from .verifier import FruitVerifier, VerifySettings
from .verifier import verify as verify_candidates

DEFAULT_SIZE = 640
#: The pyramid's finest level has at most this long side (pixels), its coarsest at least
#: ``MIN_SIDE``; each level is ``LEVEL_RATIO`` times smaller than the one before. At 96 a
#: 640-px close-up stopped at a 160-px level, where a fruit filling the frame is still
#: ~180 px across, beyond the band: on 60 close-up renders (seed 20261902, kept for this
#: choice) recall 0.909 → 1.000 and tight keypoint mAP50 0.505 → 0.672 with 64.
MAX_SIDE = 1920
MIN_SIDE = 64
LEVEL_RATIO = 2.0
#: A level keeps fruits within the band widened by this factor either way. On the validation
#: renders (seed 7, 120 images) the trained band itself did best: tight keypoint mAP50 0.79
#: at 1.0 against 0.75 at 1.4; levels √2 apart (slack 0.8) gave 0.80 for 1.5× the time.
BAND_SLACK = 1.0
#: Front/back is read from the image and from its mirror image, as test-time augmentation
#: (a mirror leaves which pole is nearer the camera unchanged); only the orientation map is
#: averaged: the near-pole maps with it did worse (orientation 0.895 against 0.907). Chosen
#: on the model loop's diagnostic seed (fine-tuned `default`, 60 held-out v1 renders of seed
#: 20261822): orientation 0.889 → 0.907, yaw p95 50.9° → 32.9°, tight keypoint mAP50 0.764 →
#: 0.765; on 120 v2 renders (seed 20261901) with `default`: orientation 0.888 → 0.899, yaw
#: p95 38.9° → 37.2°, tight keypoint mAP50 0.625 → 0.623. It costs a second detector pass.
FLIP_ORIENTATION = True


class Predictor:
    def __init__(
        self,
        model: FruitNet | str | Path = "default",
        *,
        size: int | None = None,
        device: str | None = None,
        score_threshold: float = 0.05,
        nms_iou: float = 0.6,
        fruit_px: tuple[float, float] | None = None,
        max_side: int = MAX_SIDE,
        min_side: int = MIN_SIDE,
        refiner: PoleRefiner | None = None,
        refine: bool = True,
        refine_settings: RefineSettings | None = None,
        precision: InferencePrecision = "auto",
        suppress: SuppressSettings | None = SuppressSettings(),
        condition: ConditionSettings | None = ConditionSettings(),
        flip_orientation: bool = FLIP_ORIENTATION,
        verifier: FruitVerifier | None = None,
        verify: bool = True,
        verify_settings: VerifySettings | None = None,
    ) -> None:
        """``refine``: use the refiner stored with the weights (or ``refiner``) when there is one.
        ``precision`` "bf16": both networks under bfloat16 autocast (decoding stays float32);
        "auto" (default): bf16 where the device computes it natively, else fp32.
        ``suppress``: how boxes inside boxes are rescored and dropped (:mod:`suppress`;
        None: every box NMS kept is returned with its own score).
        ``condition``: when a noisy image is smoothed (a flat one stretched) before both stages
        look (:mod:`condition`; None: images are read as they are).
        ``flip_orientation``: front/back read from the image and its mirror image, averaged
        (:data:`FLIP_ORIENTATION`).
        ``verify``: use the fruit verifier stored with the weights (or ``verifier``) when
        there is one."""
        ref_meta: dict[str, object] = {}
        if isinstance(model, FruitNet):
            self.model, self.meta = model, {}
        else:
            self.model, self.meta = load_model(model)
            if refiner is None and refine and (found := load_refiner(model)) is not None:
                refiner, ref_meta = found
            if verifier is None and verify and (judge := load_verifier(model)) is not None:
                verifier = judge[0]
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.model.to(self.device).eval()
        #: The second stage, or None (detector readings only).
        self.refiner = refiner.to(self.device).eval() if refine and refiner is not None else None
        #: The third stage, or None (the detector's scores only).
        self.verifier = verifier.to(self.device).eval() if verify and verifier is not None else None
        self.verify_settings = verify_settings or VerifySettings()
        stored = ref_meta.get("settings")
        try:
            self.refine_settings = refine_settings or (RefineSettings(**stored) if isinstance(stored, dict) else RefineSettings())
        except TypeError as exc:
            from dfpe.errors import FormatError

            raise FormatError(Path(str(model)), f"the refiner's stored settings are not understood: {exc}") from None
        #: The weights say at which size they were validated (their training zoom).
        self.size = int(size or self.meta.get("infer_size", DEFAULT_SIZE))
        self.score_threshold = score_threshold
        self.nms_iou = nms_iou
        band = fruit_px or self.meta.get("fruit_px")
        #: (lo, hi) box diagonals of the pyramid's band, or None for one letterbox size.
        self.fruit_px: tuple[float, float] | None = (float(band[0]), float(band[1])) if band and size is None else None
        self.max_side = max_side
        self.min_side = min_side
        #: The precision in use ("auto" resolved for this device).
        self.precision: Precision = resolve_precision(precision, self.device)  # refuses an unknown one here, not mid-batch
        #: Boxes-inside-boxes handling, or None (off).
        self.suppress = suppress
        #: Contrast and noise conditioning of the input, or None (off).
        self.condition = condition
        #: Whether the orientation map is averaged with the mirror image's.
        self.flip_orientation = flip_orientation

    def levels(self, shape: tuple[int, int]) -> list[tuple[float, float, float]]:
        """(scale, smallest, largest diagonal kept there) per pyramid level of an image."""
        if self.fruit_px is None:
            raise ValueError("these weights predict at one size: they have no fruit_px band for a pyramid")
        lo, hi = self.fruit_px
        long_side = max(shape)
        s = min(1.0, self.max_side / long_side)
        out = []
        while True:
            out.append([s, lo / BAND_SLACK, hi * BAND_SLACK])
            if hi / s >= float(np.hypot(*shape)) or long_side * s / LEVEL_RATIO < self.min_side:
                break
            s /= LEVEL_RATIO
        out[0][1] = 0.0
        out[-1][2] = np.inf
        return [(a, b, c) for a, b, c in out]

    def _forward(self, images: Sequence[NDArray[np.uint8]], sizes: Sequence[int]) -> list[Detections]:
        boxed = [letterbox(im, sz) for im, sz in zip(images, sizes)]
        ph = max(b[0].shape[0] for b in boxed)
        pw = max(b[0].shape[1] for b in boxed)
        canvases = []
        for img, _ in boxed:
            c = np.full((ph, pw, 3), 114, np.uint8)
            c[: img.shape[0], : img.shape[1]] = img
            canvases.append(c)
        out = self.head_maps(to_tensor(canvases).to(self.device))
        return decode_batch(
            out,
            self.model.config.stride,
            score_threshold=self.score_threshold,
            nms_iou=self.nms_iou,
            scales=[b[1] for b in boxed],
            sizes=[im.shape[:2] for im in images],
        )

    @torch.no_grad()
    def head_maps(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """The detector's raw maps (float32, on the CPU) for a batch of letterboxed canvases."""
        with autocast(self.precision, self.device):
            if self.flip_orientation:  # one batch: the canvases and their mirror images
                both = self.model(torch.cat([x, x.flip(-1)]))
                out = {k: v[: len(x)] for k, v in both.items()}
                # A mirror keeps which pole is nearer the camera; the canvas is a multiple of
                # the stride wide, so the flipped map's cells fall back onto the same centres.
                out["orient"] = (out["orient"] + both["orient"][len(x) :].flip(-1)) / 2
            else:
                out = self.model(x)
        return {k: v.float().cpu() for k, v in out.items()}

    @torch.no_grad()
    def predict(self, images: Sequence[NDArray[np.uint8]]) -> list[Detections]:
        """One batch of H×W×3 RGB uint8 images (any sizes) → detections in their pixels."""
        if not images:
            return []
        was_training = self.model.training
        self.model.eval()
        if self.condition is not None:
            images = [condition_image(im, self.condition, self.max_side) for im in images]
        try:
            if self.fruit_px is None:
                dets = self._forward(images, [self.size] * len(images))
            else:
                dets = self._predict_pyramid(images)
            if self.refiner is not None:
                with autocast(self.precision, self.device):
                    dets = [refine(self.refiner, im, d, self.refine_settings) for im, d in zip(images, dets)]
            if self.verifier is not None:  # on the refined boxes, before suppression ranks them
                with autocast(self.precision, self.device):
                    dets = [verify_candidates(self.verifier, im, d, self.verify_settings) for im, d in zip(images, dets)]
            if self.suppress is not None:  # after the refiner: it moves the boxes
                dets = [apply_suppression(d, self.suppress) for d in dets]
            return dets
        finally:
            self.model.train(was_training)

    def _predict_pyramid(self, images: Sequence[NDArray[np.uint8]]) -> list[Detections]:
        per_image: list[list[Detections]] = [[] for _ in images]
        plans = [self.levels(im.shape[:2]) for im in images]
        for k in range(max(len(p) for p in plans)):
            which = [i for i, p in enumerate(plans) if k < len(p)]
            sizes = [max(int(round(max(images[i].shape[:2]) * plans[i][k][0])), 32) for i in which]
            for i, det in zip(which, self._forward([images[i] for i in which], sizes)):
                scale, lo, hi = plans[i][k]
                diag = np.hypot(det.boxes[:, 2] - det.boxes[:, 0], det.boxes[:, 3] - det.boxes[:, 1]) * scale
                per_image[i].append(det.select((diag >= lo) & (diag <= hi)))
        merged = []
        for dets in per_image:
            d = Detections(**{f: np.concatenate([getattr(x, f) for x in dets]) for f in Detections.empty().__dict__})
            merged.append(d.select(nms(d.boxes, d.scores, self.nms_iou)))
        return merged

    def predict_paths(self, paths: Iterable[Path], batch: int = 4,
                      on_error: Callable[[Path, DfpeError], None] | None = None) -> Iterator[tuple[Path, tuple[int, int], Detections]]:
        """Streams (path, (H, W), detections); see :func:`dfpe.model.stream.predict_paths`."""
        from .stream import predict_paths

        return predict_paths(self.predict, paths, batch, on_error)
