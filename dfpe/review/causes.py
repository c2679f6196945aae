"""Why two versions of a fruit disagree, and how urgently a person must look (DESIGN §7).

Causes are bit flags so one fruit can carry several. The queue puts every dispute that
touches an occluded keypoint first (the paper's disputes were mostly occluded keypoints:
a hidden navel's position is a guess, and two guesses differ), then by the worst cause.
"""

from __future__ import annotations

from enum import IntFlag
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray


class Cause(IntFlag):
    box = 1 << 0
    roll = 1 << 1
    yaw = 1 << 2
    keypoint_position = 1 << 3
    visibility = 1 << 4
    missed_fruit = 1 << 5
    orientation = 1 << 6
    occluded_keypoint_position = 1 << 7
    #: A reviewer disputed a fruit whose proposal differs below every threshold.
    other = 1 << 8


#: From least to most urgent; a dispute's base priority is the rank of its worst cause.
CAUSE_ORDER: tuple[Cause, ...] = (
    Cause.other,
    Cause.box,
    Cause.roll,
    Cause.yaw,
    Cause.keypoint_position,
    Cause.visibility,
    Cause.missed_fruit,
    Cause.orientation,
    Cause.occluded_keypoint_position,
)
CAUSE_NAMES: tuple[str, ...] = tuple(c.name for c in reversed(CAUSE_ORDER))  # most urgent first
#: Added to the priority of every dispute that involves an occluded keypoint.
OCCLUDED_TIER = 100


def cause_names(mask: int) -> list[str]:
    """The causes in ``mask``, most urgent first."""
    return list(_names(int(mask)))


@lru_cache(maxsize=1024)
def _names(mask: int) -> tuple[str, ...]:
    return tuple(c.name for c in reversed(CAUSE_ORDER) if mask & int(c))


def primary_cause(mask: int) -> str:
    names = cause_names(mask)
    return names[0] if names else Cause.other.name


def priorities(masks: NDArray[np.int64], occluded: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Store priority (higher first) of each dispute: occluded tier, then the worst cause."""
    masks = np.asarray(masks, dtype=np.int64)
    base = np.zeros(masks.shape, np.int64)
    for rank, cause in enumerate(CAUSE_ORDER, start=1):
        base = np.where(masks & int(cause), rank, base)
    return base + OCCLUDED_TIER * np.asarray(occluded, bool)
