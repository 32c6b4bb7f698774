"""Small statistics for manner comparisons: geometric mean, Cohen's d and its bootstrap interval,
Mann-Whitney U, the manner contrast."""

from __future__ import annotations

import numpy as np

__all__ = ["D_INTERVAL_RESAMPLES", "cohens_d", "cohens_d_interval", "contrast", "geometric_mean", "mann_whitney"]

#: Bootstrap resamples behind :func:`cohens_d_interval` (seeded: the same data give the same interval).
D_INTERVAL_RESAMPLES = 2000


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


def cohens_d_interval(a, b, *, level: float = 0.95, resamples: int = D_INTERVAL_RESAMPLES,
                      seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap interval ``(lo, hi)`` of :func:`cohens_d` at ``level``: each group resampled
    with replacement ``resamples`` times (seeded), resamples whose pooled SD is zero left out; NaNs when
    a group has under 2 values or fewer than half the resamples have a defined d. With 8 rollouts per
    manner the interval is wide: it says how far a d of one evaluation can be trusted."""
    x, y = _sample("a", a, 2), _sample("b", b, 2)
    if not 0.0 < level < 1.0:
        raise ValueError(f"level: expected in (0, 1), found {level}")
    if resamples < 1:
        raise ValueError(f"resamples: expected >= 1, found {resamples}")
    rng = np.random.default_rng(seed)
    xs = x[rng.integers(0, x.size, (resamples, x.size))]
    ys = y[rng.integers(0, y.size, (resamples, y.size))]
    nx, ny = x.size, y.size
    sp = np.sqrt(((nx - 1) * xs.var(axis=1, ddof=1) + (ny - 1) * ys.var(axis=1, ddof=1)) / (nx + ny - 2))
    ok = sp > 0
    if ok.sum() < 0.5 * resamples:
        return float("nan"), float("nan")
    d = (xs.mean(axis=1)[ok] - ys.mean(axis=1)[ok]) / sp[ok]
    lo, hi = np.percentile(d, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


def mann_whitney(a, b) -> tuple[float, float]:
    """Two-sided Mann-Whitney U test: ``(U of a, p)`` (scipy's default exact/asymptotic choice)."""
    from scipy.stats import mannwhitneyu

    x, y = _sample("a", a), _sample("b", b)
    r = mannwhitneyu(x, y, alternative="two-sided")
    return float(r.statistic), float(r.pvalue)


def contrast(firm, normal, *, log: bool) -> dict[str, float]:
    """The manner contrast, firmly vs normally: ``firmly``, ``normally`` (geometric means if ``log``,
    else arithmetic), ``n_firmly``, ``n_normally``, Cohen's ``d`` (on log values if ``log``; NaN under
    2 per group or at zero pooled SD) with its 95 % bootstrap interval ``d_lo``, ``d_hi``
    (:func:`cohens_d_interval`, NaN where d is) and the two-sided Mann-Whitney ``p`` (NaN with an empty
    group). ``firm``, ``normal``: 1-D samples, positive if ``log``."""
    a = np.asarray(firm, float).reshape(-1)
    b = np.asarray(normal, float).reshape(-1)
    if log and (np.any(a <= 0) or np.any(b <= 0)):
        raise ValueError("firm, normal: expected positive values with log=True")
    la, lb = (np.log(a), np.log(b)) if log else (a, b)
    back = np.exp if log else float
    res = {"firmly": float(back(la.mean())) if a.size else float("nan"),
           "normally": float(back(lb.mean())) if b.size else float("nan"),
           "n_firmly": int(a.size), "n_normally": int(b.size), "d": float("nan"), "d_lo": float("nan"),
           "d_hi": float("nan"), "p": float("nan")}
    # Round-off (a constant 300 N/m through exp/log and the rate limiter) must not read as an effect.
    la, lb = np.round(la, 9), np.round(lb, 9)
    if a.size >= 2 and b.size >= 2:
        try:
            res["d"] = cohens_d(la, lb)
            res["d_lo"], res["d_hi"] = cohens_d_interval(la, lb)
        except ValueError:  # zero pooled SD
            pass
    if a.size >= 1 and b.size >= 1:
        res["p"] = mann_whitney(la, lb)[1]
    return res
