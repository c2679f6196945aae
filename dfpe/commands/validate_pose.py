"""``dfpe validate-pose``: the pose geometry against the ground truth of synthetic renders."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer


def validate_pose(
    gt_dir: Annotated[Path, typer.Argument(help="A `dfpe synth` folder (or its truth/ folder).")],
    as_json: Annotated[bool, typer.Option("--json", help="One JSON document on stdout.")] = False,
    plot: Annotated[Path | None, typer.Option("--plot", help="Write a PNG of yaw error against true yaw and roll.")] = None,
    m: Annotated[float | None, typer.Option("--m", help="Use this axis ratio for every fruit instead of each fruit's true m.")] = None,
    grid: Annotated[float | None, typer.Option("--grid", help="Round boxes and keypoints to this pixel grid first (e.g. 1).")] = None,
    box: Annotated[str, typer.Option("--box", help="'body': the spheroid's silhouette box (exact for the geometry); 'labeller': the label's box (renderer v2: bracts included), what a detector predicts.")] = "body",
) -> None:
    """Roll, yaw and 3D-axis errors of the geometry on ground-truth boxes and keypoints."""
    from dfpe.errors import DfpeError
    from dfpe.posevalidation import plot as make_plot
    from dfpe.posevalidation import public, validate_pose as run

    if m is not None and not m > 1.0:
        raise typer.BadParameter(f"{m} must be > 1", param_hint="--m")
    if grid is not None and not grid > 0:
        raise typer.BadParameter(f"{grid} must be > 0", param_hint="--grid")
    if box not in ("body", "labeller"):
        raise typer.BadParameter(f"{box!r} is not 'body' or 'labeller'", param_hint="--box")
    try:
        results = run(gt_dir, m=m, grid_px=grid, box=box)
    except DfpeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise typer.Exit(code=1) from None
    if plot is not None:
        make_plot(results, plot)
    if as_json:
        json.dump([public(r) for r in results], sys.stdout, indent=1)
        sys.stdout.write("\n")
        return
    from dfpe.posevalidation import markdown_table

    print(markdown_table(results))


def register(app: typer.Typer) -> None:
    app.command("validate-pose")(validate_pose)
