"""Vectorised pose geometry against a straightforward per-fruit Python reference.

Run: python -m bench.geometry [--count 1000000]
Goal (issue 2): ≥ 50× faster than the per-fruit loop, and ≥ 1,000,000 fruits/s.
"""

from __future__ import annotations

import math
import time

import numpy as np
import typer

from bench.report import update_section
from dfpe.geometry import estimate_pose
from tests.spheroids import render


def reference_pose(box, stem, navel, front, m, sigma=1.0, tol=2.0):
    """The same algorithm written plainly for one fruit, with the same outputs.

    Roll, direction, ellipse (a, b), n, signed yaw and its interval, silhouette yaw, m
    estimate, 3D axis and status, with the same fallbacks as the vectorised path.
    """
    x1, y1, x2, y2 = box
    w, h = (x2 - x1) / 2, (y2 - y1) / 2
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    if not (w > 0 and h > 0):
        return "invalid_box", None
    if any(math.isnan(v) for v in (*stem, *navel)):
        return "missing_keypoint", None
    inside = all(x1 - tol <= p[0] <= x2 + tol and y1 - tol <= p[1] <= y2 + tol for p in (stem, navel))
    du, dv = navel[0] - stem[0], navel[1] - stem[1]
    length = math.hypot(du, dv)
    direction = math.degrees(math.atan2(-dv, du))
    roll = (direction + 90) % 180 - 90
    t = math.radians(roll)
    c, s = math.cos(t), math.sin(t)
    cos2 = c * c - s * s
    ill = abs(cos2) < math.sin(math.radians(6))
    a2 = b2 = 0.0
    if not ill:
        a2 = (w * w * c * c - h * h * s * s) / cos2
        b2 = (h * h * c * c - w * w * s * s) / cos2
    contradicts = not ill and (b2 <= 0 or a2 < b2)
    if ill or contradicts:
        total = w * w + h * h
        diff = min(max((length / 2) ** 2 * (1 - 1 / (m * m)), 0.0), total * (1 - 1e-9))
        a2, b2 = (total + diff) / 2, (total - diff) / 2
    a, b = math.sqrt(a2), math.sqrt(b2)
    n = min(max(length / (2 * a), 0.0), 1.0)
    sign = 1.0 if front else -1.0

    def abs_yaw(nn):
        nn = min(max(nn, 0.0), 1.0)
        return math.degrees(math.atan2(m * math.sqrt(1 - nn * nn), nn))

    yaw = sign * abs_yaw(n)
    sd_a = math.hypot(w * c * c, h * s * s) * sigma / math.sqrt(2) / (max(abs(cos2), math.sin(math.radians(6))) * a)
    dn = 2 * n * math.sqrt((math.sqrt(2) * sigma / max(length, 1e-9)) ** 2 + (sd_a / a) ** 2)
    interval = (abs_yaw(n + dn), abs_yaw(n - dn))
    ratio = a / b
    yaw_sil = sign * math.degrees(math.acos(math.sqrt(min(max((ratio * ratio - 1) / (m * m - 1), 0.0), 1.0))))
    denom = 1 - ratio * ratio * (1 - n * n)
    m_est = n * ratio / math.sqrt(denom) if denom > 1e-6 else None
    phi = math.atan2(dv, du)
    psi = math.radians(yaw)
    axis = (math.cos(psi) * math.cos(phi), math.cos(psi) * math.sin(phi), -math.sin(psi))
    status = "ok"
    if not inside:
        status = "keypoint_outside_box"
    elif ill:
        status = "ill_conditioned"
    elif contradicts:
        status = "box_contradicts_axis"
    return status, (roll, direction, (cx, cy), a, b, n, yaw, interval, yaw_sil, m_est, axis)


def main(count: int = 1_000_000, reference_count: int = 100_000, repeats: int = 3) -> None:
    s = render(count, seed=11)
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = estimate_pose(s.boxes, s.stems, s.navels, s.front, s.m)
        best = min(best, time.perf_counter() - t0)
    vec_rate = count / best

    k = reference_count
    rows = list(zip(s.boxes[:k].tolist(), s.stems[:k].tolist(), s.navels[:k].tolist(), s.front[:k].tolist(), s.m[:k].tolist()))
    ref_time = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        ref = [reference_pose(*row) for row in rows]
        ref_time = min(ref_time, time.perf_counter() - t0)
    ref_rate = k / ref_time

    ref_yaw = np.array([x[1][6] if x[1] is not None else np.nan for x in ref])
    ok = r.ok[:k]
    assert [x[0] for x in ref] == r.status_names[:k], "reference and vectorised statuses differ"
    max_diff = float(np.abs(ref_yaw[ok] - r.yaw_deg[:k][ok]).max())
    ratio = vec_rate / ref_rate
    md = f"""## Geometry: vectorised vs per-fruit Python

Command: `python -m bench.geometry --count {count} --reference-count {reference_count}`

| path | fruits | fruits/s |
| --- | ---: | ---: |
| vectorised `estimate_pose` (best of {repeats}) | {count:,} | {vec_rate:,.0f} |
| per-fruit Python reference (`math`, same outputs, best of {repeats}) | {k:,} | {ref_rate:,.0f} |

Speed-up, measured side by side in one run: **{ratio:.0f}×** (goal ≥ 50×: {'met' if ratio >= 50 else 'NOT met'});
vectorised throughput {vec_rate / 1e6:.2f} M fruits/s (goal ≥ 1 M/s: {'met' if vec_rate >= 1e6 else 'NOT met'}).
Both compute the same outputs (roll, direction, ellipse, n, signed yaw and its interval,
silhouette yaw, m estimate, 3D axis, status) on the same {k:,} fruits; statuses are identical
and yaw agrees to {max_diff:.1e}°. The vectorised path works in blocks of 32,768 fruits so
that its temporaries stay in cache.
"""
    update_section("geometry", md)
    print(md)


if __name__ == "__main__":
    typer.run(main)
