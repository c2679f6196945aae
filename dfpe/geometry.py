"""Pose from box + stem + navel (paper Algorithm 2, reconstructed in DESIGN §4).

Everything here is vectorised over N fruits: arrays in, arrays out, no loop per fruit.
Every output is finite for every input; whether a number means anything is said by
``status`` (``STATUS_NAMES``), so callers must check it before trusting a value.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .keypoints import FRACTION as KEYPOINT_FRACTION
from .keypoints import MIN_PX as KEYPOINT_MIN_PX
from .schema import CameraIntrinsics, Fruit, Orientation

F64 = NDArray[np.float64]

STATUS_NAMES: tuple[str, ...] = (
    "ok",
    "keypoint_outside_box",
    "missing_keypoint",
    "ill_conditioned",
    "box_contradicts_axis",
    "invalid_box",
)
OK, KEYPOINT_OUTSIDE_BOX, MISSING_KEYPOINT, ILL_CONDITIONED, BOX_CONTRADICTS_AXIS, INVALID_BOX = range(6)

#: Half-width of the band around θ = ±45° (mod 90°) where the parallel-constraint fit is
#: ill-conditioned (cos 2θ → 0 leaves only a² + b² = W² + H²).
ILL_CONDITIONED_BAND_DEG = 3.0
#: a may fall this far (relative) below b before the box is said to contradict the axis:
#: near-circular silhouettes (yaw → 90°) sit on that edge through rounding alone.
AXIS_RATIO_TOLERANCE = 0.02
#: The yaw interval spans n ± K standard deviations (K = 2: about 95 %).
YAW_INTERVAL_K = 2.0


@dataclass(frozen=True)
class PoseResult:
    """Per-fruit pose; every array has length N (``axis`` is N×3)."""

    roll_deg: F64  #: θ, the SN line's inclination, counter-clockwise as seen, in (-90, 90]
    direction_deg: F64  #: φ, the full stem→navel direction as seen, in (-180, 180]
    center: F64  #: N×2 ellipse centre (u, v) = box centre
    a: F64  #: semi-major axis of the fitted ellipse, pixels
    b: F64  #: semi-minor axis, pixels
    ellipse_angle_img_deg: F64  #: major-axis angle in image coordinates (v down), = -θ
    n: F64  #: |SN| / 2a in [0, 1]
    yaw_deg: F64  #: signed ψ: positive front (navel toward camera), negative back
    yaw_abs_lo_deg: F64  #: |ψ| interval from the pixel uncertainty
    yaw_abs_hi_deg: F64
    yaw_silhouette_deg: F64  #: keypoint-free ψ from a/b and m, signed like yaw_deg
    m_estimate: F64  #: this fruit's own estimate of the 3D axis ratio
    m_estimate_valid: NDArray[np.bool_]
    axis: F64  #: N×3 unit stem→navel direction, camera frame (x right, y down, z forward)
    status: NDArray[np.int8]

    def __len__(self) -> int:
        return int(self.status.shape[0])

    @property
    def ok(self) -> NDArray[np.bool_]:
        return self.status == OK

    @property
    def status_names(self) -> list[str]:
        return [STATUS_NAMES[s] for s in self.status]

    def row(self, i: int) -> dict[str, object]:
        """One fruit as plain Python values (for tables, JSON and the app)."""
        return {
            "status": STATUS_NAMES[int(self.status[i])],
            "roll_deg": float(self.roll_deg[i]),
            "direction_deg": float(self.direction_deg[i]),
            "yaw_deg": float(self.yaw_deg[i]),
            "yaw_abs_interval_deg": [float(self.yaw_abs_lo_deg[i]), float(self.yaw_abs_hi_deg[i])],
            "yaw_silhouette_deg": float(self.yaw_silhouette_deg[i]),
            "n": float(self.n[i]),
            "a": float(self.a[i]),
            "b": float(self.b[i]),
            "a_over_b": float(self.a[i] / self.b[i]) if self.b[i] > 0 else 0.0,
            "m_estimate": float(self.m_estimate[i]) if self.m_estimate_valid[i] else None,
            "center": [float(self.center[i, 0]), float(self.center[i, 1])],
            "ellipse_angle_img_deg": float(self.ellipse_angle_img_deg[i]),
            "axis": [float(x) for x in self.axis[i]],
        }


def fruits_to_arrays(fruits: Sequence[Fruit]) -> tuple[F64, F64, F64, NDArray[np.bool_]]:
    """Boxes N×4, stems N×2, navels N×2 (NaN where absent), front N (bool)."""
    n = len(fruits)
    boxes = np.empty((n, 4))
    kps = np.full((n, 2, 2), np.nan)
    front = np.empty(n, dtype=bool)
    for i, f in enumerate(fruits):  # unpacking pydantic objects; the maths below is vectorised
        boxes[i] = (f.box.x1, f.box.y1, f.box.x2, f.box.y2)
        if f.stem is not None:
            kps[i, 0] = (f.stem.x, f.stem.y)
        if f.navel is not None:
            kps[i, 1] = (f.navel.x, f.navel.y)
        front[i] = f.orientation is Orientation.front
    return boxes, kps[:, 0], kps[:, 1], front


def _abs_yaw_rad(n: F64, m: F64) -> F64:
    """|ψ| = arctan(m·√(1 − n²) / n), 90° at n = 0."""
    n = np.clip(n, 0.0, 1.0)
    return np.arctan2(m * np.sqrt(1.0 - n * n), n)


def _rotate_to_rays(d: F64, rays: F64) -> F64:
    """Rotate each d (N×3) by the minimal rotation taking +z onto its unit ray (N×3)."""
    v = np.stack([-rays[:, 1], rays[:, 0], np.zeros(len(rays))], axis=1)  # z × r
    c = rays[:, 2:3]
    vxd = np.cross(v, d)
    return d + vxd + np.cross(v, vxd) / (1.0 + c)


#: Fruits per internal block: the ~60 temporaries of a block stay in cache, which is 2–3×
#: faster than one pass over a million fruits.
BLOCK = 32768


def estimate_pose(
    boxes: ArrayLike,
    stems: ArrayLike,
    navels: ArrayLike,
    front: ArrayLike,
    m: ArrayLike = 1.4,
    *,
    intrinsics: CameraIntrinsics | None = None,
    pixel_sigma: ArrayLike = 1.0,
    tolerance: float | None = None,
) -> PoseResult:
    """Roll, yaw, fitted ellipse and 3D axis for N fruits.

    ``boxes`` N×4 (x1, y1, x2, y2); ``stems``/``navels`` N×2 with NaN where absent;
    ``front`` N booleans; ``m`` the 3D major/minor ratio (scalar or N); ``pixel_sigma``
    the per-coordinate label uncertainty in pixels, propagated into the yaw interval.
    ``tolerance``: how far (px) a keypoint may lie outside its box; default the keypoint
    rule's (``dfpe.keypoints``: 2 % of the box diagonal, at least 2 px). A point within it
    is taken on the box edge, as the YOLO export writes it.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    count = boxes.shape[0]
    stems = np.asarray(stems, dtype=np.float64).reshape(count, 2)
    navels = np.asarray(navels, dtype=np.float64).reshape(count, 2)
    front = np.asarray(front, dtype=bool).reshape(count)
    m = np.broadcast_to(np.asarray(m, dtype=np.float64), (count,))
    sigma = np.broadcast_to(np.asarray(pixel_sigma, dtype=np.float64), (count,))
    if count <= BLOCK:
        return _estimate_block(boxes, stems, navels, front, m, intrinsics, sigma, tolerance)
    parts = [
        _estimate_block(boxes[i : i + BLOCK], stems[i : i + BLOCK], navels[i : i + BLOCK], front[i : i + BLOCK],
                        m[i : i + BLOCK], intrinsics, sigma[i : i + BLOCK], tolerance)
        for i in range(0, count, BLOCK)
    ]
    return PoseResult(**{f: np.concatenate([getattr(p, f) for p in parts]) for f in PoseResult.__dataclass_fields__})


def _estimate_block(
    boxes: F64,
    stems: F64,
    navels: F64,
    front: NDArray[np.bool_],
    m: F64,
    intrinsics: CameraIntrinsics | None,
    sigma: F64,
    tolerance: float | None,
) -> PoseResult:
    count = boxes.shape[0]
    m = np.where(np.isfinite(m) & (m > 1.0 + 1e-6), m, 1.0 + 1e-6)
    sigma = np.where(np.isfinite(sigma) & (sigma >= 0), sigma, 0.0)

    with np.errstate(all="ignore"):
        x1, y1, x2, y2 = boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3]
        centre = np.empty((count, 2))
        centre[:, 0] = (x1 + x2) / 2
        centre[:, 1] = (y1 + y2) / 2
        half_w = (x2 - x1) / 2
        half_h = (y2 - y1) / 2
        # (an overflowing diagonal makes the box invalid: no real box is 1e154 px wide)
        scale = np.sqrt(half_w * half_w + half_h * half_h)
        box_ok = (
            np.isfinite(centre[:, 0])
            & np.isfinite(centre[:, 1])
            & (half_w > 0)
            & (half_h > 0)
            & np.isfinite(scale)
            & (scale > 0)
        )
        scale = np.where(box_ok, scale, 1.0)
        # Work in box-normalised units: centred on the box, its half-diagonal = 1. This keeps
        # squares finite for any finite input and makes every tolerance scale-free.
        w = np.where(box_ok, half_w / scale, 0.6)
        h = np.where(box_ok, half_h / scale, 0.8)
        c0 = np.where(box_ok[:, None], centre, 0.0)
        s_rel = (stems - c0) / scale[:, None]
        n_rel = (navels - c0) / scale[:, None]
        kp_present = (
            np.isfinite(s_rel[:, 0]) & np.isfinite(s_rel[:, 1]) & np.isfinite(n_rel[:, 0]) & np.isfinite(n_rel[:, 1])
        )
        s_rel = np.where(kp_present[:, None], s_rel, 0.0)
        n_rel = np.where(kp_present[:, None], n_rel, 0.0)
        # The keypoint rule (dfpe.keypoints) in box-normalised units: the diagonal is 2.
        tol = (np.maximum(KEYPOINT_MIN_PX / scale, 2.0 * KEYPOINT_FRACTION) if tolerance is None
               else tolerance / scale)
        inside = (
            (np.abs(s_rel[:, 0]) <= w + tol)
            & (np.abs(s_rel[:, 1]) <= h + tol)
            & (np.abs(n_rel[:, 0]) <= w + tol)
            & (np.abs(n_rel[:, 1]) <= h + tol)
        )
        # A kept point goes onto the box edge (as exported); one outside may be far away:
        # clamped too, so the maths stays finite (the status says the number means nothing).
        wh = np.stack([w, h], axis=1)
        s_rel = np.clip(s_rel, -wh, wh)
        n_rel = np.clip(n_rel, -wh, wh)

        du = n_rel[:, 0] - s_rel[:, 0]
        dv = n_rel[:, 1] - s_rel[:, 1]
        length = np.sqrt(du * du + dv * dv)  # |du|, |dv| ≤ 8 after the clamp
        direction = np.degrees(np.arctan2(-dv, du))  # [-180, 180]
        direction = np.where(direction <= -180.0, direction + 360.0, direction)
        roll = direction - 180.0 * (direction > 90.0) + 180.0 * (direction <= -90.0)
        # cos²θ, sin²θ and the image direction φ' straight from SN: no trigonometry (these
        # transcendental calls were most of the run time). A zero-length SN reads as θ = 0.
        has_len = length > 0
        inv_len = 1.0 / np.where(has_len, length, 1.0)
        cos_phi = np.where(has_len, du * inv_len, 1.0)  # φ' in (u, v), v down
        sin_phi = dv * inv_len
        cc, ss = cos_phi * cos_phi, sin_phi * sin_phi
        cos2 = cc - ss
        w2, h2 = w * w, h * h
        ill = np.abs(cos2) < np.sin(np.radians(2 * ILL_CONDITIONED_BAND_DEG))
        safe = np.where(ill, 1.0, cos2)
        a2 = (w2 * cc - h2 * ss) / safe
        b2 = (h2 * cc - w2 * ss) / safe
        near_circle = (a2 < b2) & (a2 >= (1 - AXIS_RATIO_TOLERANCE) ** 2 * b2) & (a2 > 0)
        mean2 = (a2 + b2) / 2
        a2 = np.where(near_circle, mean2, a2)
        b2 = np.where(near_circle, mean2, b2)
        contradicts = ~ill & ((b2 <= 0) | (a2 < b2))
        # Fallback where the fit says nothing: a² + b² = W² + H² always holds, and the spheroid
        # model with ratio m gives a² − b² = (|SN|/2)²(1 − 1/m²).
        total = w2 + h2
        diff = np.clip((length / 2) ** 2 * (1 - 1 / (m * m)), 0.0, total * (1 - 1e-9))
        fallback = ill | contradicts | ~kp_present | ~box_ok
        a2 = np.where(fallback, (total + diff) / 2, a2)
        b2 = np.where(fallback, (total - diff) / 2, b2)
        a = np.sqrt(np.maximum(a2, 1e-18))
        b = np.sqrt(np.maximum(b2, 1e-18))

        n = np.clip(length / (2 * a), 0.0, 1.0)
        sign = front * 2.0 - 1.0
        # cos ψ and sin ψ algebraically from n (tan|ψ| = m·√(1 − n²)/n).
        root = m * np.sqrt(1.0 - n * n)
        hyp = np.sqrt(n * n + root * root)
        cos_psi = n / hyp
        sin_psi = sign * root / hyp
        psi = sign * np.arctan2(root, n)

        # Pixel uncertainty → n interval → |ψ| interval (|ψ| falls as n rises). σ is the
        # per-coordinate standard deviation of a label: |SN| gets √2·σ, a box half-size σ/√2,
        # and a inherits the half-sizes through the fit (amplified by 1/cos 2θ near 45°).
        len_px = np.maximum(length * scale, 1e-9)
        a_px = np.maximum(a * scale, 1e-9)
        cos2_c = np.maximum(np.abs(cos2), np.sin(np.radians(2 * ILL_CONDITIONED_BAND_DEG)))
        sd_half = sigma / np.sqrt(2.0)
        sd_a = (
            np.sqrt((w * cc) ** 2 + (h * ss) ** 2) * scale * sd_half / (cos2_c * a_px)
        )
        dn = YAW_INTERVAL_K * n * np.sqrt((np.sqrt(2.0) * sigma / len_px) ** 2 + (sd_a / a_px) ** 2)
        yaw_lo = np.degrees(_abs_yaw_rad(n + dn, m))
        yaw_hi = np.degrees(_abs_yaw_rad(n - dn, m))

        ratio = a / b
        ratio2 = ratio * ratio
        cos2_sil = np.clip((ratio2 - 1) / (m * m - 1), 0.0, 1.0)
        yaw_sil = sign * np.degrees(np.arccos(np.sqrt(cos2_sil)))

        denom = 1 - ratio2 * (1 - n * n)
        m_est_raw = n * ratio / np.sqrt(np.maximum(denom, 1e-18))
        m_est = np.where(np.isfinite(m_est_raw), m_est_raw, 0.0)

        axis = np.empty((count, 3))
        axis[:, 0] = cos_psi * cos_phi
        axis[:, 1] = cos_psi * sin_phi
        axis[:, 2] = -sin_psi
        if intrinsics is not None:
            rays = np.stack(
                [
                    (c0[:, 0] - intrinsics.cx) / intrinsics.fx,
                    (c0[:, 1] - intrinsics.cy) / intrinsics.fy,
                    np.ones(count),
                ],
                axis=1,
            )
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            rays = np.where(np.isfinite(rays).all(axis=1, keepdims=True), rays, [0.0, 0.0, 1.0])
            axis = _rotate_to_rays(axis, rays)

    status = np.full(count, OK, dtype=np.int8)
    status[contradicts] = BOX_CONTRADICTS_AXIS
    status[ill] = ILL_CONDITIONED
    status[~inside] = KEYPOINT_OUTSIDE_BOX
    status[~kp_present] = MISSING_KEYPOINT
    status[~box_ok] = INVALID_BOX

    a_out, b_out = a * scale, b * scale
    m_valid = (status == OK) & (denom > 1e-6) & (n > 0.05) & (m_est > 1.0) & np.isfinite(m_est_raw)
    fields = {
        "roll_deg": roll,
        "direction_deg": direction,
        "center": centre,
        "a": a_out,
        "b": b_out,
        "ellipse_angle_img_deg": -roll,
        "n": n,
        "yaw_deg": np.degrees(psi),
        "yaw_abs_lo_deg": yaw_lo,
        "yaw_abs_hi_deg": yaw_hi,
        "yaw_silhouette_deg": yaw_sil,
        "m_estimate": m_est,
        "axis": axis,
    }
    # The maths above keeps finite inputs finite; this is the guarantee, made cheap: one sum
    # per array proves it in the common case, a per-row scan runs only when it fails.
    with np.errstate(all="ignore"):
        suspect = [k for k, v in fields.items() if not np.isfinite(v.sum())]
    if suspect:
        bad = np.zeros(count, dtype=bool)
        for k in suspect:
            v = fields[k]
            row_bad = ~np.isfinite(v) if v.ndim == 1 else ~np.isfinite(v).all(axis=1)
            bad |= row_bad
            fields[k] = np.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0)
        status[bad & (status == OK)] = INVALID_BOX
        m_valid &= ~bad
    return PoseResult(**fields, m_estimate_valid=m_valid, status=status)


def pose_of_fruits(
    fruits: Sequence[Fruit],
    m: float = 1.4,
    *,
    intrinsics: CameraIntrinsics | None = None,
    pixel_sigma: float = 1.0,
) -> PoseResult:
    """``estimate_pose`` on schema objects."""
    boxes, stems, navels, front = fruits_to_arrays(fruits)
    return estimate_pose(boxes, stems, navels, front, m, intrinsics=intrinsics, pixel_sigma=pixel_sigma)


@dataclass(frozen=True)
class Calibration:
    m: float
    fruits_used: int
    fruits_total: int
    spread: float  #: median absolute deviation of the per-fruit estimates used


def calibrate_m(result: PoseResult, default: float = 1.4, min_yaw_deg: float = 20.0) -> Calibration:
    """A robust project-wide m: the median of per-fruit estimates after a 3·MAD cut.

    Fruits seen nearly side-on (|ψ| < ``min_yaw_deg``) carry little information about m
    (n ≈ 1 makes m ≈ a/b whatever the ratio); they are left out.
    """
    use = result.m_estimate_valid & (np.abs(result.yaw_deg) >= min_yaw_deg) & (result.m_estimate < 5.0)
    est = result.m_estimate[use]
    if est.size == 0:
        return Calibration(m=default, fruits_used=0, fruits_total=len(result), spread=0.0)
    med = float(np.median(est))
    mad = float(np.median(np.abs(est - med)))
    keep = np.abs(est - med) <= 3 * 1.4826 * mad if mad > 0 else np.ones(est.size, dtype=bool)
    kept = est[keep]
    return Calibration(
        m=float(np.median(kept)),
        fruits_used=int(kept.size),
        fruits_total=len(result),
        spread=float(np.median(np.abs(kept - np.median(kept)))),
    )


def ellipse_polylines(result: PoseResult, points: int = 64) -> F64:
    """N×points×2 outline of each fitted ellipse in image pixels, for drawing."""
    t = np.linspace(0, 2 * np.pi, points, endpoint=False)
    ang = np.radians(result.ellipse_angle_img_deg)[:, None]
    ca, sa = np.cos(ang), np.sin(ang)
    x = result.a[:, None] * np.cos(t)[None]
    y = result.b[:, None] * np.sin(t)[None]
    u = result.center[:, 0:1] + x * ca - y * sa
    v = result.center[:, 1:2] + x * sa + y * ca
    return np.stack([u, v], axis=2)
