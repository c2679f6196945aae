"""Blind comparison of two annotators: per matched fruit the agreement measures and the
dispute causes, vectorised over every pair of a whole batch of images (DESIGN §7).

Angle thresholds adapt to how well the angle is determined. Yaw from foreshortening is
second-order near 0° (DESIGN §4.7): a 6° difference is noise at 5° and a real
disagreement at 60°. So a yaw difference is a dispute only when the two propagated |ψ|
intervals (``yaw_abs_lo_deg``/``yaw_abs_hi_deg``) do not even overlap *and* it exceeds
``dispute_dyaw_deg``. Roll is the stem–navel line's inclination, uncertain by about
``atan(2·√2·σ/|SN|)`` per annotator; that uncertainty widens ``dispute_droll_deg``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dfpe import geometry
from dfpe.geometry import BOX_CONTRADICTS_AXIS, ILL_CONDITIONED, OK, estimate_pose
from dfpe.schema import Fruit, ProjectSettings

from .arrays import ABSENT, KEYPOINTS, OCCLUDED, VISIBILITY_NAMES, FruitArrays
from .causes import Cause, cause_names, primary_cause, priorities
from .matching import REVIEW_SIGMAS, Matching, match_batch

F64 = NDArray[np.float64]
IntArray = NDArray[np.intp]
#: Pose statuses under which the stem–navel line (roll) is still meaningful.
_ROLL_STATUSES = (OK, ILL_CONDITIONED, BOX_CONTRADICTS_AXIS)


@dataclass(frozen=True)
class Thresholds:
    """Dispute thresholds, from the project settings."""

    match_iou: float = 0.3  #: below this two boxes are not the same fruit
    box_iou: float = 0.7  #: a matched pair below this is a box dispute
    kp_fraction: float = 0.05  #: keypoint distance / mean box diagonal
    droll_deg: float = 10.0
    dyaw_deg: float = 5.0
    m: float = 1.4
    pixel_sigma: float = 1.0

    @classmethod
    def from_settings(cls, s: ProjectSettings) -> "Thresholds":
        return cls(
            match_iou=float(getattr(s, "dispute_match_iou", cls.match_iou)),
            box_iou=s.dispute_iou,
            kp_fraction=s.dispute_kp_fraction,
            droll_deg=s.dispute_droll_deg,
            dyaw_deg=s.dispute_dyaw_deg,
            m=s.m,
            pixel_sigma=s.pixel_sigma,
        )


@dataclass(frozen=True)
class PairMetrics:
    """Per matched pair (length P); NaN where a measure is undefined for that pair."""

    image: IntArray
    a: IntArray  #: global index into A's fruits
    b: IntArray
    iou: F64
    oks: F64
    kp_dist_px: F64  #: P×2 (stem, navel); NaN unless both labelled the keypoint
    kp_dist_frac: F64  #: P×2, distance / mean box diagonal
    kp_limit_px: F64  #: P, the distance above which a keypoint is disputed
    orientation_agree: NDArray[np.bool_]
    vis_a: NDArray[np.int8]  #: P×2
    vis_b: NDArray[np.int8]
    roll_a: F64
    roll_b: F64
    droll: F64  #: |Δθ| folded into [0, 90]; NaN unless both rolls are meaningful
    droll_limit: F64
    yaw_a: F64
    yaw_b: F64
    dyaw: F64  #: ψB − ψA signed; NaN unless both poses are ok
    yaw_gap: F64  #: separation of the |ψ| intervals (0 when they overlap)
    causes: NDArray[np.int64]  #: Cause bit mask per pair

    def __len__(self) -> int:
        return int(self.image.shape[0])

    @property
    def disputed(self) -> NDArray[np.bool_]:
        return self.causes != 0

    @property
    def occluded(self) -> NDArray[np.bool_]:
        """The pair involves a keypoint that either side marked occluded."""
        return ((self.vis_a == OCCLUDED) | (self.vis_b == OCCLUDED)).any(axis=1)

    def row(self, p: int) -> dict[str, Any]:
        """One pair as plain values (dispute details, tables, the app)."""

        def f(x: float) -> float | None:
            return None if not np.isfinite(x) else round(float(x), 4)

        return {
            "iou": f(self.iou[p]),
            "oks": f(self.oks[p]),
            "keypoints": {
                name: {
                    "a": VISIBILITY_NAMES[self.vis_a[p, k]],
                    "b": VISIBILITY_NAMES[self.vis_b[p, k]],
                    "distance_px": f(self.kp_dist_px[p, k]),
                    "distance_fraction": f(self.kp_dist_frac[p, k]),
                }
                for k, name in enumerate(KEYPOINTS)
            },
            "keypoint_limit_px": f(self.kp_limit_px[p]),
            "orientation_agree": bool(self.orientation_agree[p]),
            "roll_a_deg": f(self.roll_a[p]),
            "roll_b_deg": f(self.roll_b[p]),
            "droll_deg": f(self.droll[p]),
            "droll_limit_deg": f(self.droll_limit[p]),
            "yaw_a_deg": f(self.yaw_a[p]),
            "yaw_b_deg": f(self.yaw_b[p]),
            "dyaw_deg": f(self.dyaw[p]),
            "yaw_interval_gap_deg": f(self.yaw_gap[p]),
            "causes": cause_names(int(self.causes[p])),
        }


@dataclass(frozen=True)
class DisputeSpec:
    """One dispute to open: a disputed pair, or a fruit only one side drew."""

    image: int  #: index of the image in the batch
    cause: str  #: the most urgent cause
    causes: list[str]
    priority: int
    a_index: int | None  #: the fruit's index within A's annotation of the image
    b_index: int | None
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Comparison:
    """A batch of images compared between annotators A and B."""

    pairs: PairMetrics
    matching: Matching
    a_offsets: IntArray
    b_offsets: IntArray
    a_fruits: FruitArrays
    b_fruits: FruitArrays
    thresholds: Thresholds

    @property
    def n_images(self) -> int:
        return len(self.a_offsets) - 1

    @property
    def n_disputes(self) -> int:
        return int(self.pairs.disputed.sum() + self.matching.a_only.size + self.matching.b_only.size)

    def disputes(self) -> list[DisputeSpec]:
        """Every dispute of the batch, most urgent first within each image."""
        pm, mt = self.pairs, self.matching
        out: list[DisputeSpec] = []
        prio = priorities(pm.causes, pm.occluded)
        for p in np.flatnonzero(pm.disputed):
            img = int(pm.image[p])
            mask = int(pm.causes[p])
            out.append(
                DisputeSpec(
                    image=img,
                    cause=primary_cause(mask),
                    causes=cause_names(mask),
                    priority=int(prio[p]),
                    a_index=int(pm.a[p] - self.a_offsets[img]),
                    b_index=int(pm.b[p] - self.b_offsets[img]),
                    detail=pm.row(int(p)),
                )
            )
        for side, idx, imgs, fr, off in (
            ("a", mt.a_only, mt.a_only_image, self.a_fruits, self.a_offsets),
            ("b", mt.b_only, mt.b_only_image, self.b_fruits, self.b_offsets),
        ):
            occ = (fr.vis[idx] == OCCLUDED).any(axis=1) if idx.size else np.empty(0, bool)
            prio_only = priorities(np.full(idx.size, int(Cause.missed_fruit)), occ)
            for j, (g, img) in enumerate(zip(idx, imgs)):
                local = int(g - off[img])
                out.append(
                    DisputeSpec(
                        image=int(img),
                        cause=Cause.missed_fruit.name,
                        causes=[Cause.missed_fruit.name],
                        priority=int(prio_only[j]),
                        a_index=local if side == "a" else None,
                        b_index=local if side == "b" else None,
                        detail={"only_in": side, "causes": [Cause.missed_fruit.name]},
                    )
                )
        out.sort(key=lambda d: (d.image, -d.priority))
        return out


def _fold90(deg: F64) -> F64:
    out = np.mod(deg + 90.0, 180.0) - 90.0
    return np.where(out <= -90.0, out + 180.0, out)


def pair_metrics(
    a: FruitArrays, b: FruitArrays, matching: Matching, th: Thresholds
) -> PairMetrics:
    """Every agreement measure and dispute cause for the matched pairs, vectorised."""
    fa, fb = a.take(matching.a), b.take(matching.b)
    pose_a = estimate_pose(fa.boxes, fa.kps[:, 0], fa.kps[:, 1], fa.front, th.m, pixel_sigma=th.pixel_sigma)
    pose_b = estimate_pose(fb.boxes, fb.kps[:, 0], fb.kps[:, 1], fb.front, th.m, pixel_sigma=th.pixel_sigma)
    with np.errstate(invalid="ignore"):
        both = (fa.vis > ABSENT) & (fb.vis > ABSENT)
        dist = np.where(both, np.hypot(*(fa.kps - fb.kps).transpose(2, 0, 1)), np.nan)
        diag = (fa.diagonal + fb.diagonal) / 2
        frac = dist / diag[:, None]
        limit = th.kp_fraction * diag
        far = both & (dist > limit[:, None])
        occluded_kp = (fa.vis == OCCLUDED) | (fb.vis == OCCLUDED)
        orient = fa.front == fb.front

        roll_ok = np.isin(pose_a.status, _ROLL_STATUSES) & np.isin(pose_b.status, _ROLL_STATUSES)
        droll = np.where(roll_ok, np.abs(_fold90(pose_b.roll_deg - pose_a.roll_deg)), np.nan)
        k = float(getattr(geometry, "YAW_INTERVAL_K", 2.0))

        def roll_halfwidth(f: FruitArrays) -> F64:
            sn = np.hypot(*(f.kps[:, 1] - f.kps[:, 0]).T)
            return np.degrees(np.arctan2(k * np.sqrt(2.0) * th.pixel_sigma, np.nan_to_num(sn, nan=0.0)))

        droll_limit = th.droll_deg + roll_halfwidth(fa) + roll_halfwidth(fb)

        yaw_ok = pose_a.ok & pose_b.ok
        dyaw = np.where(yaw_ok, pose_b.yaw_deg - pose_a.yaw_deg, np.nan)
        gap = np.maximum.reduce(
            [np.zeros(len(fa)), pose_b.yaw_abs_lo_deg - pose_a.yaw_abs_hi_deg, pose_a.yaw_abs_lo_deg - pose_b.yaw_abs_hi_deg]
        )
        gap = np.where(yaw_ok, gap, np.nan)

    causes = np.zeros(len(fa), np.int64)
    causes |= np.where(matching.iou < th.box_iou, int(Cause.box), 0)
    causes |= np.where(~orient, int(Cause.orientation), 0)
    causes |= np.where((fa.vis != fb.vis).any(axis=1), int(Cause.visibility), 0)
    causes |= np.where((far & occluded_kp).any(axis=1), int(Cause.occluded_keypoint_position), 0)
    causes |= np.where((far & ~occluded_kp).any(axis=1), int(Cause.keypoint_position), 0)
    causes |= np.where(roll_ok & (droll > droll_limit), int(Cause.roll), 0)
    causes |= np.where(yaw_ok & orient & (gap > 0) & (np.abs(dyaw) > th.dyaw_deg), int(Cause.yaw), 0)
    return PairMetrics(
        image=matching.image,
        a=matching.a,
        b=matching.b,
        iou=matching.iou,
        oks=matching.oks,
        kp_dist_px=dist,
        kp_dist_frac=frac,
        kp_limit_px=limit,
        orientation_agree=orient,
        vis_a=fa.vis,
        vis_b=fb.vis,
        roll_a=np.where(roll_ok, pose_a.roll_deg, np.nan),
        roll_b=np.where(roll_ok, pose_b.roll_deg, np.nan),
        droll=droll,
        droll_limit=droll_limit,
        yaw_a=np.where(yaw_ok, pose_a.yaw_deg, np.nan),
        yaw_b=np.where(yaw_ok, pose_b.yaw_deg, np.nan),
        dyaw=dyaw,
        yaw_gap=gap,
        causes=causes,
    )


def compare_batch(
    a: FruitArrays, a_offsets: IntArray, b: FruitArrays, b_offsets: IntArray, th: Thresholds
) -> Comparison:
    """Compare A and B over many images at once (image i: fruits ``offsets[i]:offsets[i+1]``)."""
    a_offsets = np.asarray(a_offsets, np.intp)
    b_offsets = np.asarray(b_offsets, np.intp)
    matching = match_batch(a, a_offsets, b, b_offsets, th.match_iou)
    return Comparison(pair_metrics(a, b, matching, th), matching, a_offsets, b_offsets, a, b, th)


def compare_fruits(fruits_a: Sequence[Fruit], fruits_b: Sequence[Fruit], th: Thresholds | None = None) -> Comparison:
    """Compare two annotations of one image."""
    th = th or Thresholds()
    a, b = FruitArrays.from_fruits(fruits_a), FruitArrays.from_fruits(fruits_b)
    return compare_batch(a, np.array([0, len(a)]), b, np.array([0, len(b)]), th)


def offsets_of(counts: Sequence[int] | NDArray[np.intp]) -> IntArray:
    return np.concatenate([[0], np.cumsum(np.asarray(counts, np.intp))]).astype(np.intp)


__all__ = [
    "Comparison",
    "DisputeSpec",
    "PairMetrics",
    "REVIEW_SIGMAS",
    "Thresholds",
    "compare_batch",
    "compare_fruits",
    "offsets_of",
    "pair_metrics",
]
