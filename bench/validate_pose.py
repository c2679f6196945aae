"""The geometry against ground truth: ``dfpe validate-pose`` on 1,000 renders per camera.

``python -m bench.validate_pose [--count 1000]`` renders ``count`` 1920×1080 images each with
the orthographic camera and with pinhole cameras of 60° and 90° horizontal field of view
into a temporary folder, runs the validation (also with the orthographic labels rounded to
whole pixels), writes the plot ``bench/plots/validate_pose.png`` and the section
"validate-pose" of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from bench.report import update_section
from dfpe.posevalidation import markdown_table, plot, validate_pose
from dfpe.synth.dataset import write_dataset

PLOT = Path(__file__).resolve().parent / "plots" / "validate_pose.png"
CAMERAS = (("ortho", 60.0), ("pinhole", 60.0), ("pinhole", 90.0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--keep", type=Path, default=None, help="Render into this folder and keep it (default: a temporary one).")
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    results = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp_default:
        tmp = str(args.keep) if args.keep else tmp_default
        for camera, fov in CAMERAS:
            out = Path(tmp) / f"{camera}{int(fov)}"
            write_dataset(out, args.count, args.seed, size=(w, h), camera=camera, fov_deg=fov, workers=args.workers)
            results += validate_pose(out)
            if camera == "ortho":
                ortho_dir = out
        rounded = validate_pose(ortho_dir, grid_px=1.0)
    elapsed = time.perf_counter() - t0
    plot(results + rounded, PLOT)
    for r in rounded:
        r["camera"] = "ortho, labels rounded to whole pixels"
    fruits = sum(int(r["fruits"]) for r in results)
    text = [
        "## validate-pose — the geometry against ground truth",
        "",
        f"`python -m bench.validate_pose --count {args.count} --seed {args.seed} --size {args.size}`: {args.count} renders per camera "
        f"({fruits} labelled fruits over the three cameras; render + validation took {elapsed / 60:.1f} min), then "
        "`dfpe validate-pose DIR` on each. Inputs: the ground-truth box (the exact silhouette extent) and the stem and navel "
        "projections, and each fruit's true axis ratio m; only fruits whose geometry status is `ok` enter the errors.",
        "",
        "Definitions (degrees). *roll*: inclination of the estimated 3D axis in the image plane vs the true one, folded into "
        "[0, 90]. *yaw*: estimated vs true yaw relative to the optical axis. *3D axis*: angle between the estimated and the "
        "true unit stem→navel axis. *Without correction*: the orthographic estimate taken as the camera-frame axis; *with*: "
        "rotated by the viewing ray through the box centre (`estimate_pose(..., intrinsics=...)`).",
        "",
        markdown_table(results + rounded),
        "",
        "![yaw error against true yaw and roll](bench/plots/validate_pose.png)",
    ]
    update_section("validate-pose", "\n".join(text))
    print("\n".join(text))


if __name__ == "__main__":
    main()
