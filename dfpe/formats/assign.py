"""Assigning flat keypoints to boxes (LabelMe stores shapes flat, DESIGN §5).

A stem or navel belongs to a box that contains it; a point that no box contains may go to a
box it lies within the keypoint rule's tolerance of (:mod:`dfpe.keypoints`). Where boxes overlap, a point may lie in
several; then the whole cluster of overlapping boxes is solved at once, one stem and one
navel per box at most, minimising

* 10 for every point left unassigned (every point is used if containment allows it), plus
* per box with both keypoints: |midpoint(stem, navel) − box centre| / box diagonal, and
* per box with one keypoint: 0.25.

The midpoint cue is the geometry itself: a fruit's silhouette is centred on its box and the
stem and navel project symmetrically about that centre (DESIGN §4), so the right pairing of
two overlapping fruits puts each pair's midpoint on its own box's centre, whichever fruit is
in front. Small clusters are solved exactly (every stem assignment enumerated, the navels
then by ``scipy.optimize.linear_sum_assignment``); big ones by alternating linear
assignments from a deterministic start. Every point that lay in more than one box, and every
close call, is reported.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from dfpe.formats.assign_small import (BRUTE_FORCE_LIMIT, CLOSE_CALL, SINGLE_COST, SMALL_PROBLEM,  # noqa: F401
                                       UNASSIGNED_COST, _best_joint, _injective_maps, box_clusters, solve_small)

#: Clusters with more stem assignments than this are solved approximately (and say so).
MAX_ENUMERATION = 4096
_FORBIDDEN = 1e6


@dataclass
class Assignment:
    """Result for B boxes: the index of each box's stem / navel (−1: none), and the notes."""

    stem_of_box: NDArray[np.int64]
    navel_of_box: NDArray[np.int64]
    #: (kind, point index, reason, candidate boxes, chosen box or −1) for every point worth a word.
    notes: list[tuple[str, int, str, tuple[int, ...], int]] = field(default_factory=list)
    #: Clusters (as box index tuples) whose best assignment had a near-equal alternative.
    close_calls: list[tuple[tuple[int, ...], float]] = field(default_factory=list)
    #: Clusters solved by the approximate method.
    approximate: list[tuple[int, ...]] = field(default_factory=list)


def containment(points: NDArray[np.float64], boxes: NDArray[np.float64],
                tol: float | NDArray[np.float64]) -> NDArray[np.bool_]:
    """P×B: does box b (x1, y1, x2, y2) contain point p, within ``tol`` pixels (one number,
    or one per box)."""
    if len(points) == 0 or len(boxes) == 0:
        return np.zeros((len(points), len(boxes)), dtype=bool)
    x = points[:, 0:1]
    y = points[:, 1:2]
    t = np.broadcast_to(np.asarray(tol, dtype=np.float64), (len(boxes),))[None, :]
    return (
        (x >= boxes[None, :, 0] - t)
        & (x <= boxes[None, :, 2] + t)
        & (y >= boxes[None, :, 1] - t)
        & (y <= boxes[None, :, 3] + t)
    )


def _candidates(points: NDArray[np.float64], boxes: NDArray[np.float64], tol: NDArray[np.float64]) -> NDArray[np.bool_]:
    """P×B candidate boxes of each point: those that contain it, or where none does, those
    within ``tol`` of it (the tolerance mends a slip; it does not make a point that lies
    inside one fruit ambiguous with the fruit beside it)."""
    strict = containment(points, boxes, 0.0)
    return np.where(strict.any(axis=1, keepdims=True), strict, containment(points, boxes, tol))


def _pair_cost(stems: NDArray[np.float64], navels: NDArray[np.float64], boxes: NDArray[np.float64]) -> NDArray[np.float64]:
    """S×N×B midpoint cost (normalised by each box's diagonal)."""
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2.0
    diag = np.hypot(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
    mid = (stems[:, None, None, :] + navels[None, :, None, :]) / 2.0
    return np.hypot(*(mid - centre[None, None]).transpose(3, 0, 1, 2)) / diag[None, None, :]


class _Cluster:
    """One connected cluster: local boxes, stems and navels with their costs."""

    def __init__(self, boxes: list[int], stems: list[int], navels: list[int], cs: NDArray[np.bool_],
                 cn: NDArray[np.bool_], pair: NDArray[np.float64]) -> None:
        self.boxes, self.stems, self.navels = boxes, stems, navels
        self.cs = cs[stems][:, boxes]  # local S×B containment
        self.cn = cn[navels][:, boxes]
        self.pair = (pair[stems][:, navels][:, :, boxes] if stems and navels
                     else np.zeros((len(stems), len(navels), len(boxes))))

    def brute_force(self) -> tuple[NDArray[np.int64], NDArray[np.int64], float, float] | None:
        """Exact over every (stem, navel) assignment in plain Python — cheapest for the small
        clusters real images have; None when the cluster is too big for it."""
        nb = len(self.boxes)
        s_choices = [[b for b in range(nb) if row[b]] + [-1] for row in self.cs.tolist()]
        n_choices = [[b for b in range(nb) if row[b]] + [-1] for row in self.cn.tolist()]
        total = 1
        for ch in s_choices + n_choices:
            total *= len(ch)
        if total > BRUTE_FORCE_LIMIT:
            return None

        best, second = _best_joint(s_choices, n_choices, nb, self.pair.tolist())
        return (np.array(best[1], dtype=np.int64), np.array(best[2], dtype=np.int64), float(best[0]), float(second))

    def _best_second(self, fixed: NDArray[np.int64], free_c: NDArray[np.bool_],
                     cost_with: NDArray[np.float64]) -> tuple[float, NDArray[np.int64]]:
        """Optimal assignment of the free kind given the fixed kind's per-box choice.

        ``fixed[b]`` is the local index of the fixed-kind point in box b or −1;
        ``cost_with[f, g, b]`` is the pair cost when fixed point f and free point g share box b.
        Returns (total cost, free point index per box).
        """
        from scipy.optimize import linear_sum_assignment

        nb = len(self.boxes)
        ng = free_c.shape[0]
        has = fixed >= 0
        base = SINGLE_COST * int(has.sum())
        out = np.full(nb, -1, dtype=np.int64)
        if ng == 0:
            return base, out
        c = np.where(has[None, :], 0.0, SINGLE_COST) + np.zeros((ng, nb))
        if has.any():
            bi = np.nonzero(has)[0]
            c[:, bi] = cost_with[fixed[bi], :, bi].T - SINGLE_COST
        c = np.where(free_c, c, _FORBIDDEN)
        full = np.concatenate([c, np.full((ng, ng), UNASSIGNED_COST)], axis=1)
        rows, cols = linear_sum_assignment(full)
        total = base + float(full[rows, cols].sum())
        for r, k in zip(rows, cols):
            if k < nb:
                out[k] = r
        return total, out

    def _stem_choices(self) -> list[list[int]]:
        return [[int(b) for b in np.nonzero(self.cs[i])[0]] + [-1] for i in range(len(self.stems))]

    def solve(self) -> tuple[NDArray[np.int64], NDArray[np.int64], float, float, bool]:
        """(stem per box, navel per box, best cost, second-best cost or inf, exact?)."""
        nb = len(self.boxes)
        brute = self.brute_force()
        if brute is not None:
            return (*brute, True)
        choices = self._stem_choices()
        count = 1
        for ch in choices:
            count *= len(ch)
        if count <= MAX_ENUMERATION:
            best: tuple[float, NDArray[np.int64], NDArray[np.int64]] | None = None
            second = np.inf
            for combo in itertools.product(*choices):
                used = [b for b in combo if b >= 0]
                if len(used) != len(set(used)):
                    continue
                stem_of = np.full(nb, -1, dtype=np.int64)
                for i, b in enumerate(combo):
                    if b >= 0:
                        stem_of[b] = i
                unassigned = UNASSIGNED_COST * (len(combo) - len(used))
                cost, navel_of = self._best_second(stem_of, self.cn, self.pair)
                cost += unassigned
                if best is None or cost < best[0] - 1e-12:
                    if best is not None:
                        second = min(second, best[0])
                    best = (cost, stem_of, navel_of)
                else:
                    second = min(second, cost)
            assert best is not None
            return best[1], best[2], best[0], second, True
        # Approximate: alternate exact navel-given-stems and stem-given-navels assignments.
        pair_t = self.pair.transpose(1, 0, 2)
        _, stem_of = self._best_second(np.full(nb, -1, dtype=np.int64), self.cs, pair_t)
        navel_of = np.full(nb, -1, dtype=np.int64)
        prev = None
        for _ in range(20):
            _, navel_of = self._best_second(stem_of, self.cn, self.pair)
            _, stem_of = self._best_second(navel_of, self.cs, pair_t)
            state = (tuple(stem_of), tuple(navel_of))
            if state == prev:
                break
            prev = state
        return stem_of, navel_of, self.total(stem_of, navel_of), np.inf, False

    def total(self, stem_of: NDArray[np.int64], navel_of: NDArray[np.int64]) -> float:
        cost = UNASSIGNED_COST * (len(self.stems) - int((stem_of >= 0).sum()))
        cost += UNASSIGNED_COST * (len(self.navels) - int((navel_of >= 0).sum()))
        for b in range(len(self.boxes)):
            s, n = stem_of[b], navel_of[b]
            if s >= 0 and n >= 0:
                cost += float(self.pair[s, n, b])
            elif s >= 0 or n >= 0:
                cost += SINGLE_COST
        return cost


def _clusters(cs: NDArray[np.bool_], cn: NDArray[np.bool_]) -> list[tuple[list[int], list[int], list[int]]]:
    """Connected components of boxes linked by shared points, with their points."""
    return box_clusters(cs.shape[1], [np.flatnonzero(r).tolist() for r in cs], [np.flatnonzero(r).tolist() for r in cn])


def _assign_small(boxes: list[list[float]], stems: list[list[float]], navels: list[list[float]],
                  tol: list[float]) -> Assignment | None:
    """:func:`~dfpe.formats.assign_small.solve_small` as an :class:`Assignment`; None if a
    cluster is too big for brute force (then the numpy path runs)."""
    small = solve_small(boxes, stems, navels, tol, BRUTE_FORCE_LIMIT)
    if small is None:
        return None
    return Assignment(np.array(small.stem_of_box, dtype=np.int64), np.array(small.navel_of_box, dtype=np.int64),
                      small.notes, small.close_calls, small.approximate)


def assign_keypoints(boxes: NDArray[np.float64], stems: NDArray[np.float64], navels: NDArray[np.float64],
                     tol: float | NDArray[np.float64] | None = None, small_path: bool = True) -> Assignment:
    """Assign stems (S×2) and navels (N×2) to boxes (B×4, x1 y1 x2 y2).

    ``tol``: how far outside a box a point still counts as in it, in pixels (one number or
    one per box); default the keypoint rule's per-box tolerance (``dfpe.keypoints``).
    """
    from dfpe.keypoints import MIN_PX, FRACTION, tolerance_px

    if small_path:
        bl_, sl_, nl_ = (np.asarray(a, dtype=np.float64).reshape(-1, d).tolist()
                         for a, d in ((boxes, 4), (stems, 2), (navels, 2)))
        if len(bl_) * (len(sl_) + len(nl_)) <= SMALL_PROBLEM:
            if tol is None:  # the rule per box, in plain Python (numpy's call cost dominates here)
                tl = [max(MIN_PX, FRACTION * math.hypot(x2 - x1, y2 - y1)) for x1, y1, x2, y2 in bl_]
            else:
                tl = np.broadcast_to(np.asarray(tol, dtype=np.float64), (len(bl_),)).tolist()
            small = _assign_small(bl_, sl_, nl_, tl)
            if small is not None:
                return small
    nboxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    tol = tolerance_px(nboxes) if tol is None else np.broadcast_to(np.asarray(tol, dtype=np.float64), (len(nboxes),))
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    stems = np.asarray(stems, dtype=np.float64).reshape(-1, 2)
    navels = np.asarray(navels, dtype=np.float64).reshape(-1, 2)
    nb = len(boxes)
    cs = _candidates(stems, boxes, tol)
    cn = _candidates(navels, boxes, tol)
    result = Assignment(np.full(nb, -1, dtype=np.int64), np.full(nb, -1, dtype=np.int64))
    for kind, c in (("stem", cs), ("navel", cn)):
        for p in np.nonzero(~c.any(axis=1))[0]:
            result.notes.append((kind, int(p), "outside", (), -1))
    if nb == 0:
        return result
    # Fast path: every point in at most one box and no box with two of a kind (the usual file).
    if (cs.sum(axis=1) <= 1).all() and (cn.sum(axis=1) <= 1).all() and (cs.sum(axis=0) <= 1).all() \
            and (cn.sum(axis=0) <= 1).all():
        for p, b in zip(*np.nonzero(cs)):
            result.stem_of_box[b] = p
        for p, b in zip(*np.nonzero(cn)):
            result.navel_of_box[b] = p
        return result
    pair = _pair_cost(stems, navels, boxes) if len(stems) and len(navels) else np.zeros((len(stems), len(navels), nb))
    for bl, sl, nl in _clusters(cs, cn):
        if not sl and not nl:
            continue
        if len(bl) == 1 and len(sl) <= 1 and len(nl) <= 1:  # nothing to choose
            if sl:
                result.stem_of_box[bl[0]] = sl[0]
            if nl:
                result.navel_of_box[bl[0]] = nl[0]
            continue
        cl = _Cluster(bl, sl, nl, cs, cn, pair)
        stem_of, navel_of, best, second, exact = cl.solve()
        key = tuple(bl)
        if not exact:
            result.approximate.append(key)
        if len(bl) > 1 and second - best < CLOSE_CALL:
            result.close_calls.append((key, float(second - best)))
        for lb, b in enumerate(bl):
            if stem_of[lb] >= 0:
                result.stem_of_box[b] = sl[stem_of[lb]]
            if navel_of[lb] >= 0:
                result.navel_of_box[b] = nl[navel_of[lb]]
    for kind, c, of_box in (("stem", cs, result.stem_of_box), ("navel", cn, result.navel_of_box)):
        chosen = {int(p): b for b, p in enumerate(of_box) if p >= 0}
        for p in range(c.shape[0]):
            cand = tuple(int(b) for b in np.nonzero(c[p])[0])
            if not cand:
                continue
            got = chosen.get(p, -1)
            if got < 0:
                result.notes.append((kind, p, "unassigned", cand, -1))
            elif len(cand) > 1:
                result.notes.append((kind, p, "ambiguous", cand, got))
    return result
