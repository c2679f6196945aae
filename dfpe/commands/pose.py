"""``dfpe pose``: roll, yaw and the fitted ellipse of the fruits in LabelMe files."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer


def pose(
    files: Annotated[list[Path], typer.Argument(help="LabelMe JSON files.", exists=False)],
    m: Annotated[float, typer.Option("--m", help="3D major/minor axis ratio of the variety.")] = 1.4,
    sigma: Annotated[float, typer.Option(help="Label uncertainty per coordinate (px) for the yaw interval.")] = 1.0,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON document on stdout, for machines.")] = False,
    root: Annotated[
        list[Path] | None,
        typer.Option(help="Folders imagePath may resolve into (default: the current folder, each file's own "
                          "and the project it lies in)."),
    ] = None,
) -> None:
    """Print the pose of every fruit: orientation, roll, yaw (with its interval), n, a/b, m, status."""
    from dfpe.errors import DfpeError
    from dfpe.formats.convert import project_root
    from dfpe.formats.labelme import read_labelme
    from dfpe.geometry import pose_of_fruits

    if not m > 1.0:
        raise typer.BadParameter(f"--m = {m} must be > 1 (a prolate fruit)", param_hint="--m")
    roots = [Path.cwd()] + list(root or [])
    out: list[dict[str, object]] = []
    failed = 0
    for path in files:
        try:
            # A keypoint beyond every box's tolerance goes to the nearest box, so
            # that the table says keypoint_outside_box rather than missing_keypoint.
            around = project_root(path.absolute())  # as dfpe convert: labels/alice/ → the project
            res = read_labelme(path, roots=[*roots, path.absolute().parent, *([around] if around else [])],
                               check_image=False, outside_box="nearest")
        except (DfpeError, OSError) as exc:
            failed += 1
            print(f"error: {exc}", file=sys.stderr)
            continue
        for w in res.warnings:
            print(f"warning: {w}", file=sys.stderr)
        fruits = res.annotation.fruits
        result = pose_of_fruits(fruits, m=m, pixel_sigma=sigma)
        for i, fruit in enumerate(fruits):
            row = result.row(i)
            out.append({"file": str(path), "fruit": i, "orientation": fruit.orientation.value, **row})

    if as_json:
        json.dump({"m": m, "pixel_sigma": sigma, "fruits": out, "files_failed": failed}, sys.stdout, indent=1)
        sys.stdout.write("\n")
    elif out or not failed:
        _print_table(out)
    if failed:
        raise typer.Exit(code=1)


_COLUMNS = ("file", "#", "orient.", "roll°", "yaw° (interval)", "n", "a/b", "m est.", "status")
_LEFT = {"file", "orient.", "status"}


def _print_table(rows: list[dict[str, object]]) -> None:
    """A plain aligned table, one line per fruit whatever the terminal's width (a pipe, a
    log or a narrow window): nothing wrapped, nothing cut. Files with no fruit print nothing."""
    from dfpe.yawtext import yaw_with_interval

    if not rows:
        print("no fruits in the given files", file=sys.stderr)
        return
    table: list[tuple[str, ...]] = []
    for r in rows:
        ok = r["status"] == "ok"
        lo, hi = r["yaw_abs_interval_deg"]  # type: ignore[misc]
        m_est = r["m_estimate"]
        table.append((
            str(r["file"]),
            str(r["fruit"]),
            str(r["orientation"]),
            f"{r['roll_deg']:.1f}" if ok else "—",
            yaw_with_interval(float(r["yaw_deg"]), float(lo), float(hi), minus="-") if ok else "—",  # type: ignore[arg-type]
            f"{r['n']:.3f}" if ok else "—",
            f"{r['a_over_b']:.3f}" if ok else "—",
            f"{m_est:.2f}" if ok and m_est is not None else "—",
            str(r["status"]),
        ))
    widths = [max(len(c), *(len(t[k]) for t in table)) for k, c in enumerate(_COLUMNS)]

    def line(cells: tuple[str, ...]) -> str:
        return "  ".join(c.ljust(w) if name in _LEFT else c.rjust(w)
                         for c, w, name in zip(cells, widths, _COLUMNS)).rstrip()

    print(line(_COLUMNS))
    for t in table:
        print(line(t))


def register(app: typer.Typer) -> None:
    app.command("pose")(pose)
