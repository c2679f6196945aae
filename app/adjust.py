"""Brightness, contrast and gamma for looking at dark or flat photos: applied to the texture
the browser shows, never to the image file, the cache or anything stored."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ViewAdjust:
    brightness: float = 0.0  #: added, in units of full scale (−0.5 … 0.5)
    contrast: float = 1.0  #: gain about mid-grey (0.5 … 3)
    gamma: float = 1.0  #: > 1 lifts the shadows (0.3 … 3)

    @property
    def identity(self) -> bool:
        return self.brightness == 0.0 and self.contrast == 1.0 and self.gamma == 1.0

    def lut(self) -> np.ndarray:
        """The 256-entry uint8 table the adjustment is (one lookup per pixel)."""
        x = np.arange(256, dtype=np.float64) / 255.0
        x = np.power(x, 1.0 / max(self.gamma, 1e-3))
        x = (x - 0.5) * self.contrast + 0.5 + self.brightness
        return np.clip(np.round(x * 255.0), 0, 255).astype(np.uint8)

    def apply(self, rgb: np.ndarray) -> np.ndarray:
        """A new adjusted array (``rgb`` itself is the cache's and is never changed)."""
        if self.identity:
            return rgb
        import cv2  # a table lookup in C: 8 ms on 1920×1080, against 115 ms for numpy indexing

        return cv2.LUT(np.ascontiguousarray(rgb), self.lut())
