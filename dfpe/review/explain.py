"""A dispute's differences in words, for the dispute queue (app) and ``dfpe disputes``."""

from __future__ import annotations

from typing import Any


def _pct(x: float | None) -> str:
    return "?" if x is None else f"{100 * x:.1f} %"


def difference_lines(detail: dict[str, Any]) -> list[str]:
    """What differs between version A and version B, one line per difference, worst first."""
    a = detail.get("a_annotator", "A")
    b = detail.get("b_annotator", "B")
    only = detail.get("only_in")
    if only == "a":
        return [f"only {a} has this fruit ({b} {'proposes removing it' if detail.get('mode') == 'cross' else 'did not draw it'})"]
    if only == "b":
        return [f"only {b} has this fruit ({a} did not draw it)"]
    causes = set(detail.get("causes", []))
    lines: list[str] = []
    kps = detail.get("keypoints") or {}
    limit = detail.get("keypoint_limit_px")
    for name, k in kps.items():
        occluded = "occluded" in (k.get("a"), k.get("b"))
        if k.get("a") != k.get("b"):
            lines.append(f"{name}: {k.get('a')} for {a}, {k.get('b')} for {b}")
        d = k.get("distance_px")
        if d is not None and limit is not None and d > limit:
            tag = " — occluded" if occluded else ""
            lines.append(f"{name}: {d:.1f} px apart ({_pct(k.get('distance_fraction'))} of the box diagonal; "
                         f"limit {limit:.1f} px){tag}")
    if "orientation" in causes:
        lines.append("orientation: front vs back (the navel's side towards the camera differs)")
    if "roll" in causes and detail.get("droll_deg") is not None:
        lines.append(f"roll: {detail['roll_a_deg']:.1f}° vs {detail['roll_b_deg']:.1f}° "
                     f"(Δ {detail['droll_deg']:.1f}°, limit {detail['droll_limit_deg']:.1f}°)")
    if "yaw" in causes and detail.get("dyaw_deg") is not None:
        lines.append(f"yaw: {detail['yaw_a_deg']:.1f}° vs {detail['yaw_b_deg']:.1f}° "
                     f"(Δ {detail['dyaw_deg']:+.1f}°; their uncertainty intervals are "
                     f"{detail.get('yaw_interval_gap_deg', 0):.1f}° apart)")
    if "box" in causes and detail.get("iou") is not None:
        lines.append(f"box: IoU {detail['iou']:.2f} (below the dispute threshold)")
    if not lines:
        lines.append("no measured difference above the thresholds" + (f": {detail['comment']}" if detail.get("comment") else ""))
    if detail.get("comment"):
        lines.append(f"comment from {b}: {detail['comment']}")
    return lines
