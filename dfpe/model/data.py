"""Training samples, augmentation that keeps stem/navel semantics, and letterboxing.

Augmentations are exact on the labels: scale (resize), crop/pad, horizontal flip and
rotations by multiples of 90°. A mirror keeps which end is the stem and which end is
nearer the camera, so slots and orientation stay; a rotation moves the roll. Small-angle
rotations are not used, since the tight box of a rotated fruit is not the rotated box.
Every random draw comes from ``(seed, epoch, index)``, so a run is reproducible whatever
the number of loader workers. A view's geometry is drawn first (``plan_view``) and only the
source pixels that land on its crop are resampled (``render_view``): a 3× zoom of a 640 px
render would otherwise resample 1920² pixels to keep 128² of them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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


def load_rgb(path: Path, reduced: int = 1) -> NDArray[np.uint8]:
    """Fast path for training (OpenCV applies EXIF orientation as our labels expect);
    ``reduced`` 2, 4 or 8 has the JPEG decoder shrink the image by that factor."""
    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}[reduced]
    img = cv2.imread(str(path), flag)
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
    #: Camera degradations, each drawn with this probability (0: off, and no random draw,
    #: so runs without them stay what they were): defocus (a disk kernel whose radius is a
    #: fraction of the view's side in ``defocus_frac``), a flat exposure (the tones squeezed
    #: into a span drawn from ``contrast_span`` at a random level, as haze or backlight do)
    #: and sensor noise (Gaussian, σ a fraction of full scale in ``noise_sigma``). They are
    #: not the corruption suite's operations (Gaussian blur, contrast about the image mean),
    #: so that suite stays a held-out test of what they teach.
    camera: float = 0.0
    defocus_frac: tuple[float, float] = (0.01, 0.06)
    contrast_span: tuple[float, float] = (0.15, 1.0)
    noise_sigma: tuple[float, float] = (0.01, 0.08)


def _hsv_jitter(img: NDArray[np.uint8], rng: np.random.Generator, gains: tuple[float, float, float]) -> NDArray[np.uint8]:
    r = rng.uniform(-1, 1, 3) * np.asarray(gains) + 1
    hue, sat, val = cv2.split(cv2.cvtColor(img, cv2.COLOR_RGB2HSV))
    x = np.arange(0, 256, dtype=np.float64)
    lut_h = ((x * r[0]) % 180).astype(np.uint8)
    lut_s = np.clip(x * r[1], 0, 255).astype(np.uint8)
    lut_v = np.clip(x * r[2], 0, 255).astype(np.uint8)
    hsv = cv2.merge((cv2.LUT(hue, lut_h), cv2.LUT(sat, lut_s), cv2.LUT(val, lut_v)))
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def _orient(p: NDArray[np.float64], size: tuple[int, int], flip: bool, turns: int) -> NDArray[np.float64]:
    """Points (…×2) of a ``size`` = (w, h) image into its mirrored (first) and turned frame.

    A turn is 90° counter-clockwise: (x, y) → (y, W − x)."""
    w, h = size
    if flip:
        p = np.stack([w - p[..., 0], p[..., 1]], axis=-1)
    for _ in range(turns):
        p = np.stack([p[..., 1], w - p[..., 0]], axis=-1)
        w, h = h, w
    return p


def _unorient(p: NDArray[np.float64], size: tuple[int, int], flip: bool, turns: int) -> NDArray[np.float64]:
    """The inverse of ``_orient`` (``size`` is the image's own, before mirroring and turning)."""
    w, h = size
    widths = [w if t % 2 == 0 else h for t in range(turns)]  # the width before each turn
    for wt in reversed(widths):
        p = np.stack([wt - p[..., 1], p[..., 0]], axis=-1)
    if flip:
        p = np.stack([w - p[..., 0], p[..., 1]], axis=-1)
    return p


def _orient_boxes(b: NDArray[np.float64], size: tuple[int, int], flip: bool, turns: int) -> NDArray[np.float64]:
    c = _orient(b.reshape(-1, 2, 2), size, flip, turns)
    return np.concatenate([c.min(1), c.max(1)], axis=1)


@dataclass(frozen=True)
class View:
    """One augmented view's geometry, drawn before any pixel is touched: the source is
    scaled to ``scaled`` = (w, h), mirrored, turned ``turns`` × 90° and cut at ``origin``."""

    source: tuple[int, int]  #: the image's (w, h)
    scaled: tuple[int, int]
    flip: bool
    turns: int
    origin: tuple[int, int]  #: the crop's top-left corner in the turned frame (negative: padding)
    out_size: int

    @property
    def scale(self) -> tuple[float, float]:
        return self.scaled[0] / self.source[0], self.scaled[1] / self.source[1]

    def window(self) -> tuple[int, int, int, int]:
        """The part of the scaled (unturned) image that lands on the canvas: x0, y0, x1, y1."""
        cw, ch = self.scaled if self.turns % 2 == 0 else self.scaled[::-1]
        ox, oy = self.origin
        x0, y0, x1, y1 = max(ox, 0), max(oy, 0), min(ox + self.out_size, cw), min(oy + self.out_size, ch)
        c = _unorient(np.array([[x0, y0], [x1, y1]], np.float64), self.scaled, self.flip, self.turns)
        lo, hi = np.rint(c.min(0)).astype(int), np.rint(c.max(0)).astype(int)
        return int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])

    def reduction(self) -> int:
        """The JPEG decoder's own downscale (1, 2, 4 or 8) that the view can afford."""
        s = max(self.scale)
        return next((r for r in (8, 4, 2) if s * r <= 1.0), 1)


def plan_view(s: Sample, source: tuple[int, int], rng: np.random.Generator, out_size: int, cfg: AugmentConfig, base_size: int = 640) -> View:
    """Draw a view's zoom, mirror, turn and crop (in this order, from ``rng``)."""
    w, h = source
    focus = -1
    if len(s.boxes) and rng.random() < cfg.fruit_centred:
        focus = int(rng.integers(len(s.boxes)))
        diag = float(np.hypot(*(s.boxes[focus, 2:] - s.boxes[focus, :2])))
        scale = float(np.exp(rng.uniform(np.log(cfg.fruit_px[0]), np.log(cfg.fruit_px[1])))) / max(diag, 1.0)
    else:
        base = base_size / max(h, w)
        scale = base * float(np.exp(rng.uniform(np.log(cfg.scale[0]), np.log(cfg.scale[1]))))
    scaled = max(int(round(w * scale)), 1), max(int(round(h * scale)), 1)
    flip = bool(rng.random() < cfg.flip)
    turns = int(rng.integers(1, 4)) if rng.random() < cfg.rot90 else 0
    cw, ch = scaled if turns % 2 == 0 else scaled[::-1]
    # A random window over the content (holding the focus fruit), or padding around it.
    ox = int(rng.integers(0, cw - out_size + 1)) if cw > out_size else -int(rng.integers(0, out_size - cw + 1))
    oy = int(rng.integers(0, ch - out_size + 1)) if ch > out_size else -int(rng.integers(0, out_size - ch + 1))
    if focus >= 0:
        sx, sy = scaled[0] / w, scaled[1] / h
        fx1, fy1, fx2, fy2 = _orient_boxes(s.boxes[focus : focus + 1] * np.array([sx, sy, sx, sy]), scaled, flip, turns)[0]
        lo_x, hi_x = int(np.ceil(fx2)) - out_size, int(np.floor(fx1))
        lo_y, hi_y = int(np.ceil(fy2)) - out_size, int(np.floor(fy1))
        if lo_x <= hi_x:
            ox = int(rng.integers(lo_x, hi_x + 1))
        if lo_y <= hi_y:
            oy = int(rng.integers(lo_y, hi_y + 1))
    return View((w, h), scaled, flip, turns, (ox, oy), out_size)


def render_view(img: NDArray[Any], view: View, reduced: int = 1) -> tuple[NDArray[Any], NDArray[np.float64]]:
    """The view's canvas, resampling only the source pixels that land on it.

    ``img`` is the source decoded at 1/``reduced`` of its size. The resampled patch starts
    on the source's pixel grid, so it sits up to half a pixel off the scaled image's grid:
    that shift (x, y, in scaled pixels) is returned for the labels to follow it exactly.
    """
    sx, sy = view.scale
    fx, fy = sx * reduced, sy * reduced
    x0, y0, x1, y1 = view.window()
    hr, wr = img.shape[:2]
    xs0, ys0 = max(int(np.floor(x0 / fx)) - 1, 0), max(int(np.floor(y0 / fy)) - 1, 0)
    xs1, ys1 = min(int(np.ceil(x1 / fx)) + 1, wr), min(int(np.ceil(y1 / fy)) + 1, hr)
    interp = cv2.INTER_AREA if max(fx, fy) < 1 else cv2.INTER_LINEAR
    patch = cv2.resize(img[ys0:ys1, xs0:xs1], None, fx=fx, fy=fy, interpolation=interp)
    jx, jy = int(round(x0 - xs0 * fx)), int(round(y0 - ys0 * fy))
    shift = np.array([xs0 * fx + jx - x0, ys0 * fy + jy - y0])
    patch = patch[jy : jy + y1 - y0, jx : jx + x1 - x0]
    if patch.shape[:2] != (y1 - y0, x1 - x0):  # a rounding short at the far edge: repeat it
        patch = np.pad(patch, ((0, y1 - y0 - patch.shape[0]), (0, x1 - x0 - patch.shape[1]), (0, 0)), mode="edge")
    if view.flip:
        patch = patch[:, ::-1]
    patch = np.rot90(patch, view.turns)
    canvas = np.full((view.out_size, view.out_size, img.shape[2]), PAD_VALUE, img.dtype)
    ox, oy = view.origin
    cx, cy = max(-ox, 0), max(-oy, 0)
    canvas[cy : cy + patch.shape[0], cx : cx + patch.shape[1]] = patch
    return canvas, shift


def carry_labels(
    s: Sample, view: View, shift: NDArray[np.float64], cfg: AugmentConfig
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_], NDArray[np.float64]]:
    """The sample's labels on the view's canvas: boxes, keypoints, states, back flags (of the
    fruits kept) and the boxes of fruits cut too much by the crop, to be ignored."""
    out_size = view.out_size
    sx, sy = view.scale
    o = np.asarray(view.origin, np.float64)
    ign = np.asarray(s.extra.get("ignore_boxes", np.zeros((0, 4))), np.float64).reshape(-1, 4)
    nb = len(s.boxes)
    boxes = np.concatenate([s.boxes.reshape(-1, 4), ign]) * np.array([sx, sy, sx, sy]) - np.tile(shift, 2)
    boxes = _orient_boxes(boxes, view.scaled, view.flip, view.turns) - np.tile(o, 2)
    kps = _orient(s.kps * np.array([sx, sy]) - shift, view.scaled, view.flip, view.turns) - o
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
    state = np.where(outside | ~np.isfinite(kps).all(-1), 0, s.kp_state)
    return boxes[keep], kps[keep], state[keep], s.back[keep], ignore


def _disk(radius: float) -> NDArray[np.float32]:
    r = int(np.ceil(radius))
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    k = (x * x + y * y <= radius * radius + 0.5).astype(np.float32)
    return k / k.sum()


def camera_faults(img: NDArray[np.uint8], rng: np.random.Generator, cfg: AugmentConfig) -> NDArray[np.uint8]:
    """Defocus, a flat exposure and sensor noise, each with probability ``cfg.camera``
    (four draws per view whatever happens, so a view's later draws do not depend on them)."""
    u = rng.random(4)
    side = min(img.shape[:2])
    if u[0] < cfg.camera:
        radius = rng.uniform(*cfg.defocus_frac) * side
        if radius >= 1.0:
            img = cv2.filter2D(img, -1, _disk(radius), borderType=cv2.BORDER_REFLECT)
    if u[1] < cfg.camera:
        span = rng.uniform(*cfg.contrast_span)
        low = rng.uniform(0.0, 1.0 - span) * 255.0
        lut = np.clip(low + np.arange(256) * span + 0.5, 0, 255).astype(np.uint8)
        img = cv2.LUT(img, lut)
    if u[2] < cfg.camera:
        sigma = rng.uniform(*cfg.noise_sigma) * 255.0
        seed = int(u[3] * 2**31)
        noise = np.random.default_rng(seed).standard_normal(img.shape, dtype=np.float32) * np.float32(sigma)
        img = np.clip(img.astype(np.float32) + noise + 0.5, 0, 255).astype(np.uint8)
    return img


def _photometric(canvas: NDArray[np.uint8], rng: np.random.Generator, cfg: AugmentConfig) -> NDArray[np.uint8]:
    if rng.random() < cfg.blur:
        canvas = cv2.GaussianBlur(canvas, (3, 3), 0)
    out = _hsv_jitter(np.ascontiguousarray(canvas), rng, cfg.hsv)
    return camera_faults(out, rng, cfg) if cfg.camera > 0 else out


Augmented = tuple[NDArray[np.uint8], NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_], NDArray[np.float64]]


def _make_view(img: NDArray[np.uint8], s: Sample, view: View, rng: np.random.Generator, cfg: AugmentConfig, reduced: int = 1) -> Augmented:
    """Pixels, labels, then colour (its draws come last, after the geometry's)."""
    canvas, shift = render_view(img, view, reduced)
    labels = carry_labels(s, view, shift, cfg)
    return (_photometric(canvas, rng, cfg), *labels)


def augment(img: NDArray[np.uint8], s: Sample, rng: np.random.Generator, out_size: int, cfg: AugmentConfig, base_size: int = 640) -> Augmented:
    """A random ``out_size``² view of one sample with its labels carried exactly.

    The zoom is relative to the letterbox scale at ``base_size`` (what prediction uses), so a
    1920×1080 image is seen at the scale its fruits have at inference. Returns the image,
    boxes, keypoints, keypoint states, back flags and the boxes of ignored fruits.
    """
    view = plan_view(s, (img.shape[1], img.shape[0]), rng, out_size, cfg, base_size)
    return _make_view(img, s, view, rng, cfg)


class DecodedCache:
    """Decoded images kept in memory up to ``limit_mb``: a fine-tune on a small project runs
    hundreds of epochs over the same few images, and decoding them again every epoch took a
    quarter of its time. Once full it stops taking more (no eviction: the set is fixed)."""

    def __init__(self, limit_mb: float) -> None:
        self.limit = int(limit_mb * 2**20)
        self.used = 0
        self.images: dict[tuple[str, int], NDArray[np.uint8]] = {}

    def load(self, path: Path, reduced: int = 1) -> NDArray[np.uint8]:
        key = (str(path), reduced)
        if (img := self.images.get(key)) is not None:
            return img
        img = load_rgb(path, reduced)
        if self.used + img.nbytes <= self.limit:
            img.setflags(write=False)  # a view must never change the cached pixels
            self.images[key] = img
            self.used += img.nbytes
        return img


def augment_file(s: Sample, seed: Sequence[int], out_size: int, cfg: AugmentConfig, base_size: int = 640,
                 load: Callable[[Path, int], NDArray[np.uint8]] = load_rgb) -> Augmented:
    """``augment`` of the sample's image file, read no larger than the view needs: where the
    sample knows its image size, a view that shrinks a JPEG to half or less has the decoder
    shrink it (its scaled IDCT keeps the pixel grid: pixel i covers source pixels
    [r·i, r·i + r)). The same draws as ``augment`` of the whole decoded image."""
    rng = np.random.default_rng(seed)
    size = s.extra.get("size")
    if size is not None and Path(s.image).suffix.lower() in (".jpg", ".jpeg"):
        h, w = (int(v) for v in size)  # type: ignore[union-attr]
        view = plan_view(s, (w, h), rng, out_size, cfg, base_size)
        r = view.reduction()
        img = load(s.image, r)
        if img.shape[:2] == (-(-h // r), -(-w // r)):
            return _make_view(img, s, view, rng, cfg, r)
        rng = np.random.default_rng(seed)  # the record's size is not the file's: start again
    return augment(load(s.image, 1), s, rng, out_size, cfg, base_size)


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

    def __init__(self, samples: Sequence[Sample], size: int, seed: int, cfg: AugmentConfig | None = None, stride: int = 4,
                 cache_mb: float = 0.0) -> None:
        self.samples = list(samples)
        self.cache = DecodedCache(cache_mb) if cache_mb > 0 else None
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
        load = self.cache.load if self.cache is not None else load_rgb
        img, boxes, kps, state, back, ignore = augment_file(s, [self.seed, epoch, i], self.size, self.cfg, load=load)
        t = encode(boxes, kps, state, back, (self.size, self.size), self.stride, ignore=ignore)
        out = t.arrays()
        out["image"] = img
        out["count"] = np.float32(t.count)
        return out


def collate(items: list[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
    batch = {k: torch.from_numpy(np.stack([it[k] for it in items])) for k in items[0] if k != "image"}
    batch["image"] = to_tensor([it["image"] for it in items])
    return batch
