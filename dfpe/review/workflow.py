"""The review workflow on a project store (DESIGN §7): blind comparison, cross-verification
verdicts, and resolving disputes into consensus.

Everything a person decides goes through the store's review API (verdicts, disputes,
consensus revisions), so it lands in the append-only audit log. Each step is one write
transaction: a comparison opens all of its disputes or none, and a resolution reads the
consensus draft and writes the new consensus under the same lock, so two people resolving
disputes of one image at once cannot lose each other's decision.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from dfpe.metrics import iou_matrix
from dfpe.schema import Fruit, Provenance
from dfpe.store import CONSENSUS, Dispute, ImageSnapshot, Project, Revision, Verdict
from dfpe.store import review_queries as rq

from .causes import Cause, cause_names, primary_cause, priorities
from .arrays import FruitArrays
from .compare import Comparison, DisputeSpec, Thresholds, compare_batch, compare_fruits, offsets_of
from .sampling import ReviewError, check_reviewer

Choice = Literal["a", "b", "edit"]
BLIND, CROSS = "blind", "cross"


def _fruit_json(f: Fruit | None) -> dict[str, Any] | None:
    return None if f is None else f.model_dump(mode="json", exclude_none=True)


def _fruit(d: dict[str, Any] | None) -> Fruit | None:
    return None if d is None else Fruit.model_validate(d)


# -- blind double annotation ---------------------------------------------------------------
@dataclass(frozen=True)
class BlindOutcome:
    image_id: int
    a_annotator: str
    b_annotator: str
    a_revision_id: int
    b_revision_id: int
    #: The comparison (one image), or None when it was not run (compared before, or batch mode).
    comparison: Comparison | None
    dispute_ids: list[int] = field(default_factory=list)
    #: True when these two revisions had been compared before (nothing new was opened).
    already_compared: bool = False


def annotators_in_order(project: Project, image_id: int, snapshot: ImageSnapshot | None = None) -> list[str]:
    """Human annotators of the image with a current head, first labeller first. ``snapshot``:
    the image's :meth:`~dfpe.store.Project.image_snapshot` when the caller holds one."""
    if snapshot is not None and snapshot.image_id == int(image_id):
        heads, first = snapshot.heads, snapshot.first_revision_ids
    else:
        heads, first = project.heads(image_id), rq.first_revision_ids(project, image_id)
    humans = [a for a in heads if a != CONSENSUS]
    return sorted(humans, key=lambda a: first.get(a, heads[a].id))


def _open_blind(
    project: Project,
    image_id: int,
    names: tuple[str, str],
    revs: tuple[int, int],
    fruits: tuple[Sequence[dict[str, Any]], Sequence[dict[str, Any]]],
    specs: Sequence[DisputeSpec],
    pairs: int,
    actor: str | None,
) -> list[int]:
    """Open the disputes of one compared image and log the comparison (caller's transaction)."""
    (a, b), (ra, rb), (fa, fb) = names, revs, fruits
    rq.supersede_blind_disputes(project, image_id, a, b, ra, rb, actor)
    ids = []
    for spec in specs:
        detail = {
            "mode": BLIND,
            "a_annotator": a,
            "b_annotator": b,
            "a_index": spec.a_index,
            "b_index": spec.b_index,
            "a_fruit": fa[spec.a_index] if spec.a_index is not None else None,
            "b_fruit": fb[spec.b_index] if spec.b_index is not None else None,
            **spec.detail,
            "causes": spec.causes,
        }
        ids.append(project.open_dispute(image_id, spec.cause, detail, ra, rb, spec.priority,
                                        created_by=actor or f"blind:{a}/{b}"))
    rq.record_comparison(project.db.conn, image_id, ra, rb, actor,
                         {"a_annotator": a, "b_annotator": b, "pairs": pairs, "disputes": ids})
    return ids


def blind_compare(
    project: Project, image_id: int, a: str | None = None, b: str | None = None, actor: str | None = None
) -> BlindOutcome:
    """Compare two independent annotations of one image and open a dispute per disagreement.

    Without names, A is whoever labelled the image first and B the second. Running it again
    on the same two revisions opens nothing new; after either side edits, it compares anew.
    """
    order = annotators_in_order(project, image_id)
    a = a or (order[0] if order else None)
    b = b or next((x for x in order if x != a), None)
    if a is None or b is None or a == b:
        raise ReviewError(f"image {image_id}: a blind comparison needs two annotators' work (have: {', '.join(order) or 'none'})")
    th = Thresholds.from_settings(project.settings)
    with project.db.write() as conn:
        ra, rb = project.head(image_id, a), project.head(image_id, b)
        if ra is None or rb is None:
            raise ReviewError(f"image {image_id}: {a if ra is None else b!r} has no annotation to compare")
        if rq.comparison_recorded(conn, image_id, ra.id, rb.id):
            return BlindOutcome(image_id, a, b, ra.id, rb.id, None, already_compared=True)
        comp = compare_fruits(ra.fruits, rb.fruits, th)
        fa = [_fruit_json(f) for f in ra.fruits]
        fb = [_fruit_json(f) for f in rb.fruits]
        ids = _open_blind(project, image_id, (a, b), (ra.id, rb.id), (fa, fb), comp.disputes(), len(comp.pairs), actor)
    return BlindOutcome(image_id, a, b, ra.id, rb.id, comp, ids)


def blind_compare_all(
    project: Project, actor: str | None = None, progress: bool = False, chunk: int = 500
) -> list[BlindOutcome]:
    """Blind-compare every image two people labelled (the first two labellers), skipping
    revision pairs compared before.

    One vectorised comparison over all of them, then the disputes are opened in
    transactions of ``chunk`` images; an image whose heads moved meanwhile is left for the
    next run (its outcome says ``already_compared`` False and has no disputes).
    """
    import json

    from tqdm import tqdm

    th = Thresholds.from_settings(project.settings)
    done = rq.compared_revision_pairs(project)
    by_image: dict[int, list[rq.HeadRow]] = {}
    for h in rq.double_annotated_heads(project):
        by_image.setdefault(h.image_id, []).append(h)
    outcomes: list[BlindOutcome] = []
    todo: list[tuple[int, rq.HeadRow, rq.HeadRow]] = []
    for image_id, rows in by_image.items():
        ra, rb = sorted(rows, key=lambda r: r.first_revision_id)[:2]
        if (ra.revision_id, rb.revision_id) in done:
            outcomes.append(BlindOutcome(image_id, ra.annotator, rb.annotator, ra.revision_id, rb.revision_id,
                                         None, already_compared=True))
        else:
            todo.append((image_id, ra, rb))
    fa = [json.loads(ra.payload) for _, ra, _ in todo]
    fb = [json.loads(rb.payload) for _, _, rb in todo]
    comp = compare_batch(
        FruitArrays.from_dicts([f for fs in fa for f in fs]), offsets_of([len(x) for x in fa]),
        FruitArrays.from_dicts([f for fs in fb for f in fs]), offsets_of([len(x) for x in fb]), th,
    )
    specs: dict[int, list[DisputeSpec]] = {}
    for spec in comp.disputes():
        specs.setdefault(spec.image, []).append(spec)
    pairs_per = np.bincount(comp.pairs.image, minlength=len(todo))
    bar = tqdm(total=len(todo), disable=not progress, desc="comparing", unit="img")
    for start in range(0, len(todo), chunk):
        with project.db.write() as conn:
            for k in range(start, min(start + chunk, len(todo))):
                image_id, ra, rb = todo[k]
                now_a, now_b = (project.head(image_id, x.annotator) for x in (ra, rb))
                if now_a is None or now_b is None or (now_a.id, now_b.id) != (ra.revision_id, rb.revision_id):
                    continue  # edited since we read it: the next run compares the new revisions
                if rq.comparison_recorded(conn, image_id, ra.revision_id, rb.revision_id):
                    continue
                ids = _open_blind(project, image_id, (ra.annotator, rb.annotator), (ra.revision_id, rb.revision_id),
                                  (fa[k], fb[k]), specs.get(k, []), int(pairs_per[k]), actor)
                outcomes.append(BlindOutcome(image_id, ra.annotator, rb.annotator, ra.revision_id, rb.revision_id,
                                             None, ids))
        bar.update(min(chunk, len(todo) - start))
    bar.close()
    outcomes.sort(key=lambda o: o.image_id)
    return outcomes


# -- cross-verification --------------------------------------------------------------------
def cross_verify(
    project: Project,
    image_id: int,
    reviewer: str,
    revision_id: int,
    fruit_index: int | None,
    verdict: Literal["agreed", "disputed"],
    proposal: Fruit | None = None,
    comment: str | None = None,
) -> tuple[Verdict, int | None]:
    """The reviewer's verdict on fruit ``fruit_index`` of the revision they were shown.

    ``disputed`` with a ``proposal``: the reviewer's edited fruit; without one: the fruit
    should not be there. ``fruit_index`` None with a proposal: a fruit the first annotator
    missed. A disputed verdict opens a dispute (returned id) in the same transaction.
    """
    rev = project.revision(revision_id)
    if rev.image_id != int(image_id):
        raise ReviewError(f"revision {revision_id} belongs to image {rev.image_id}, not {image_id}")
    if rev.annotator == CONSENSUS:
        raise ReviewError(f"revision {revision_id} is a consensus; cross-verification reviews an annotator's work")
    settings = project.settings
    check_reviewer(settings, reviewer, rev.annotator)
    if verdict == "agreed" and proposal is not None:
        raise ReviewError("an 'agreed' verdict carries no proposal; dispute the fruit to propose a change")
    if verdict == "disputed" and fruit_index is None and proposal is None and not comment:
        raise ReviewError("disputing a whole annotation needs a comment saying what is wrong")
    fruits = rev.fruits
    a_fruit = fruits[fruit_index] if fruit_index is not None and 0 <= fruit_index < len(fruits) else None
    with project.db.write():
        v = project.add_verdict(image_id, reviewer, revision_id, fruit_index, verdict, proposal, comment)
        if verdict == "agreed":
            return v, None
        mask, metrics, only_in = _cross_causes(a_fruit, v.proposal, Thresholds.from_settings(settings))
        occluded = any(kp is not None and not kp.visible
                       for f in (a_fruit, v.proposal) if f is not None for kp in (f.stem, f.navel))
        prio = int(priorities(np.array([mask]), np.array([occluded]))[0])
        detail = {
            "mode": CROSS,
            "a_annotator": rev.annotator,
            "b_annotator": reviewer,
            "a_index": fruit_index,
            "b_index": None,
            "a_fruit": _fruit_json(a_fruit),
            "b_fruit": _fruit_json(v.proposal),
            "verdict_id": v.id,
            "comment": comment,
            **metrics,
            "causes": cause_names(mask),
        }
        if only_in:
            detail["only_in"] = only_in
        did = project.open_dispute(image_id, primary_cause(mask), detail, rev.id, None, prio, created_by=reviewer)
    return v, did


def _cross_causes(a: Fruit | None, b: Fruit | None, th: Thresholds) -> tuple[int, dict[str, Any], str | None]:
    if a is None and b is None:
        return int(Cause.other), {}, None
    if a is None or b is None:
        return int(Cause.missed_fruit), {}, "b" if a is None else "a"
    forced = Thresholds(**{**th.__dict__, "match_iou": 0.0})  # the reviewer says these are one fruit
    comp = compare_fruits([a], [b], forced)
    mask = int(comp.pairs.causes[0]) or int(Cause.other)
    return mask, comp.pairs.row(0), None


# -- resolution ----------------------------------------------------------------------------
def _same_geometry(f: Fruit, g: Fruit) -> bool:
    return (f.box, f.orientation, f.stem, f.navel) == (g.box, g.orientation, g.stem, g.navel)


def _slot(draft: Sequence[Fruit], fruit: Fruit | None, min_iou: float, by_iou: bool) -> int | None:
    if fruit is None or not draft:
        return None
    for i, f in enumerate(draft):
        if _same_geometry(f, fruit):
            return i
    if not by_iou:
        return None
    iou = iou_matrix([fruit.box.as_tuple()], [f.box.as_tuple() for f in draft])[0]
    best = int(np.argmax(iou))
    return best if iou[best] >= min_iou else None


def consensus_draft(project: Project, dispute: Dispute) -> list[Fruit]:
    """What a resolution edits: the consensus so far, else annotator A's revision."""
    head = project.head(dispute.image_id, CONSENSUS)
    if head is not None:
        return list(head.fruits)
    if dispute.a_revision_id is not None:
        return list(project.revision(dispute.a_revision_id).fruits)
    return []


def resolve(
    project: Project,
    dispute_id: int,
    decided_by: str,
    choice: Choice,
    comment: str,
    edited: Fruit | None = None,
) -> Revision:
    """Settle one dispute: take A's fruit, B's, or an edit (``edited`` None: no fruit).

    The consensus draft (``consensus_draft``) gets this fruit replaced, added or removed,
    and is written as the new consensus revision, author ``decided_by``, ``comment`` the
    reason. The other fruits stay as they are (A's until their own disputes are settled).
    """
    if choice not in ("a", "b", "edit"):
        raise ReviewError(f"choice = {choice!r}: take 'a', take 'b', or 'edit'")
    if not comment or not comment.strip():
        raise ReviewError("a resolution needs a comment: why this version (it goes into the audit log)")
    th = Thresholds.from_settings(project.settings)
    with project.db.write():
        d = project.dispute(dispute_id)
        if d.status != "open":
            raise ReviewError(f"dispute {dispute_id} is already {d.status}")
        _check_decider(project, d, decided_by)
        a_fruit, b_fruit = _fruit(d.detail.get("a_fruit")), _fruit(d.detail.get("b_fruit"))
        chosen = {"a": a_fruit, "b": b_fruit, "edit": edited}[choice]
        draft = consensus_draft(project, d)
        slot = _slot(draft, a_fruit, th.match_iou, by_iou=True)
        if slot is None:
            slot = _slot(draft, b_fruit, th.match_iou, by_iou=False)
        if chosen is not None:
            chosen = chosen.model_copy(update={"provenance": Provenance.consensus})
        if slot is None:
            if chosen is not None:
                draft.append(chosen)
        elif chosen is None:
            del draft[slot]
        else:
            draft[slot] = chosen
        why = f"dispute {dispute_id} ({d.cause}): took {'an edit' if choice == 'edit' else choice.upper()} — {comment.strip()}"
        return project.resolve_dispute(dispute_id, decided_by, draft, why)


def resolve_image(project: Project, image_id: int, decided_by: str, side: Literal["a", "b"], comment: str) -> Revision:
    """Settle every open dispute of an image at once by taking one side's whole annotation."""
    if not comment or not comment.strip():
        raise ReviewError("a resolution needs a comment: why this version (it goes into the audit log)")
    with project.db.write():
        open_ = project.disputes("open", image_id=image_id, limit=1)
        if not open_:
            raise ReviewError(f"image {image_id} has no open dispute")
        d = open_[0]
        _check_decider(project, d, decided_by)
        rid = d.a_revision_id if side == "a" else d.b_revision_id
        if rid is None:
            raise ReviewError(f"dispute {d.id} has no revision {side.upper()} to take (cross-verification: resolve per fruit)")
        fruits = [f.model_copy(update={"provenance": Provenance.consensus}) for f in project.revision(rid).fruits]
        why = f"image {image_id}: took {side.upper()}'s whole annotation — {comment.strip()}"
        return project.resolve_dispute(d.id, decided_by, fruits, why, close_image_disputes=True)


def _check_decider(project: Project, d: Dispute, decided_by: str) -> None:
    """Who may settle: with reviewers configured (the ``reviewers`` setting, or accounts with the
    reviewer or admin role) only one of them, and never a party to the dispute; without any,
    anyone (a team of one)."""
    if not decided_by:
        raise ReviewError("a resolution must say who decided")
    reviewers = set(project.settings.reviewers) | set(project.reviewers())
    parties = {d.detail.get("a_annotator"), d.detail.get("b_annotator")} - {None}
    if not reviewers:
        return
    if decided_by not in reviewers:
        raise ReviewError(f"{decided_by!r} may not settle disputes here (reviewers: {', '.join(sorted(reviewers))})")
    if decided_by in parties:
        raise ReviewError(f"{decided_by!r} is a party to dispute {d.id} ({' vs '.join(sorted(parties))}) and may not "
                          "settle it; another reviewer must")