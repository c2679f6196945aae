"""DFPE: dragon-fruit pose estimation from box, stem and navel keypoints."""

__version__ = "0.1.0"
