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

``box``: which box the geometry is given. "body" is the spheroid's silhouette box (renderer
v2 records it as ``body_box``; v1's ``box`` is that box), the case the geometry is exact
for; "labeller" is the box the label file carries (v2: bracts included, clipped to the
frame), which is what a detector learns and predicts: the difference is what the bracts
do to roll and yaw.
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
MAX_POINTS = 2500
BOX_KINDS = ("body", "labeller")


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


def load_rows(gt_dir: str | Path, box: str = "body") -> dict[str, FruitRows]:
    """All labelled fruits of the truth files under ``gt_dir`` (or ``gt_dir/truth``), per
    camera, with the ``box`` of ``BOX_KINDS`` (see the module docstring)."""
    if box not in BOX_KINDS:
        raise DfpeError(f"box = {box!r} is not one of {BOX_KINDS}")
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
            g["boxes"].append(f.body_box if box == "body" and f.body_box is not None else f.box)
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


def validate_pose(gt_dir: str | Path, m: float | None = None, grid_px: float | None = None, box: str = "body") -> list[dict[str, object]]:
    """One result per camera setting found under ``gt_dir``; ``box``: "body" or "labeller"."""
    out = []
    for _, rows in sorted(load_rows(gt_dir, box).items()):
        r = evaluate(rows, m=m, grid_px=grid_px)
        r["box"] = box
        out.append(r)
    return out


def public(result: dict[str, object]) -> dict[str, object]:
    """The result without its raw arrays (for JSON)."""
    return {k: v for k, v in result.items() if not k.startswith("_")}


def plot(results: list[dict[str, object]], out: str | Path) -> Path:
    """Yaw error against true yaw (left) and true roll (right): the top row with the
    perspective correction (and the orthographic camera), the bottom row without it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    has_pinhole = any("with_correction" in r for r in results)
    rows = [("with_correction", "with perspective correction (ortho: exact camera)")]
    if has_pinhole:
        rows.append(("without_correction", "without correction (orthographic formulas taken as camera frame)"))
    fig, axes = plt.subplots(len(rows), 2, figsize=(11, 3.6 * len(rows)), squeeze=False)
    colours = {}
    palette = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]
    for ri, (variant, title) in enumerate(rows):
        lim = 1.0
        for res in results:
            arr = res["_arrays"]  # type: ignore[index]
            errs = arr["yaw_err"]  # type: ignore[index]
            pinhole = "with_correction" in errs
            if variant == "without_correction" and not pinhole:
                continue
            err = errs[variant] if pinhole else errs["without_correction"]
            c = colours.setdefault(str(res["camera"]) + str(res.get("grid_px")), palette[len(colours) % len(palette)])
            label = str(res["camera"]) + (f", labels on a {res['grid_px']:g} px grid" if res.get("grid_px") else "")
            # at most MAX_POINTS dots per series keep the PNG small; the medians use all
            pick = np.random.default_rng(0).permutation(err.size)[:MAX_POINTS]
            for ci, x in enumerate((arr["true_yaw"], arr["true_roll"])):
                axes[ri, ci].scatter(x[pick], err[pick], s=2, alpha=0.35, color=c, label=label, rasterized=True)
            # median |error| per 5° of true yaw
            edges = np.arange(-80, 85, 5)
            mid, med = [], []
            for lo, hi in zip(edges[:-1], edges[1:]):
                sel = (arr["true_yaw"] >= lo) & (arr["true_yaw"] < hi)
                if sel.sum() >= 5:
                    mid.append((lo + hi) / 2)
                    med.append(float(np.median(np.abs(err[sel]))))
            axes[ri, 0].plot(mid, med, color=c, lw=1.5)
            if err.size:
                lim = max(lim, float(np.percentile(np.abs(err), 99.5)))
        for ci, xl in enumerate(("true yaw ψ (°, relative to the optical axis)", "true roll θ (°)")):
            ax = axes[ri, ci]
            ax.axhline(0, color="k", lw=0.5)
            ax.set_ylim(-1.1 * lim, 1.1 * lim)
            ax.grid(alpha=0.3)
            ax.set_xlabel(xl)
            ax.set_ylabel("yaw error (°)")
            ax.set_title(title, fontsize=8)
        axes[ri, 0].legend(markerscale=5, fontsize=7, loc="upper left")
    fig.suptitle("dfpe validate-pose: geometry on ground-truth boxes and keypoints (lines: median |error| per 5° of yaw)", fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    tmp.replace(out)
    return out


def _s(d: dict) -> str:
    return f"{d['mean']:.2f} / {d['median']:.2f} / {d['p95']:.2f} / {d['max']:.2f}" if d["n"] else "—"


def markdown_table(results: list[dict[str, object]]) -> str:
    """The summary and the yaw-binned tables as Markdown."""
    lines = []
    if any(r.get("box") == "labeller" for r in results):
        lines += ["Boxes given to the geometry: the labeller's (bracts included, clipped to the frame).", ""]
    lines += [
        "| camera | correction | fruits ok / all | roll error ° mean / median / p95 / max | yaw error ° mean / median / p95 / max | 3D axis error ° mean / median / p95 / max |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        ok = r["status"].get("ok", 0)  # type: ignore[union-attr]
        for variant in ("without_correction", "with_correction"):
            if variant not in r:
                continue
            v = r[variant]
            corr = "—" if str(r["camera"]).startswith("ortho") else ("with" if variant == "with_correction" else "without")
            lines.append(f"| {r['camera']} | {corr} | {ok} / {r['fruits']} | {_s(v['roll'])} | {_s(v['yaw'])} | {_s(v['axis'])} |")
    lines += ["", "Yaw error (°) by true |yaw|, median (p95):", ""]
    bins = list(zip(YAW_BINS[:-1], YAW_BINS[1:]))
    lines.append("| camera | correction | " + " | ".join(f"{lo}–{hi}°" for lo, hi in bins) + " |")
    lines.append("| --- | --- | " + " | ".join("---" for _ in bins) + " |")
    for r in results:
        for variant in ("without_correction", "with_correction"):
            if variant not in r:
                continue
            corr = "—" if str(r["camera"]).startswith("ortho") else ("with" if variant == "with_correction" else "without")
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
