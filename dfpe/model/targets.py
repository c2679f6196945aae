"""Dense training targets at the head's stride (TTFNet-style Gaussian-weighted regression).

Head cell (i, j) covers input pixels [s·j, s·j + s) × [s·i, s·i + s); its centre is at
(s·j + s/2, s·i + s/2). Each fruit paints an elliptical Gaussian peaked (= 1 exactly) at the
cell holding its box centre; every cell under that Gaussian and inside the box regresses the
fruit's box sides and keypoints *relative to itself*, weighted by the Gaussian, so that many
cells learn from every fruit (faster convergence than one cell per object: that matters on
a CPU budget). Where fruits overlap, the smaller one owns the cell.

What tells one end of a fruit from the other (the navel's cavity, the stem's cap and
branch) is small and lies at the poles, not at the centre, so the attributes that need it
are taught densely where the evidence is and pooled at decoding:

- orientation and the *polarity* (the unit vector from navel to stem) are averaged over
  the fruit's core (its box shrunk to ``REGION`` about the centre) and the averages are
  taught, as a classifier with global average pooling is: the cells that see the evidence
  carry the decision, the others need not guess;
- visibility at the cells around each keypoint (is the point *here* visible?), and
  *nearness* there (is the pole here the one nearer the camera: the stem of a fruit seen
  from the back, the navel of one seen from the front?). The near pole shows its own
  face (cavity or cap), so this is local evidence; orientation is decoded from it.

The centre cells regress the two poles as an unordered pair (the loss takes the better of
the two assignments); the pooled polarity then says which one is the stem.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]

#: Gaussian size relative to the box (σ = ALPHA·w/6), TTFNet's value.
ALPHA = 0.54
#: σ of a keypoint's heatmap peak as a fraction of its box diagonal (at least 0.7 cell).
KP_SIGMA_FRACTION = 0.03
#: The fruit's core, where orientation and polarity are taught and pooled: the box shrunk
#: to this fraction about its centre (about the rectangle inscribed in the fruit's ellipse).
REGION = 0.7
#: Cells within this many keypoint-σ of a keypoint learn its visibility.
VIS_RADIUS_SIGMAS = 1.5


def core_cells(boxes: NDArray[np.float64], stride: int, shape: tuple[int, int]) -> NDArray[np.int64]:
    """N×4 cell index ranges (i0, i1, j0, j1), half-open, of the boxes' cores: the cells
    whose centres lie in the box shrunk to ``REGION``, and at least the centre cell."""
    hh, ww = shape
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    cx, cy = (b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2
    hx, hy = REGION * (b[:, 2] - b[:, 0]) / 2, REGION * (b[:, 3] - b[:, 1]) / 2
    cj = np.clip(np.floor(cx / stride), 0, ww - 1)
    ci = np.clip(np.floor(cy / stride), 0, hh - 1)
    j0 = np.minimum(np.clip(np.ceil((cx - hx) / stride - 0.5), 0, None), cj)
    j1 = np.maximum(np.clip(np.floor((cx + hx) / stride - 0.5) + 1, None, ww), cj + 1)
    i0 = np.minimum(np.clip(np.ceil((cy - hy) / stride - 0.5), 0, None), ci)
    i1 = np.maximum(np.clip(np.floor((cy + hy) / stride - 0.5) + 1, None, hh), ci + 1)
    return np.stack([i0, i1, j0, j1], axis=1).astype(np.int64)


@dataclass
class Targets:
    heat: F32  #: 1×h×w, 1 at centre cells
    weight: F32  #: h×w regression weight; sums to 1 per fruit
    box: F32  #: 4×h×w distances l, t, r, b (pixels) from the cell centre
    kps: F32  #: 4×h×w stem dx, dy, navel dx, dy (pixels) from the cell centre
    kp_mask: F32  #: 2×h×w 1 where the keypoint is labelled
    orient: F32  #: h×w 1 back, 0 front, over each fruit's core
    core: F32  #: h×w weight of the core cells; sums to 1 per fruit
    fid: F32  #: h×w index of the fruit whose core the cell is in, −1 if none
    pol: F32  #: 2×h×w unit vector navel → stem over the core
    pol_mask: F32  #: h×w 1 where both keypoints are labelled
    vis: F32  #: 1×h×w 1 visible, 0 occluded, around each labelled keypoint
    vis_mask: F32  #: 1×h×w 1 where ``vis`` (and ``near``) is taught
    near: F32  #: 1×h×w 1 around the pole nearer the camera, 0 around the farther one
    diag: F32  #: h×w diagonal of the owning box (pixels), the error scale
    ignore: F32  #: h×w 1 inside ignored fruits (no background penalty there)
    kp_heat: F32  #: 2×h×w stem and navel heatmaps, 1 at the keypoint's cell
    kp_off: F32  #: 4×h×w sub-cell offset (in cells, from the cell centre) at those cells
    kp_off_mask: F32  #: 2×h×w 1 at the keypoint cells
    count: int  #: fruits painted

    def arrays(self) -> dict[str, F32]:
        return {k: v for k, v in self.__dict__.items() if k != "count"}


def encode(
    boxes: NDArray[np.float64],
    kps: NDArray[np.float64],
    kp_state: NDArray[np.int64],
    back: NDArray[np.bool_],
    size: tuple[int, int],
    stride: int = 4,
    ignore: NDArray[np.float64] | None = None,
) -> Targets:
    """Targets for one image of ``size`` (H, W).

    ``boxes`` N×4, ``kps`` N×2×2 (stem, navel; NaN where absent), ``kp_state`` N×2 in the
    YOLO convention (2 visible, 1 occluded, 0 absent), ``back`` N; ``ignore`` M×4 boxes of
    fruits that are neither taught as fruit nor as background (heavily occluded, cut off).
    """
    hh, ww = size[0] // stride, size[1] // stride
    heat = np.zeros((1, hh, ww), np.float32)
    weight = np.zeros((hh, ww), np.float32)
    box_t = np.zeros((4, hh, ww), np.float32)
    kps_t = np.zeros((4, hh, ww), np.float32)
    kp_mask = np.zeros((2, hh, ww), np.float32)
    orient = np.zeros((hh, ww), np.float32)
    core = np.zeros((hh, ww), np.float32)
    fid = np.full((hh, ww), -1.0, np.float32)
    pol = np.zeros((2, hh, ww), np.float32)
    pol_mask = np.zeros((hh, ww), np.float32)
    vis = np.zeros((1, hh, ww), np.float32)
    vis_mask = np.zeros((1, hh, ww), np.float32)
    near = np.zeros((1, hh, ww), np.float32)
    diag = np.ones((hh, ww), np.float32)
    ign = np.zeros((hh, ww), np.float32)
    kp_heat = np.zeros((2, hh, ww), np.float32)
    kp_off = np.zeros((4, hh, ww), np.float32)
    kp_off_mask = np.zeros((2, hh, ww), np.float32)
    if ignore is not None:
        for x1, y1, x2, y2 in np.asarray(ignore, np.float64).reshape(-1, 4):
            j0, j1 = int(max(np.floor(x1 / stride), 0)), int(min(np.ceil(x2 / stride), ww))
            i0, i1 = int(max(np.floor(y1 / stride), 0)), int(min(np.ceil(y2 / stride), hh))
            ign[i0:i1, j0:j1] = 1.0
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    n = 0
    if len(boxes):
        area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
        order = np.argsort(-area, kind="stable")  # large first: small ones overwrite
        ys = (np.arange(hh) + 0.5) * stride
        xs = (np.arange(ww) + 0.5) * stride
        for i in order:
            x1, y1, x2, y2 = boxes[i]
            w, h = x2 - x1, y2 - y1
            if not (w > 1 and h > 1):
                continue
            cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
            ci = min(max(int(cy // stride), 0), hh - 1)
            cj = min(max(int(cx // stride), 0), ww - 1)
            sx = max(ALPHA * w / 6 / stride, 0.3)
            sy = max(ALPHA * h / 6 / stride, 0.3)
            ri, rj = int(np.ceil(3 * sy)), int(np.ceil(3 * sx))
            i0, i1 = max(ci - ri, 0), min(ci + ri + 1, hh)
            j0, j1 = max(cj - rj, 0), min(cj + rj + 1, ww)
            di = (np.arange(i0, i1) - ci)[:, None]
            dj = (np.arange(j0, j1) - cj)[None, :]
            g = np.exp(-(dj**2) / (2 * sx * sx) - di**2 / (2 * sy * sy)).astype(np.float32)
            heat[0, i0:i1, j0:j1] = np.maximum(heat[0, i0:i1, j0:j1], g)
            py = ys[i0:i1, None]
            px = xs[None, j0:j1]
            inside = (px > x1) & (px < x2) & (py > y1) & (py < y2)
            inside[ci - i0, cj - j0] = True  # the centre cell always learns
            gw = np.where(inside, g, 0.0)
            gw /= gw.sum()
            own = gw > 0
            sl = (slice(i0, i1), slice(j0, j1))
            weight[sl] = np.where(own, gw, weight[sl])
            for c, val in enumerate((px - x1, py - y1, x2 - px, y2 - py)):
                box_t[c][sl] = np.where(own, np.maximum(val, 0.5), box_t[c][sl])
            for k in range(2):
                labelled = kp_state[i, k] > 0 and np.isfinite(kps[i, k]).all()
                kp_mask[k][sl] = np.where(own, float(labelled), kp_mask[k][sl])
                if labelled:
                    kps_t[2 * k][sl] = np.where(own, kps[i, k, 0] - px, kps_t[2 * k][sl])
                    kps_t[2 * k + 1][sl] = np.where(own, kps[i, k, 1] - py, kps_t[2 * k + 1][sl])
            r0, r1, q0, q1 = (int(v) for v in core_cells(boxes[i], stride, (hh, ww))[0])
            cs = (slice(r0, r1), slice(q0, q1))
            core[cs] = 1.0 / ((r1 - r0) * (q1 - q0))
            fid[cs] = float(n)
            orient[cs] = float(back[i])
            both = bool((kp_state[i] > 0).all() and np.isfinite(kps[i]).all())
            axis = kps[i, 0] - kps[i, 1] if both else np.zeros(2)
            length = float(np.hypot(*axis))
            pol_mask[cs] = float(both and length > 1.0)
            pol[(slice(None), *cs)] = (axis / length if length > 1.0 else np.zeros(2))[:, None, None]
            ks = max(KP_SIGMA_FRACTION * np.hypot(w, h) / stride, 0.7)
            for k in range(2):
                if not (kp_state[i, k] > 0 and np.isfinite(kps[i, k]).all()):
                    continue
                fx, fy = kps[i, k, 0] / stride, kps[i, k, 1] / stride
                kj, ki = int(np.floor(fx)), int(np.floor(fy))
                if not (0 <= ki < hh and 0 <= kj < ww):
                    continue
                r = int(np.ceil(3 * ks))
                a0, a1 = max(ki - r, 0), min(ki + r + 1, hh)
                b0, b1 = max(kj - r, 0), min(kj + r + 1, ww)
                gy = (np.arange(a0, a1) - ki)[:, None]
                gx = (np.arange(b0, b1) - kj)[None, :]
                gk = np.exp(-(gx**2 + gy**2) / (2 * ks * ks)).astype(np.float32)
                kp_heat[k, a0:a1, b0:b1] = np.maximum(kp_heat[k, a0:a1, b0:b1], gk)
                close = gk > np.exp(-(VIS_RADIUS_SIGMAS**2) / 2)
                vis[0, a0:a1, b0:b1] = np.where(close, float(kp_state[i, k] == 2), vis[0, a0:a1, b0:b1])
                vis_mask[0, a0:a1, b0:b1] = np.where(close, 1.0, vis_mask[0, a0:a1, b0:b1])
                is_near = float(back[i]) if k == 0 else 1.0 - float(back[i])  # stem near ⇔ back
                near[0, a0:a1, b0:b1] = np.where(close, is_near, near[0, a0:a1, b0:b1])
                kp_off[2 * k, ki, kj] = fx - kj - 0.5
                kp_off[2 * k + 1, ki, kj] = fy - ki - 0.5
                kp_off_mask[k, ki, kj] = 1.0
            diag[sl] = np.where(own, float(np.hypot(w, h)), diag[sl])
            n += 1
        heat[0][heat[0] > 1 - 1e-6] = 1.0
        kp_heat[kp_heat > 1 - 1e-6] = 1.0
    return Targets(
        heat, weight, box_t, kps_t, kp_mask, orient, core, fid, pol, pol_mask, vis, vis_mask, near, diag, ign, kp_heat, kp_off, kp_off_mask, n
    )
