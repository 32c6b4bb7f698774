"""Sensorless external wrench from joint torques, its bias models and its noise floor.

Stages (each (N, 6), ``[fx, fy, fz, tx, ty, tz]`` in the base frame about the TCP, N and N m,
the wrench BY the tool ON the environment):

* ``raw``: ``(J^T)^+ (tau_J - g_0(q))`` with ``J`` the TCP Jacobian (rows [v; w]) and a damped
  pseudo-inverse ``(J J^T + mu^2 I)^-1 J``;
* ``payload``: the identified payload's gravity torque also removed from ``tau_J``;
* ``session_bias``: minus the mean of the ``payload`` stage over the session's initial still hold;
* ``rff``: minus the random-Fourier-feature ridge model of the remaining bias on ``(q, dq)``.

Dynamics (``M qdd + C dq``) are not subtracted: the task is quasi-static, and the velocity
dependent remainder is what the RFF model learns from free-space sweeps.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from compliance.identification.payload import PayloadEstimate
from compliance.robot_model import N_JOINTS, Fr3Model

__all__ = [
    "STAGES",
    "RffRidge",
    "WrenchStages",
    "WrenchEstimator",
    "NoiseFloor",
    "noise_floor",
    "initial_hold_mask",
    "session_bias",
    "stage_rmse",
    "estimate_wrench_from_recording",
    "fit_bias_model",
]

STAGES = ("raw", "payload", "session_bias", "rff")


# -- random Fourier feature ridge ----------------------------------------------------------------
class RffRidge:
    """Ridge regression on random Fourier features of standardised inputs (RBF kernel approx.).

    ``phi(x) = sqrt(2 / D) cos(z W + b)``, ``z = (x - mean_) / scale_``, ``W ~ N(0, 1/l^2)``
    (d, D), ``b ~ U(0, 2 pi)``; the weights solve ``min |Y - phi W - c|^2 + ridge |W|^2`` in
    closed form per output column with an unpenalised intercept ``c``.

    Learned state: ``mean_``, ``scale_`` (d,), ``omega_`` (d, D), ``phase_`` (D,), ``coef_``
    (D, n_out), ``intercept_`` (n_out,), ``n_features_in_``, ``n_outputs_``.
    """

    def __init__(self, n_features: int = 512, length_scale: float = 30.0, ridge: float = 0.1, seed: int = 0,
                 fit_intercept: bool = True):
        if int(n_features) < 1:
            raise ValueError(f"n_features: expected >= 1, found {n_features!r}")
        if not (length_scale > 0 and np.isfinite(length_scale)):
            raise ValueError(f"length_scale: expected > 0, found {length_scale!r}")
        if not (ridge >= 0 and np.isfinite(ridge)):
            raise ValueError(f"ridge: expected >= 0, found {ridge!r}")
        self.n_features = int(n_features)
        self.length_scale = float(length_scale)
        self.ridge = float(ridge)
        self.seed = int(seed)
        self.fit_intercept = bool(fit_intercept)

    def _check_X(self, X: np.ndarray, fitted: bool) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        if X.ndim != 2:
            raise ValueError(f"X: expected shape (N, d), found {X.shape}")
        if fitted and X.shape[1] != self.n_features_in_:
            raise ValueError(f"X: expected {self.n_features_in_} columns (as fitted), found {X.shape[1]}")
        if not np.all(np.isfinite(X)):
            raise ValueError("X: expected finite values")
        return X

    def features(self, X: np.ndarray) -> np.ndarray:
        """Feature matrix (N, D) of a fitted model."""
        self._require_fitted()
        return self._features(self._check_X(X, True))

    def _features(self, X: np.ndarray) -> np.ndarray:
        z = (X - self.mean_) / self.scale_
        return np.sqrt(2.0 / self.n_features) * np.cos(z @ self.omega_ + self.phase_)

    def fit(self, X: np.ndarray, Y: np.ndarray, chunk: int = 16384) -> RffRidge:
        """Fit on inputs ``X`` (N, d) and targets ``Y`` (N,) or (N, n_out)."""
        X = self._check_X(X, False)
        Y = np.asarray(Y, dtype=float)
        self._y_1d = Y.ndim == 1
        Y2 = Y[:, None] if Y.ndim == 1 else Y
        if Y2.ndim != 2 or Y2.shape[0] != X.shape[0]:
            raise ValueError(f"Y: expected shape ({X.shape[0]},) or ({X.shape[0]}, n_out), found {Y.shape}")
        if not np.all(np.isfinite(Y2)):
            raise ValueError("Y: expected finite values")
        if X.shape[0] < 2:
            raise ValueError(f"X: expected at least 2 samples, found {X.shape[0]}")
        n, d = X.shape
        rng = np.random.default_rng(self.seed)
        self.n_features_in_ = d
        self.n_outputs_ = Y2.shape[1]
        self.mean_ = X.mean(0)
        sd = X.std(0)
        self.scale_ = np.where(sd > 1e-12, sd, 1.0)  # constant inputs (e.g. an unused one-hot) pass through
        self.omega_ = rng.standard_normal((d, self.n_features)) / self.length_scale
        self.phase_ = rng.uniform(0.0, 2.0 * np.pi, self.n_features)
        D = self.n_features
        G = np.zeros((D, D))
        PtY = np.zeros((D, self.n_outputs_))
        psum = np.zeros(D)
        for s in range(0, n, chunk):
            P = self._features(X[s:s + chunk])
            G += P.T @ P
            PtY += P.T @ Y2[s:s + chunk]
            psum += P.sum(0)
        if self.fit_intercept:
            pbar, ybar = psum / n, Y2.mean(0)
            G -= n * np.outer(pbar, pbar)
            PtY -= n * np.outer(pbar, ybar)
        else:
            pbar, ybar = np.zeros(D), np.zeros(self.n_outputs_)
        G[np.diag_indices(D)] += self.ridge
        try:
            c, low = _cho_factor(G)
            self.coef_ = _cho_solve(c, low, PtY)
        except np.linalg.LinAlgError:  # ridge = 0 with a singular Gram matrix
            self.coef_ = np.linalg.lstsq(G, PtY, rcond=None)[0]
        self.intercept_ = ybar - pbar @ self.coef_
        return self

    def predict(self, X: np.ndarray, chunk: int = 65536) -> np.ndarray:
        """Predictions (N,) or (N, n_out), matching the shape of the fitted targets."""
        self._require_fitted()
        X = self._check_X(X, True)
        out = np.empty((X.shape[0], self.n_outputs_))
        for s in range(0, X.shape[0], chunk):
            out[s:s + chunk] = self._features(X[s:s + chunk]) @ self.coef_ + self.intercept_
        return out[:, 0] if self._y_1d else out

    def _require_fitted(self) -> None:
        if not hasattr(self, "coef_"):
            raise RuntimeError("RffRidge: call fit() before predict()/features()/save()")

    def get_params(self) -> dict:
        return {"n_features": self.n_features, "length_scale": self.length_scale, "ridge": self.ridge,
                "seed": self.seed, "fit_intercept": self.fit_intercept}

    def save(self, path: str | Path) -> None:
        """Write parameters and learned state to an ``.npz`` file."""
        self._require_fitted()
        np.savez(path, params=np.array([self.n_features, self.length_scale, self.ridge, self.seed,
                                        float(self.fit_intercept), float(self._y_1d)]),
                 mean_=self.mean_, scale_=self.scale_, omega_=self.omega_, phase_=self.phase_,
                 coef_=self.coef_, intercept_=self.intercept_)

    @classmethod
    def load(cls, path: str | Path) -> RffRidge:
        with np.load(path) as z:
            p = z["params"]
            obj = cls(int(p[0]), float(p[1]), float(p[2]), int(p[3]), bool(p[4]))
            obj._y_1d = bool(p[5])
            for name in ("mean_", "scale_", "omega_", "phase_", "coef_", "intercept_"):
                setattr(obj, name, z[name].copy())
        obj.n_features_in_ = obj.mean_.shape[0]
        obj.n_outputs_ = obj.coef_.shape[1]
        return obj


def _cho_factor(G):
    from scipy.linalg import cho_factor

    return cho_factor(G, lower=True, check_finite=False)


def _cho_solve(c, low, B):
    from scipy.linalg import cho_solve

    return cho_solve((c, low), B, check_finite=False)


# -- wrench estimation ---------------------------------------------------------------------------
@dataclass
class WrenchStages:
    """Every stage of the estimate, each (N, 6). ``bias`` (6,) the session bias subtracted;
    ``applied`` which corrections were available (a missing one repeats the previous stage)."""

    raw: np.ndarray
    payload: np.ndarray
    session_bias: np.ndarray
    rff: np.ndarray
    bias: np.ndarray
    applied: dict

    @property
    def final(self) -> np.ndarray:
        """The fully corrected estimate (N, 6)."""
        return self.rff

    def stage(self, name: str) -> np.ndarray:
        if name not in STAGES:
            raise KeyError(f"stage: expected one of {STAGES}, found {name!r}")
        return getattr(self, name)


def _check_joint(name: str, a: np.ndarray, n: int | None = None) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[1] != N_JOINTS or (n is not None and a.shape[0] != n):
        exp = f"({n if n is not None else 'N'}, {N_JOINTS})"
        raise ValueError(f"{name}: expected shape {exp}, found {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values")
    return a


class WrenchEstimator:
    """Estimate the tool-on-environment wrench at the TCP from measured joint torques.

    ``model`` the nominal arm (its ``tcp_offset`` sets the TCP); ``payload`` the identified tool
    (None: not removed); ``rff`` a fitted :class:`RffRidge` on ``[q, dq]`` (14,) -> wrench bias (6,)
    (None: not removed); ``damping`` ``mu`` of the pseudo-inverse (m-scaled, 1e-3 keeps the
    error below 1e-4 relative away from singularities).
    """

    def __init__(self, model: Fr3Model, payload: PayloadEstimate | None = None, rff: RffRidge | None = None,
                 damping: float = 1e-3):
        if rff is not None and (getattr(rff, "n_features_in_", None) != 2 * N_JOINTS
                                or getattr(rff, "n_outputs_", None) != 6):
            raise ValueError("rff: expected a fitted RffRidge mapping (q, dq) (14,) to a wrench (6,)")
        if not damping >= 0:
            raise ValueError(f"damping: expected >= 0, found {damping!r}")
        self.model = model
        self.payload = payload
        self.rff = rff
        self.damping = float(damping)

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per-sample ``g_0`` (N, 7), TCP Jacobian (N, 6, 7), flange Jacobian (N, 6, 7), ``base_R_flange`` (N, 3, 3)."""
        q = _check_joint("q", q)
        n = q.shape[0]
        M, D = self.model.model, self.model.data
        tcp, fl = self.model.tcp_frame_id, self.model.flange_frame_id
        lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        g = np.empty((n, N_JOINTS))
        Jt = np.empty((n, 6, N_JOINTS))
        Jf = np.empty((n, 6, N_JOINTS))
        R = np.empty((n, 3, 3))
        for i in range(n):
            qi = q[i]
            g[i] = pin.computeGeneralizedGravity(M, D, qi)
            pin.computeJointJacobians(M, D, qi)
            pin.updateFramePlacements(M, D)
            Jt[i] = pin.getFrameJacobian(M, D, tcp, lwa)
            Jf[i] = pin.getFrameJacobian(M, D, fl, lwa)
            R[i] = D.oMf[fl].rotation
        return g, Jt, Jf, R

    def _payload_torque(self, Jf: np.ndarray, R: np.ndarray) -> np.ndarray:
        th = self.payload.theta
        g_d = -np.asarray(self.model.model.gravity.linear, dtype=float)
        # A[:, 0] = Jv^T g_d ;  A[:, 1:] c = -Jw^T (g_d x (R c))
        lin = np.einsum("nkj,k->nj", Jf[:, :3], g_d) * th[0]
        rc = np.einsum("nab,b->na", R, th[1:])
        ang = -np.einsum("nkj,nk->nj", Jf[:, 3:], np.cross(g_d, rc))
        return lin + ang

    def wrench_from_torque(self, J: np.ndarray, tau_ext: np.ndarray) -> np.ndarray:
        """Damped least-squares wrench (N, 6) with ``J^T w ~ tau_ext``; J (N, 6, 7), tau_ext (N, 7)."""
        JJt = J @ np.swapaxes(J, 1, 2)
        JJt[:, np.arange(6), np.arange(6)] += self.damping**2
        return np.linalg.solve(JJt, (J @ tau_ext[:, :, None]))[:, :, 0]

    def estimate(self, q: np.ndarray, dq: np.ndarray, tau_J: np.ndarray, *, hold: np.ndarray | None = None,
                 bias: np.ndarray | None = None, rff_axes: np.ndarray | None = None) -> WrenchStages:
        """All stages for a recording: ``q``, ``dq``, ``tau_J`` (N, 7).

        The session bias is ``bias`` (6,) when given, else the mean ``payload`` stage over the
        samples selected by ``hold`` (bool (N,) or indices), else zero. ``rff_axes`` (6,) bool
        limits the RFF correction to the axes where it measurably helped on held-out sweeps
        (``NoiseFloor.used_corrected``, the paper's Eq. 7 rule); None corrects every axis.
        """
        q = _check_joint("q", q)
        n = q.shape[0]
        dq = _check_joint("dq", dq, n)
        tau_J = _check_joint("tau_J", tau_J, n)
        g, Jt, Jf, R = self.kinematics(q)
        raw = self.wrench_from_torque(Jt, tau_J - g)
        if self.payload is not None:
            pay = self.wrench_from_torque(Jt, tau_J - g - self._payload_torque(Jf, R))
        else:
            pay = raw
        applied = {"payload": self.payload is not None, "session_bias": True, "rff": self.rff is not None}
        if bias is not None:
            b = np.asarray(bias, dtype=float)
            if b.shape != (6,):
                raise ValueError(f"bias: expected shape (6,), found {b.shape}")
        elif hold is not None:
            b = session_bias(pay, hold)
        else:
            b = np.zeros(6)
            applied["session_bias"] = False
        sb = pay - b
        if self.rff is not None:
            axes = np.ones(6, bool) if rff_axes is None else np.asarray(rff_axes, bool).reshape(6)
            rff = sb - self.rff.predict(np.hstack([q, dq])) * axes
            applied["rff_axes"] = axes.tolist()
        else:
            rff = sb
        return WrenchStages(raw=raw, payload=pay, session_bias=sb, rff=rff, bias=b, applied=applied)


# -- session bias, RFF fit, noise floor --------------------------------------------------------
def initial_hold_mask(phase: np.ndarray, t: np.ndarray, *, hold_s: float = 1.0, min_hold_s: float = 0.5,
                      still_phases: tuple[int, ...] = (0,)) -> np.ndarray:
    """Samples (bool (N,)) of the session's initial still hold used for the session bias.

    The hold is the initial run of samples whose ``phase`` is in ``still_phases`` (default
    ``Phase.HOLD``); the last ``hold_s`` seconds of it are selected. Raises when the session does
    not start with a hold of at least ``min_hold_s``.
    """
    ph = np.rint(np.asarray(phase, dtype=float).reshape(-1)).astype(int)
    t = np.asarray(t, dtype=float)
    if ph.shape[0] != t.shape[0]:
        raise ValueError(f"phase: expected {t.shape[0]} samples (as t), found {ph.shape[0]}")
    still = np.isin(ph, still_phases)
    if ph.size == 0 or not still[0]:
        first = int(ph[0]) if ph.size else None
        raise ValueError(f"phase: expected the session to start with a still hold (phase in {still_phases}), "
                         f"found phase {first} at t[0]")
    moving = np.flatnonzero(~still)
    stop = int(moving[0]) if moving.size else ph.size
    dur = t[stop - 1] - t[0]
    if dur < min_hold_s:
        raise ValueError(f"phase: initial hold lasts {dur:.3f} s, expected >= {min_hold_s} s")
    mask = np.zeros(ph.size, dtype=bool)
    half_dt = 0.5 * float(np.median(np.diff(t[:stop]))) if stop > 1 else 0.0
    mask[:stop] = t[:stop] > t[stop - 1] - hold_s + half_dt  # the last round(hold_s / dt) samples
    return mask


def session_bias(wrench: np.ndarray, hold: np.ndarray) -> np.ndarray:
    """Mean (6,) of ``wrench`` (N, 6) over the hold samples (bool mask (N,) or indices)."""
    w = np.asarray(wrench, dtype=float)
    h = np.asarray(hold)
    sel = w[h] if h.dtype == bool else w[h.astype(int)]
    if h.dtype == bool and h.shape != (w.shape[0],):
        raise ValueError(f"hold: expected a bool mask of shape ({w.shape[0]},), found {h.shape}")
    if sel.shape[0] == 0:
        raise ValueError("hold: expected at least one sample, found none")
    return sel.mean(0)


def fit_bias_model(q: list[np.ndarray] | np.ndarray, dq: list[np.ndarray] | np.ndarray,
                   wrench: list[np.ndarray] | np.ndarray, **rff_params) -> RffRidge:
    """Fit the RFF bias model on free-space data: inputs ``[q, dq]`` (N, 14), targets the
    session-bias-corrected wrench (N, 6). Lists of per-session arrays are concatenated."""
    cat = (lambda a: np.concatenate(a, axis=0)) if isinstance(q, (list, tuple)) else np.asarray
    Q, DQ, W = cat(q), cat(dq), cat(wrench)
    _check_joint("q", Q)
    _check_joint("dq", DQ, Q.shape[0])
    if W.shape != (Q.shape[0], 6):
        raise ValueError(f"wrench: expected shape ({Q.shape[0]}, 6), found {W.shape}")
    params = {"n_features": 512, "length_scale": 30.0, "ridge": 0.1, "seed": 0} | rff_params
    return RffRidge(**params).fit(np.hstack([Q, DQ]), W)


@dataclass
class NoiseFloor:
    """Per-axis free-space noise floor (6,): ``sigma = min(rms_raw, rms_corrected)``;
    ``used_corrected`` True where the bias-corrected RMS was the smaller."""

    sigma: np.ndarray
    rms_raw: np.ndarray
    rms_corrected: np.ndarray
    used_corrected: np.ndarray
    n_samples: int

    def to_dict(self) -> dict:
        return {"sigma": self.sigma.tolist(), "rms_raw": self.rms_raw.tolist(),
                "rms_corrected": self.rms_corrected.tolist(), "used_corrected": self.used_corrected.tolist(),
                "n_samples": self.n_samples}


def noise_floor(raw: np.ndarray | list[np.ndarray], corrected: np.ndarray | list[np.ndarray]) -> NoiseFloor:
    """Noise floor from held-out free-space residuals (any wrench there is error).

    ``raw``: estimate without the RFF correction (``session_bias`` stage), (N, 6) or a list of
    per-session arrays; ``corrected``: the same samples after the RFF correction.
    """
    R = np.concatenate(raw, 0) if isinstance(raw, (list, tuple)) else np.asarray(raw, float)
    C = np.concatenate(corrected, 0) if isinstance(corrected, (list, tuple)) else np.asarray(corrected, float)
    if R.ndim != 2 or R.shape[1] != 6 or R.shape != C.shape or R.shape[0] == 0:
        raise ValueError(f"raw, corrected: expected equal shapes (N>0, 6), found {R.shape}, {C.shape}")
    rr = np.sqrt(np.mean(R**2, axis=0))
    rc = np.sqrt(np.mean(C**2, axis=0))
    used = rc < rr
    return NoiseFloor(sigma=np.where(used, rc, rr), rms_raw=rr, rms_corrected=rc, used_corrected=used,
                      n_samples=int(R.shape[0]))


def stage_rmse(stages: WrenchStages, truth: np.ndarray, mask: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-axis RMSE (6,) of every stage against a true wrench (N, 6), optionally on ``mask`` samples."""
    truth = np.asarray(truth, dtype=float)
    if truth.shape != stages.raw.shape:
        raise ValueError(f"truth: expected shape {stages.raw.shape}, found {truth.shape}")
    sel = slice(None) if mask is None else np.asarray(mask, dtype=bool)
    return {s: np.sqrt(np.mean((stages.stage(s)[sel] - truth[sel]) ** 2, axis=0)) for s in STAGES}


def estimate_wrench_from_recording(recording, estimator: WrenchEstimator, *, hold_s: float = 1.0,
                                   min_hold_s: float = 0.5, still_phases: tuple[int, ...] = (0,),
                                   require_hold: bool = True) -> WrenchStages:
    """:meth:`WrenchEstimator.estimate` on a ``SessionRecording``'s follower channels, with the
    session bias from its initial hold (channel ``phase``). With ``require_hold=False`` a session
    that does not start with a hold gets no session bias instead of an error."""
    try:
        hold = initial_hold_mask(recording["phase"], recording.t, hold_s=hold_s, min_hold_s=min_hold_s,
                                 still_phases=still_phases)
    except ValueError:
        if require_hold:
            raise
        hold = None
    return estimator.estimate(recording["follower.q"], recording["follower.dq"], recording["follower.tau_J"],
                              hold=hold)
