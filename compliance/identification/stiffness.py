"""Windowed impedance regression: per-axis stiffness and damping labels from (e, e_dot, f).

For every label time ``t`` (``out_hz`` apart) and axis ``i`` the trailing window ``W`` of
``window_s`` seconds of samples ending at ``t`` is fitted by

    min_u  sum_W (f - k e - d e_dot)^2 + lam (u - log k_prior)^2,   k = exp(u),  u in [log lo, log hi]

with ``d = 2 sqrt(k)`` (``damping="critical"``, the paper's text, unit mass) or ``d`` free in
``d_bounds`` (``damping="free"``, the authors' release; ``d`` is eliminated in closed form given
``k`` and clipped). The data term only needs six windowed sums (``See, Sed, Sdd, Sfe, Sfd, Sff``),
taken from cumulative sums, so every window of every axis is solved at once: a dense grid in
``u`` brackets the global minimum, bisection on ``dQ/du`` narrows the bracket and two Newton
steps inside it polish ``log k`` to ~1e-12.

:func:`fit_stiffness_reference` solves the same problem one window at a time with scipy directly
on the raw samples; it exists to check :func:`fit_stiffness` and is far too slow for datasets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "StiffnessFit",
    "fit_stiffness",
    "fit_stiffness_reference",
    "label_end_indices",
    "windowed_sums",
    "window_condition_number",
    "COND_CAP",
]

#: Condition numbers are capped here: beyond 1/eps the regressor is numerically singular.
COND_CAP = 1e16
_DAMPINGS = ("critical", "free")


@dataclass
class StiffnessFit:
    """Labels of :func:`fit_stiffness`, one row per label time.

    ``t`` (M,) s since the first sample (= ``end_index / fs``); ``end_index`` (M,) index of the
    last sample of each window; ``log_k`` (M, n_axes) natural log of stiffness (units of f / e);
    ``d`` (M, n_axes) damping (units of f / e_dot); ``cond`` (M, n_axes) 2-norm condition number
    of ``A^T A`` with ``A = [e, e_dot]`` over the window (capped at :data:`COND_CAP`).
    """

    t: np.ndarray
    end_index: np.ndarray
    log_k: np.ndarray
    d: np.ndarray
    cond: np.ndarray
    window: int
    fs: float
    damping: str

    @property
    def k(self) -> np.ndarray:
        """Stiffness (M, n_axes)."""
        return np.exp(self.log_k)


# -- input handling ----------------------------------------------------------------------------
def _as_2d(name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise ValueError(f"{name}: expected shape (N,) or (N, n_axes), found {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values, found {int(np.sum(~np.isfinite(a)))} non-finite")
    return a


def _per_axis(name: str, v, n_axes: int) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.ndim == 0:
        a = np.full(n_axes, float(a))
    if a.shape != (n_axes,):
        raise ValueError(f"{name}: expected a scalar or shape ({n_axes},), found {a.shape}")
    return a


def _parse_bounds(k_bounds, n_axes: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        lo, hi = k_bounds
    except (TypeError, ValueError):
        raise ValueError(f"k_bounds: expected a pair (lo, hi) of scalars or ({n_axes},) arrays, found {k_bounds!r}") from None
    lo = _per_axis("k_bounds[0]", lo, n_axes)
    hi = _per_axis("k_bounds[1]", hi, n_axes)
    if np.any(lo <= 0) or np.any(~np.isfinite(hi)):
        raise ValueError(f"k_bounds: expected 0 < lo and finite hi, found lo={lo}, hi={hi}")
    if np.any(hi <= lo):
        raise ValueError(f"k_bounds: expected lo < hi on every axis, found lo={lo}, hi={hi}")
    return lo, hi


def _check_common(e, e_dot, f, fs, window_s, out_hz, k_bounds, lam, k_prior, damping, d_bounds):
    e = _as_2d("e", e)
    e_dot = _as_2d("e_dot", e_dot)
    f = _as_2d("f", f)
    if e_dot.shape != e.shape or f.shape != e.shape:
        raise ValueError(f"e, e_dot, f: expected equal shapes, found {e.shape}, {e_dot.shape}, {f.shape}")
    if not (np.isfinite(fs) and fs > 0):
        raise ValueError(f"fs: expected a positive sample rate (Hz), found {fs!r}")
    if not (np.isfinite(out_hz) and 0 < out_hz <= fs):
        raise ValueError(f"out_hz: expected 0 < out_hz <= fs ({fs}), found {out_hz!r}")
    window = int(round(window_s * fs))
    if window < 2:
        raise ValueError(f"window_s: expected at least 2 samples at fs={fs}, found {window_s!r} s ({window} samples)")
    if window > e.shape[0]:
        raise ValueError(f"window_s: window of {window} samples is longer than the data ({e.shape[0]} samples)")
    if not (np.isfinite(lam) and lam >= 0):
        raise ValueError(f"lam: expected >= 0, found {lam!r}")
    if damping not in _DAMPINGS:
        raise ValueError(f"damping: expected one of {_DAMPINGS}, found {damping!r}")
    n_axes = e.shape[1]
    lo, hi = _parse_bounds(k_bounds, n_axes)
    if k_prior is None:
        u0 = 0.5 * (np.log(lo) + np.log(hi))
    else:
        kp = _per_axis("k_prior", k_prior, n_axes)
        if np.any(kp <= 0):
            raise ValueError(f"k_prior: expected > 0, found {kp}")
        u0 = np.log(kp)
    dlo, dhi = (float(v) for v in d_bounds)
    if not (0 <= dlo < dhi):
        raise ValueError(f"d_bounds: expected 0 <= lo < hi, found {d_bounds!r}")
    return e, e_dot, f, window, np.log(lo), np.log(hi), u0, dlo, dhi


def label_end_indices(n_samples: int, fs: float, window: int, out_hz: float) -> np.ndarray:
    """Indices (M,) of the last sample of each label window: ``window - 1 + round(m fs / out_hz)``."""
    step = fs / out_hz
    n = int(np.floor((n_samples - window) / step + 1e-9)) + 1
    idx = (window - 1) + np.floor(np.arange(n) * step + 0.5).astype(np.int64)
    return idx[idx <= n_samples - 1]


def windowed_sums(e: np.ndarray, e_dot: np.ndarray, f: np.ndarray, end: np.ndarray, window: int) -> dict[str, np.ndarray]:
    """Sums over each window (end - window, end] of the six products, each (M, n_axes)."""
    start = end + 1 - window
    out = {}
    for name, a, b in (("ee", e, e), ("ed", e, e_dot), ("dd", e_dot, e_dot),
                       ("fe", f, e), ("fd", f, e_dot), ("ff", f, f)):
        c = np.zeros((a.shape[0] + 1, a.shape[1]))
        np.cumsum(a * b, axis=0, out=c[1:])
        out[name] = c[end + 1] - c[start]
    return out


def window_condition_number(see: np.ndarray, sed: np.ndarray, sdd: np.ndarray) -> np.ndarray:
    """2-norm condition number of ``[[See, Sed], [Sed, Sdd]]`` (closed form), capped at COND_CAP."""
    half_tr = 0.5 * (see + sdd)
    rad = np.sqrt((0.5 * (see - sdd)) ** 2 + sed**2)
    lmax = half_tr + rad
    det = see * sdd - sed**2
    with np.errstate(divide="ignore", invalid="ignore"):
        lmin = np.where(lmax > 0, det / lmax, 0.0)
        cond = np.where(lmin > 0, lmax / lmin, COND_CAP)
    return np.minimum(cond, COND_CAP)


# -- vectorised solver -------------------------------------------------------------------------
def _damping_of(k, S, damping, dlo, dhi):
    if damping == "critical":
        return 2.0 * np.sqrt(k)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(S["dd"] > 0, (S["fd"] - k * S["ed"]) / S["dd"], dlo)
    return np.clip(d, dlo, dhi)


def _objective(u, S, u0, lam, damping, dlo, dhi):
    k = np.exp(u)
    d = _damping_of(k, S, damping, dlo, dhi)
    return (S["ff"] - 2 * k * S["fe"] - 2 * d * S["fd"] + k * k * S["ee"] + 2 * k * d * S["ed"]
            + d * d * S["dd"] + lam * (u - u0) ** 2)


def _gradient(u, S, u0, lam, damping, dlo, dhi):
    k = np.exp(u)
    d = _damping_of(k, S, damping, dlo, dhi)
    g = 2 * k * (k * S["ee"] + d * S["ed"] - S["fe"]) + 2 * lam * (u - u0)
    if damping == "critical":  # dd/du = d / 2; for free damping dQ/dd = 0 or d is clipped
        g = g + d * (k * S["ed"] + d * S["dd"] - S["fd"])
    return g


def _curvature(u, S, lam, damping, dlo, dhi):
    """d^2 Q / du^2 of the profile objective (for the Newton polish)."""
    k = np.exp(u)
    if damping == "critical":
        d = 2.0 * np.sqrt(k)  # dk/du = k, dd/du = d / 2
        r_k = k * S["ee"] + d * S["ed"] - S["fe"]
        r_d = k * S["ed"] + d * S["dd"] - S["fd"]
        return (2 * k * r_k + 2 * k * (k * S["ee"] + 0.5 * d * S["ed"])
                + 0.5 * d * r_d + d * (k * S["ed"] + 0.5 * d * S["dd"]) + 2 * lam)
    with np.errstate(divide="ignore", invalid="ignore"):
        raw = np.where(S["dd"] > 0, (S["fd"] - k * S["ed"]) / S["dd"], dlo)
        d_u = np.where((raw > dlo) & (raw < dhi), -k * S["ed"] / S["dd"], 0.0)
    d = np.clip(raw, dlo, dhi)
    return 2 * k * (k * S["ee"] + d * S["ed"] - S["fe"]) + 2 * k * (k * S["ee"] + d_u * S["ed"]) + 2 * lam


_ORDER = ("ff", "fe", "fd", "ee", "ed", "dd")


def _grid_objective(S, grid, u0, lam, damping, dlo, dhi):
    """Objective (M, n, G) on the grid (n, G)."""
    if damping == "critical":
        # Q is linear in the six sums for a fixed k: one small matrix product per axis.
        k = np.exp(grid)
        d = 2.0 * np.sqrt(k)
        C = np.stack([np.ones_like(k), -2 * k, -2 * d, k * k, 2 * k * d, d * d], axis=1)  # (n, 6, G)
        St = np.stack([S[key] for key in _ORDER], axis=-1).transpose(1, 0, 2)  # (n, M, 6)
        q = np.matmul(St, C).transpose(1, 0, 2)  # (M, n, G)
        return q + (lam * (grid - u0[:, None]) ** 2)[None]
    Sg = {key: v[..., None] for key, v in S.items()}
    return _objective(grid[None], Sg, u0[None, :, None], lam, damping, dlo, dhi)


def _solve_u(S, lo_u, hi_u, u0, lam, damping, dlo, dhi, n_grid, n_iter, n_newton=2):
    """Global minimiser of the profile objective in u for every (window, axis); shapes (M, n)."""
    M, n = S["ee"].shape
    frac = np.linspace(0.0, 1.0, n_grid)
    grid = lo_u[:, None] + (hi_u - lo_u)[:, None] * frac  # (n, G)
    j = np.argmin(_grid_objective(S, grid, u0, lam, damping, dlo, dhi), axis=-1)
    step = (hi_u - lo_u)[None, :] / (n_grid - 1)
    a = lo_u[None, :] + np.maximum(j - 1, 0) * step
    b = lo_u[None, :] + np.minimum(j + 1, n_grid - 1) * step
    u0b = np.broadcast_to(u0, (M, n))
    # Bisection on the sign of dQ/du narrows the bracket around the stationary point (or the
    # bound when the objective is monotone there), then Newton steps inside it polish.
    for _ in range(n_iter):
        mid = 0.5 * (a + b)
        pos = _gradient(mid, S, u0b, lam, damping, dlo, dhi) > 0
        b = np.where(pos, mid, b)
        a = np.where(pos, a, mid)
    u = 0.5 * (a + b)
    for _ in range(n_newton):
        g = _gradient(u, S, u0b, lam, damping, dlo, dhi)
        h = _curvature(u, S, lam, damping, dlo, dhi)
        with np.errstate(divide="ignore", invalid="ignore"):
            un = u - g / h
        ok = (h > 0) & (un >= a) & (un <= b)
        u = np.where(ok, un, u)
    # Bound-active labels sit exactly on the bound.
    lo_b, hi_b = np.broadcast_to(lo_u, (M, n)), np.broadcast_to(hi_u, (M, n))
    at_lo = (j == 0) & (_gradient(lo_b, S, u0b, lam, damping, dlo, dhi) >= 0)
    at_hi = (j == n_grid - 1) & (_gradient(hi_b, S, u0b, lam, damping, dlo, dhi) <= 0)
    u = np.where(at_lo, lo_b, np.where(at_hi, hi_b, u))
    # Safeguard against a stationary point that is not the bracket's minimum.
    u_grid = lo_u[None, :] + j * step
    worse = _objective(u, S, u0b, lam, damping, dlo, dhi) > _objective(u_grid, S, u0b, lam, damping, dlo, dhi)
    return np.clip(np.where(worse, u_grid, u), lo_u, hi_u)


def fit_stiffness(
    e: np.ndarray,
    e_dot: np.ndarray,
    f: np.ndarray,
    *,
    fs: float,
    window_s: float = 0.3,
    out_hz: float = 30.0,
    k_bounds,
    lam: float = 0.1,
    k_prior=None,
    damping: str = "critical",
    d_bounds: tuple[float, float] = (0.0, 500.0),
    n_grid: int = 48,
    n_iter: int = 16,
    chunk: int = 8192,
) -> StiffnessFit:
    """Per-axis stiffness/damping on trailing windows, all windows solved at once.

    Args:
        e: displacement ``x_eq - x`` (N, n_axes) or (N,) (m or rad), sampled at ``fs``.
        e_dot: its rate (N, n_axes) (m/s or rad/s).
        f: wrench component along the same axes (N, n_axes) (N or N m).
        fs: sample rate (Hz). ``window_s``: window length (s). ``out_hz``: label rate (Hz).
        k_bounds: ``(lo, hi)``, scalars or (n_axes,) arrays, 0 < lo < hi.
        lam: weight of ``(log k - log k_prior)^2``. ``k_prior``: scalar or (n_axes,);
            default the log-midpoint ``sqrt(lo hi)`` of the bounds.
        damping: ``"critical"`` (``d = 2 sqrt(k)``) or ``"free"`` (``d`` in ``d_bounds``).
        n_grid, n_iter: grid points bracketing the minimum and bisection steps narrowing it
            (two Newton steps then polish to ~1e-12).
        chunk: windows solved per block (bounds memory to ~chunk * n_axes * n_grid doubles).

    Returns:
        :class:`StiffnessFit` with M = number of full windows at ``out_hz``.
    """
    e, e_dot, f, window, lo_u, hi_u, u0, dlo, dhi = _check_common(
        e, e_dot, f, fs, window_s, out_hz, k_bounds, lam, k_prior, damping, d_bounds)
    if n_grid < 3 or n_iter < 1:
        raise ValueError(f"n_grid, n_iter: expected >= 3 and >= 1, found {n_grid}, {n_iter}")
    end = label_end_indices(e.shape[0], fs, window, out_hz)
    S = windowed_sums(e, e_dot, f, end, window)
    u = np.empty_like(S["ee"])
    for s in range(0, end.shape[0], chunk):
        block = {key: v[s:s + chunk] for key, v in S.items()}
        u[s:s + chunk] = _solve_u(block, lo_u, hi_u, u0, float(lam), damping, dlo, dhi, n_grid, n_iter)
    d = _damping_of(np.exp(u), S, damping, dlo, dhi)
    cond = window_condition_number(S["ee"], S["ed"], S["dd"])
    return StiffnessFit(t=end / fs, end_index=end, log_k=u, d=d, cond=cond, window=window, fs=float(fs),
                        damping=damping)


# -- slow reference ----------------------------------------------------------------------------
def fit_stiffness_reference(
    e: np.ndarray,
    e_dot: np.ndarray,
    f: np.ndarray,
    *,
    fs: float,
    window_s: float = 0.3,
    out_hz: float = 30.0,
    k_bounds,
    lam: float = 0.1,
    k_prior=None,
    damping: str = "critical",
    d_bounds: tuple[float, float] = (0.0, 500.0),
) -> StiffnessFit:
    """The same fit as :func:`fit_stiffness`, one scipy solve per window and axis on raw samples.

    Critical damping: a 25-point scan of the objective, then ``minimize_scalar(method="bounded")``
    on the bracket around the best point. Free damping: ``minimize(method="L-BFGS-B")`` jointly
    over ``(log k, d / 100)`` with bounds and the analytic gradient, started from the best point
    of a coarse 2-D scan. The condition number is ``np.linalg.cond(A.T @ A)``.
    """
    from scipy.optimize import minimize, minimize_scalar

    e, e_dot, f, window, lo_u, hi_u, u0, dlo, dhi = _check_common(
        e, e_dot, f, fs, window_s, out_hz, k_bounds, lam, k_prior, damping, d_bounds)
    end = label_end_indices(e.shape[0], fs, window, out_hz)
    M, n = end.shape[0], e.shape[1]
    log_k = np.empty((M, n))
    dd = np.empty((M, n))
    cond = np.empty((M, n))
    d_scale = 100.0
    for m, t_end in enumerate(end):
        sl = slice(t_end + 1 - window, t_end + 1)
        for i in range(n):
            ew, vw, fw = e[sl, i], e_dot[sl, i], f[sl, i]
            A = np.stack([ew, vw], axis=1)
            with np.errstate(divide="ignore", invalid="ignore"):
                c = np.linalg.cond(A.T @ A)
            cond[m, i] = min(c, COND_CAP) if np.isfinite(c) else COND_CAP
            if damping == "critical":
                def obj(u, ew=ew, vw=vw, fw=fw, i=i):
                    k = np.exp(u)
                    r = fw - k * ew - 2.0 * np.sqrt(k) * vw
                    return float(r @ r + lam * (u - u0[i]) ** 2)

                scan = np.linspace(lo_u[i], hi_u[i], 25)
                j = int(np.argmin([obj(x) for x in scan]))
                a, b = scan[max(j - 1, 0)], scan[min(j + 1, 24)]
                res = minimize_scalar(obj, bounds=(a, b), method="bounded", options={"xatol": 1e-11})
                cands = [(res.fun, res.x), (obj(lo_u[i]), lo_u[i]), (obj(hi_u[i]), hi_u[i])]
                u_best = min(cands)[1]
                log_k[m, i] = u_best
                dd[m, i] = 2.0 * np.sqrt(np.exp(u_best))
            else:
                def obj2(x, ew=ew, vw=vw, fw=fw, i=i):
                    u, dv = x[0], x[1] * d_scale
                    k = np.exp(u)
                    r = fw - k * ew - dv * vw
                    val = r @ r + lam * (u - u0[i]) ** 2
                    grad = np.array([-2.0 * k * (r @ ew) + 2.0 * lam * (u - u0[i]), -2.0 * d_scale * (r @ vw)])
                    return float(val), grad

                us = np.linspace(lo_u[i], hi_u[i], 17)
                ds = np.linspace(dlo, dhi, 17) / d_scale
                best = min((obj2(np.array([a, b]))[0], a, b) for a in us for b in ds)
                res = minimize(obj2, x0=np.array(best[1:]), jac=True, method="L-BFGS-B",
                               bounds=[(lo_u[i], hi_u[i]), (dlo / d_scale, dhi / d_scale)],
                               options={"ftol": 1e-16, "gtol": 1e-12, "maxiter": 2000, "maxcor": 20})
                log_k[m, i] = res.x[0]
                dd[m, i] = res.x[1] * d_scale
    return StiffnessFit(t=end / fs, end_index=end, log_k=log_k, d=dd, cond=cond, window=window, fs=float(fs),
                        damping=damping)
