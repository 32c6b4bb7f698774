"""Per-demonstration compliance labels: from leader/follower poses and a wrench to 30 Hz log K + mask.

Pipeline (arrays at the 1 kHz control rate):

1. ``e = x_eq - x_f`` with ``x_eq`` the leader TCP pose: position difference, and the rotation
   vector of ``R_l R_f^T`` (equal to ``R_f log(R_f^T R_l)``), both in the base frame;
   ``e_dot`` by central differences.
2. The contact frame from firm-contact follower positions (:func:`fit_contact_frame`), unless given.
3. ``e``, ``e_dot`` and the wrench rotated into the contact frame (forces and torques alike).
4. The windowed fit per axis (:func:`fit_stiffness`) and the identifiability mask (Eq. 6).

The noise floor ``sigma_f`` is measured per base axis; by default it is carried into the contact
frame as the standard deviation of independent per-axis noise, ``sqrt(R**2 @ sigma**2)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from compliance.control.rotations import pose6_from_pose7
from compliance.identification.contact_frame import ContactFrame, fit_contact_frame, rotate_wrench
from compliance.identification.mask import SIGMA_E_DEFAULT, contact_fraction, identifiability_mask, stroke_reversal
from compliance.identification.stiffness import fit_stiffness

__all__ = [
    "K_BOUNDS",
    "ComplianceLabels",
    "extract_labels",
    "labels_from_recording",
    "pose_error",
    "sample_rate",
]

#: Controller-realisable stiffness: 50..1500 N/m translational, 5..100 N m/rad rotational.
K_BOUNDS = (np.array([50.0, 50.0, 50.0, 5.0, 5.0, 5.0]), np.array([1500.0, 1500.0, 1500.0, 100.0, 100.0, 100.0]))


def pose_error(x_eq: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``x_eq - x`` (N, 6) for poses ``[p, rotvec]`` (N, 6): ``p_eq - p`` and ``log(R_eq R^T)``, base frame."""
    a = np.asarray(x_eq, dtype=float)
    b = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] != 6 or a.shape != b.shape:
        raise ValueError(f"x_eq, x: expected equal shapes (N, 6), found {a.shape}, {b.shape}")
    rot = (Rotation.from_rotvec(a[:, 3:]) * Rotation.from_rotvec(b[:, 3:]).inv()).as_rotvec()
    return np.hstack([a[:, :3] - b[:, :3], rot])


def sample_rate(t: np.ndarray, fs: float | None = None) -> float:
    """Sample rate (Hz) of uniformly sampled times ``t`` (N,); raises on gaps or a mismatch with ``fs``."""
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"t: expected shape (N >= 2,), found {t.shape}")
    dt = np.diff(t)
    step = float(np.median(dt))
    if step <= 0 or np.max(np.abs(dt - step)) > 0.25 * step:
        raise ValueError(f"t: expected uniform sampling, found steps in [{dt.min():.6g}, {dt.max():.6g}] s")
    rate = 1.0 / step
    if fs is not None and abs(rate - fs) > 1e-3 * fs:
        raise ValueError(f"fs: given {fs} Hz but t is sampled at {rate:.6g} Hz")
    return float(fs) if fs is not None else rate


@dataclass
class ComplianceLabels:
    """Labels of one demonstration at ``out_hz``.

    ``t`` (M,) s recording time of each label (= ``t_rec[frame_index]``); ``frame_index`` (M,) the
    1 kHz sample nearest the label time (the window's last sample); ``log_k`` (M, 6) ln of
    stiffness in the contact frame (N/m x3, N m/rad x3); ``d`` (M, 6) damping; ``cond`` (M, 6);
    ``mask`` (M, 6) bool; ``contact_R_base`` (3, 3); ``contact_origin`` (3,) m; ``planarity``;
    ``sigma_f`` (6,) the force thresholds used (contact frame); ``mask_terms`` each condition (M, 6).
    """

    t: np.ndarray
    frame_index: np.ndarray
    log_k: np.ndarray
    d: np.ndarray
    cond: np.ndarray
    mask: np.ndarray
    contact_R_base: np.ndarray
    contact_origin: np.ndarray
    planarity: float
    sigma_f: np.ndarray
    k_bounds: np.ndarray
    damping: str
    mask_terms: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def coverage(self) -> np.ndarray:
        """Fraction (6,) of labels kept by the mask."""
        return self.mask.mean(0) if self.mask.shape[0] else np.zeros(6)

    def at_bound(self, tol: float = 1e-6) -> np.ndarray:
        """(M, 6) bool: log K within ``tol`` of a stiffness bound, outside them, or not finite.

        The fit clips to the bounds, so a label at a bound is a fit that wanted to leave the range.
        """
        lo, hi = np.log(self.k_bounds[0]), np.log(self.k_bounds[1])
        with np.errstate(invalid="ignore"):
            return ~np.isfinite(self.log_k) | (self.log_k <= lo + tol) | (self.log_k >= hi - tol)

    def masked_out(self, term: str) -> ComplianceLabels:
        """A copy with every label masked and the failed condition ``term`` recorded in ``mask_terms``
        (e.g. ``"contact_frame"`` when the session has no contact plane to express the axes in)."""
        off = np.zeros_like(self.mask, dtype=bool)
        return dataclasses.replace(self, mask=off, mask_terms={**self.mask_terms, term: off.copy()})

    def to_dict(self) -> dict[str, np.ndarray]:
        out = {"t": self.t, "frame_index": self.frame_index, "log_k": self.log_k, "d": self.d,
               "cond": self.cond, "mask": self.mask, "contact_R_base": self.contact_R_base,
               "contact_origin": self.contact_origin, "planarity": np.array(self.planarity),
               "sigma_f": self.sigma_f, "k_bounds": self.k_bounds, "damping": np.array(self.damping)}
        out.update({f"mask_terms.{k}": v for k, v in self.mask_terms.items()})
        return out

    def save_npz(self, path: str | Path) -> None:
        np.savez_compressed(path, **self.to_dict())

    @classmethod
    def from_dict(cls, d) -> ComplianceLabels:
        terms = {k.split(".", 1)[1]: np.asarray(d[k]) for k in d if str(k).startswith("mask_terms.")}
        return cls(t=np.asarray(d["t"], float), frame_index=np.asarray(d["frame_index"], np.int64),
                   log_k=np.asarray(d["log_k"], float), d=np.asarray(d["d"], float),
                   cond=np.asarray(d["cond"], float), mask=np.asarray(d["mask"], bool),
                   contact_R_base=np.asarray(d["contact_R_base"], float),
                   contact_origin=np.asarray(d["contact_origin"], float), planarity=float(d["planarity"]),
                   sigma_f=np.asarray(d["sigma_f"], float), k_bounds=np.asarray(d["k_bounds"], float),
                   damping=str(d["damping"]), mask_terms=terms)

    @classmethod
    def load_npz(cls, path: str | Path) -> ComplianceLabels:
        with np.load(path) as z:
            return cls.from_dict({k: z[k] for k in z.files})


def extract_labels(
    t: np.ndarray,
    x_leader: np.ndarray,
    x_follower: np.ndarray,
    wrench: np.ndarray,
    *,
    sigma_f,
    sigma_f_frame: str = "base",
    contact_frame: ContactFrame | None = None,
    fs: float | None = None,
    window_s: float = 0.3,
    out_hz: float = 30.0,
    k_bounds=K_BOUNDS,
    lam: float = 0.1,
    k_prior=None,
    damping: str = "critical",
    sigma_e=SIGMA_E_DEFAULT,
    cond_max: float = 1e3,
    contact_force: float = 2.0,
    contact_min_frac: float = 0.8,
    firm_force: float = 8.0,
    max_planarity: float = 0.15,
    reversal_speed: float | None = 0.005,
) -> ComplianceLabels:
    """Labels of one demonstration from arrays.

    Args:
        t: sample times (N,) s, uniform (``fs`` inferred unless given).
        x_leader, x_follower: TCP poses ``[p, rotvec]`` (N, 6), base frame (m, rad).
        wrench: estimated tool-on-environment wrench (N, 6), base frame about the TCP (N, N m).
        sigma_f: per-axis force noise floor (6,) (N x3, N m x3), in ``sigma_f_frame``
            (``"base"``: rotated into the contact frame; ``"contact"``: used as is).
        contact_frame: a frame fitted elsewhere (e.g. pooled over a session); None fits one.
        reversal_speed: mask out in-plane labels whose window straddles a stroke reversal faster
            than this both ways (m/s, :func:`stroke_reversal`); None keeps the paper's mask.
        Others: see :func:`fit_stiffness`, :func:`identifiability_mask`, :func:`fit_contact_frame`.

    Raises:
        ContactFrameError: when no contact frame is given and none can be fitted.
    """
    rate = sample_rate(t, fs)
    t = np.asarray(t, dtype=float)
    n = t.shape[0]
    w = np.asarray(wrench, dtype=float)
    if w.shape != (n, 6):
        raise ValueError(f"wrench: expected shape ({n}, 6), found {w.shape}")
    if np.shape(x_leader) != (n, 6) or np.shape(x_follower) != (n, 6):
        raise ValueError(f"x_leader, x_follower: expected shape ({n}, 6), found {np.shape(x_leader)}, "
                         f"{np.shape(x_follower)}")
    if sigma_f_frame not in ("base", "contact"):
        raise ValueError(f"sigma_f_frame: expected 'base' or 'contact', found {sigma_f_frame!r}")
    sf = np.asarray(sigma_f, dtype=float)
    if sf.shape != (6,):
        raise ValueError(f"sigma_f: expected shape (6,), found {sf.shape}")
    xf = np.asarray(x_follower, dtype=float)
    if contact_frame is None:
        contact_frame = fit_contact_frame(xf[:, :3], w[:, :3], firm_force=firm_force, max_planarity=max_planarity)
    R = contact_frame.contact_R_base
    e_b = pose_error(x_leader, xf)
    e_dot_b = np.gradient(e_b, 1.0 / rate, axis=0)
    e_c = rotate_wrench(R, e_b)
    e_dot_c = rotate_wrench(R, e_dot_b)
    f_c = rotate_wrench(R, w)
    if sigma_f_frame == "base":
        R2 = R**2
        sf_c = np.concatenate([np.sqrt(R2 @ sf[:3] ** 2), np.sqrt(R2 @ sf[3:] ** 2)])
    else:
        sf_c = sf
    fit = fit_stiffness(e_c, e_dot_c, f_c, fs=rate, window_s=window_s, out_hz=out_hz, k_bounds=k_bounds,
                        lam=lam, k_prior=k_prior, damping=damping)
    end = fit.end_index
    frac = contact_fraction(np.linalg.norm(w[:, :3], axis=1), end, fit.window, contact_force=contact_force)
    reversal = None
    if reversal_speed is not None:
        v_c = np.gradient(xf[:, :3], 1.0 / rate, axis=0) @ R.T
        reversal = stroke_reversal(v_c, end, fit.window, speed=reversal_speed)
    im = identifiability_mask(fit.cond, e_c[end], f_c[end], frac, sigma_e=sigma_e, sigma_f=sf_c,
                              cond_max=cond_max, contact_min_frac=contact_min_frac, reversal=reversal)
    lo, hi = k_bounds
    kb = np.stack([np.broadcast_to(np.asarray(lo, float), (6,)), np.broadcast_to(np.asarray(hi, float), (6,))])
    return ComplianceLabels(
        t=t[end], frame_index=end.astype(np.int64), log_k=fit.log_k, d=fit.d, cond=fit.cond, mask=im.mask,
        contact_R_base=R.copy(), contact_origin=np.asarray(contact_frame.origin, float).copy(),
        planarity=float(contact_frame.planarity), sigma_f=sf_c, k_bounds=kb, damping=damping,
        mask_terms={"cond_ok": im.cond_ok, "e_ok": im.e_ok, "f_ok": im.f_ok, "contact": im.contact,
                    **({} if im.no_reversal is None else {"no_reversal": im.no_reversal})})


def labels_from_recording(
    recording,
    *,
    sigma_f,
    estimator=None,
    wrench: np.ndarray | None = None,
    wrench_source: str = "estimate",
    hold_s: float = 1.0,
    **kwargs,
) -> ComplianceLabels:
    """:func:`extract_labels` on a demonstration ``SessionRecording``.

    Poses from ``leader.pose`` / ``follower.pose`` (``[p, quat xyzw]``). The wrench is ``wrench``
    (N, 6) when given; otherwise ``wrench_source="estimate"`` runs ``estimator`` (a
    :class:`~compliance.identification.wrench.WrenchEstimator`) with the session bias from the
    initial hold, and ``"truth"`` uses the simulator's ``truth.contact_wrench`` (validation only).
    """
    from compliance.identification.wrench import estimate_wrench_from_recording

    if wrench is None:
        if wrench_source == "truth":
            wrench = recording["truth.contact_wrench"]
        elif wrench_source == "estimate":
            if estimator is None:
                raise ValueError("estimator: expected a WrenchEstimator when wrench_source='estimate' and no wrench is given")
            wrench = estimate_wrench_from_recording(recording, estimator, hold_s=hold_s).final
        else:
            raise ValueError(f"wrench_source: expected 'estimate' or 'truth', found {wrench_source!r}")
    t = np.asarray(recording.t, dtype=float)
    x_l, x_f = recording["leader.pose"], recording["follower.pose"]
    grid = uniform_grid(t)
    if grid is None:
        return extract_labels(t, pose6_from_pose7(x_l), pose6_from_pose7(x_f), wrench, sigma_f=sigma_f, **kwargs)
    # A real arm's clock skips cycles the host missed: fit on a uniform grid, then index the recording.
    labels = extract_labels(grid, pose6_from_pose7(resample_pose7(t, x_l, grid)),
                            pose6_from_pose7(resample_pose7(t, x_f, grid)), resample_linear(t, wrench, grid),
                            sigma_f=sigma_f, **kwargs)
    idx = nearest_index(t, labels.t)
    return dataclasses.replace(labels, t=t[idx], frame_index=idx.astype(np.int64))


def uniform_grid(t: np.ndarray, max_jitter: float = 0.25) -> np.ndarray | None:
    """None when ``t`` (N,) s is uniform within ``max_jitter`` of its median step; else the uniform
    grid (M,) at that median step spanning ``t`` (a recording whose clock skipped cycles)."""
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"t: expected shape (N >= 2,), found {t.shape}")
    dt = np.diff(t)
    step = float(np.median(dt))
    if not step > 0 or np.any(dt <= 0):
        raise ValueError(f"t: expected increasing times, found steps in [{dt.min():.6g}, {dt.max():.6g}] s")
    if np.max(np.abs(dt - step)) <= max_jitter * step:
        return None
    return t[0] + step * np.arange(int(np.floor((t[-1] - t[0]) / step + 1e-9)) + 1)


def resample_linear(t: np.ndarray, x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Columns of ``x`` (N, D) sampled at ``t`` (N,), linearly interpolated at ``grid`` (M,)."""
    x = np.asarray(x, dtype=float)
    return np.stack([np.interp(grid, t, x[:, j]) for j in range(x.shape[1])], axis=1)


def resample_pose7(t: np.ndarray, pose7: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Poses ``[p, quat xyzw]`` (N, 7) at ``t`` resampled at ``grid`` (M,): positions linearly, rotations by slerp."""
    from scipy.spatial.transform import Slerp

    pose7 = np.asarray(pose7, dtype=float)
    rot = Slerp(t, Rotation.from_quat(pose7[:, 3:]))(np.clip(grid, t[0], t[-1]))
    return np.hstack([resample_linear(t, pose7[:, :3], grid), rot.as_quat()])


def nearest_index(t: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Index (M,) of the sample of ``t`` (N,) nearest each of ``times`` (M,)."""
    j = np.clip(np.searchsorted(t, times), 1, len(t) - 1)
    return np.where(np.abs(t[j - 1] - times) <= np.abs(t[j] - times), j - 1, j)
