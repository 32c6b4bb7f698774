"""Identifiability mask (paper Eq. 6): keep a label only where the data can support it.

Per axis ``i`` and label time ``t``::

    m_i(t) = cond(A^T A) < cond_max  and  |e_i(t)| > sigma_e,i  and  |f_i(t)| > sigma_f,i  and contact(t)

with ``A = [e_i, e_dot_i]`` over the label's window, ``e_i(t)``, ``f_i(t)`` the samples at the
label time, and ``contact(t)``: at least ``contact_min_frac`` of the window's samples have
``|f| > contact_force`` (``|f|`` the norm of the force part). Masked-out labels stay in the arrays
(finite) and are excluded through the mask, never imputed.

Beyond the paper, a fifth reason (``no_reversal``, in-plane axes only): the window must not
straddle a stroke reversal, where the follower's velocity along the axis changes sign
(:func:`stroke_reversal`). There the sliding friction flips before the displacement does, so
``f = k e + d e_dot`` does not hold across the window: measured on the simulated rig, about two
thirds of the in-plane labels that sat at a stiffness bound came from such windows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SIGMA_E_DEFAULT", "IdentifiabilityMask", "contact_fraction", "identifiability_mask", "stroke_reversal"]

#: Minimum displacement (1e-5 m translational, 1e-4 rad rotational) unless measured.
SIGMA_E_DEFAULT = np.array([1e-5, 1e-5, 1e-5, 1e-4, 1e-4, 1e-4])


@dataclass
class IdentifiabilityMask:
    """The mask (M, n_axes) bool and each of its conditions (same shape; ``contact`` broadcast)."""

    mask: np.ndarray
    cond_ok: np.ndarray
    e_ok: np.ndarray
    f_ok: np.ndarray
    contact: np.ndarray
    no_reversal: np.ndarray | None = None

    def coverage(self, within: np.ndarray | None = None) -> np.ndarray:
        """Fraction (n_axes,) of labels kept, optionally among rows selected by ``within`` (M,)."""
        m = self.mask if within is None else self.mask[np.asarray(within, dtype=bool)]
        return m.mean(0) if m.shape[0] else np.zeros(self.mask.shape[1])


def contact_fraction(force_norm: np.ndarray, end_index: np.ndarray, window: int, *,
                     contact_force: float = 2.0) -> np.ndarray:
    """Fraction (M,) of each window ``(end - window, end]`` with ``force_norm > contact_force``."""
    fn = np.asarray(force_norm, dtype=float).reshape(-1)
    end = np.asarray(end_index, dtype=np.int64)
    if end.size and (end.min() < window - 1 or end.max() >= fn.size):
        raise ValueError(f"end_index: expected values in [{window - 1}, {fn.size - 1}], "
                         f"found [{end.min()}, {end.max()}]")
    c = np.zeros(fn.size + 1)
    np.cumsum(fn > contact_force, out=c[1:])
    return (c[end + 1] - c[end + 1 - window]) / window


def stroke_reversal(velocity: np.ndarray, end_index: np.ndarray, window: int, *, speed: float = 0.005,
                    axes: tuple[int, ...] = (0, 1), n_axes: int = 6) -> np.ndarray:
    """(M, n_axes) bool: the window ``(end - window, end]`` holds samples moving faster than ``speed``
    (m/s) both ways along an axis of ``axes``; ``velocity`` (N, len >= max(axes) + 1) in the label frame."""
    v = np.asarray(velocity, dtype=float)
    end = np.asarray(end_index, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] <= max(axes):
        raise ValueError(f"velocity: expected shape (N, >= {max(axes) + 1}), found {v.shape}")
    if end.size and (end.min() < window - 1 or end.max() >= v.shape[0]):
        raise ValueError(f"end_index: expected values in [{window - 1}, {v.shape[0] - 1}], found [{end.min()}, {end.max()}]")
    out = np.zeros((end.size, n_axes), dtype=bool)
    for a in axes:
        counts = []
        for moving in (v[:, a] > speed, v[:, a] < -speed):
            c = np.zeros(v.shape[0] + 1)
            np.cumsum(moving, out=c[1:])
            counts.append(c[end + 1] - c[end + 1 - window])
        out[:, a] = (counts[0] > 0) & (counts[1] > 0)
    return out


def _per_axis(name, v, n):
    a = np.asarray(v, dtype=float)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"{name}: expected a scalar or shape ({n},), found {a.shape}")
    if np.any(a < 0) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values >= 0, found {a}")
    return a


def identifiability_mask(
    cond: np.ndarray,
    e_t: np.ndarray,
    f_t: np.ndarray,
    contact_frac: np.ndarray,
    *,
    sigma_e,
    sigma_f,
    cond_max: float = 1e3,
    contact_min_frac: float = 0.8,
    reversal: np.ndarray | None = None,
) -> IdentifiabilityMask:
    """Evaluate Eq. 6.

    Args:
        cond: window condition numbers (M, n_axes) (from :func:`fit_stiffness`).
        e_t, f_t: displacement and wrench (M, n_axes) at the label times, in the label frame.
        contact_frac: (M,) from :func:`contact_fraction`.
        sigma_e, sigma_f: thresholds, scalars or (n_axes,).
        reversal: (M, n_axes) bool from :func:`stroke_reversal` (None: the paper's four conditions).
    """
    cond = np.asarray(cond, dtype=float)
    e_t = np.asarray(e_t, dtype=float)
    f_t = np.asarray(f_t, dtype=float)
    cf = np.asarray(contact_frac, dtype=float).reshape(-1)
    if cond.ndim != 2:
        raise ValueError(f"cond: expected shape (M, n_axes), found {cond.shape}")
    M, n = cond.shape
    for name, a in (("e_t", e_t), ("f_t", f_t)):
        if a.shape != cond.shape:
            raise ValueError(f"{name}: expected shape {cond.shape} (as cond), found {a.shape}")
    if cf.shape != (M,):
        raise ValueError(f"contact_frac: expected shape ({M},), found {cf.shape}")
    se = _per_axis("sigma_e", sigma_e, n)
    sf = _per_axis("sigma_f", sigma_f, n)
    cond_ok = cond < cond_max
    e_ok = np.abs(e_t) > se
    f_ok = np.abs(f_t) > sf
    contact = np.broadcast_to((cf >= contact_min_frac)[:, None], (M, n)).copy()
    mask = cond_ok & e_ok & f_ok & contact
    no_reversal = None
    if reversal is not None:
        rev = np.asarray(reversal, dtype=bool)
        if rev.shape != (M, n):
            raise ValueError(f"reversal: expected shape ({M}, {n}), found {rev.shape}")
        no_reversal = ~rev
        mask &= no_reversal
    return IdentifiabilityMask(mask=mask, cond_ok=cond_ok, e_ok=e_ok, f_ok=f_ok, contact=contact,
                               no_reversal=no_reversal)
