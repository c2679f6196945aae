"""The pose geometry checked against the ground truth of synthetic renders.

For every labelled fruit of a set of ``dfpe synth`` renders, ``estimate_pose`` runs on the
ground-truth box and keypoints (optionally rounded to a pixel grid) with the fruit's true
axis ratio m (or a fixed m), and its result is compared with the true 3D axis.

What the errors mean (all in degrees):

- ``roll``: the inclination of the estimated axis in the camera's image plane against the
  true axis's, folded into [0, 90] (a line has no direction);
- ``yaw``: the estimated signed yaw against the true yaw **relative to the optical axis**
  (``asin(−d_z)`` in the camera frame);
- ``axis``: the angle between the estimated and the true 3D unit stem→navel axis.

*Without correction* the orthographic estimate is taken as the camera-frame axis
(``estimate_pose(..., intrinsics=None)``); *with correction* it is rotated by the viewing
ray through the box centre (``intrinsics=`` the camera's). ``yaw_ray`` compares the
uncorrected yaw with the true yaw relative to the viewing ray through the fruit's centre:
the geometry's own error once the viewing direction is accounted for. For an orthographic
camera all variants coincide. Only fruits whose status is ``ok`` enter the errors; the
others are counted by status.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .errors import DfpeError
from .geometry import STATUS_NAMES, estimate_pose
from .schema import CameraIntrinsics

F64 = NDArray[np.float64]
YAW_BINS = (0, 10, 20, 30, 40, 50, 60, 70, 90)


@dataclass
class FruitRows:
    """Per-fruit arrays of one camera setting (N each; axes N×3)."""

    camera: str
    boxes: F64
    stems: F64
    navels: F64
    front: NDArray[np.bool_]
    m: F64
    axis: F64
    yaw: F64
    roll: F64
    yaw_ray: F64
    intrinsics: list[CameraIntrinsics | None] = field(default_factory=list)


def _fold90(x: F64) -> F64:
    return np.abs((x + 90.0) % 180.0 - 90.0)


def _roll_of(axis: F64) -> F64:
    return np.degrees(np.arctan2(-axis[:, 1], axis[:, 0]))


def _yaw_of(axis: F64) -> F64:
    return np.degrees(np.arcsin(np.clip(-axis[:, 2], -1.0, 1.0)))


def _angle(a: F64, b: F64) -> F64:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


def camera_key(truth) -> str:
    cam = truth.camera
    return "ortho" if cam.model == "ortho" else f"pinhole {cam.hfov_deg:g}°"


def load_rows(gt_dir: str | Path) -> dict[str, FruitRows]:
    """All labelled fruits of the truth files under ``gt_dir`` (or ``gt_dir/truth``), per camera."""
    from .synth.truth import read_truth

    root = Path(gt_dir)
    folder = root / "truth" if (root / "truth").is_dir() else root
    files = sorted(folder.glob("*.json"))
    if not files:
        raise DfpeError(f"{folder}: no ground-truth JSON files (expected the truth/ folder of `dfpe synth`)")
    groups: dict[str, dict[str, list]] = {}
    for path in files:
        t = read_truth(path)
        key = camera_key(t)
        g = groups.setdefault(key, {k: [] for k in ("boxes", "stems", "navels", "front", "m", "axis", "yaw", "roll", "yaw_ray", "intr")})
        intr = t.camera.intrinsics()
        for f in t.labelled:
            g["boxes"].append(f.box)
            g["stems"].append((f.stem.x, f.stem.y))
            g["navels"].append((f.navel.x, f.navel.y))
            g["front"].append(f.orientation.value == "front")
            g["m"].append(f.m)
            g["axis"].append(f.axis)
            g["yaw"].append(f.yaw_deg)
            g["roll"].append(f.roll_deg)
            g["yaw_ray"].append(f.yaw_ray_deg)
            g["intr"].append(intr)
    out = {}
    for key, g in groups.items():
        out[key] = FruitRows(
            camera=key,
            boxes=np.asarray(g["boxes"], float).reshape(-1, 4),
            stems=np.asarray(g["stems"], float).reshape(-1, 2),
            navels=np.asarray(g["navels"], float).reshape(-1, 2),
            front=np.asarray(g["front"], bool),
            m=np.asarray(g["m"], float),
            axis=np.asarray(g["axis"], float).reshape(-1, 3),
            yaw=np.asarray(g["yaw"], float),
            roll=np.asarray(g["roll"], float),
            yaw_ray=np.asarray(g["yaw_ray"], float),
            intrinsics=g["intr"],
        )
    return out


def summary(err: F64) -> dict[str, float | int]:
    e = np.abs(np.asarray(err, float))
    if e.size == 0:
        return {"n": 0, "mean": float("nan"), "median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"n": int(e.size), "mean": float(e.mean()), "median": float(np.median(e)), "p95": float(np.percentile(e, 95)), "max": float(e.max())}


def binned(err: F64, true_yaw: F64, bins: tuple[int, ...] = YAW_BINS) -> list[dict[str, object]]:
    out = []
    a = np.abs(true_yaw)
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (a >= lo) & (a < hi)
        out.append({"yaw_abs_range": [lo, hi], **summary(err[sel])})
    return out


def evaluate(rows: FruitRows, m: float | None = None, grid_px: float | None = None) -> dict[str, object]:
    """Errors of one camera setting; see the module docstring for their definitions."""
    boxes, stems, navels = rows.boxes, rows.stems, rows.navels
    if grid_px:
        q = float(grid_px)
        boxes, stems, navels = (np.round(x / q) * q for x in (boxes, stems, navels))
    mm = rows.m if m is None else np.full(len(rows.m), float(m))
    plain = estimate_pose(boxes, stems, navels, rows.front, mm)
    ok = plain.ok
    result: dict[str, object] = {
        "camera": rows.camera,
        "fruits": int(len(rows.m)),
        "status": {STATUS_NAMES[s]: int((plain.status == s).sum()) for s in range(len(STATUS_NAMES)) if (plain.status == s).any()},
        "m": "true per fruit" if m is None else float(m),
        "grid_px": grid_px,
    }
    axis0 = plain.axis
    variants = {"without_correction": axis0}
    pinhole = any(i is not None for i in rows.intrinsics)
    if pinhole:
        # One image per camera setting shares its intrinsics; group fruits by them.
        axis1 = np.empty_like(axis0)
        keys = [None if i is None else (i.fx, i.fy, i.cx, i.cy) for i in rows.intrinsics]
        for key in set(keys):
            sel = np.array([k == key for k in keys])
            intr = None if key is None else CameraIntrinsics(fx=key[0], fy=key[1], cx=key[2], cy=key[3])
            axis1[sel] = estimate_pose(boxes[sel], stems[sel], navels[sel], rows.front[sel], mm[sel], intrinsics=intr).axis
        variants["with_correction"] = axis1
    true_axis = rows.axis
    for name, ax in variants.items():
        d_roll = _fold90(_roll_of(ax[ok]) - rows.roll[ok])
        d_yaw = _yaw_of(ax[ok]) - rows.yaw[ok]
        d_axis = _angle(ax[ok], true_axis[ok])
        result[name] = {
            "roll": summary(d_roll),
            "yaw": summary(d_yaw),
            "axis": summary(d_axis),
            "yaw_by_true_yaw": binned(d_yaw, rows.yaw[ok]),
        }
    result["yaw_ray"] = summary(plain.yaw_deg[ok] - rows.yaw_ray[ok])
    result["_arrays"] = {
        "true_yaw": rows.yaw[ok],
        "true_roll": rows.roll[ok],
        "yaw_err": {k: _yaw_of(v[ok]) - rows.yaw[ok] for k, v in variants.items()},
    }
    return result


def validate_pose(gt_dir: str | Path, m: float | None = None, grid_px: float | None = None) -> list[dict[str, object]]:
    """One result per camera setting found under ``gt_dir``."""
    return [evaluate(rows, m=m, grid_px=grid_px) for _, rows in sorted(load_rows(gt_dir).items())]


def public(result: dict[str, object]) -> dict[str, object]:
    """The result without its raw arrays (for JSON)."""
    return {k: v for k, v in result.items() if not k.startswith("_")}


def plot(results: list[dict[str, object]], out: str | Path) -> Path:
    """Yaw error against true yaw and against roll, one colour per camera setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]
    ci = 0
    for res in results:
        arr = res["_arrays"]  # type: ignore[index]
        for variant, err in arr["yaw_err"].items():  # type: ignore[union-attr]
            if variant == "without_correction" and "with_correction" in arr["yaw_err"]:  # type: ignore[operator]
                label, alpha = f"{res['camera']} (no correction)", 0.25
            else:
                label, alpha = f"{res['camera']}" + (" (corrected)" if variant == "with_correction" else ""), 0.5
            c = colours[ci % len(colours)]
            ci += 1
            axes[0].scatter(arr["true_yaw"], err, s=2, alpha=alpha, color=c, label=label, rasterized=True)
            axes[1].scatter(arr["true_roll"], err, s=2, alpha=alpha, color=c, rasterized=True)
    axes[0].set_xlabel("true yaw ψ (°, relative to the optical axis)")
    axes[1].set_xlabel("true roll θ (°)")
    axes[0].set_ylabel("yaw error (°)")
    for ax in axes:
        ax.axhline(0, color="k", lw=0.5)
        ax.grid(alpha=0.3)
    axes[0].legend(markerscale=5, fontsize=7, loc="best")
    fig.suptitle("dfpe validate-pose: geometry on ground-truth boxes and keypoints of synthetic renders", fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(out)
    return out


def _s(d: dict) -> str:
    return f"{d['mean']:.2f} / {d['median']:.2f} / {d['p95']:.2f} / {d['max']:.2f}" if d["n"] else "—"


def markdown_table(results: list[dict[str, object]]) -> str:
    """The summary and the yaw-binned tables as Markdown."""
    lines = [
        "| camera | correction | fruits ok / all | roll error ° mean / median / p95 / max | yaw error ° mean / median / p95 / max | 3D axis error ° mean / median / p95 / max |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        ok = r["status"].get("ok", 0)  # type: ignore[union-attr]
        for variant in ("without_correction", "with_correction"):
            if variant not in r:
                continue
            v = r[variant]
            corr = "—" if r["camera"] == "ortho" else ("with" if variant == "with_correction" else "without")
            lines.append(f"| {r['camera']} | {corr} | {ok} / {r['fruits']} | {_s(v['roll'])} | {_s(v['yaw'])} | {_s(v['axis'])} |")
    lines += ["", "Yaw error (°) by true |yaw|, median (p95):", ""]
    bins = list(zip(YAW_BINS[:-1], YAW_BINS[1:]))
    lines.append("| camera | correction | " + " | ".join(f"{lo}–{hi}°" for lo, hi in bins) + " |")
    lines.append("| --- | --- | " + " | ".join("---" for _ in bins) + " |")
    for r in results:
        for variant in ("without_correction", "with_correction"):
            if variant not in r:
                continue
            corr = "—" if r["camera"] == "ortho" else ("with" if variant == "with_correction" else "without")
            cells = [f"{b['median']:.2f} ({b['p95']:.2f})" if b["n"] else "—" for b in r[variant]["yaw_by_true_yaw"]]
            lines.append(f"| {r['camera']} | {corr} | " + " | ".join(cells) + " |")
    others = []
    for r in results:
        bad = {k: v for k, v in r["status"].items() if k != "ok"}  # type: ignore[union-attr]
        if bad:
            others.append(f"{r['camera']}: " + ", ".join(f"{v} {k}" for k, v in sorted(bad.items())))
        others.append(f"{r['camera']}: yaw relative to the viewing ray (uncorrected estimate): {_s(r['yaw_ray'])}")
    if others:
        lines += ["", "Not in the errors (status not ok) and the geometry's own yaw error:", ""] + [f"- {o}" for o in others]
    return "\n".join(lines)
