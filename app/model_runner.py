"""The pre-annotation model, loaded on first use and shared by every client.

It is optional: without weights (or with a broken file) :meth:`ModelRunner.status` says why
and every panel shows that notice instead of failing. Inference is serialised (one forward
at a time) so that two clients pre-annotating do not double the memory. Switching models
(:meth:`use`) loads the new one first and keeps the previous one when that fails; so does
turning the fruit verifier on or off (:meth:`set_verify`: blurred or washed-out photos).
"""

from __future__ import annotations

import logging
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from dfpe.schema import Fruit

if TYPE_CHECKING:
    from dfpe.model.registry import LoadedModel

log = logging.getLogger("dfpe.app")

MODEL_NAME = "default"


class ModelUnavailable(RuntimeError):
    pass


class ModelRunner:
    def __init__(self, model: str = MODEL_NAME, device: str | None = "cpu", project: Any = None, verify: bool = True) -> None:
        #: The reference in use (what the user picked: 'default', a registered name, a file).
        self.model = model
        self.device = device
        #: Whether a model's fruit verifier (where it has one) judges its candidates.
        self.verify = verify
        self.project = project
        #: The reference given on the command line, offered in the picker beside the project's models.
        self.initial = model
        self._loaded: LoadedModel | None = None
        self._error: str | None = None
        self._lock = threading.Lock()

    @property
    def name(self) -> str:
        """The name proposals are recorded under (the registered name or the file's stem)."""
        return self._loaded.name if self._loaded is not None else self.model

    def status(self) -> str | None:
        """None when usable (or not tried yet); otherwise why not."""
        return self._error

    def describe(self) -> str:
        return self._loaded.describe() if self._loaded is not None else f"{self.model} (loaded on first use)"

    def choices(self) -> list[str]:
        """What the picker offers: the shipped weights, the command line's model, the project's models."""
        from dfpe.model.io import BUILTIN_ALIASES, BUILTIN_WEIGHTS

        out = [name for name, path in BUILTIN_WEIGHTS.items() if path.exists() and name not in BUILTIN_ALIASES]
        if self.initial not in out:
            out.append(self.initial)
        if self.project is not None:
            try:
                out += [m.name for m in self.project.models() if m.name not in out]
            except Exception:  # noqa: BLE001 - a listing failure must not break the panel
                log.exception("listing the project's models failed")
        if self.model not in out:
            out.append(self.model)
        return out

    def _open(self, ref: str, verify: bool) -> LoadedModel:
        from dfpe.model.registry import load

        return load(ref, self.project, device=self.device, score_threshold=0.05, verify=verify)

    def _load(self) -> LoadedModel:
        if self._loaded is not None:
            return self._loaded
        if self._error is not None:
            raise ModelUnavailable(self._error)
        try:
            self._loaded = self._open(self.model, self.verify)
        except Exception as exc:  # noqa: BLE001 - missing weights, missing torch, corrupt file
            self._error = f"no pre-annotation model available ({exc})"
            log.warning("pre-annotation disabled: %s", self._error)
            raise ModelUnavailable(self._error) from exc
        return self._loaded

    @property
    def loaded(self) -> bool:
        """Whether the model is in memory (else the next use loads it first: seconds)."""
        return self._loaded is not None

    def ensure_loaded(self) -> str:
        """Load the model now (a GUI says "loading model" around this); returns its description."""
        with self._lock:
            return self._load().describe()

    def use(self, ref: str, verify: bool | None = None) -> str:
        """Make ``ref`` the pre-annotation model for every client, with its fruit verifier on
        or off (``verify``; default: as now); returns its description. Raises
        ``ModelUnavailable`` (the previous model stays) when it cannot be loaded."""
        on = self.verify if verify is None else verify
        try:
            loaded = self._open(ref, on)
        except Exception as exc:  # noqa: BLE001 - any broken file: say why, keep the old one
            raise ModelUnavailable(f"cannot use model {ref!r}: {exc}") from exc
        with self._lock:
            self.model, self.verify, self._loaded, self._error = ref, on, loaded, None
        log.info("pre-annotation model: %s", loaded.describe())
        return loaded.describe()

    def set_verify(self, on: bool) -> str:
        """Turn the fruit verifier on or off for every client: the model opened again with or
        without it (:meth:`use`)."""
        if on == self.verify and self._loaded is not None:
            return self._loaded.describe()
        return self.use(self.model, verify=on)

    def rank(self, project: Any, **kw: Any) -> dict[str, int]:
        """A ranking pass (:func:`dfpe.model.uncertainty.score_project`) with the current model;
        one batch at a time under the lock, so single-image pre-annotation interleaves."""
        from dfpe.model.uncertainty import score_project

        with self._lock:
            loaded = self._load()

        def predict(images: Any) -> Any:  # the pass's forwards take turns with every client's
            with self._lock:
                return loaded.detector.predict(images)

        return score_project(project, loaded.name, predict, **kw)

    def predict(self, rgb: np.ndarray) -> list[Fruit]:
        """Proposals for one RGB image, in its own pixels, provenance ``model`` with confidences."""
        with self._lock:
            return self._load().predict_fruits(rgb)
