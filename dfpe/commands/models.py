"""``dfpe models``: the models registered in a project (list, add, remove)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from dfpe.commands.common import ProjectArg, fail, open_project

#: The held-out figures shown in the listing (the registry keeps them all).
SHOWN = (("box_recall", "recall"), ("kp_mAP50_tight", "kp mAP50"), ("yaw_p95_deg", "yaw p95°"))


def models(
    project: ProjectArg,
    add: Annotated[Path | None, typer.Option(help="Register this model file (a DFPE .pt or a YOLO-pose .onnx/.pt): it is copied into PROJECT/models/.")] = None,
    name: Annotated[str | None, typer.Option(help="The name to register --add under (default: the file's stem).")] = None,
    remove: Annotated[str | None, typer.Option(help="Unregister this model (its file stays in PROJECT/models/).")] = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """List the project's models: name, kind, source, training data, date, held-out figures."""
    from dfpe.errors import DfpeError

    p = open_project(project, progress=False)
    try:
        if add is not None:
            from dfpe.model.registry import kind_of_file, open_detector, ModelRef

            kind = kind_of_file(add)
            open_detector(ModelRef(str(add), add.stem, add, kind))  # refuse a file that does not load, before copying it
            row = p.register_model(name or add.stem, add, kind, source="added", info={"added_from": str(add.resolve())})
            print(f"registered {row.name!r} ({row.kind}) as {row.path}", file=sys.stderr)
        if remove is not None:
            p.remove_model(remove)
            print(f"unregistered {remove!r}", file=sys.stderr)
    except DfpeError as exc:
        fail(exc)
    rows = p.models()
    if as_json:
        json.dump([{"name": r.name, "kind": r.kind, "path": r.path, "sha256": r.sha256, "source": r.source,
                    "created_at": r.created_at, "created_by": r.created_by, "info": r.info} for r in rows],
                  sys.stdout, indent=1, default=float)
        sys.stdout.write("\n")
        return
    if add is not None or remove is not None:
        return
    if not rows:
        print(f"no models registered in {p.root} (dfpe train {p.root} --register NAME, or dfpe models {p.root} --add FILE)")
        return
    head = ["name", "kind", "source", "trained on", "date"] + [f"{label} (before→after)" for _, label in SHOWN]
    table = []
    for r in rows:
        before, after = r.info.get("before", {}), r.info.get("after", {})
        data = (f"{r.info['train_images']} images from {r.info.get('init', '?')}" if "train_images" in r.info
                else r.info.get("added_from", "-"))
        figs = [f"{before[k]:.3f}→{after[k]:.3f}" if k in before and k in after else "-" for k, _ in SHOWN]
        table.append([r.name, r.kind, r.source, data, r.created_at[:16].replace("T", " "), *figs])
    widths = [max(len(str(x)) for x in col) for col in zip(head, *table)]
    for line in [head, *table]:
        print("  ".join(str(x).ljust(w) for x, w in zip(line, widths)).rstrip())


def rank(
    project: ProjectArg,
    model: Annotated[str, typer.Option("--model", "-m", help="'default' (or 'default-v1': the shipped weights), a registered model, or a model file.")] = "default",
    top: Annotated[int, typer.Option(help="Show this many of each list.")] = 10,
    batch: Annotated[int, typer.Option()] = 4,
    device: Annotated[str | None, typer.Option()] = None,
) -> None:
    """Rank images by the model's doubt (unlabelled: label these first) and by its disagreement
    with the saved labels (labelled: check these first); kept in the project for the app."""
    from tqdm import tqdm

    from dfpe.errors import DfpeError
    from dfpe.model.registry import load
    from dfpe.model.uncertainty import score_project

    p = open_project(project, progress=False)
    try:
        loaded = load(model, p, device=device, score_threshold=0.01)
    except DfpeError as exc:
        fail(exc)
    bar = tqdm(total=p.image_count(), desc=f"rank ({loaded.name})", unit="img")
    counts = score_project(p, loaded.name, loaded.detector.predict, batch=batch, on_progress=lambda d, _t: bar.update(d - bar.n))
    bar.close()
    print(f"{counts['uncertainty']} unlabelled images ranked by doubt, {counts['qc']} labelled images by disagreement"
          + (f", {counts['failed']} unreadable" if counts["failed"] else "") + f" (model {loaded.name})")
    for kind, title in (("uncertainty", "label these first (most doubtful)"), ("qc", "check these labels first")):
        rows = p.image_scores(kind, loaded.name, limit=top)
        if rows:
            print(f"\n{title}:")
        for r in rows:
            what = r.detail.get("reason") or ", ".join(sorted({d["kind"] for d in r.detail.get("disagreements", [])})) or "-"
            print(f"  {r.score:6.3f}  {p.image(r.image_id).path}  ({what})")


def register(app: typer.Typer) -> None:
    app.command("models")(models)
    app.command("rank")(rank)
