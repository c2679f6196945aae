"""The detector: a small ResNet-ish backbone, a light top-down FPN and a dense head at stride 4.

Single-stage and anchor-free (CenterNet/TTFNet style). Every head position predicts:

- ``heat``: the logit that a fruit centre lies here (one class: orientation is separate so
  that a front/back confusion can never split one fruit into two detections);
- ``box``: log-distances (l, t, r, b) from the position to the box sides;
- ``kps``: the two poles' (dx, dy) offsets from the position in units of the position's
  own half box size, so each keypoint is tied to its fruit; an unordered pair (``pol``
  says which is the stem);
- ``kp_logb``: the log Laplace scale of each keypoint's error (its own uncertainty);
- ``orient``: the logit of *back* (0 = front, 1 = back, the LabelMe group_id), and
  ``pol``: the unit vector from navel to stem, both dense over the fruit (decoding pools
  them over its core: the evidence lies at the poles, not at the centre);
- ``vis``: the logit that a keypoint lying *here* is visible, ``near``: that the pole here
  is the one nearer the camera (both read at each keypoint; orientation is decoded from
  the stem's and the navel's nearness together with ``orient``);
- ``kp_heat``: stem and navel heatmaps (logits), ``kp_off``: their sub-cell offsets. A
  regressed keypoint is snapped to the nearest heatmap peak near it (CenterNet's pose
  decoding): heatmaps localise far more precisely than regression, the regression says
  which fruit a peak belongs to.

Regular convolutions where channels are few (they are what CPUs run fastest), bottlenecks
and depthwise-separable convolutions where resolution is high.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TypeVar

import torch
from torch import Tensor, nn
from torch.nn import functional as F

_C = TypeVar("_C", bound="DictConfig")

#: Output channel layout of the dense head.
HEAD_CHANNELS = {"heat": 1, "orient": 1, "pol": 2, "box": 4, "kps": 4, "kp_logb": 2, "kp_heat": 2, "kp_off": 4, "vis": 1, "near": 1}
#: Pixel scale of the raw box/keypoint regressions (keeps the initial outputs O(1)).
BOX_SCALE_PX = 16.0


class DictConfig:
    """A dataclass config that round-trips through a checkpoint's JSON-like dict (lists
    come back as tuples)."""

    def to_dict(self) -> dict[str, object]:
        return asdict(self)  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls: type[_C], d: dict[str, object]) -> _C:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


@dataclass(frozen=True)
class NetConfig(DictConfig):
    widths: tuple[int, int, int, int, int] = (16, 32, 64, 128, 192)  #: strides 2, 4, 8, 16, 32
    blocks: tuple[int, int, int] = (2, 2, 2)  #: bottlenecks at strides 8, 16, 32
    neck: int = 64  #: FPN width at strides 32..8
    neck4: int = 48  #: width at stride 4 (the head's resolution)
    stride: int = 4


def _cbr(cin: int, cout: int, k: int = 3, s: int = 1, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, s, k // 2, groups=groups, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class Bottleneck(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        h = c // 2
        self.body = nn.Sequential(_cbr(c, h, 1), _cbr(h, h, 3), nn.Conv2d(h, c, 1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(x + self.body(x))


class DWSep(nn.Module):
    """Depthwise 3×3 then pointwise: cheap spatial mixing at high resolution."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.dw = _cbr(cin, cin, 3, groups=cin)
        self.pw = _cbr(cin, cout, 1)

    def forward(self, x: Tensor) -> Tensor:
        return self.pw(self.dw(x))


class FruitNet(nn.Module):
    def __init__(self, config: NetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or NetConfig()
        if cfg.stride != 4:
            raise ValueError("only stride 4 is implemented")
        w = cfg.widths
        self.s2 = _cbr(3, w[0], 3, 2)
        self.s4 = nn.Sequential(_cbr(w[0], w[1], 3, 2), DWSep(w[1], w[1]))
        self.s8 = nn.Sequential(_cbr(w[1], w[2], 3, 2), *[Bottleneck(w[2]) for _ in range(cfg.blocks[0])])
        self.s16 = nn.Sequential(_cbr(w[2], w[3], 3, 2), *[Bottleneck(w[3]) for _ in range(cfg.blocks[1])])
        self.s32 = nn.Sequential(_cbr(w[3], w[4], 3, 2), *[Bottleneck(w[4]) for _ in range(cfg.blocks[2])])
        n, n4 = cfg.neck, cfg.neck4
        self.lat32 = _cbr(w[4], n, 1)
        self.lat16 = _cbr(w[3], n, 1)
        self.lat8 = _cbr(w[2], n, 1)
        self.lat4 = _cbr(w[1], n4, 1)
        self.fuse16 = DWSep(n, n)
        self.fuse8 = DWSep(n, n)
        self.down8 = _cbr(n, n4, 1)
        self.fuse4 = DWSep(n4, n4)
        # Two towers: detection (heat, orientation, polarity) and geometry (box, keypoints).
        self.tower_det = DWSep(n4, n4)
        self.tower_geo = DWSep(n4, n4)
        self.out_det = nn.Conv2d(n4, HEAD_CHANNELS["heat"] + HEAD_CHANNELS["orient"] + HEAD_CHANNELS["pol"], 1)
        self.out_geo = nn.Conv2d(n4, HEAD_CHANNELS["box"] + HEAD_CHANNELS["kps"] + HEAD_CHANNELS["kp_logb"], 1)
        self.out_kp = nn.Conv2d(n4, HEAD_CHANNELS["kp_heat"] + HEAD_CHANNELS["kp_off"] + HEAD_CHANNELS["vis"] + HEAD_CHANNELS["near"], 1)
        self._init_head()

    def _init_head(self) -> None:
        nn.init.normal_(self.out_det.weight, std=0.01)
        nn.init.normal_(self.out_geo.weight, std=0.01)
        nn.init.normal_(self.out_kp.weight, std=0.01)
        with torch.no_grad():
            self.out_det.bias.zero_()
            self.out_det.bias[0] = -4.6  # prior p = 0.01 that a position is a centre
            self.out_geo.bias.zero_()
            self.out_geo.bias[0:4] = 0.5  # boxes start ~26 px each side
            self.out_kp.bias.zero_()
            self.out_kp.bias[0:2] = -4.6

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """``x``: B×3×H×W RGB in [0, 1], H and W multiples of 32. Raw head maps at H/4×W/4."""
        x = (x - 0.45) / 0.25
        c2 = self.s2(x)
        c4 = self.s4(c2)
        c8 = self.s8(c4)
        c16 = self.s16(c8)
        c32 = self.s32(c16)
        p = self.lat32(c32)
        p = self.fuse16(self.lat16(c16) + F.interpolate(p, scale_factor=2.0, mode="nearest"))
        p = self.fuse8(self.lat8(c8) + F.interpolate(p, scale_factor=2.0, mode="nearest"))
        p = self.fuse4(self.lat4(c4) + F.interpolate(self.down8(p), scale_factor=2.0, mode="nearest"))
        det = self.out_det(self.tower_det(p))
        g = self.tower_geo(p)
        geo = self.out_geo(g)
        kp = self.out_kp(g)
        return {
            "heat": det[:, 0:1],
            "orient": det[:, 1:2],
            "pol": det[:, 2:4],
            "box": geo[:, 0:4],
            "kps": geo[:, 4:8],
            "kp_logb": geo[:, 8:10],
            "kp_heat": kp[:, 0:2],
            "kp_off": kp[:, 2:6],
            "vis": kp[:, 6:7],
            "near": kp[:, 7:8],
        }


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_flops(model: nn.Module, size: tuple[int, int] = (640, 640)) -> int:
    """FLOPs of one forward pass at ``size`` (H, W), batch 1.

    ``torch.utils.flop_counter`` counts 2 FLOPs per multiply-accumulate, which is also the
    convention behind Ultralytics' "GFLOPs" (YOLO11n-Pose: 6.6), so the two compare directly.
    """
    from torch.utils.flop_counter import FlopCounterMode

    was_training = model.training
    model.eval()
    x = torch.zeros(1, 3, size[0], size[1])
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        model(x)
    model.train(was_training)
    return int(fc.get_total_flops())
