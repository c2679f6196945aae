"""The pre-annotation model, loaded once on first use and shared by every client.

It is optional: without torch weights (or with a broken file) :meth:`ModelRunner.status`
says why and every panel shows that notice instead of failing. Inference is serialised
(one forward at a time) so that two clients pre-annotating do not double the memory.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import numpy as np

from dfpe.schema import Fruit

log = logging.getLogger("dfpe.app")

MODEL_NAME = "default"


class ModelUnavailable(RuntimeError):
    pass


class ModelRunner:
    def __init__(self, model: str = MODEL_NAME) -> None:
        self.model = model
        self._predictor: Any = None
        self._error: str | None = None
        self._lock = threading.Lock()

    def status(self) -> str | None:
        """None when usable (or not tried yet); otherwise why not."""
        return self._error

    def _load(self) -> Any:
        if self._predictor is not None:
            return self._predictor
        if self._error is not None:
            raise ModelUnavailable(self._error)
        try:
            from dfpe.model.predict import Predictor

            self._predictor = Predictor(self.model, device="cpu")
        except Exception as exc:  # noqa: BLE001 - missing weights, missing torch, corrupt file
            self._error = f"no pre-annotation model available ({exc})"
            log.warning("pre-annotation disabled: %s", self._error)
            raise ModelUnavailable(self._error) from exc
        return self._predictor

    def predict(self, rgb: np.ndarray) -> list[Fruit]:
        """Proposals for one RGB image, in its own pixels, provenance ``model`` with confidences."""
        with self._lock:
            predictor = self._load()
            from dfpe.model.decode import clip_to_image, to_fruits

            det = predictor.predict([rgb])[0]
        det = clip_to_image(det, rgb.shape[:2])
        b = det.boxes
        keep = ((b[:, 2] - b[:, 0]) >= 2.0) & ((b[:, 3] - b[:, 1]) >= 2.0)
        return to_fruits(det.select(keep))
