"""The pole refiner: a second, top-down stage that looks at one fruit at a time.

The detector sees a whole image at stride 4 and must find fruits of every size; its stem
and navel are good to a few per cent of the box diagonal, not to the ~1 % that tight OKS
asks. The refiner sees each detected fruit at a fixed size (``crops.SIZE``², the fruit
filling 1/``CONTEXT`` of it) together with the detector's guess drawn as input planes
(stem and navel Gaussians, the box as a rectangle), so it learns a correction: where the
poles lie on *this* silhouette (the hidden pole mirrors the visible one about the box
centre) and the tight box. Orientation and visibility stay the detector's: read from
pooled crop features they learnt too slowly and too unreliably within the training budget
(stuck at chance in one of four runs).

Keypoints come from integral regression (soft-argmax over a stride-2 heatmap): sub-pixel,
trained on the coordinates themselves. The box's four sides come the same way in one
dimension (a soft-argmax over x for the left and right sides, over y for the top and
bottom): pooled features cannot say where an edge is.

With ``body`` (renderer v2's weights) a second set of four sides reads the *body box*:
the fruit's silhouette without its bracts. The labeller's box (bracts included, the
paper's convention) is longer than the stem–navel span by the bracts' overhang, which
the pose geometry would read as foreshortening (about 35° of yaw on a side-on fruit,
README "validate-pose"); the pose is computed on the body box instead.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from . import crops
from .network import Bottleneck, DictConfig, DWSep, _cbr

IN_CHANNELS = 6  #: RGB, stem prior, navel prior, box prior


@dataclass(frozen=True)
class RefinerConfig(DictConfig):
    widths: tuple[int, int, int, int] = (24, 32, 64, 128)  #: strides 2 (the heatmap), 2, 4, 8
    blocks: tuple[int, int] = (2, 2)  #: bottlenecks at strides 4 and 8
    head: int = 48
    body: bool = False  #: a second box head for the body box (bracts excluded)


class PoleRefiner(nn.Module):
    def __init__(self, config: RefinerConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or RefinerConfig()
        w = cfg.widths
        self.s2 = nn.Sequential(_cbr(IN_CHANNELS, w[0], 3, 2), DWSep(w[0], w[1]), _cbr(w[1], w[1], 3))
        self.s4 = nn.Sequential(_cbr(w[1], w[2], 3, 2), *[Bottleneck(w[2]) for _ in range(cfg.blocks[0])])
        self.s8 = nn.Sequential(_cbr(w[2], w[3], 3, 2), *[Bottleneck(w[3]) for _ in range(cfg.blocks[1])])
        h = cfg.head
        self.lat8 = _cbr(w[3], h, 1)
        self.lat4 = _cbr(w[2], h, 1)
        self.lat2 = _cbr(w[1], h, 1)
        self.fuse4 = DWSep(h, h)
        self.fuse2 = nn.Sequential(DWSep(h, h), DWSep(h, h))
        self.heat = nn.Conv2d(h, 2, 1)
        self.edges = nn.Conv2d(h, 4, 1)  #: x1, y1, x2, y2
        self.body_edges = nn.Conv2d(h, 4, 1) if cfg.body else None

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """``x``: N×6×SIZE×SIZE (RGB in [0, 1] and the three prior planes)."""
        x = torch.cat([(x[:, :3] - 0.45) / 0.25, x[:, 3:]], dim=1)
        c2 = self.s2(x)
        c4 = self.s4(c2)
        c8 = self.s8(c4)
        p = self.fuse4(self.lat4(c4) + F.interpolate(self.lat8(c8), scale_factor=2.0, mode="nearest"))
        p = self.fuse2(self.lat2(c2) + F.interpolate(p, scale_factor=2.0, mode="nearest"))
        heat = self.heat(p).float()  # N×2×h×w; the soft-argmaxes run in float32 even under autocast
        n, k, hh, ww = heat.shape
        prob = heat.reshape(n, k, -1).softmax(-1).reshape(n, k, hh, ww)
        stride = crops.SIZE / ww
        gx = (torch.arange(ww, dtype=heat.dtype, device=heat.device) + 0.5) * stride
        gy = (torch.arange(hh, dtype=heat.dtype, device=heat.device) + 0.5) * stride
        kps = torch.stack([(prob.sum(2) * gx).sum(-1), (prob.sum(3) * gy).sum(-1)], dim=-1)  # N×2×2
        out = {"kps": kps, "prob": prob, "box": _sides(self.edges(p).float(), gx, gy)}
        if self.body_edges is not None:
            out["body"] = _sides(self.body_edges(p).float(), gx, gy)
        return out


def without_body_head(model: PoleRefiner) -> PoleRefiner:
    """``model`` without its body box head (a new module: ``model`` is left as it was), so
    that predictions read the pose from the box."""
    if model.body_edges is None:
        return model
    out = PoleRefiner(replace(model.config, body=False))
    out.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("body_edges.")})
    return out.train(model.training)


def _sides(e: Tensor, gx: Tensor, gy: Tensor) -> Tensor:
    """A box (N×4) from four side maps: each side's logits pooled (log-sum-exp) across the
    other axis, then a 1-D soft-argmax."""
    ex = torch.logsumexp(e[:, 0::2], dim=2).softmax(-1)  # N×2×w: x1, x2
    ey = torch.logsumexp(e[:, 1::2], dim=3).softmax(-1)  # N×2×h: y1, y2
    sx, sy = (ex * gx).sum(-1), (ey * gy).sum(-1)
    return torch.stack([sx[:, 0], sy[:, 0], sx[:, 1], sy[:, 1]], dim=1)
