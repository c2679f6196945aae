"""Cohen's κ, vectorised over groups (one κ per annotator pair in one pass).

κ = (p_o − p_e) / (1 − p_e), p_o the observed agreement and p_e the agreement expected
from each rater's marginal frequencies. When p_e = 1 (both raters used one and the same
category for everything) κ is 0/0: undefined, reported as NaN, never as 1.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def confusion(a: ArrayLike, b: ArrayLike, n_categories: int, groups: ArrayLike | None = None, n_groups: int | None = None) -> NDArray[np.int64]:
    """G×K×K counts: [g, i, j] = items of group g rated i by A and j by B."""
    a = np.asarray(a, np.int64).ravel()
    b = np.asarray(b, np.int64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"two raters need the same items ({a.size} vs {b.size} ratings)")
    k = int(n_categories)
    if a.size and (a.min() < 0 or b.min() < 0 or a.max() >= k or b.max() >= k):
        raise ValueError(f"ratings must be category codes in [0, {k})")
    g = np.zeros(a.size, np.int64) if groups is None else np.asarray(groups, np.int64).ravel()
    ng = int(n_groups if n_groups is not None else (g.max() + 1 if g.size else 1))
    flat = np.bincount((g * k + a) * k + b, minlength=ng * k * k)
    return flat.reshape(ng, k, k)


def kappa_from_confusion(cm: ArrayLike) -> NDArray[np.float64]:
    """κ of each K×K confusion matrix in a (…, K, K) stack; NaN where undefined."""
    cm = np.asarray(cm, np.float64)
    n = cm.sum(axis=(-2, -1))
    with np.errstate(invalid="ignore", divide="ignore"):
        po = np.trace(cm, axis1=-2, axis2=-1) / n
        pe = (cm.sum(-1) * cm.sum(-2)).sum(-1) / (n * n)
        kappa = (po - pe) / (1.0 - pe)
    return np.where((n > 0) & (pe < 1.0 - 1e-12), kappa, np.nan)


def cohen_kappa(a: ArrayLike, b: ArrayLike, n_categories: int, groups: ArrayLike | None = None, n_groups: int | None = None) -> NDArray[np.float64] | float:
    """κ between raters ``a`` and ``b`` (category codes); one value per group if ``groups``."""
    cm = confusion(a, b, n_categories, groups, n_groups)
    k = kappa_from_confusion(cm)
    return float(k[0]) if groups is None else k
