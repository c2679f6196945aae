"""How pose numbers and states read in the app (one wording for the overlay and the panels)."""

from __future__ import annotations

from dfpe.geometry import PoseResult

STATUS_TEXT = {
    "ok": "ok",
    "keypoint_outside_box": "a keypoint lies outside its box (beyond the tolerance): exports skip this image",
    "missing_keypoint": "stem or navel not placed yet",
    "ill_conditioned": "stem–navel line near 45°: the ellipse fit is ill-conditioned",
    "box_contradicts_axis": "the box's aspect contradicts the stem–navel direction",
    "invalid_box": "the box is degenerate",
}


def roll_text(pose: PoseResult, i: int) -> str:
    return f"roll {pose.roll_deg[i]:.1f}°"


def yaw_text(pose: PoseResult, i: int) -> str:
    """``yaw −43.4° (−46…−41°)``: signed yaw (front +, back −) and the interval a ±1 px
    labelling error allows, on the yaw's side."""
    from dfpe.yawtext import yaw_with_interval

    return "yaw " + yaw_with_interval(float(pose.yaw_deg[i]), float(pose.yaw_abs_lo_deg[i]), float(pose.yaw_abs_hi_deg[i]))


def status_name(pose: PoseResult, i: int) -> str:
    return pose.status_names[i]


def pose_line(pose: PoseResult, i: int) -> str:
    """One fruit's pose on one line; a non-ok status says why instead of numbers."""
    status = status_name(pose, i)
    if status == "ok":
        return f"{roll_text(pose, i)} · {yaw_text(pose, i)}"
    if status == "missing_keypoint":
        return STATUS_TEXT[status]
    return f"⚠ {status}: {STATUS_TEXT.get(status, status)} ({roll_text(pose, i)} · {yaw_text(pose, i)})"
