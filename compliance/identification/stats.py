"""Small statistics for manner comparisons: geometric mean, Cohen's d, Mann-Whitney U."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GroupComparison", "cohens_d", "compare_groups", "geometric_mean", "mann_whitney"]


def _sample(name: str, x, min_n: int = 1) -> np.ndarray:
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.size < min_n:
        raise ValueError(f"{name}: expected at least {min_n} values, found {a.size}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values")
    return a


def geometric_mean(x) -> float:
    """``exp(mean(log x))`` of positive values (e.g. stiffness)."""
    a = _sample("x", x)
    if np.any(a <= 0):
        raise ValueError(f"x: expected positive values, found min {a.min():.6g}")
    return float(np.exp(np.mean(np.log(a))))


def cohens_d(a, b) -> float:
    """Cohen's d of ``a`` over ``b``: ``(mean a - mean b) / s_pooled``, pooled SD with ddof 1."""
    x, y = _sample("a", a, 2), _sample("b", b, 2)
    nx, ny = x.size, y.size
    sp = np.sqrt(((nx - 1) * x.var(ddof=1) + (ny - 1) * y.var(ddof=1)) / (nx + ny - 2))
    if sp == 0:
        raise ValueError("a, b: pooled standard deviation is zero; Cohen's d is undefined")
    return float((x.mean() - y.mean()) / sp)


def mann_whitney(a, b) -> tuple[float, float]:
    """Two-sided Mann-Whitney U test: ``(U of a, p)`` (scipy's default exact/asymptotic choice)."""
    from scipy.stats import mannwhitneyu

    x, y = _sample("a", a), _sample("b", b)
    r = mannwhitneyu(x, y, alternative="two-sided")
    return float(r.statistic), float(r.pvalue)


@dataclass(frozen=True)
class GroupComparison:
    """``a`` against ``b`` (e.g. firm against normal): means, Cohen's d, U and two-sided p."""

    n_a: int
    n_b: int
    mean_a: float
    mean_b: float
    cohens_d: float
    u: float
    p: float


def compare_groups(a, b) -> GroupComparison:
    x, y = _sample("a", a, 2), _sample("b", b, 2)
    u, p = mann_whitney(x, y)
    return GroupComparison(n_a=x.size, n_b=y.size, mean_a=float(x.mean()), mean_b=float(y.mean()),
                           cohens_d=cohens_d(x, y), u=u, p=p)
