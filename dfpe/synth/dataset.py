"""Write a folder of renders: images/, labels/ (LabelMe 5.2.1), truth/, then manifest.json.

Every file is written atomically (temp file + rename) and the manifest comes last, so an
interrupted run leaves only whole files and no manifest: a folder with a manifest is
complete. Images are independent (one generator per (seed, index)), so they may be
rendered by several processes in any order with the same result.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..fsutil import atomic_write_bytes, atomic_write_text
from .render import SynthSample, render_sample, sample_name

SIZES = {"640x640": (640, 640), "1920x1080": (1920, 1080)}
MANIFEST = "manifest.json"


def parse_size(text: str) -> tuple[int, int] | str:
    """'WxH' → (W, H); 'mixed' stays 'mixed' (640×640 or 1920×1080, drawn per image)."""
    if text == "mixed":
        return "mixed"
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size = {text!r} is not WxH (e.g. 640x640, 1920x1080) or 'mixed'") from None
    if not (64 <= w <= 8192 and 64 <= h <= 8192):
        raise ValueError(f"size = {text!r}: each side must lie in [64, 8192]")
    return (w, h)


def size_for(size: tuple[int, int] | str, seed: int, index: int) -> tuple[int, int]:
    if size != "mixed":
        return size  # type: ignore[return-value]
    pick = np.random.default_rng([int(seed), int(index), 7]).random()
    return SIZES["640x640"] if pick < 0.5 else SIZES["1920x1080"]


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def label_image_path(levels_up: int, name: str) -> str:
    return "../" * levels_up + f"images/{name}.jpg"


def write_sample(out: Path, sample: SynthSample, quality: int = 90, label_dir: str = "labels", truth: bool = True) -> None:
    """One render's JPEG, truth and label files (label last: a label always has its image)."""
    from ..formats.labelme import write_labelme

    atomic_write_bytes(out / "images" / f"{sample.name}.jpg", encode_jpeg(sample.image, quality), fsync=False)
    if truth:
        atomic_write_text(out / "truth" / f"{sample.name}.json", sample.truth.dumps(), fsync=False)
    depth = len(Path(label_dir).parts)
    write_labelme(out / label_dir / f"{sample.name}.json", sample.annotation, label_image_path(depth, sample.name))


def tune_malloc() -> None:
    """Let glibc keep freed blocks of up to 64 MB instead of unmapping them.

    The renderer's per-fruit temporaries are a few hundred kB to a few MB; with glibc's
    default they are mmap'ed and page-faulted afresh on every numpy operation, which costs
    about a fifth of the render time. Process-wide, so it is done by the process that
    renders a data set (``write_dataset`` and its workers), not on import. No-op elsewhere.
    """
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 64 << 20)  # M_MMAP_THRESHOLD
        libc.mallopt(-1, 128 << 20)  # M_TRIM_THRESHOLD
    except (OSError, AttributeError):
        pass


@dataclass(frozen=True)
class _Job:
    out: str
    seed: int
    size: tuple[int, int] | str
    camera: str
    fov_deg: float
    quality: int
    layout: str = "orchard"
    renderer: str = "v1"
    label_stages: tuple[str, ...] = ("ripe", "yellow")
    backdrops: tuple[str, ...] | None = None


def _one(job: _Job, index: int) -> tuple[str, int, int, int]:
    sample = render_sample(job.seed, index, size_for(job.size, job.seed, index), job.camera, job.fov_deg, job.layout, job.renderer, job.label_stages, job.backdrops)
    write_sample(Path(job.out), sample, job.quality)
    ignored = sum(1 for f in sample.truth.fruits if f.ignored)
    unlabelled = sum(1 for f in sample.truth.fruits if f.unlabelled_reason)
    return sample.name, len(sample.annotation.fruits), ignored, unlabelled


def _run(job: _Job, count: int, workers: int) -> Iterator[tuple[str, int, int, int]]:
    if workers <= 1:
        for i in range(count):
            yield _one(job, i)
        return
    with ProcessPoolExecutor(max_workers=workers, initializer=tune_malloc) as pool:
        yield from pool.map(_one, [job] * count, range(count), chunksize=4)


def write_dataset(
    out: str | Path,
    count: int,
    seed: int,
    size: tuple[int, int] | str = (640, 640),
    camera: str = "ortho",
    fov_deg: float = 60.0,
    progress: bool = True,
    workers: int = 1,
    quality: int = 90,
    layout: str = "orchard",
    renderer: str = "v1",
    label_stages: str = "mature",
    backdrops: str | None = None,
) -> dict:
    """Render ``count`` images into ``out``; returns the manifest (also written last).
    ``layout``: "orchard" (default) or "closeup" (one fruit filling most of the frame).
    ``renderer``: "v1" (default) or "v2"; ``label_stages`` (v2): which ripeness stages
    are labelled ("mature": ripe and the yellow variety; "all"; or a comma list);
    ``backdrops`` (v2): a comma list of backdrop families to draw from (None: all)."""
    from tqdm import tqdm

    if count < 0:
        raise ValueError(f"count = {count} must be ≥ 0")
    if isinstance(size, str):
        size = parse_size(size)
    from .camera import Camera

    Camera.make(camera, 640, 640, fov_deg)  # a bad camera or fov fails before anything is written
    from .scene import LAYOUTS

    if layout not in LAYOUTS:
        raise ValueError(f"layout = {layout!r} is not one of {LAYOUTS}")
    from .fruit_v2 import parse_label_stages
    from .render import RENDERERS

    if renderer not in RENDERERS:
        raise ValueError(f"renderer = {renderer!r} is not one of {RENDERERS}")
    stages = parse_label_stages(label_stages)
    from .backdrop_v2 import parse_backdrops

    fams = parse_backdrops(backdrops)
    if renderer == "v1" and fams is not None:
        raise ValueError("backdrops: only renderer v2 draws from backdrop families")
    out = Path(out)
    for sub in ("images", "labels", "truth"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    stale = out / MANIFEST
    if stale.exists():
        stale.unlink()  # the folder is incomplete until this run's manifest lands
    tune_malloc()
    job = _Job(str(out), int(seed), size, camera, float(fov_deg), int(quality), layout, renderer, stages, fams)
    names: list[str] = []
    labelled = ignored = unlabelled = 0
    bar = tqdm(_run(job, count, workers), total=count, unit="img", desc="dfpe synth", disable=not progress)
    try:
        for name, n_lab, n_ign, n_unl in bar:
            names.append(name)
            labelled += n_lab
            ignored += n_ign
            unlabelled += n_unl
    except BaseException:
        # An interrupt can land inside an atomic write between the temporary file's creation
        # and the handler that removes it (or kill a pool worker mid-write): sweep them, so
        # that an interrupted folder holds only whole files.
        for sub in ("images", "labels", "truth"):
            for tmp in (out / sub).glob(".*.tmp"):
                tmp.unlink(missing_ok=True)
        raise
    manifest = {
        "generator": "dfpe.synth",
        "seed": int(seed),
        "count": int(count),
        "size": size if isinstance(size, str) else f"{size[0]}x{size[1]}",
        "camera": camera,
        "fov_deg": float(fov_deg) if camera == "pinhole" else None,
        "jpeg_quality": int(quality),
        "labelled_fruits": labelled,
        "ignored_fruits": ignored,
        "images": names,
    }
    if layout != "orchard":  # the default's manifest stays byte-identical to earlier versions'
        manifest = {**manifest, "layout": layout}
    if renderer != "v1":  # likewise: v1 manifests carry no renderer
        manifest = {**manifest, "renderer": renderer, "label_stages": list(stages), "unlabelled_fruits": unlabelled}
        if fams is not None:
            manifest["backdrops"] = list(fams)
    atomic_write_text(out / MANIFEST, json.dumps(manifest, indent=1) + "\n")
    return manifest


__all__ = ["write_dataset", "write_sample", "parse_size", "size_for", "encode_jpeg", "sample_name", "MANIFEST"]
