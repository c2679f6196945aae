"""Training samples, augmentation that keeps stem/navel semantics, and letterboxing.

Augmentations are exact on the labels: scale (resize), crop/pad, horizontal flip and
rotations by multiples of 90°. A mirror keeps which end is the stem and which end is
nearer the camera, so slots and orientation stay; a rotation moves the roll. Small-angle
rotations are not used, since the tight box of a rotated fruit is not the rotated box.
Every random draw comes from ``(seed, epoch, index)``, so a run is reproducible whatever
the number of loader workers.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from dfpe.schema import Annotation, Fruit, Orientation

from .targets import encode

PAD_VALUE = 114


@dataclass
class Sample:
    """One labelled image as arrays."""

    image: Path
    boxes: NDArray[np.float64]  #: N×4
    kps: NDArray[np.float64]  #: N×2×2 stem, navel (NaN where absent)
    kp_state: NDArray[np.int64]  #: N×2: 2 visible, 1 occluded, 0 absent
    back: NDArray[np.bool_]  #: N
    #: Ground-truth pose per fruit where the data has it (rendered sets): roll, yaw in degrees.
    truth: dict[str, NDArray[np.float64]] | None = None
    extra: dict[str, object] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


def arrays_from_fruits(fruits: Sequence[Fruit]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]:
    n = len(fruits)
    boxes = np.zeros((n, 4))
    kps = np.full((n, 2, 2), np.nan)
    state = np.zeros((n, 2), np.int64)
    back = np.zeros(n, bool)
    for i, f in enumerate(fruits):  # unpacking pydantic objects
        boxes[i] = f.box.as_tuple()
        for k, kp in enumerate((f.stem, f.navel)):
            if kp is not None:
                kps[i, k] = (kp.x, kp.y)
                state[i, k] = 2 if kp.visible else 1
        back[i] = f.orientation is Orientation.back
    return boxes, kps, state, back


def sample_from_annotation(image: Path, annotation: Annotation, truth: dict[str, NDArray[np.float64]] | None = None) -> Sample:
    boxes, kps, state, back = arrays_from_fruits(annotation.fruits)
    return Sample(Path(image), boxes, kps, state, back, truth)


def load_rgb(path: Path) -> NDArray[np.uint8]:
    """Fast path for training (OpenCV applies EXIF orientation as our labels expect)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        from dfpe.imageio import read_image

        return read_image(path)  # raises a clear ImageError
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


@dataclass(frozen=True)
class AugmentConfig:
    scale: tuple[float, float] = (0.3, 0.9)  #: content zoom, log-uniform, relative to native pixels
    flip: float = 0.5
    rot90: float = 0.5  #: probability of a k·90° turn (k uniform in 1..3)
    hsv: tuple[float, float, float] = (0.015, 0.5, 0.35)
    blur: float = 0.1
    min_area_kept: float = 0.4  #: a fruit cut by the crop is kept if this much of its box remains
    #: Fruit-centred views: with this probability the view is scaled so that one fruit,
    #: drawn at random, has a box diagonal in ``fruit_px`` (log-uniform) and the crop holds
    #: it; otherwise ``scale`` applies. Telling the stem end from the navel end is learnt
    #: far faster when fruits come at a steady size (prediction runs an image pyramid).
    fruit_centred: float = 0.0
    fruit_px: tuple[float, float] = (40.0, 120.0)


def _hsv_jitter(img: NDArray[np.uint8], rng: np.random.Generator, gains: tuple[float, float, float]) -> NDArray[np.uint8]:
    r = rng.uniform(-1, 1, 3) * np.asarray(gains) + 1
    hue, sat, val = cv2.split(cv2.cvtColor(img, cv2.COLOR_RGB2HSV))
    x = np.arange(0, 256, dtype=np.float64)
    lut_h = ((x * r[0]) % 180).astype(np.uint8)
    lut_s = np.clip(x * r[1], 0, 255).astype(np.uint8)
    lut_v = np.clip(x * r[2], 0, 255).astype(np.uint8)
    hsv = cv2.merge((cv2.LUT(hue, lut_h), cv2.LUT(sat, lut_s), cv2.LUT(val, lut_v)))
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def augment(
    img: NDArray[np.uint8], s: Sample, rng: np.random.Generator, out_size: int, cfg: AugmentConfig, base_size: int = 640
) -> tuple[NDArray[np.uint8], NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_], NDArray[np.float64]]:
    """A random ``out_size``² view of one sample with its labels carried exactly.

    The zoom is relative to the letterbox scale at ``base_size`` (what prediction uses), so a
    1920×1080 image is seen at the scale its fruits have at inference. Returns the image,
    boxes, keypoints, keypoint states, back flags and the boxes of ignored fruits.
    """
    h, w = img.shape[:2]
    focus = -1
    if len(s.boxes) and rng.random() < cfg.fruit_centred:
        focus = int(rng.integers(len(s.boxes)))
        diag = float(np.hypot(*(s.boxes[focus, 2:] - s.boxes[focus, :2])))
        scale = float(np.exp(rng.uniform(np.log(cfg.fruit_px[0]), np.log(cfg.fruit_px[1])))) / max(diag, 1.0)
    else:
        base = base_size / max(h, w)
        scale = base * float(np.exp(rng.uniform(np.log(cfg.scale[0]), np.log(cfg.scale[1]))))
    nw, nh = max(int(round(w * scale)), 1), max(int(round(h * scale)), 1)
    img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    sx, sy = nw / w, nh / h
    ign = np.asarray(s.extra.get("ignore_boxes", np.zeros((0, 4))), np.float64).reshape(-1, 4)
    nb = len(s.boxes)
    boxes = np.concatenate([s.boxes.reshape(-1, 4), ign]) * np.array([sx, sy, sx, sy])
    kps = s.kps * np.array([sx, sy])
    state = s.kp_state.copy()
    if rng.random() < cfg.flip:
        img = img[:, ::-1]
        boxes = np.stack([nw - boxes[:, 2], boxes[:, 1], nw - boxes[:, 0], boxes[:, 3]], axis=1)
        kps = np.stack([nw - kps[..., 0], kps[..., 1]], axis=-1)
    k = int(rng.integers(1, 4)) if rng.random() < cfg.rot90 else 0
    for _ in range(k):  # 90° counter-clockwise: (x, y) → (y, W − x)
        cw = img.shape[1]
        img = np.rot90(img)
        boxes = np.stack([boxes[:, 1], cw - boxes[:, 2], boxes[:, 3], cw - boxes[:, 0]], axis=1)
        kps = np.stack([kps[..., 1], cw - kps[..., 0]], axis=-1)
    ch, cw = img.shape[:2]
    # Crop (or pad) to out_size: a random window over the content (holding the focus fruit).
    ox = int(rng.integers(0, cw - out_size + 1)) if cw > out_size else -int(rng.integers(0, out_size - cw + 1))
    oy = int(rng.integers(0, ch - out_size + 1)) if ch > out_size else -int(rng.integers(0, out_size - ch + 1))
    if focus >= 0:
        fx1, fy1, fx2, fy2 = boxes[focus]
        lo_x, hi_x = int(np.ceil(fx2)) - out_size, int(np.floor(fx1))
        lo_y, hi_y = int(np.ceil(fy2)) - out_size, int(np.floor(fy1))
        if lo_x <= hi_x:
            ox = int(rng.integers(lo_x, hi_x + 1))
        if lo_y <= hi_y:
            oy = int(rng.integers(lo_y, hi_y + 1))
    canvas = np.full((out_size, out_size, 3), PAD_VALUE, np.uint8)
    x0, y0 = max(ox, 0), max(oy, 0)
    x1, y1 = min(ox + out_size, cw), min(oy + out_size, ch)
    canvas[y0 - oy : y1 - oy, x0 - ox : x1 - ox] = img[y0:y1, x0:x1]
    boxes = boxes - np.array([ox, oy, ox, oy])
    kps = kps - np.array([ox, oy])
    full_area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    boxes = boxes.clip(0, out_size)
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    big_enough = (boxes[:, 2] - boxes[:, 0] >= 3) & (boxes[:, 3] - boxes[:, 1] >= 3)
    keep = (area >= cfg.min_area_kept * np.maximum(full_area, 1e-9)) & big_enough
    # A fruit cut too much by the crop is neither taught as fruit nor as background.
    ignore = np.concatenate([boxes[:nb][~keep[:nb] & big_enough[:nb]], boxes[nb:][big_enough[nb:]]])
    keep = keep[:nb]
    boxes = boxes[:nb]
    outside = ~((kps[..., 0] >= 0) & (kps[..., 0] <= out_size) & (kps[..., 1] >= 0) & (kps[..., 1] <= out_size))
    state = np.where(outside | ~np.isfinite(kps).all(-1), 0, state)
    if rng.random() < cfg.blur:
        canvas = cv2.GaussianBlur(canvas, (3, 3), 0)
    canvas = _hsv_jitter(np.ascontiguousarray(canvas), rng, cfg.hsv)
    return canvas, boxes[keep], kps[keep], state[keep], s.back[keep], ignore


def letterbox(img: NDArray[np.uint8], size: int, multiple: int = 32, square: bool = False) -> tuple[NDArray[np.uint8], float]:
    """Resize so the long side is ``size``, pad right/bottom to a multiple of 32 (or square)."""
    h, w = img.shape[:2]
    scale = size / max(h, w)
    nw, nh = max(int(round(w * scale)), 1), max(int(round(h * scale)), 1)
    if (nw, nh) != (w, h):
        img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    if square:
        ph = pw = size
    else:
        ph, pw = -(-nh // multiple) * multiple, -(-nw // multiple) * multiple
    canvas = np.full((ph, pw, 3), PAD_VALUE, np.uint8)
    canvas[:nh, :nw] = img
    return canvas, nw / w


def to_tensor(imgs: Sequence[NDArray[np.uint8]]) -> torch.Tensor:
    return torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).float().div_(255.0)


class TrainDataset(torch.utils.data.Dataset):
    """Augmented views with dense targets; ``epoch`` is set by the trainer."""

    def __init__(self, samples: Sequence[Sample], size: int, seed: int, cfg: AugmentConfig | None = None, stride: int = 4) -> None:
        self.samples = list(samples)
        self.size = size
        self.seed = seed
        self.cfg = cfg or AugmentConfig()
        self.stride = stride
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, k: int) -> dict[str, np.ndarray]:
        """``k`` = epoch · len + index (see ``EpochSampler``); a plain index is this epoch's."""
        cv2.setNumThreads(1)  # the loader must not compete with the training threads
        epoch, i = divmod(k, len(self.samples)) if k >= len(self.samples) else (self.epoch, k)
        s = self.samples[i]
        rng = np.random.default_rng([self.seed, epoch, i])
        img, boxes, kps, state, back, ignore = augment(load_rgb(s.image), s, rng, self.size, self.cfg)
        t = encode(boxes, kps, state, back, (self.size, self.size), self.stride, ignore=ignore)
        out = t.arrays()
        out["image"] = img
        out["count"] = np.float32(t.count)
        return out


def collate(items: list[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
    batch = {k: torch.from_numpy(np.stack([it[k] for it in items])) for k in items[0] if k != "image"}
    batch["image"] = to_tensor([it["image"] for it in items])
    return batch
