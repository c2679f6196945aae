"""A user's own Ultralytics YOLO-pose model, trained on our pseudo four-keypoint export
(paper Algorithm 1, :mod:`dfpe.formats.yolo`), used as a DFPE predictor.

``.onnx`` (``yolo export format=onnx``) runs on onnxruntime, with Ultralytics' predict
reproduced step by step (``ultralytics`` 8.4: ``LetterBox``, ``non_max_suppression``,
``scale_boxes``/``scale_coords``), so that its proposals are Ultralytics' own on the same
image; ``.pt`` needs the optional ``ultralytics`` extra and runs Ultralytics itself.

Decoding inverts Algorithm 1. Two classes: class 0 is a front fruit whose stem and navel
are k1 and k2, class 1 a back fruit whose stem and navel are k3 and k4. One class: the slot
pair with the higher mean keypoint confidence is the filled one, and names the orientation
(k3/k4 → back; a tie → front). The box confidence stays with the fruit (``scores``).

Keypoint confidence gives visibility (≥ 0.5 visible, as in :func:`~dfpe.model.decode.to_fruits`).
Ultralytics' pose loss trains that confidence on "labelled" (v > 0), not on "visible"
(v = 2), so a YOLO-pose model cannot tell an occluded keypoint from a visible one: both
come out visible. ``kp_spread`` is NaN (YOLO-pose predicts no spread), and ``p_back`` is
the back class's share of the two class scores (ONNX) or the class itself (``.pt``, whose
results keep only the winning class).
"""

from __future__ import annotations

import ast
import pickletools
import zipfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from dfpe.errors import DfpeError, FormatError

from .decode import Detections

KPT_SHAPE = [4, 3]
#: Ultralytics' letterbox padding value and its per-class box offset in class-aware NMS.
PAD_VALUE = 114
MAX_WH = 7680
MAX_NMS = 30000
_EXTRA = "pip install 'dfpe-studio[ultralytics]'"
_EXPECTED = ("an Ultralytics YOLO-pose model trained on `dfpe export --to yolo` (kpt_shape [4, 3]; "
             "names {0: fruit_front, 1: fruit_back}, or one class with --single-class)")
#: How much of a checkpoint's pickle the sniff reads at most.
_SNIFF_BYTES = 64 * 1024 * 1024


def is_ultralytics_checkpoint(path: Path) -> bool:
    """True for a torch zip checkpoint whose pickle names an ``ultralytics`` class.

    The pickle's opcodes are only listed, never run, so a hostile file executes nothing.
    """
    try:
        with zipfile.ZipFile(path) as zf:
            pkl = next((n for n in zf.namelist() if n.endswith("/data.pkl") or n == "data.pkl"), None)
            if pkl is None or zf.getinfo(pkl).file_size > _SNIFF_BYTES:
                return False
            data = zf.read(pkl)
    except (OSError, zipfile.BadZipFile, ValueError):
        return False
    strings: list[str] = []
    try:
        for op, arg, _ in pickletools.genops(data):
            if op.name == "GLOBAL" and isinstance(arg, str):
                if arg.split(" ", 1)[0].split(".", 1)[0] == "ultralytics":
                    return True
            elif op.name in ("SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE") and isinstance(arg, str):
                strings.append(arg)
            elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                if strings[-2].split(".", 1)[0] == "ultralytics":
                    return True
    except Exception:  # noqa: BLE001 - a malformed pickle is simply not a checkpoint of theirs
        return False
    return False


def _literal(meta: dict[str, str], key: str) -> Any:
    """Ultralytics writes metadata values as ``str(python value)``."""
    if key not in meta:
        return None
    try:
        return ast.literal_eval(meta[key])
    except (ValueError, SyntaxError):
        return meta[key]


def layout_of(names: Any, kpt_shape: Any, task: Any, path: Path) -> str:
    """'two-class' or 'single-class'; FormatError for any model not trained on our export."""
    if task is not None and task != "pose":
        raise FormatError(path, f"an Ultralytics {task!r} model; expected {_EXPECTED}")
    if kpt_shape is None:
        raise FormatError(path, f"no kpt_shape in the model's metadata (not exported by Ultralytics?); expected {_EXPECTED}")
    if list(kpt_shape) != KPT_SHAPE:
        raise FormatError(path, f"kpt_shape {list(kpt_shape)}; expected {_EXPECTED}")
    if isinstance(names, list):
        names = dict(enumerate(names))
    if not isinstance(names, dict):
        raise FormatError(path, f"no class names in the model's metadata; expected {_EXPECTED}")
    if len(names) == 1:
        return "single-class"
    if len(names) == 2:
        n0, n1 = str(names.get(0, "")).lower(), str(names.get(1, "")).lower()
        if "front" in n0 and "back" in n1:
            return "two-class"
        raise FormatError(path, f"class names {names} do not fit the two-class layout "
                                "(class 0 front, class 1 back: {0: fruit_front, 1: fruit_back})")
    raise FormatError(path, f"{len(names)} classes {names}; expected {_EXPECTED}")


# --- Ultralytics' predict, step by step ------------------------------------------------


def letterbox(image: NDArray[np.uint8], new_shape: tuple[int, int]) -> NDArray[np.uint8]:
    """``ultralytics.data.augment.LetterBox`` (auto=False, scaleup, centred, pad 114)."""
    h0, w0 = image.shape[:2]
    r = min(new_shape[0] / h0, new_shape[1] / w0)
    new_unpad = max(round(w0 * r), 1), max(round(h0 * r), 1)
    dw, dh = (new_shape[1] - new_unpad[0]) / 2, (new_shape[0] - new_unpad[1]) / 2
    if (w0, h0) != new_unpad:
        image = cv2.resize(image, new_unpad, interpolation=cv2.INTER_LINEAR)
    top, bottom = round(dh - 0.1), round(dh + 0.1)
    left, right = round(dw - 0.1), round(dw + 0.1)
    return cv2.copyMakeBorder(image, top, bottom, left, right, cv2.BORDER_CONSTANT, value=(PAD_VALUE,) * 3)


def _scale_params(in_shape: tuple[int, int], orig: tuple[int, int]) -> tuple[float, float, int, int]:
    """``scale_boxes``' gains and paddings: (gain_x, gain_y, pad_x, pad_y)."""
    gain = min(in_shape[0] / orig[0], in_shape[1] / orig[1])
    new_h, new_w = (max(round(x * gain), 1) for x in orig)
    return new_w / orig[1], new_h / orig[0], round((in_shape[1] - new_w) / 2 - 0.1), round((in_shape[0] - new_h) / 2 - 0.1)


def scale_back(boxes: NDArray[np.float32], kpts: NDArray[np.float32], in_shape: tuple[int, int],
               orig: tuple[int, int]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """``scale_boxes`` and ``scale_coords``: letterbox pixels → image pixels, clipped to the image."""
    gx, gy, px, py = _scale_params(in_shape, orig)
    h, w = orig
    b = boxes.copy()
    b[:, [0, 2]] = ((b[:, [0, 2]] - px) / np.float32(gx)).clip(0, w)
    b[:, [1, 3]] = ((b[:, [1, 3]] - py) / np.float32(gy)).clip(0, h)
    k = kpts.copy()
    k[..., 0] = ((k[..., 0] - px) / np.float32(gx)).clip(0, w)
    k[..., 1] = ((k[..., 1] - py) / np.float32(gy)).clip(0, h)
    return b, k


def nms_float32(boxes: NDArray[np.float32], scores: NDArray[np.float32], iou: float) -> NDArray[np.int64]:
    """``torchvision.ops.nms`` on the CPU: stable sort by score, float32 IoU, drop IoU > ``iou``."""
    order = np.argsort(-scores, kind="stable")
    b = boxes[order]
    area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    alive = np.ones(len(order), dtype=bool)
    keep: list[int] = []
    thr = np.float32(iou)
    for i in range(len(order)):
        if not alive[i]:
            continue
        keep.append(i)
        rest = np.nonzero(alive[i + 1:])[0] + i + 1
        if len(rest) == 0:
            break
        iw = np.maximum(np.float32(0), np.minimum(b[i, 2], b[rest, 2]) - np.maximum(b[i, 0], b[rest, 0]))
        ih = np.maximum(np.float32(0), np.minimum(b[i, 3], b[rest, 3]) - np.maximum(b[i, 1], b[rest, 1]))
        inter = iw * ih
        alive[rest[inter / (area[i] + area[rest] - inter) > thr]] = False
    return order[np.asarray(keep, dtype=np.int64)]


def non_max_suppression(pred: NDArray[np.float32], nc: int, conf: float, iou: float,
                        max_det: int) -> NDArray[np.float32]:
    """``ultralytics.utils.nms.non_max_suppression`` for one image's (4 + nc + 12, anchors)
    output: rows (x1, y1, x2, y2, conf, class, nc class scores, 12 keypoint numbers)."""
    x = pred.T
    x = x[x[:, 4:4 + nc].max(1) > conf]
    cls = x[:, 4:4 + nc]
    j = cls.argmax(1)
    best = cls[np.arange(len(x)), j]
    half = x[:, 2:4] / 2
    box = np.concatenate([x[:, :2] - half, x[:, :2] + half], axis=1)
    rows = np.concatenate([box, best[:, None], j[:, None].astype(np.float32), cls, x[:, 4 + nc:]], axis=1)
    rows = rows[best > conf]
    if len(rows) > MAX_NMS:
        rows = rows[np.argsort(-rows[:, 4], kind="stable")[:MAX_NMS]]
    if len(rows) == 0:
        return rows
    keep = nms_float32(rows[:, :4] + rows[:, 5:6] * np.float32(MAX_WH), rows[:, 4], iou)[:max_det]
    return rows[keep]


def detections_from(boxes: NDArray[np.floating], scores: NDArray[np.floating], classes: NDArray[np.integer],
                    kpts: NDArray[np.floating], layout: str,
                    class_scores: NDArray[np.floating] | None = None) -> Detections:
    """Algorithm 1 inverted: (N×4 boxes, N scores, N classes, N×4×3 keypoints) → Detections.

    Boxes whose clipped width or height is 0 (wholly outside the image) are dropped: a fruit
    needs a box.
    """
    n = len(scores)
    kpts = np.asarray(kpts, np.float64).reshape(n, 4, 3)
    conf = kpts[..., 2]
    front_c, back_c = conf[:, 0:2].mean(1), conf[:, 2:4].mean(1)
    if layout == "two-class":
        back = np.asarray(classes) == 1
        if class_scores is not None and class_scores.shape[1] == 2:
            s = np.asarray(class_scores, np.float64)
            p_back = np.divide(s[:, 1], s.sum(1), out=back.astype(np.float64), where=s.sum(1) > 0)
        else:
            p_back = back.astype(np.float64)
    else:
        back = back_c > front_c
        tot = front_c + back_c
        p_back = np.divide(back_c, tot, out=np.full(n, 0.5), where=tot > 0)
    slots = np.where(back[:, None], np.array([2, 3]), np.array([0, 1]))  # N×2: stem slot, navel slot
    picked = np.take_along_axis(kpts, slots[:, :, None], axis=1)  # N×2×3
    kc = picked[..., 2]
    det = Detections(
        boxes=np.asarray(boxes, np.float64).reshape(n, 4),
        scores=np.asarray(scores, np.float64),
        back=back,
        p_back=p_back,
        kps=picked[..., :2].copy(),
        kp_visible=kc.copy(),
        kp_confidence=kc.copy(),
        kp_spread=np.full((n, 2), np.nan),
    )
    return det.select((det.boxes[:, 2] > det.boxes[:, 0]) & (det.boxes[:, 3] > det.boxes[:, 1]))


# --- the predictor ---------------------------------------------------------------------


class YoloPose:
    """An Ultralytics YOLO-pose model (``.onnx``, or ``.pt`` with the ``ultralytics`` extra)
    used like :class:`~dfpe.model.predict.Predictor`: ``predict`` and ``predict_paths``.

    Thresholds are Ultralytics' own (``conf``, ``iou``, ``max_det``) with its predict
    defaults; ``size`` is its ``imgsz`` (default: the size the model was exported or
    trained at; a static ONNX takes only that size).
    """

    def __init__(self, path: str | Path, *, device: str | None = None, score_threshold: float = 0.25,
                 nms_iou: float = 0.7, size: int | None = None, max_det: int = 300) -> None:
        self.path = Path(path)
        self.name = self.path.stem
        self.score_threshold = float(score_threshold)
        self.nms_iou = float(nms_iou)
        self.max_det = int(max_det)
        self.precision = "fp32"
        if not 0.0 <= self.score_threshold <= 1.0 or not 0.0 <= self.nms_iou <= 1.0:
            raise ValueError(f"score_threshold {score_threshold} and nms_iou {nms_iou} must lie in [0, 1]")
        if not self.path.is_file():
            raise FormatError(self.path, "model file not found")
        suffix = self.path.suffix.lower()
        if suffix == ".onnx":
            self._open_onnx(device, size)
        elif suffix == ".pt":
            self._open_pt(device, size)
        else:
            raise FormatError(self.path, f"file type {self.path.suffix or '(none)'!r}; expected {_EXPECTED} "
                                         "as .onnx (`yolo export format=onnx`) or .pt")

    # ONNX ------------------------------------------------------------------------------

    def _open_onnx(self, device: str | None, size: int | None) -> None:
        import onnxruntime as ort

        available = ort.get_available_providers()
        has_cuda = "CUDAExecutionProvider" in available
        if device not in (None, "cpu", "cuda"):
            raise DfpeError(f"device {device!r}: expected 'cpu' or 'cuda'")
        if device == "cuda" and not has_cuda:
            raise DfpeError(f"{self.path}: device 'cuda' asked for, but this onnxruntime has no CUDA provider "
                            "(pip install onnxruntime-gpu)")
        self.device = device or ("cuda" if has_cuda else "cpu")
        providers = (["CUDAExecutionProvider"] if self.device == "cuda" else []) + ["CPUExecutionProvider"]
        try:
            sess = ort.InferenceSession(str(self.path), providers=providers)
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own types for a bad file
            raise FormatError(self.path, f"not a readable ONNX model ({type(exc).__name__}: {str(exc)[:200]}); "
                                         f"expected {_EXPECTED}") from None
        meta = dict(sess.get_modelmeta().custom_metadata_map)
        names = _literal(meta, "names")
        self.layout = layout_of(names, _literal(meta, "kpt_shape"), meta.get("task"), self.path)
        self.names: dict[int, str] = dict(enumerate(names)) if isinstance(names, list) else dict(names)
        self.nc = len(self.names)
        self.end2end = str(meta.get("end2end", "False")) == "True"
        inputs, outputs = sess.get_inputs(), sess.get_outputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise FormatError(self.path, f"inputs {[(i.name, i.shape) for i in inputs]}; expected one image "
                                         "batch (N, 3, H, W)")
        if len(outputs) != 1:
            raise FormatError(self.path, f"{len(outputs)} outputs {[o.name for o in outputs]} (a segmentation "
                                         f"model?); expected one pose output, from {_EXPECTED}")
        shape = outputs[0].shape
        want = 4 + self.nc + 12
        if self.end2end:
            ok = len(shape) == 3 and shape[2] == 6 + 12
            expected = f"(batch, max_det, {6 + 12}) for an end-to-end pose model"
        else:
            ok = len(shape) == 3 and shape[1] == want
            expected = f"(batch, {want}, anchors) = 4 box + {self.nc} class + 4 keypoints × 3"
        if not ok:
            raise FormatError(self.path, f"output shape {shape}; expected {expected} "
                                         "(another kpt_shape, a detection or a segmentation model?)")
        _, ch, ih, iw = inputs[0].shape
        if isinstance(ch, int) and ch != 3:
            raise FormatError(self.path, f"input has {ch} channels; expected 3 (RGB)")
        imgsz = _literal(meta, "imgsz")
        if isinstance(ih, int) and isinstance(iw, int):
            if size is not None and (size, size) != (ih, iw):
                raise FormatError(self.path, f"exported for {iw}x{ih} input (dynamic=False); size={size} needs "
                                             f"`yolo export format=onnx imgsz={size}` or dynamic=True")
            self.input_shape = (ih, iw)
        elif size is not None:
            self.input_shape = (int(size), int(size))
        elif isinstance(imgsz, (list, tuple)) and len(imgsz) == 2:
            self.input_shape = (int(imgsz[0]), int(imgsz[1]))
        else:
            self.input_shape = (int(imgsz or 640),) * 2
        self.size = max(self.input_shape)
        self.batch_fixed = isinstance(inputs[0].shape[0], int)
        self._dtype = np.float16 if "float16" in inputs[0].type else np.float32
        self.precision = "fp16" if self._dtype == np.float16 else "fp32"
        self._sess, self._input = sess, inputs[0].name

    def _onnx_predict(self, images: Sequence[NDArray[np.uint8]]) -> list[Detections]:
        # A static-batch export (the default) takes one image at a time.
        step = int(self._sess.get_inputs()[0].shape[0]) if self.batch_fixed else max(len(images), 1)
        out: list[Detections] = []
        for s in range(0, len(images), step):
            chunk = images[s:s + step]
            x = np.stack([letterbox(np.ascontiguousarray(im), self.input_shape) for im in chunk])
            x = np.ascontiguousarray(x.transpose(0, 3, 1, 2)).astype(np.float32) / np.float32(255)
            y = self._sess.run(None, {self._input: x.astype(self._dtype)})[0].astype(np.float32)
            for im, pred in zip(chunk, y):
                out.append(self._decode(pred, im.shape[:2]))
        return out

    def _decode(self, pred: NDArray[np.float32], orig: tuple[int, int]) -> Detections:
        if self.end2end:  # (max_det, 6 + 12): boxes already xyxy, no NMS
            rows = pred[pred[:, 4] > self.score_threshold][: self.max_det]
            boxes, scores, classes, kp, cls_scores = rows[:, :4], rows[:, 4], rows[:, 5], rows[:, 6:], None
        else:
            rows = non_max_suppression(pred, self.nc, self.score_threshold, self.nms_iou, self.max_det)
            boxes, scores, classes = rows[:, :4], rows[:, 4], rows[:, 5]
            cls_scores, kp = rows[:, 6:6 + self.nc], rows[:, 6 + self.nc:]
        kp = kp.reshape(-1, 4, 3)
        b, k = scale_back(boxes, kp[..., :2], self.input_shape, orig)
        kp = np.concatenate([k, kp[..., 2:]], axis=2)
        return detections_from(b, scores, classes.astype(np.int64), kp, self.layout, cls_scores)

    # .pt (Ultralytics itself) -------------------------------------------------------------

    def _open_pt(self, device: str | None, size: int | None) -> None:
        if not is_ultralytics_checkpoint(self.path):
            raise FormatError(self.path, f"not an Ultralytics checkpoint (no ultralytics model inside); expected "
                                         f"{_EXPECTED}")
        try:
            from ultralytics import YOLO
        except ImportError:
            raise FormatError(self.path, f"an Ultralytics .pt model needs the optional extra: {_EXTRA} "
                                         "(or export it to ONNX: `yolo export model=FILE.pt format=onnx`, "
                                         "which needs no ultralytics here)") from None
        try:
            model = YOLO(str(self.path))
        except Exception as exc:  # noqa: BLE001 - ultralytics raises many types for a bad file
            raise FormatError(self.path, f"Ultralytics cannot load it ({type(exc).__name__}: {exc})") from None
        head = model.model.model[-1] if hasattr(model.model, "model") else None
        kpt_shape = getattr(head, "kpt_shape", None) or getattr(model.model, "yaml", {}).get("kpt_shape")
        self.layout = layout_of(model.names, kpt_shape, model.task, self.path)
        self.names = dict(model.names)
        self.nc = len(self.names)
        args = getattr(model.model, "args", {}) or {}
        train_size = args.get("imgsz", 640) if isinstance(args, dict) else 640
        self.size = int(size or (max(train_size) if isinstance(train_size, (list, tuple)) else train_size))
        import torch

        if device == "cuda" and not torch.cuda.is_available():
            raise DfpeError(f"{self.path}: device 'cuda' asked for, but torch sees no CUDA device")
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self._yolo = model

    def _pt_predict(self, images: Sequence[NDArray[np.uint8]]) -> list[Detections]:
        bgr = [np.ascontiguousarray(im[..., ::-1]) for im in images]  # Ultralytics takes arrays as BGR
        results = self._yolo.predict(bgr, conf=self.score_threshold, iou=self.nms_iou, imgsz=self.size,
                                     max_det=self.max_det, device=self.device, verbose=False)
        out = []
        for r in results:
            k = r.keypoints.data.cpu().numpy()
            out.append(detections_from(r.boxes.xyxy.cpu().numpy(), r.boxes.conf.cpu().numpy(),
                                       r.boxes.cls.cpu().numpy().astype(np.int64), k, self.layout))
        return out

    # The predictor interface -------------------------------------------------------------

    def predict(self, images: Sequence[NDArray[np.uint8]]) -> list[Detections]:
        """Detections per RGB H×W×3 uint8 image (any sizes), in the image's own pixels."""
        for im in images:
            if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
                raise ValueError(f"images must be H×W×3 uint8 RGB; got {im.shape} {im.dtype}")
        if not images:
            return []
        return self._pt_predict(images) if hasattr(self, "_yolo") else self._onnx_predict(images)

    def predict_paths(self, paths: Iterable[Path], batch: int = 4,
                      on_error: Callable[[Path, DfpeError], None] | None = None) -> Iterator[tuple[Path, tuple[int, int], Detections]]:
        """Streams (path, (H, W), detections); see :func:`dfpe.model.stream.predict_paths`."""
        from .stream import predict_paths

        return predict_paths(self.predict, paths, batch, on_error)
