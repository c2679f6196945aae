"""Synthetic orchard renderer with ground-truth 3D pose (issue 3).

``render_sample(seed, index, ...)`` renders one image with its labels and ground truth;
``write_dataset(out, count, seed, ...)`` writes a folder of them. ``renderer="v1"`` (the
default, what every seed always rendered) or ``"v2"`` (issue 14: 3D bracts, ripeness
stages, cladodes, posts, more backdrops, camera effects; ``render_v2.py`` and friends).
"""

from __future__ import annotations

from .render import SynthSample, render_sample, sample_name
from .truth import FruitTruth, ImageTruth, read_truth

__all__ = ["SynthSample", "render_sample", "sample_name", "write_dataset", "ImageTruth", "FruitTruth", "read_truth"]


def __getattr__(name: str):  # write_dataset pulls in tqdm and the label writer: load on use
    if name == "write_dataset":
        from .dataset import write_dataset

        return write_dataset
    raise AttributeError(name)
