"""Review commands: ``dfpe review-settings``, ``review-compare``, ``disputes``, ``resolve``,
``review-report`` (DESIGN §7). The store and numpy are imported inside each command."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dfpe.commands.common import ProjectArg, fail, open_project


def review_compare(
    project: ProjectArg,
    actor: Annotated[str | None, typer.Option("--by", help="Who ran the comparison (audit log).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Blind-compare every image two people labelled; open a dispute per disagreement.

    Images whose current two revisions were compared before are skipped.
    """
    from dfpe.errors import DfpeError
    from dfpe.review.workflow import blind_compare_all

    p = open_project(project, progress=False)
    try:
        outcomes = blind_compare_all(p, actor=actor, progress=not quiet)
    except DfpeError as exc:
        fail(exc)
    finally:
        p.close()
    new = [o for o in outcomes if not o.already_compared]
    opened = sum(len(o.dispute_ids) for o in new)
    print(f"{project}: {len(outcomes)} double-annotated images, {len(new)} compared now "
          f"({len(outcomes) - len(new)} unchanged since their last comparison), {opened} disputes opened")


def disputes(
    project: ProjectArg,
    status: Annotated[str, typer.Option(help="open | resolved | all")] = "open",
    limit: Annotated[int, typer.Option(help="At most this many.")] = 50,
    as_json: Annotated[bool, typer.Option("--json", help="Machine-readable.")] = False,
) -> None:
    """The dispute queue, occluded-keypoint disputes first."""
    import json

    if status not in ("open", "resolved", "all"):
        raise typer.BadParameter("status must be open, resolved or all")
    p = open_project(project, progress=False)
    try:
        rows = p.disputes(None if status == "all" else status, limit=limit)
        paths = {d.image_id: p.image(d.image_id).path for d in rows}
    finally:
        p.close()
    if as_json:
        print(json.dumps([{**d.__dict__, "path": paths[d.image_id]} for d in rows], indent=1, default=str))
        return
    if not rows:
        print(f"{project}: no {status} disputes")
        return
    for d in rows:
        det = d.detail
        who = f"{det.get('a_annotator', '?')} vs {det.get('b_annotator', '?')} ({det.get('mode', '?')})"
        causes = ", ".join(det.get("causes", [d.cause]))
        fruit = f"A#{det.get('a_index')}" if det.get("a_index") is not None else f"B#{det.get('b_index')}"
        line = f"#{d.id:<5} p{d.priority:<4} {d.status:<8} {paths[d.image_id]}  {fruit}  {who}: {causes}"
        if d.status == "resolved":
            line += f"  — {d.resolved_by}: {d.resolution_comment}"
        print(line)


def resolve(
    project: ProjectArg,
    dispute_id: Annotated[int, typer.Argument(help="Dispute id (see `dfpe disputes`).")],
    take: Annotated[str, typer.Option("--take", help="a | b: whose version becomes consensus.")],
    by: Annotated[str, typer.Option("--by", help="Who decided.")],
    comment: Annotated[str, typer.Option("--comment", "-m", help="Why (kept in the audit log).")],
    whole_image: Annotated[bool, typer.Option("--whole-image", help="Take that side's whole annotation, settling every open dispute of the image.")] = False,
) -> None:
    """Settle a dispute by taking A's or B's version (edits are made in the app)."""
    from dfpe.errors import DfpeError
    from dfpe.review.workflow import resolve as do_resolve, resolve_image

    if take not in ("a", "b"):
        raise typer.BadParameter("--take must be a or b")
    p = open_project(project, progress=False)
    try:
        if whole_image:
            rev = resolve_image(p, p.dispute(dispute_id).image_id, by, take, comment)  # type: ignore[arg-type]
        else:
            rev = do_resolve(p, dispute_id, by, take, comment)  # type: ignore[arg-type]
    except DfpeError as exc:
        fail(exc)
    finally:
        p.close()
    print(f"dispute {dispute_id} resolved by {by}: consensus revision {rev.id} ({rev.n_fruits} fruits)")


def review_report(
    project: ProjectArg,
    out: Annotated[Path, typer.Option("--out", help="Folder for index.html, PNG plots, JSON and CSV.")],
    compare: Annotated[bool, typer.Option("--compare/--no-compare", help="Open disputes for new blind pairs first.")] = False,
) -> None:
    """Agreement report: κ for orientation and visibility, IoU/OKS/keypoint/Δroll/Δyaw
    distributions per annotator pair, disputes by cause, images awaiting a second pass."""
    import time

    from dfpe.errors import DfpeError
    from dfpe.review.report import write_report
    from dfpe.review.summary import agreement_summary
    from dfpe.review.workflow import blind_compare_all
    from dfpe.store import review_queries as rq

    t0 = time.perf_counter()
    p = open_project(project, progress=False)
    try:
        if compare:
            blind_compare_all(p)
        s = agreement_summary(p)
        waiting = rq.awaiting_paths(p)
        files = write_report(s, out, waiting)
    except DfpeError as exc:
        fail(exc)
    finally:
        p.close()
    print(f"{project}: agreement report in {out}/index.html ({len(files)} files, {time.perf_counter() - t0:.2f} s)")
    for ps in s.pairs:
        ko = "n/a" if ps.kappa_orientation is None else f"{ps.kappa_orientation:.3f}"
        kv = "n/a" if ps.kappa_visibility is None else f"{ps.kappa_visibility:.3f}"
        iou = ps.stats["iou"]["median"]
        print(f"  {ps.label}: {ps.matched} fruit pairs on {ps.images} images, κ orientation {ko}, "
              f"κ visibility {kv}, median IoU {iou}, {ps.disputed_pairs} disputed pairs, "
              f"{ps.only_a + ps.only_b} unmatched")
    print(f"  disputes: {s.disputes['open']} open, {s.disputes['resolved']} resolved; "
          f"{s.awaiting_second_pass} images awaiting a second pass")


REVIEW_SETTINGS = ("second_pass_fraction", "second_pass_seed", "reviewers", "dispute_iou", "dispute_kp_fraction",
                   "dispute_droll_deg", "dispute_dyaw_deg", "dispute_match_iou")


def review_settings(
    project: ProjectArg,
    fraction: Annotated[float | None, typer.Option("--fraction", help="Share of images that get a second pass (0–1).")] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Seed of the reproducible second-pass sample.")] = None,
    reviewers: Annotated[str | None, typer.Option("--reviewers", help="Comma-separated names allowed to review and settle ('' = anyone but the author).")] = None,
    iou: Annotated[float | None, typer.Option("--iou", help="Matched boxes below this IoU are a box dispute.")] = None,
    kp_fraction: Annotated[float | None, typer.Option("--kp-fraction", help="Keypoint distance limit, as a fraction of the box diagonal.")] = None,
    droll: Annotated[float | None, typer.Option("--droll", help="Δroll limit in degrees (widened for short stem–navel lines).")] = None,
    dyaw: Annotated[float | None, typer.Option("--dyaw", help="Δyaw limit in degrees (only where the yaw intervals are disjoint).")] = None,
    match_iou: Annotated[float | None, typer.Option("--match-iou", help="Below this IoU two boxes are different fruits.")] = None,
    by: Annotated[str | None, typer.Option("--by", help="Who changed them (audit log).")] = None,
) -> None:
    """Show, or change, who gets a second pass, who may review, and the dispute thresholds."""
    from pydantic import ValidationError

    changes = {k: v for k, v in {
        "second_pass_fraction": fraction, "second_pass_seed": seed, "dispute_iou": iou,
        "dispute_kp_fraction": kp_fraction, "dispute_droll_deg": droll, "dispute_dyaw_deg": dyaw,
        "dispute_match_iou": match_iou,
    }.items() if v is not None}
    if reviewers is not None:
        changes["reviewers"] = [r.strip() for r in reviewers.split(",") if r.strip()]
    p = open_project(project, progress=False)
    try:
        s = p.update_settings(actor=by, **changes) if changes else p.settings
        selected = p.status_counts()["second_pass_selected"]
    except ValidationError as exc:
        fail(ValueError("; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())))
    finally:
        p.close()
    for k in REVIEW_SETTINGS:
        v = getattr(s, k)
        print(f"  {k} = {', '.join(v) or '(anyone but the author)' if isinstance(v, list) else v}")
    print(f"  → {selected} images selected for a second pass")


def register(app: typer.Typer) -> None:
    app.command("review-settings")(review_settings)
    app.command("review-compare")(review_compare)
    app.command("disputes")(disputes)
    app.command("resolve")(resolve)
    app.command("review-report")(review_report)
