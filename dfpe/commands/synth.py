"""``dfpe synth`` (render a synthetic orchard data set) and ``dfpe synth-sample``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer


def synth(
    out: Annotated[Path, typer.Argument(help="Output folder: images/, labels/, truth/, manifest.json.")],
    count: Annotated[int, typer.Option("--count", "-n", min=0, help="Number of images.")] = 100,
    seed: Annotated[int, typer.Option("--seed", "-s", help="Seed: the same seed gives the same files.")] = 0,
    size: Annotated[str, typer.Option(help="WxH (640x640, 1920x1080, ...) or 'mixed' (either, per image).")] = "640x640",
    camera: Annotated[str, typer.Option(help="'ortho' (orthographic) or 'pinhole'.")] = "ortho",
    fov: Annotated[float, typer.Option("--fov", help="Pinhole horizontal field of view, degrees.")] = 60.0,
    workers: Annotated[int, typer.Option(min=1, help="Render processes (images are independent).")] = 1,
    quality: Annotated[int, typer.Option(min=10, max=100, help="JPEG quality.")] = 90,
    layout: Annotated[str, typer.Option(help="'orchard' (scenes of several fruits) or 'closeup' (one fruit filling 40-90 % of the frame, possibly cut by its border).")] = "orchard",
    renderer: Annotated[str, typer.Option(help="'v1' (the default: what every seed always rendered) or 'v2' (3D bracts, ripeness stages, cladodes, posts, eight backdrop families, camera effects, domain randomisation).")] = "v1",
    label_stages: Annotated[str, typer.Option("--label-stages", help="v2: ripeness stages that get labels: 'mature' (ripe and the yellow variety, the paper's convention), 'all', or a comma list of unripe,turning,ripe,yellow. The others are rendered as unlabelled background.")] = "mature",
    backdrops: Annotated[str | None, typer.Option("--backdrops", help="v2: backdrop families to draw from, a comma list of sky,soil,canopy,grass,net,table,lab,texture (default: all). Hold a style out by rendering training without it and a test set with it alone.")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Render dragon fruit in orchard scenes with LabelMe labels and ground-truth 3D pose."""
    from dfpe.synth.dataset import parse_size, write_dataset

    try:
        parsed = parse_size(size)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--size") from None
    if camera not in ("ortho", "pinhole"):
        raise typer.BadParameter(f"{camera!r} is not 'ortho' or 'pinhole'", param_hint="--camera")
    if not 1.0 <= fov <= 170.0:
        raise typer.BadParameter(f"{fov} must lie in [1, 170]", param_hint="--fov")
    if layout not in ("orchard", "closeup"):
        raise typer.BadParameter(f"{layout!r} is not 'orchard' or 'closeup'", param_hint="--layout")
    if renderer not in ("v1", "v2"):
        raise typer.BadParameter(f"{renderer!r} is not 'v1' or 'v2'", param_hint="--renderer")
    from dfpe.synth.fruit_v2 import parse_label_stages

    try:
        parse_label_stages(label_stages)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--label-stages") from None
    from dfpe.synth.backdrop_v2 import parse_backdrops

    try:
        if parse_backdrops(backdrops) is not None and renderer == "v1":
            raise ValueError("only --renderer v2 draws from backdrop families")
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--backdrops") from None
    manifest = write_dataset(
        out, count, seed, size=parsed, camera=camera, fov_deg=fov, progress=not quiet, workers=workers, quality=quality, layout=layout,
        renderer=renderer, label_stages=label_stages, backdrops=backdrops,
    )
    print(
        f"{manifest['count']} images, {manifest['labelled_fruits']} labelled fruits, "
        f"{manifest['ignored_fruits']} ignored (> 50 % occluded) in {out}"
        + (f" (renderer {renderer}; {manifest['unlabelled_fruits']} rendered unlabelled: not of the label stages)" if renderer != "v1" else ""),
        file=sys.stderr,
    )


def synth_sample(
    out: Annotated[Path, typer.Argument(help="Folder to (re)create, e.g. sample_data.")] = Path("sample_data"),
    seed: Annotated[int, typer.Option("--seed", "-s", help="The shipped sample's is 7 (another seed may not fit all of bob's planned disagreements).")] = 7,
    renderer: Annotated[str, typer.Option(help="'v2' (the default: the shipped sample_data) or 'v1' (with --seed 7, the earlier sample byte for byte).")] = "v2",
) -> None:
    """Make the ready sample project: images, alice's and bob's LabelMe labels, ground truth."""
    from dfpe.synth.sample import make_sample_project

    if renderer not in ("v1", "v2"):
        raise typer.BadParameter(f"{renderer!r} is not 'v1' or 'v2'", param_hint="--renderer")
    report = make_sample_project(out, seed=seed, renderer=renderer)
    print(report, file=sys.stderr)


def register(app: typer.Typer) -> None:
    app.command("synth")(synth)
    app.command("synth-sample")(synth_sample)
