"""Training loss: focal heatmap + GIoU/L1 boxes + L1 keypoints (+ their own Laplace scale),
orientation and polarity over each fruit's core, visibility and nearness around each
keypoint.

The regressed poles are an unordered pair: their loss is the better of the two
assignments, so that the regression need not tell the ends apart (the polarity does).

Box and keypoint errors are divided by the box diagonal, since pose angles depend on
errors relative to the fruit's size, not on pixels.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor
from torch.nn import functional as F

from .network import BOX_SCALE_PX

#: Loss weights (heat, giou, box L1, keypoint L1, keypoint scale NLL, orientation, visibility).
WEIGHTS = {"heat": 1.0, "giou": 2.0, "box_l1": 5.0, "kp": 5.0, "kp_nll": 0.1, "orient": 2.0, "pol": 2.0, "vis": 1.0, "near": 1.0, "kp_heat": 2.0, "kp_off": 1.0}


def decode_box(raw: Tensor) -> Tensor:
    """Raw box channels → positive side distances in pixels."""
    return torch.exp(raw.clamp(-6.0, 6.0)) * BOX_SCALE_PX


def decode_kps(raw: Tensor, ltrb: Tensor) -> Tensor:
    """Raw keypoint channels (…×4) → pixel offsets: in units of the cell's own predicted
    half box size, so the target is a scale-free shape (where along the fruit the poles
    lie) rather than a pixel distance; the box is detached so keypoints cannot bend it."""
    half = torch.stack([(ltrb[..., 0] + ltrb[..., 2]) / 2, (ltrb[..., 1] + ltrb[..., 3]) / 2], dim=-1).detach()
    return raw * torch.cat([half, half], dim=-1)


def focal_heat(logits: Tensor, target: Tensor, ignore: Tensor | None = None) -> Tensor:
    """CenterNet's penalty-reduced focal loss, summed (normalise by the fruit count)."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    neg = 1.0 - pos
    if ignore is not None:
        neg = neg * (1.0 - ignore)
    pos_loss = -torch.log(p) * (1 - p) ** 2 * pos
    neg_loss = -torch.log(1 - p) * p**2 * (1 - target) ** 4 * neg
    return (pos_loss + neg_loss).sum()


def giou_ltrb(pred: Tensor, gt: Tensor) -> Tensor:
    """GIoU of boxes given as side distances from the same point (…×4)."""
    pl, pt, pr, pb = pred.unbind(-1)
    gl, gt_, gr, gb = gt.unbind(-1)
    pa = (pl + pr) * (pt + pb)
    ga = (gl + gr) * (gt_ + gb)
    iw = torch.minimum(pl, gl) + torch.minimum(pr, gr)
    ih = torch.minimum(pt, gt_) + torch.minimum(pb, gb)
    inter = iw.clamp(min=0) * ih.clamp(min=0)
    union = pa + ga - inter
    iou = inter / union.clamp(min=1e-6)
    ew = torch.maximum(pl, gl) + torch.maximum(pr, gr)
    eh = torch.maximum(pt, gt_) + torch.maximum(pb, gb)
    enc = (ew * eh).clamp(min=1e-6)
    return iou - (enc - union) / enc


def pool_cores(out: dict[str, Tensor], t: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Per fruit, the core averages of the orientation logit and the polarity vector, with
    their targets (and which fruits have a polarity target)."""
    fid = t["fid"]  # B×h×w
    k = int(fid.max().item()) + 1 if fid.numel() else 0
    cells = fid >= 0
    b = torch.arange(fid.shape[0], device=fid.device)[:, None, None].expand_as(fid)
    idx = (b * max(k, 1) + fid.long())[cells]
    w = t["core"][cells]
    n = fid.shape[0] * max(k, 1)

    def pool(x: Tensor) -> Tensor:  # P×C values at the core cells → F×C weighted sums
        return torch.zeros(n, x.shape[1], dtype=x.dtype, device=x.device).index_add_(0, idx, x * w[:, None])

    wsum = pool(torch.ones_like(w)[:, None])[:, 0]
    have = wsum > 0
    norm = wsum[have][:, None]
    po = pool(out["orient"][:, 0][cells][:, None])[have] / norm
    to = pool(t["orient"][cells][:, None])[have] / norm
    pp = pool(out["pol"].permute(0, 2, 3, 1)[cells])[have] / norm
    tp = pool(t["pol"].permute(0, 2, 3, 1)[cells])[have] / norm
    pm = pool(t["pol_mask"][cells][:, None])[have][:, 0] / norm[:, 0]
    return po[:, 0], to[:, 0], pp, tp, (pm > 0.5).float()


def compute_loss(out: dict[str, Tensor], t: dict[str, Tensor],
                 across: Callable[[Tensor], Tensor] | None = None) -> tuple[Tensor, dict[str, float]]:
    """Total loss and its parts; ``t`` holds the batched ``Targets`` arrays plus ``count``.

    ``across`` turns this process's counts (fruits, visible poles, pole cells) into their mean
    over the processes of a distributed step, so that the processes' averaged gradients are
    those of the whole global batch (each normalised by its own counts, they are not)."""
    n = across or (lambda x: x)
    nobj = n(t["count"].sum()).clamp(min=1.0)
    w = t["weight"]  # B×h×w
    pos = w > 0
    parts: dict[str, Tensor] = {"heat": focal_heat(out["heat"], t["heat"], t["ignore"][:, None]) / nobj}
    wp = w[pos]
    diag = t["diag"][pos]
    pb = decode_box(out["box"].permute(0, 2, 3, 1)[pos])
    gb = t["box"].permute(0, 2, 3, 1)[pos]
    parts["giou"] = ((1 - giou_ltrb(pb, gb)) * wp).sum() / nobj
    parts["box_l1"] = ((pb - gb).abs().sum(-1) / diag * wp).sum() / nobj
    pk = decode_kps(out["kps"].permute(0, 2, 3, 1)[pos], pb).reshape(-1, 2, 2)
    gk = t["kps"].permute(0, 2, 3, 1)[pos].reshape(-1, 2, 2)
    km = t["kp_mask"].permute(0, 2, 3, 1)[pos]  # P×2
    direct = (pk - gk).abs().sum(-1) / diag[:, None]  # P×2, L1 in units of the diagonal
    swapped = (pk - gk.flip(1)).abs().sum(-1) / diag[:, None]
    cost_d = (direct * km).sum(-1)
    cost_s = (swapped * km.flip(1)).sum(-1)
    use_s = (cost_s < cost_d)[:, None]
    err = torch.where(use_s, swapped, direct)
    km = torch.where(use_s, km.flip(1), km)
    parts["kp"] = (err * km * wp[:, None]).sum() / nobj
    logb = out["kp_logb"].permute(0, 2, 3, 1)[pos].clamp(-9.0, 3.0)
    nll = err.detach() / torch.exp(logb) / 2 + logb  # Laplace scale per coordinate
    parts["kp_nll"] = (nll * km * wp[:, None]).sum() / nobj
    po, to, pp, tp, pm = pool_cores(out, t)
    parts["orient"] = F.binary_cross_entropy_with_logits(po, to, reduction="sum") / nobj
    parts["pol"] = ((pp - tp).square().sum(-1) * pm).sum() / nobj
    vm = t["vis_mask"] > 0
    nvm = n(vm.sum()).clamp(min=1)
    parts["vis"] = F.binary_cross_entropy_with_logits(out["vis"][vm], t["vis"][vm], reduction="sum") / nvm
    parts["near"] = F.binary_cross_entropy_with_logits(out["near"][vm], t["near"][vm], reduction="sum") / nvm
    npk = n(t["kp_off_mask"].sum()).clamp(min=1.0)
    parts["kp_heat"] = focal_heat(out["kp_heat"], t["kp_heat"]) / npk
    off_err = (out["kp_off"] - t["kp_off"]).abs().reshape(out["kp_off"].shape[0], 2, 2, *out["kp_off"].shape[2:]).sum(2)
    parts["kp_off"] = (off_err * t["kp_off_mask"]).sum() / npk
    total = sum(WEIGHTS[k] * v for k, v in parts.items())
    return total, {k: float(v.detach()) for k, v in parts.items()}
