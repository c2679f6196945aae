"""Where training and evaluation data come from: a project, a YOLO dataset, or a folder of
LabelMe files (a ``dfpe synth`` folder adds its ground-truth pose).

Every source becomes a list of :class:`~dfpe.model.data.Sample` with a split ("train" or
"val"): a project and a synth folder use the formats' stable per-image split (the paper's
leakage rule: decided per source image, before any augmentation); a YOLO dataset keeps
its own train/val folders.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from dfpe.errors import FormatError

from .data import Sample, sample_from_annotation

LABEL_DIRS = ("labels", ".")


def kind_of(path: Path) -> str:
    """'project', 'yolo' or 'labelme'."""
    if path.is_file() and path.suffix in (".yaml", ".yml"):
        return "yolo"
    if path.is_file() and path.suffix == ".sqlite":
        return "project"
    if not path.is_dir():
        raise FormatError(path, "no such dataset: give a project, a YOLO dataset (data.yaml) or a folder of LabelMe JSON")
    if (path / "data.yaml").is_file():
        return "yolo"
    if any(path.glob("*.sqlite")) or (path / "project.sqlite").exists() or (path / ".dfpe" / "store.json").exists():
        return "project"
    if any((path / "labels").glob("*.json")) or any(path.glob("*.json")):
        return "labelme"
    if (path / "images").is_dir():
        return "project"  # a bare project folder: the store builds it
    raise FormatError(path, "neither a project, a YOLO dataset (data.yaml) nor a folder of LabelMe JSON files")


def _truth_for(json_path: Path, root: Path, sample: Sample) -> None:
    """Attach a synth truth file's per-fruit roll/yaw and its ignored fruits, if it has one."""
    tp = root / "truth" / json_path.name
    if not tp.is_file():
        return
    from dfpe.synth import read_truth

    t = read_truth(tp)
    lab = t.labelled
    if len(lab) != len(sample) or (len(lab) and np.abs(np.array([f.box for f in lab]) - sample.boxes).max() > 0.5):
        raise FormatError(tp, "ground truth does not match its label file (different fruits)")
    if lab:
        # Under a pinhole camera the image-based pose is relative to the viewing ray.
        ray = t.camera.model == "pinhole"
        sample.truth = {
            "roll_deg": np.array([f.roll_ray_deg if ray else f.roll_deg for f in lab]),
            "yaw_deg": np.array([f.yaw_ray_deg if ray else f.yaw_deg for f in lab]),
            "m": np.array([f.m for f in lab]),
        }
        if all(f.body_box is not None for f in lab):  # renderer v2: the box without the bracts
            sample.extra["body_boxes"] = np.array([f.body_box for f in lab], np.float64)
    ign = [f.box for f in t.fruits if f.ignored]
    sample.extra["ignore_boxes"] = np.array(ign, np.float64).reshape(-1, 4)
    # Renderer v2: fruits of stages that carry no label (background to the detector), kept
    # so that a bench can say which false boxes sit on them.
    unl = [f for f in t.fruits if f.label_index is None and not f.ignored and f.ripeness is not None]
    sample.extra["unlabelled_boxes"] = np.array([f.box for f in unl], np.float64).reshape(-1, 4)
    sample.extra["unlabelled_stages"] = [f.ripeness for f in unl]


def load_labelme_folder(root: Path, progress: bool = True) -> list[tuple[Sample, str]]:
    from tqdm import tqdm

    from dfpe.formats.labelme import read_labelme
    from dfpe.formats.yolo import split_key, split_of

    files = sorted((root / "labels").glob("*.json")) or sorted(root.glob("*.json"))
    out = []
    for jp in tqdm(files, desc=f"reading {root.name}", disable=not progress, unit="file"):
        res = read_labelme(jp, roots=[root], check_image=False)
        if not res.image_exists:
            raise FormatError(jp, f"its image {res.image_path} does not exist")
        s = sample_from_annotation(res.image_path, res.annotation)
        s.extra["size"] = (res.annotation.image.height, res.annotation.image.width)
        _truth_for(jp, root, s)
        rec = res.annotation.image.model_copy(update={"path": Path(res.image_path).name})
        out.append((s, split_of(split_key(rec), 0.1)))
    return out


def load_yolo(path: Path) -> list[tuple[Sample, str]]:
    from dfpe.formats.yolo import _inside, read_data_yaml, read_yolo_dataset

    yml, data, _ = read_data_yaml(path)
    val_dir = _inside(yml.parent.resolve(), data["val"], "val", yml) if "val" in data else None
    train_dir = _inside(yml.parent.resolve(), data["train"], "train", yml) if "train" in data else None
    if val_dir is not None and train_dir is not None and (train_dir == val_dir or train_dir.is_relative_to(val_dir)):
        val_dir = None  # data.yaml validates on its training images: no held-out split
    out = []
    for ann, img in read_yolo_dataset(path):
        s = sample_from_annotation(img, ann)
        s.extra["size"] = (ann.image.height, ann.image.width)
        in_val = val_dir is not None and Path(img).resolve().is_relative_to(val_dir)
        out.append((s, "val" if in_val else "train"))
    return out


def load_project(path: Path, which: str = "consensus") -> list[tuple[Sample, str]]:
    from dfpe.formats.yolo import split_key, split_of
    from dfpe.store import Project

    project = Project.open(path)
    out = []
    for item in project.export_items(which=which):
        ann = item.annotation()
        s = sample_from_annotation(item.abs_path, ann)
        s.extra["size"] = (item.height, item.width)
        out.append((s, split_of(split_key(ann.image), 0.1)))
    return out


def load_samples(path: str | Path, progress: bool = True) -> list[tuple[Sample, str]]:
    """(sample, split) for every labelled image of a dataset of any supported kind."""
    path = Path(path)
    kind = kind_of(path)
    if kind == "yolo":
        return load_yolo(path)
    if kind == "project":
        return load_project(path)
    return load_labelme_folder(path, progress)


def split(items: Iterable[tuple[Sample, str]]) -> tuple[list[Sample], list[Sample]]:
    train, val = [], []
    for s, which in items:
        (val if which == "val" else train).append(s)
    return train, val
