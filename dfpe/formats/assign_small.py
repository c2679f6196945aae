"""The keypoint assignment (:mod:`dfpe.formats.assign`) for a handful of fruits, in plain Python.

A LabelMe file holds a few fruits; numpy's per-call cost is most of the work there, and its
import alone is a tenth of a second of ``dfpe convert``'s start. This module is that
algorithm on lists, with no numpy: :func:`solve_small` gives the same assignment, notes and
close calls as :func:`dfpe.formats.assign.assign_keypoints` (tests/test_formats_assign.py),
or None when a cluster is too big to enumerate.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

UNASSIGNED_COST = 10.0
SINGLE_COST = 0.25
#: Alternative assignments within this much total cost of the best are reported as close calls.
CLOSE_CALL = 0.02
#: Clusters with at most this many joint (stem, navel) combinations are brute-forced exactly.
BRUTE_FORCE_LIMIT = 20_000
#: Inputs up to this many box–point pairs take the pure-Python path (numpy's per-call cost
#: dominates on a handful of fruits); both paths give identical assignments (tested).
SMALL_PROBLEM = 400

#: Memo of :func:`_injective_maps` for small choice patterns: a folder repeats the same few
#: (two overlapping fruits, each point in both) thousands of times.
_MAPS: dict[tuple[tuple[tuple[int, ...], ...], int], tuple[tuple[tuple[int, ...], int], ...]] = {}
_MEMO_COMBOS = 256
_MEMO_ENTRIES = 4096


def _enumerate_maps(choices: list[list[int]] | tuple[tuple[int, ...], ...],
                    n_boxes: int) -> list[tuple[tuple[int, ...], int]]:
    out = []
    for combo in itertools.product(*choices):
        used = [b for b in combo if b >= 0]
        if len(used) != len(set(used)):
            continue
        per_box = [-1] * n_boxes
        for i, b in enumerate(combo):
            if b >= 0:
                per_box[b] = i
        out.append((tuple(per_box), len(combo) - len(used)))
    return out


def _injective_maps(choices: list[list[int]], n_boxes: int) -> list[tuple[tuple[int, ...], int]] \
        | tuple[tuple[tuple[int, ...], int], ...]:
    """Every way to give each point one of its candidate boxes (−1: none) with no box taken
    twice, as (point index per box, number of points left unassigned); read-only."""
    combos = 1
    for ch in choices:
        combos *= len(ch)
    if combos > _MEMO_COMBOS:
        return _enumerate_maps(choices, n_boxes)
    key = (tuple(map(tuple, choices)), n_boxes)
    got = _MAPS.get(key)
    if got is None:
        got = tuple(_enumerate_maps(choices, n_boxes))
        if len(_MAPS) < _MEMO_ENTRIES:
            _MAPS[key] = got
    return got


def _best_joint(
    s_choices: list[list[int]], n_choices: list[list[int]], n_boxes: int, pair: list[list[list[float]]]
) -> tuple[tuple[float, tuple[int, ...], tuple[int, ...]], float]:
    """The cheapest joint (stem, navel) assignment by enumeration, and the runner-up's cost.

    ``pair[si][ni][b]``: the cost of stem ``si`` and navel ``ni`` both in box ``b``; a box
    with one of them costs SINGLE_COST, an unassigned point UNASSIGNED_COST.
    """
    best: tuple[float, tuple[int, ...], tuple[int, ...]] = (math.inf, (), ())
    second = math.inf
    s_maps = _injective_maps(s_choices, n_boxes)
    n_maps = _injective_maps(n_choices, n_boxes)
    # Every box costs at most `top`, so a joint assignment leaving a point more unassigned
    # than the fewest possible costs more than every one that does not, by more than a
    # close call: it can be neither the best nor a runner-up worth a word. Leaving those
    # out keeps the best (found first in the same order) and any runner-up within
    # CLOSE_CALL, bit for bit; only a far runner-up's cost, never reported, may differ.
    top = max([SINGLE_COST, *(c for per_navel in pair for per_box in per_navel for c in per_box)])
    if s_maps and n_maps and UNASSIGNED_COST - n_boxes * top > 5 * CLOSE_CALL:
        s_min = min(u for _, u in s_maps)
        n_min = min(u for _, u in n_maps)
        s_maps = [m for m in s_maps if m[1] == s_min]
        n_maps = [m for m in n_maps if m[1] == n_min]
    boxes = range(n_boxes)
    for s_box, s_un in s_maps:
        # Per box: the pair costs of its stem with each navel (None: no stem in it).
        rows = [pair[si] if si >= 0 else None for si in s_box]
        for n_box, n_un in n_maps:
            cost = UNASSIGNED_COST * (s_un + n_un)
            for b in boxes:  # the same additions in the same order as ever: the same float
                ni = n_box[b]
                row = rows[b]
                if row is not None:
                    cost += row[ni][b] if ni >= 0 else SINGLE_COST
                elif ni >= 0:
                    cost += SINGLE_COST
            if cost < best[0] - 1e-12:
                second = min(second, best[0])
                best = (cost, s_box, n_box)
            else:
                second = min(second, cost)
    return best, second


class SmallAssignment:
    """:class:`dfpe.formats.assign.Assignment` with lists for the per-box indices."""

    __slots__ = ("stem_of_box", "navel_of_box", "notes", "close_calls", "approximate")

    def __init__(self, nb: int) -> None:
        self.stem_of_box: list[int] = [-1] * nb
        self.navel_of_box: list[int] = [-1] * nb
        self.notes: list[tuple[str, int, str, tuple[int, ...], int]] = []
        self.close_calls: list[tuple[tuple[int, ...], float]] = []
        self.approximate: list[tuple[int, ...]] = []


def box_clusters(nb: int, stem_boxes: Sequence[Sequence[int]], navel_boxes: Sequence[Sequence[int]]
                 ) -> list[tuple[list[int], list[int], list[int]]]:
    """Connected components of ``nb`` boxes linked by points inside several of them, each
    with its stems and navels (``*_boxes[p]``: the boxes point p may go to), in order of
    their first box."""
    parent = list(range(nb))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for c in (*stem_boxes, *navel_boxes):
        for b in c[1:]:
            ra, rb = find(c[0]), find(b)
            if ra != rb:
                parent[rb] = ra
    clusters: dict[int, tuple[list[int], list[int], list[int]]] = {}
    for b in range(nb):
        clusters.setdefault(find(b), ([], [], []))[0].append(b)
    for kind, cand in ((1, stem_boxes), (2, navel_boxes)):
        for p, c in enumerate(cand):
            if c:
                clusters[find(c[0])][kind].append(p)
    return list(clusters.values())


def solve_small(boxes: list[list[float]] | list[tuple[float, float, float, float]],
                stems: list[list[float]], navels: list[list[float]], tol: list[float],
                limit: int = BRUTE_FORCE_LIMIT) -> SmallAssignment | None:
    """Assign stems and navels to boxes (x1, y1, x2, y2), ``tol`` pixels per box; None if a
    cluster has more than ``limit`` joint combinations (then the numpy path runs)."""
    nb = len(boxes)
    inside = [[b for b, (x1, y1, x2, y2) in enumerate(boxes) if x1 <= x <= x2 and y1 <= y <= y2]
              or [b for b, ((x1, y1, x2, y2), t) in enumerate(zip(boxes, tol))
                  if x1 - t <= x <= x2 + t and y1 - t <= y <= y2 + t] for x, y in stems + navels]
    ns = len(stems)
    s_in, n_in = inside[:ns], inside[ns:]
    result = SmallAssignment(nb)
    stem_of_box, navel_of_box = result.stem_of_box, result.navel_of_box
    for kind, cand in (("stem", s_in), ("navel", n_in)):
        for p, c in enumerate(cand):
            if not c:
                result.notes.append((kind, p, "outside", (), -1))
    clusters = box_clusters(nb, s_in, n_in)
    centre: list[tuple[float, float, float]] | None = None
    for bl, sl, nl in clusters:
        if not sl and not nl:
            continue
        if len(bl) == 1 and len(sl) <= 1 and len(nl) <= 1:  # nothing to choose
            if sl:
                stem_of_box[bl[0]] = sl[0]
            if nl:
                navel_of_box[bl[0]] = nl[0]
            continue
        local = {b: i for i, b in enumerate(bl)}
        s_choices = [[local[b] for b in s_in[p]] + [-1] for p in sl]
        n_choices = [[local[b] for b in n_in[p]] + [-1] for p in nl]
        total = 1
        for ch in s_choices + n_choices:
            total *= len(ch)
        if total > limit:
            return None
        k = len(bl)
        if centre is None:
            centre = [((x1 + x2) / 2.0, (y1 + y2) / 2.0, math.hypot(x2 - x1, y2 - y1)) for x1, y1, x2, y2 in boxes]
        cl = [centre[b] for b in bl]
        pair: list[list[list[float]]] = []
        for sp in sl:
            sx, sy = stems[sp]
            per_navel = []
            for npi in nl:
                nx, ny = navels[npi]
                mx, my = (sx + nx) / 2.0, (sy + ny) / 2.0
                per_navel.append([math.hypot(mx - cx, my - cy) / diag for cx, cy, diag in cl])
            pair.append(per_navel)
        best, second = _best_joint(s_choices, n_choices, k, pair)
        if k > 1 and second - best[0] < CLOSE_CALL:
            result.close_calls.append((tuple(bl), float(second - best[0])))
        for lb, b in enumerate(bl):
            if best[1][lb] >= 0:
                stem_of_box[b] = sl[best[1][lb]]
            if best[2][lb] >= 0:
                navel_of_box[b] = nl[best[2][lb]]
    for kind, cand, of_box in (("stem", s_in, stem_of_box), ("navel", n_in, navel_of_box)):
        chosen = {p: b for b, p in enumerate(of_box) if p >= 0}
        for p, c in enumerate(cand):
            if not c:
                continue
            got = chosen.get(p, -1)
            if got < 0:
                result.notes.append((kind, p, "unassigned", tuple(c), -1))
            elif len(c) > 1:
                result.notes.append((kind, p, "ambiguous", tuple(c), got))
    return result
