"""The fruit verifier: a third stage that looks at each detection's crop and says whether it
is a fruit the project labels.

The detector's score tells a ripe fruit from an unripe one, a worker's head or a patch of
noisy purple texture poorly: on 500 validation renders (seeds 20262101–2) the boxes it put
on them at conf ≥ 0.3 scored 0.31–0.78 (5th–95th percentile), the true fruits' 0.61–0.90, so
no threshold gives one box per fruit, and a logistic recalibration on the detector's own
readings (score, keypoint confidences, size, visibility, front/back certainty) separated
them no better than the score alone. A classifier trained on the detector's own mistakes (its detections on
labelled images: those on a labelled fruit are positives, every other one a negative,
R-CNN's hard negatives) sees each candidate at one size, centred, with context, and learns
what the dense detector could not afford to. Its probability is combined with the
detector's score (:func:`combine`), so ``scores`` keep meaning "a fruit to label".

The crop is the refiner's (:mod:`crops`: the box's longer side × ``CONTEXT`` at
``crops.SIZE``²), so both stages share one cut per fruit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from . import crops
from .decode import Detections
from .network import Bottleneck, DictConfig, DWSep, _cbr


@dataclass(frozen=True)
class VerifierConfig(DictConfig):
    widths: tuple[int, int, int, int] = (24, 48, 96, 128)  #: strides 2, 4, 8, 16
    blocks: tuple[int, int] = (1, 1)  #: bottlenecks at strides 8 and 16


class FruitVerifier(nn.Module):
    def __init__(self, config: VerifierConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or VerifierConfig()
        w = cfg.widths
        self.features = nn.Sequential(
            _cbr(3, w[0], 3, 2), DWSep(w[0], w[1]), _cbr(w[1], w[1], 3, 2),
            _cbr(w[1], w[2], 3, 2), *[Bottleneck(w[2]) for _ in range(cfg.blocks[0])],
            _cbr(w[2], w[3], 3, 2), *[Bottleneck(w[3]) for _ in range(cfg.blocks[1])],
        )
        self.logit = nn.Linear(w[3], 1)

    def forward(self, x: Tensor) -> Tensor:
        """``x``: N×3×SIZE×SIZE RGB in [0, 1] → N logits (a labelled fruit)."""
        f = self.features((x - 0.45) / 0.25)
        return self.logit(f.mean((2, 3))).float()[:, 0]


#: Detections scoring below this are not looked at (they stay below every threshold a user
#: sets; a 640×640 render has ~20 above 0.05 and a few above 0.1).
MIN_SCORE = 0.1


@dataclass(frozen=True)
class VerifySettings:
    min_score: float = MIN_SCORE
    #: The combined score is score^(1 − weight) · p^weight (a weighted geometric mean).
    weight: float = 0.5
    #: Read each crop and its mirror image and average the two logits.
    flip_average: bool = True


def combine(scores: NDArray[np.float64], p: NDArray[np.float64], weight: float) -> NDArray[np.float64]:
    """The detector's score and the verifier's probability as one confidence."""
    return np.clip(scores, 1e-9, 1.0) ** (1.0 - weight) * np.clip(p, 1e-9, 1.0) ** weight


@torch.no_grad()
def fruit_probability(model: FruitVerifier, image: NDArray[np.uint8], boxes: NDArray[np.float64], flip_average: bool = True) -> NDArray[np.float64]:
    """P(a labelled fruit) for each box (N×4, image pixels) of ``image``."""
    if len(boxes) == 0:
        return np.zeros(0)
    stored, origin, scale = crops.stored_crops(image, boxes)
    centre, side = crops.centre_windows(boxes, origin, scale)
    images = torch.from_numpy(stored).permute(0, 3, 1, 2).float().div_(255.0)
    c, s = torch.from_numpy(centre), torch.from_numpy(side)
    x = [crops.views(images, c, s)]
    if flip_average:
        x.append(crops.views(images, c, s, torch.ones(len(boxes), dtype=torch.bool)))
    was_training = model.training
    model.eval()
    try:
        logits = model(torch.cat(x).to(next(model.parameters()).device)).double().cpu().numpy()
    finally:
        model.train(was_training)
    n = len(boxes)
    z = (logits[:n] + logits[n:]) / 2 if flip_average else logits
    return 1.0 / (1.0 + np.exp(-z))


def verify(model: FruitVerifier, image: NDArray[np.uint8], det: Detections, settings: VerifySettings | None = None) -> Detections:
    """``det`` with the scores of its candidates (score ≥ ``min_score``) combined with the
    verifier's probability; the pose scores move by the same factor."""
    st = settings or VerifySettings()
    sel = np.flatnonzero(det.scores >= st.min_score)
    if len(sel) == 0:
        return det
    p = fruit_probability(model, image, det.boxes[sel], st.flip_average)
    res = Detections(**{k: v.copy() for k, v in det.__dict__.items()})
    new = combine(det.scores[sel], p, st.weight)
    res.pose_scores[sel] = det.pose_scores[sel] * new / np.clip(det.scores[sel], 1e-9, None)
    res.scores[sel] = new
    return res
