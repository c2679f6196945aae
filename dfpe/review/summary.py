"""The agreement summary of a project (DESIGN §7): per annotator pair, Cohen's κ for
orientation and visibility, distributions of IoU, OKS, keypoint distance, Δroll and Δyaw,
disputes by cause, and the images still waiting for their second pass.

Two sources of pairs, kept apart because they mean different things:

- ``blind``: two people labelled the image independently; fruits are matched (Hungarian on
  IoU) and every measure is a true inter-annotator agreement;
- ``cross``: a reviewer walked the first annotator's fruits (cross-verification); an
  agreed fruit counts as identical, a disputed one is compared with the reviewer's
  proposal. The reviewer saw A's work, so these figures are biased towards agreement.

Built from a handful of bulk queries and one vectorised comparison over the whole project.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dfpe.store import Project
from dfpe.store import review_queries as rq

from .agreement import confusion, kappa_from_confusion
from .arrays import KEYPOINTS, FruitArrays
from .causes import CAUSE_NAMES, Cause, cause_names
from .compare import Comparison, Thresholds, compare_batch, offsets_of
from .matching import REVIEW_SIGMAS

F64 = NDArray[np.float64]
#: The distributions reported per pair: (key, label, unit).
MEASURES: tuple[tuple[str, str, str], ...] = (
    ("iou", "box IoU", ""),
    ("oks", "OKS", ""),
    ("kp_dist_px", "keypoint distance", "px"),
    ("kp_dist_frac", "keypoint distance / box diagonal", ""),
    ("droll", "|Δroll|", "°"),
    ("dyaw", "Δyaw (B − A, same orientation)", "°"),
)


def describe(x: F64) -> dict[str, float | int | None]:
    """n, mean, min, p5, median, p95, max of the finite values."""
    x = np.asarray(x, np.float64).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"n": 0, "mean": None, "min": None, "p5": None, "median": None, "p95": None, "max": None}
    p5, med, p95 = np.percentile(x, [5, 50, 95])
    r = lambda v: round(float(v), 4)  # noqa: E731
    return {"n": int(x.size), "mean": r(x.mean()), "min": r(x.min()), "p5": r(p5), "median": r(med), "p95": r(p95), "max": r(x.max())}


#: |yaw| bins (degrees) for the Δyaw breakdown.
YAW_BINS: tuple[float, ...] = (0.0, 15.0, 30.0, 45.0, 60.0, 90.0)


def _dyaw_by_yaw(yaw_a: F64, dyaw: F64) -> dict[str, dict[str, Any]]:
    ya = np.abs(yaw_a)
    return {
        f"{lo:g}-{hi:g}": describe(np.abs(dyaw[(ya >= lo) & ((ya < hi) | (hi == YAW_BINS[-1]))]))
        for lo, hi in zip(YAW_BINS[:-1], YAW_BINS[1:])
    }


def _nan_none(v: float) -> float | None:
    return None if not np.isfinite(v) else round(float(v), 4)


@dataclass
class PairSummary:
    """One (mode, annotator A, annotator B) group."""

    mode: str
    a: str
    b: str
    images: int
    fruits_a: int
    fruits_b: int
    matched: int
    only_a: int
    only_b: int
    disputed_pairs: int
    kappa_orientation: float | None
    kappa_visibility: float | None
    agreement_orientation: float | None
    agreement_visibility: float | None
    confusion_orientation: list[list[int]]
    confusion_visibility: list[list[int]]
    stats: dict[str, dict[str, Any]]
    causes: dict[str, int]
    #: |Δyaw| by A's |yaw| (DESIGN §4.7: yaw is poorly determined near 0°, so expect more there).
    dyaw_by_yaw: dict[str, dict[str, Any]]
    #: Raw per-pair values for the plots (not in the JSON).
    values: dict[str, F64] = field(default_factory=dict, repr=False)

    @property
    def label(self) -> str:
        return f"{self.a} vs {self.b} ({self.mode})"

    def to_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "values"}
        d["label"] = self.label
        return d


@dataclass
class AgreementSummary:
    project: str
    generated_at: str
    thresholds: dict[str, float]
    oks_sigmas: list[float]
    images: int
    second_pass_selected: int
    awaiting_second_pass: int
    awaiting_paths: list[str]
    awaiting_by_annotator: dict[str, int]
    #: Of those awaiting: labelled by two people, waiting only for the blind comparison.
    awaiting_comparison: int
    pairs: list[PairSummary]
    disputes: dict[str, Any]
    verdicts: dict[str, dict[str, int]]
    #: One row per matched fruit pair (blind and cross), as columns, for the CSV.
    columns: dict[str, list[Any]] = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k not in ("pairs", "columns")}
        d["pairs"] = [p.to_dict() for p in self.pairs]
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, default=str)


@dataclass
class _Side:
    dicts: list[dict[str, Any]] = field(default_factory=list)
    counts: list[int] = field(default_factory=list)

    def add(self, fruits: list[dict[str, Any]]) -> None:
        self.dicts.extend(fruits)
        self.counts.append(len(fruits))

    def arrays(self) -> tuple[FruitArrays, NDArray[np.intp]]:
        return FruitArrays.from_dicts(self.dicts), offsets_of(self.counts)


def _ranges(starts: NDArray[np.intp], ends: NDArray[np.intp]) -> NDArray[np.intp]:
    """Concatenated ``arange(s, e)`` for each pair, vectorised."""
    counts = ends - starts
    total = int(counts.sum())
    return (np.repeat(starts - (np.cumsum(counts) - counts), counts) + np.arange(total)).astype(np.intp)


def _blind_items(project: Project) -> tuple[list[tuple[str, str, str]], list[int], list[str], Comparison | None, Thresholds | None]:
    """Every (image, annotator pair) with two independent human annotations."""
    heads = rq.double_annotated_heads(project, payload=False)
    by_image: dict[int, list[rq.HeadRow]] = defaultdict(list)
    for h in heads:
        by_image[h.image_id].append(h)
    groups: list[tuple[str, str, str]] = []
    item_group: list[int] = []
    item_path: list[str] = []
    gindex: dict[tuple[str, str, str], int] = {}
    rev_a: list[int] = []
    rev_b: list[int] = []
    for rows in by_image.values():
        rows.sort(key=lambda r: r.first_revision_id)  # who labelled first is A
        for i in range(len(rows)):
            for j in range(i + 1, len(rows)):
                key = ("blind", rows[i].annotator, rows[j].annotator)
                g = gindex.setdefault(key, len(gindex))
                if g == len(groups):
                    groups.append(key)
                item_group.append(g)
                item_path.append(rows[i].path)
                rev_a.append(rows[i].revision_id)
                rev_b.append(rows[j].revision_id)
    return groups, item_group, item_path, np.asarray(rev_a, np.int64), np.asarray(rev_b, np.int64)


def _side(table: dict[str, Any], revs: NDArray[np.int64]) -> tuple[FruitArrays, NDArray[np.intp]]:
    """The fruits of each revision in ``revs`` (in that order) and their offsets."""
    rid = table["revision_id"]
    starts = np.searchsorted(rid, revs, "left").astype(np.intp)
    ends = np.searchsorted(rid, revs, "right").astype(np.intp)
    return FruitArrays.from_table(table, _ranges(starts, ends)), offsets_of(ends - starts)


def _cross_items(project: Project):
    """Verdict pairs: (A's fruit, the reviewer's version) per reviewed fruit."""
    verdicts = rq.latest_verdicts(project)
    payloads: dict[int, list[dict[str, Any]]] = {}
    groups: list[tuple[str, str, str]] = []
    gindex: dict[tuple[str, str, str], int] = {}
    item_group: list[int] = []
    item_path: list[str] = []
    a, b = _Side(), _Side()
    only_a: dict[int, int] = defaultdict(int)
    only_b: dict[int, int] = defaultdict(int)
    images: dict[int, set[int]] = defaultdict(set)
    counts: dict[str, dict[str, int]] = defaultdict(lambda: {"agreed": 0, "disputed": 0})
    for v in verdicts:
        counts[v.reviewer][v.verdict] += 1
        key = ("cross", v.annotator, v.reviewer)
        g = gindex.setdefault(key, len(gindex))
        if g == len(groups):
            groups.append(key)
        images[g].add(v.image_id)
        fruits = payloads.setdefault(v.revision_id, json.loads(v.payload))
        fa = fruits[v.fruit_index] if v.fruit_index is not None and v.fruit_index < len(fruits) else None
        fb = fa if v.verdict == "agreed" else (json.loads(v.proposal) if v.proposal else None)
        if fa is None and fb is None:
            continue  # a whole-revision verdict without a proposal: no fruit to compare
        if fa is None:
            only_b[g] += 1
        elif fb is None:
            only_a[g] += 1
        else:
            item_group.append(g)
            item_path.append(v.path)
            a.add([fa])
            b.add([fb])
    return groups, item_group, item_path, a, b, only_a, only_b, images, dict(counts)


def _col(x: NDArray[np.float64]) -> list[float | None]:
    """A float column for CSV/JSON: rounded, NaN as None."""
    r = np.round(np.asarray(x, np.float64), 4)
    return [None if v != v else v for v in r.tolist()]


def _pair_columns(mode_groups: list[tuple[str, str, str]], comp: Comparison, item_group: NDArray[np.intp], item_path: list[str]) -> dict[str, list[Any]]:
    """One row per matched fruit pair, as columns (built vectorised)."""
    pm = comp.pairs
    g = item_group[pm.image] if len(pm) else np.empty(0, np.intp)
    labels = np.array([list(k) for k in mode_groups] or [["", "", ""]], dtype=object)
    paths = np.array(item_path or [""], dtype=object)
    cols: dict[str, list[Any]] = {
        "mode": labels[g, 0].tolist(), "a": labels[g, 1].tolist(), "b": labels[g, 2].tolist(),
        "image": paths[pm.image].tolist(),
        "a_index": (pm.a - comp.a_offsets[pm.image]).tolist(), "b_index": (pm.b - comp.b_offsets[pm.image]).tolist(),
        "iou": _col(pm.iou), "oks": _col(pm.oks),
    }
    for i, k in enumerate(KEYPOINTS):
        cols[f"{k}_dist_px"] = _col(pm.kp_dist_px[:, i])
    for i, k in enumerate(KEYPOINTS):
        cols[f"{k}_dist_frac"] = _col(pm.kp_dist_frac[:, i])
    orient = np.array(["back", "front"], dtype=object)
    cols["orientation_a"] = orient[comp.a_fruits.front[pm.a].astype(int)].tolist()
    cols["orientation_b"] = orient[comp.b_fruits.front[pm.b].astype(int)].tolist()
    for side, vis in (("a", pm.vis_a), ("b", pm.vis_b)):
        for i, k in enumerate(KEYPOINTS):
            cols[f"{k}_vis_{side}"] = vis[:, i].tolist()
    for name in ("roll_a", "roll_b", "droll", "yaw_a", "yaw_b", "dyaw"):
        cols[name] = _col(getattr(pm, name))
    cols["causes"] = [";".join(cause_names(m)) for m in pm.causes.tolist()]
    return cols


def _merge_columns(x: dict[str, list[Any]], y: dict[str, list[Any]]) -> dict[str, list[Any]]:
    return {k: x[k] + y[k] for k in x}


def _summarise(
    groups: list[tuple[str, str, str]],
    comp: Comparison,
    item_group: NDArray[np.intp],
    only_a: NDArray[np.int64],
    only_b: NDArray[np.int64],
    images: NDArray[np.int64],
    fruits_a: NDArray[np.int64],
    fruits_b: NDArray[np.int64],
) -> list[PairSummary]:
    """Per-group κ and distributions, vectorised over groups with bincount."""
    pm = comp.pairs
    ng = len(groups)
    g = item_group[pm.image] if len(pm) else np.empty(0, np.intp)
    cm_o = confusion(~comp.a_fruits.front[pm.a], ~comp.b_fruits.front[pm.b], 2, g, ng)  # 0 front, 1 back
    cm_v = confusion(pm.vis_a, pm.vis_b, 3, np.repeat(g, 2), ng)
    k_o, k_v = kappa_from_confusion(cm_o), kappa_from_confusion(cm_v)
    disputed = np.bincount(g[pm.disputed], minlength=ng)
    same = pm.orientation_agree
    out = []
    for k, (mode, a, b) in enumerate(groups):
        sel = g == k
        vals = {
            "iou": pm.iou[sel],
            "oks": pm.oks[sel],
            "kp_dist_px": pm.kp_dist_px[sel].ravel(),
            "kp_dist_frac": pm.kp_dist_frac[sel].ravel(),
            "droll": pm.droll[sel],
            "dyaw": pm.dyaw[sel & same],
        }
        masks = pm.causes[sel]
        causes = {name: int(((masks & int(Cause[name])) != 0).sum()) for name in CAUSE_NAMES}
        causes["missed_fruit"] += int(only_a[k] + only_b[k])
        n_o, n_v = cm_o[k].sum(), cm_v[k].sum()
        out.append(PairSummary(
            mode=mode, a=a, b=b, images=int(images[k]), fruits_a=int(fruits_a[k]), fruits_b=int(fruits_b[k]),
            matched=int(sel.sum()), only_a=int(only_a[k]), only_b=int(only_b[k]),
            disputed_pairs=int(disputed[k]),
            kappa_orientation=_nan_none(k_o[k]), kappa_visibility=_nan_none(k_v[k]),
            agreement_orientation=_nan_none(np.trace(cm_o[k]) / n_o) if n_o else None,
            agreement_visibility=_nan_none(np.trace(cm_v[k]) / n_v) if n_v else None,
            confusion_orientation=cm_o[k].tolist(), confusion_visibility=cm_v[k].tolist(),
            stats={key: describe(v) for key, v in vals.items()},
            dyaw_by_yaw=_dyaw_by_yaw(pm.yaw_a[sel & same], pm.dyaw[sel & same]),
            causes=causes, values=vals,
        ))
    return out


def _disputes_summary(project: Project) -> dict[str, Any]:
    counts = rq.dispute_cause_counts(project)
    by_cause: dict[str, dict[str, int]] = {c: {"open": 0, "resolved": 0} for c in CAUSE_NAMES}
    primary: dict[str, dict[str, int]] = {c: {"open": 0, "resolved": 0} for c in CAUSE_NAMES}
    by_pair: dict[str, dict[str, int]] = defaultdict(lambda: {"open": 0, "resolved": 0})
    for r in counts:
        table = primary if r["primary"] else by_cause
        table.setdefault(r["cause"], {"open": 0, "resolved": 0})[r["status"]] += r["count"]
        if r["primary"]:
            label = f"{r['a']} vs {r['b']} ({r['mode']})" if r["a"] else "other"
            by_pair[label][r["status"]] += r["count"]
    total_open = sum(v["open"] for v in primary.values())
    total_resolved = sum(v["resolved"] for v in primary.values())
    return {"open": total_open, "resolved": total_resolved, "superseded": rq.superseded_count(project),
            "by_cause": by_cause, "by_primary_cause": primary, "by_pair": dict(by_pair)}


def agreement_summary(project: Project, awaiting_limit: int = 200) -> AgreementSummary:
    """The whole project's agreement, as one object the CLI report and the app panel share."""
    settings = project.settings
    th = Thresholds.from_settings(settings)
    counts = project.status_counts()

    groups_b, ig_b, paths_b, rev_a, rev_b = _blind_items(project)
    table = rq.double_annotated_fruits(project)
    fa, oa = _side(table, rev_a)
    fb, ob = _side(table, rev_b)
    comp_b = compare_batch(fa, oa, fb, ob, th)
    ig_b_arr = np.asarray(ig_b, np.intp)
    nb = len(groups_b)
    mt = comp_b.matching
    pairs = _summarise(
        groups_b, comp_b, ig_b_arr,
        np.bincount(ig_b_arr[mt.a_only_image], minlength=nb), np.bincount(ig_b_arr[mt.b_only_image], minlength=nb),
        np.bincount(ig_b_arr, minlength=nb),
        np.bincount(ig_b_arr, weights=np.diff(oa), minlength=nb).astype(np.int64),
        np.bincount(ig_b_arr, weights=np.diff(ob), minlength=nb).astype(np.int64),
    )
    columns = _pair_columns(groups_b, comp_b, ig_b_arr, paths_b)

    groups_c, ig_c, paths_c, a_c, b_c, only_a, only_b, images_c, verdicts = _cross_items(project)
    if groups_c:
        forced = Thresholds(**{**th.__dict__, "match_iou": 0.0})  # a verdict names its fruit
        ca, oca = a_c.arrays()
        cb, ocb = b_c.arrays()
        comp_c = compare_batch(ca, oca, cb, ocb, forced)
        ig_c_arr = np.asarray(ig_c, np.intp)
        nc = len(groups_c)
        fruits_a = np.bincount(ig_c_arr, minlength=nc) + np.array([only_a[k] for k in range(nc)], np.int64)
        fruits_b = np.bincount(ig_c_arr, minlength=nc) + np.array([only_b[k] for k in range(nc)], np.int64)
        pairs += _summarise(
            groups_c, comp_c, ig_c_arr,
            np.array([only_a[k] for k in range(nc)], np.int64), np.array([only_b[k] for k in range(nc)], np.int64),
            np.array([len(images_c[k]) for k in range(nc)], np.int64), fruits_a, fruits_b,
        )
        columns = _merge_columns(columns, _pair_columns(groups_c, comp_c, ig_c_arr, paths_c))

    n_wait, wait_paths, wait_by, wait_compare = rq.awaiting_second_pass(project, awaiting_limit)
    return AgreementSummary(
        project=str(project.root),
        generated_at=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        thresholds={k: float(v) for k, v in th.__dict__.items()},
        oks_sigmas=[float(s) for s in REVIEW_SIGMAS],
        images=int(counts["images"]),
        second_pass_selected=int(counts["second_pass_selected"]),
        awaiting_second_pass=int(n_wait),
        awaiting_paths=wait_paths,
        awaiting_by_annotator=wait_by,
        awaiting_comparison=wait_compare,
        pairs=pairs,
        disputes=_disputes_summary(project),
        verdicts=verdicts,
        columns=columns,
    )
