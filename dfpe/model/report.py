"""Human-readable evaluation report."""

from __future__ import annotations

from typing import Any

from .evaluate import bars


def _pct(x: float) -> str:
    return f"{100 * x:.1f}%"


def format_report(r: dict[str, Any]) -> str:
    o = r["oks"]
    lines = [f"{r['images']} images, {r['fruits']} fruits; classes front/back (a wrong orientation is a miss)", ""]
    lines.append(f"{'':24}{'P':>8}{'R':>8}{'mAP50':>8}{'mAP50-95':>10}")
    rows = [
        ("boxes (B)", r["box"]),
        ("boxes, class-agnostic", r["box_class_agnostic"]),
        (f"keypoints (P) s={o['sigma_tight']:g}", r["pose_tight"]),
        (f"keypoints (P) s={o['sigma_yolo_default']:g}", r["pose_yolo_sigma"]),
    ]
    for name, m in rows:
        lines.append(f"{name:24}{m['P']:8.3f}{m['R']:8.3f}{m['mAP50']:8.3f}{m['mAP50-95']:10.3f}")
    lines.append(f"OKS: sigma in COCO's convention, area = {o['area']}; sigma {o['sigma_yolo_default']:g} is YOLO-pose's default for kpt_shape [4, 3]")
    mt = r["matched"]
    lines += [
        "",
        f"matched at conf >= {mt['conf']:g}: {mt['matched']}/{r['fruits']} fruits (recall {_pct(mt['recall'])}), mean IoU {mt['mean_iou']:.3f}",
        f"orientation accuracy {_pct(mt['orientation_accuracy'])}, visibility accuracy {_pct(mt['visibility_accuracy'])}",
    ]
    for k in ("stem", "navel"):
        e = mt[f"{k}_error_frac_diag"]
        lines.append(f"{k} error / box diagonal: mean {e['mean']:.4f}, median {e['median']:.4f}, p95 {e['p95']:.4f}, max {e['max']:.4f}")
    a = r["angles"]
    lines += ["", f"angle errors vs {a['reference']} (m: {a['m']}), degrees:"]
    lines.append(f"{'':14}{'mean':>8}{'median':>8}{'p95':>8}{'max':>8}")
    for k, label in (("roll_deg", "roll"), ("yaw_deg", "yaw (signed)"), ("abs_yaw_deg", "|yaw|")):
        e = a[k]
        lines.append(f"{label:14}{e['mean']:8.2f}{e['median']:8.2f}{e['p95']:8.2f}{e['max']:8.2f}")
    lines.append("by true |yaw|:    n   roll med  roll p95   yaw med   yaw p95  orientation")
    for b in a["by_true_yaw"]:
        lo, hi = b["true_abs_yaw_deg"]
        lines.append(
            f"  {lo:4.0f}-{hi:<4.0f}° {b['count']:6d} {b['roll']['median']:9.2f} {b['roll']['p95']:9.2f} {b['yaw']['median']:9.2f} {b['yaw']['p95']:9.2f} {100 * b.get('orientation_accuracy', float('nan')):10.1f} %"
        )
    lines += ["", "bars:"]
    for name, v, c, bar, ok in bars(r):
        lines.append(f"  {name:24} {v:8.3f} {c} {bar:<6g} {'met' if ok else 'MISSED'}")
    return "\n".join(lines)
