"""The per-epoch validation the trainer runs: a quick evaluation of the EMA weights."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from .data import Sample
from .network import FruitNet


def make_validator(size: int | None = 640, conf: float = 0.3, fruit_px: tuple[float, float] | None = None) -> Callable[[FruitNet, Sequence[Sample]], dict[str, float]]:
    def validate(model: FruitNet, samples: Sequence[Sample]) -> dict[str, float]:
        from .evaluate import evaluate_model
        from .predict import Predictor

        device = next(model.parameters()).device
        pred = Predictor(model, size=None if fruit_px else size, device=str(device), score_threshold=0.001, fruit_px=fruit_px,
                         precision="fp32")  # the checkpoint choice must not depend on the CPU
        r = evaluate_model(pred, samples, progress=False, conf=conf)
        a, mt = r["angles"], r["matched"]
        return {
            "mAP50_B": r["box"]["mAP50"],
            "mAP50-95_B": r["box"]["mAP50-95"],
            "mAP50_P": r["pose_tight"]["mAP50"],
            "mAP50-95_P": r["pose_tight"]["mAP50-95"],
            "orient_acc": mt["orientation_accuracy"],
            "roll_med": a["roll_deg"]["median"],
            "yaw_med": a["yaw_deg"]["median"],
            "yaw_p95": a["yaw_deg"]["p95"],
            # What best.pt maximises: tight keypoint mAP plus box mAP (both 50-95).
            "score": 0.5 * r["pose_tight"]["mAP50-95"] + 0.5 * r["box"]["mAP50-95"],
        }

    return validate
