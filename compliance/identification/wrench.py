"""Sensorless external wrench from joint torques, its bias models and its noise floor.

Stages (each (N, 6), ``[fx, fy, fz, tx, ty, tz]`` in the base frame about the TCP, N and N m,
the wrench BY the tool ON the environment):

* ``raw``: ``(J^T)^+ (tau_J - g_0(q))`` with ``J`` the TCP Jacobian (rows [v; w]) and a damped
  pseudo-inverse ``(J J^T + mu^2 I)^-1 J``;
* ``payload``: the identified payload's gravity torque also removed from ``tau_J``;
* ``session_bias``: minus the session bias, the mean of the fully corrected estimate over the
  session's initial still hold (so the final estimate reads zero at rest); every later stage
  has it removed too;
* ``dynamics``: the nominal rigid-body dynamics ``M qdd + C dq`` (with the payload) removed by a
  generalized-momentum observer (or filtered RNEA), :mod:`compliance.identification.dynamics`;
* ``friction``: minus the identified joint friction (viscous + smooth Coulomb);
* ``transient``: where a fast observer parts from the slow one by more than its noise (more than
  its recent difference too, where it reads more force), the fast one's estimate (a contact's
  touch-down, lift-off and friction flips, which the slow observer lags;
  :mod:`compliance.identification.dynamics`);
* ``rff``: minus the random-Fourier-feature ridge model of the remaining bias on ``(q, dq)``.

The paper's estimator is ``raw -> payload -> session_bias -> rff`` (``dynamics=None``): the
dynamics, friction and transient stages then repeat the session-bias stage. Beyond the paper, each
stage is applied on an axis only where it lowers the held-out free-space RMS (:func:`select_stage_axes`),
the rule the paper uses for the RFF model; the transient stage is the deliberate exception: its
gain is in contact, where free-space sweeps cannot show it, so it is applied where it raises the
held-out RMS by at most ``TRANSIENT_MAX_RISE``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin
from scipy.signal import lfilter

from compliance.identification.dynamics import (
    DynamicsConfig,
    JointFriction,
    FastObserverFilter,
    ObserverFilter,
    causal_acceleration,
    fit_joint_friction,
    observer_steps,
    sample_periods,
    payload_model,
    rnea_acceleration,
)
from compliance.identification import online_kernel as _kernel
from compliance.identification.online_kernel import varstep_observer
from compliance.identification.payload import PayloadEstimate
from compliance.robot_model import N_JOINTS, Fr3Model

__all__ = [
    "FRICTION_WIDTHS",
    "STAGES",
    "RffRidge",
    "WrenchStages",
    "WrenchEstimator",
    "OnlineWrenchEstimator",
    "PAPER_STAGES",
    "TRANSIENT_MAX_RISE",
    "TRANSIENT_CLIP",
    "WrenchDynamicsModel",
    "identify_wrench_dynamics",
    "select_stage_axes",
    "NoiseFloor",
    "noise_floor",
    "initial_hold_mask",
    "session_bias",
    "stage_rmse",
    "estimate_wrench_from_recording",
    "fit_bias_model",
]

STAGES = ("raw", "payload", "session_bias", "dynamics", "friction", "transient", "rff")
#: The transient stage is applied on an axis where it raises the held-out free-space RMS by at most this share.
TRANSIENT_MAX_RISE = 0.10
#: The running mean of the transient stage's switch-over takes each squared difference up to this many squared scales.
TRANSIENT_CLIP = 4.0
#: The stages of the paper's static estimator.
PAPER_STAGES = ("raw", "payload", "session_bias", "rff")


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

    def predict(self, X: np.ndarray, chunk: int = 2048) -> np.ndarray:
        """Predictions (N,) or (N, n_out), matching the shape of the fitted targets."""
        self._require_fitted()
        X = self._check_X(X, True)
        out = np.empty((X.shape[0], self.n_outputs_))
        # Blocks of a few MB, computed in place: the (N, D) feature matrix of a long session would
        # otherwise stream through memory four times (2.5x slower measured at D = 512).
        buf = np.empty((min(chunk, X.shape[0]), self.n_features))
        coef = np.sqrt(2.0 / self.n_features) * self.coef_
        for s in range(0, X.shape[0], chunk):
            x = X[s:s + chunk]
            b = buf[:x.shape[0]]
            np.matmul((x - self.mean_) / self.scale_, self.omega_, out=b)
            b += self.phase_
            np.cos(b, out=b)
            o = out[s:s + x.shape[0]]
            np.matmul(b, coef, out=o)
            o += self.intercept_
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
    ``applied`` which corrections were available and on which axes (a stage not applied on an
    axis repeats the previous stage there)."""

    raw: np.ndarray
    payload: np.ndarray
    session_bias: np.ndarray
    rff: np.ndarray
    bias: np.ndarray
    applied: dict
    dynamics: np.ndarray | None = None
    friction: np.ndarray | None = None
    transient: np.ndarray | None = None
    transient_gap: np.ndarray | None = None
    rff_at_hold: np.ndarray | None = None
    """(6,) the RFF correction's mean over the hold, which the session bias carries (zero without
    RFF or with a given bias)."""

    def __post_init__(self) -> None:
        # estimates without the dynamics stages (the paper's) repeat the session-bias stage
        if self.dynamics is None:
            self.dynamics = self.session_bias
        if self.friction is None:
            self.friction = self.dynamics
        if self.transient is None:
            self.transient = self.friction

    @property
    def final(self) -> np.ndarray:
        """The fully corrected estimate (N, 6)."""
        return self.rff

    @property
    def before_rff(self) -> np.ndarray:
        """The stage the RFF model corrects (N, 6): what it is fitted on. Its session bias is the
        full estimate's, taken after the RFF correction; see :attr:`without_rff`."""
        return self.transient

    @property
    def without_rff(self) -> np.ndarray:
        """The estimate without the RFF stage, its session bias from the same hold (N, 6): what the
        estimator without an RFF model gives, the noise floor's "raw". :attr:`before_rff` differs by
        the RFF correction's mean over the hold (the full estimate's bias removes it, so an RFF
        model reading a force at the hold posture would shift the raw estimate by it)."""
        return self.transient if self.rff_at_hold is None else self.transient - self.rff_at_hold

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


def _axes(name: str, axes, default: bool = True) -> np.ndarray:
    if axes is None:
        return np.full(6, default)
    a = np.asarray(axes, bool).reshape(-1)
    if a.shape != (6,):
        raise ValueError(f"stage_axes[{name!r}]: expected 6 booleans, found shape {a.shape}")
    return a


@dataclass
class _Terms:
    """Per-sample model terms of a recording: ``g0`` (N, 7) nominal gravity, ``pinv`` (N, 6, 7)
    damped pseudo-inverse of the TCP Jacobian transpose, ``Jf`` (N, 6, 7) flange Jacobian, ``R``
    (N, 3, 3) ``base_R_flange``; with dynamics ``p`` (N, 7) momentum ``M dq`` and ``ctdq`` (N, 7)
    ``C^T dq`` (observer) or ``tau_inertial`` (N, 7) ``M qdd_f + C dq`` (rnea)."""

    g0: np.ndarray
    pinv: np.ndarray
    Jf: np.ndarray
    R: np.ndarray
    p: np.ndarray | None = None
    ctdq: np.ndarray | None = None
    tau_inertial: np.ndarray | None = None


def transient_correction(gap: np.ndarray, scale: np.ndarray, config: DynamicsConfig | None = None,
                         periods: np.ndarray | None = None, slow: np.ndarray | None = None) -> np.ndarray:
    """The transient stage's correction (N, 6): ``(1 - exp(-gap^2 / (2 S^2))) gap`` from the
    fast-minus-slow difference ``gap`` (N, 6) and the per-axis ``scale`` (6,) ``c s`` (0: no
    correction there). ``S^2 = scale^2 + c^2 v`` with ``v`` the running mean of the previous
    ``min(gap^2, TRANSIENT_CLIP scale^2)`` over ``config.transient_window_s``
    (:mod:`~compliance.identification.dynamics`; ``periods`` (N,) s where the samples' periods vary);
    ``S = scale`` without a window. The clip keeps one large transient from raising its own
    switch-over within its first few milliseconds; a sustained difference still does. ``slow``
    (N, 6) the slow stage before the session bias: where the fast observer reads less force on an
    axis (``|slow + gap| < |slow|``) the window does not raise the switch-over. The window guards
    against the fast observer's model error reading jerky free motion as contact, which following
    it toward less force cannot do; after a lift-off the window, raised by the contact, would
    otherwise leave the slow observer's 10 ms decay in the estimate."""
    gap = np.asarray(gap, float)
    scale = np.asarray(scale, float)
    on = scale > 0
    s2 = np.where(on, scale, 1.0) ** 2
    if config is not None and config.transient_window_s is not None:
        v = FastObserverFilter(1.0 / config.transient_window_s, config.dt).filter(
            np.minimum(gap * gap, TRANSIENT_CLIP * s2), periods)
        raised = s2 + config.transient_sigmas**2 * v
        s2 = raised if slow is None else np.where(np.abs(slow + gap) < np.abs(slow), s2, raised)
    return np.where(on, -np.expm1(-0.5 * gap * gap / s2) * gap, 0.0)


class WrenchEstimator:
    """Estimate the tool-on-environment wrench at the TCP from measured joint torques.

    ``model`` the nominal arm (its ``tcp_offset`` sets the TCP); ``payload`` the identified tool
    (None: not removed); ``rff`` a fitted :class:`RffRidge` on ``[q, dq]`` (14,) -> wrench bias (6,)
    (None: not removed); ``damping`` ``mu`` of the pseudo-inverse (m-scaled, 1e-3 keeps the
    error below 1e-4 relative away from singularities). ``dynamics`` a
    :class:`~compliance.identification.dynamics.DynamicsConfig` (None: the paper's static estimator)
    and ``friction`` a fitted :class:`~compliance.identification.dynamics.JointFriction` (None: not
    removed; needs ``dynamics``). ``stage_axes`` {"dynamics", "friction", "rff"} -> (6,) bool, the
    axes on which each stage is applied (selected on held-out sweeps); missing: every axis.
    ``transient_scale`` (6,) N, N m the transient stage's switch-over scale per axis (``c`` times the
    held-out RMS of the fast-slow difference; 0: off on that axis), None: no transient stage; it
    needs ``dynamics`` with a ``fast_gain``.
    """

    def __init__(self, model: Fr3Model, payload: PayloadEstimate | None = None, rff: RffRidge | None = None,
                 damping: float = 1e-3, *, dynamics: DynamicsConfig | None = None,
                 friction: JointFriction | None = None, stage_axes: dict | None = None,
                 transient_scale: np.ndarray | None = None):
        if rff is not None and (getattr(rff, "n_features_in_", None) != 2 * N_JOINTS
                                or getattr(rff, "n_outputs_", None) != 6):
            raise ValueError("rff: expected a fitted RffRidge mapping (q, dq) (14,) to a wrench (6,)")
        if not damping >= 0:
            raise ValueError(f"damping: expected >= 0, found {damping!r}")
        if friction is not None and dynamics is None:
            raise ValueError("friction: the friction stage needs a dynamics stage (dynamics=DynamicsConfig())")
        if transient_scale is not None:
            if dynamics is None or not dynamics.transient:
                raise ValueError("transient_scale: the transient stage needs observer dynamics with a fast_gain")
            transient_scale = np.asarray(transient_scale, float).reshape(-1)
            if transient_scale.shape != (6,) or not np.all(np.isfinite(transient_scale)) or np.any(transient_scale < 0):
                raise ValueError(f"transient_scale: expected 6 finite values >= 0, found {transient_scale!r}")
        unknown = set(stage_axes or {}) - {"dynamics", "friction", "transient", "rff"}
        if unknown:
            raise ValueError(f"stage_axes: expected keys among dynamics, friction, transient, rff, found {sorted(unknown)}")
        self.model = model
        self.payload = payload
        self.rff = rff
        self.damping = float(damping)
        self.dynamics = dynamics
        self.friction = friction
        self.stage_axes = {k: _axes(k, v) for k, v in (stage_axes or {}).items()}
        self.transient_scale = transient_scale
        self._pm = self._pd = None
        if dynamics is not None:
            self._pm, self._pd = payload_model(model, payload)

    @property
    def variant(self) -> str:
        """``"paper"`` (static: gravity, payload, bias, RFF) or ``"dynamic:<method>"``."""
        return "paper" if self.dynamics is None else f"dynamic:{self.dynamics.method}"

    def axes_of(self, stage: str) -> np.ndarray:
        return self.stage_axes.get(stage, np.ones(6, bool))

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per-sample ``g_0`` (N, 7), TCP Jacobian (N, 6, 7), flange Jacobian (N, 6, 7), ``base_R_flange`` (N, 3, 3)."""
        q = _check_joint("q", q)
        n = q.shape[0]
        M, D = self.model.model, self.model.data
        tcp, fl = self.model.tcp_frame_id, self.model.flange_frame_id
        lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        g = np.empty((n, N_JOINTS))
        Jf = np.empty((n, 6, N_JOINTS))
        R = np.empty((n, 3, 3))
        # Two pinocchio calls a sample (the frame Jacobian call places the flange too); the TCP
        # Jacobian follows from the flange's, both rigid on link 7: v_tcp = v_f - r x w, r = R t.
        for i in range(n):
            qi = q[i]
            g[i] = pin.computeGeneralizedGravity(M, D, qi)
            Jf[i] = pin.computeFrameJacobian(M, D, qi, fl, lwa)
            R[i] = D.oMf[fl].rotation
        t = (M.frames[fl].placement.inverse() * M.frames[tcp].placement).translation
        r = R @ t  # (N, 3) flange -> TCP in the base frame
        Jt = Jf.copy()
        Jt[:, :3] -= np.cross(r[:, None, :], np.swapaxes(Jf[:, 3:], 1, 2)).swapaxes(1, 2)
        return g, Jt, Jf, R

    def _terms(self, q: np.ndarray, dq: np.ndarray) -> _Terms:
        g0, Jt, Jf, R = self.kinematics(q)
        terms = _Terms(g0=g0, pinv=self.pseudo_inverse(Jt), Jf=Jf, R=R)
        if self.dynamics is None:
            return terms
        n = q.shape[0]
        pm, pd = self._pm, self._pd
        if self.dynamics.method == "observer":
            p = np.empty((n, N_JOINTS))
            ctdq = np.empty((n, N_JOINTS))
            zero = np.zeros(N_JOINTS)
            for i in range(n):
                qi, vi = q[i], dq[i]
                ctdq[i] = vi.dot(pin.computeCoriolisMatrix(pm, pd, qi, vi))  # C^T dq
                p[i] = pin.rnea(pm, pd, qi, zero, vi)  # M dq + g
            # minus the gravity of the arm with its payload: the nominal one plus the payload's
            p -= g0 if self.payload is None else g0 + self._payload_torque(Jf, R)
            terms.p, terms.ctdq = p, ctdq
        else:
            qdd = rnea_acceleration(dq, self.dynamics.cutoff_hz, self.dynamics.dt)
            tau = np.empty((n, N_JOINTS))
            for i in range(n):
                tau[i] = pin.rnea(pm, pd, q[i], dq[i], qdd[i]) - pin.computeGeneralizedGravity(pm, pd, q[i])
            terms.tau_inertial = tau
        return terms

    def _payload_torque(self, Jf: np.ndarray, R: np.ndarray) -> np.ndarray:
        th = self.payload.theta
        g_d = -np.asarray(self.model.model.gravity.linear, dtype=float)
        # A[:, 0] = Jv^T g_d ;  A[:, 1:] c = -Jw^T (g_d x (R c))
        lin = np.einsum("nkj,k->nj", Jf[:, :3], g_d) * th[0]
        rc = np.einsum("nab,b->na", R, th[1:])
        ang = -np.einsum("nkj,nk->nj", Jf[:, 3:], np.cross(g_d, rc))
        return lin + ang

    def pseudo_inverse(self, J: np.ndarray) -> np.ndarray:
        """``(J J^T + mu^2 I)^-1 J`` (N, 6, 7) of TCP Jacobians J (N, 6, 7)."""
        JJt = J @ np.swapaxes(J, 1, 2)
        JJt[:, np.arange(6), np.arange(6)] += self.damping**2
        return np.linalg.solve(JJt, J)

    def wrench_from_torque(self, J: np.ndarray, tau_ext: np.ndarray) -> np.ndarray:
        """Damped least-squares wrench (N, 6) with ``J^T w ~ tau_ext``; J (N, 6, 7), tau_ext (N, 7)."""
        return np.einsum("nij,nj->ni", self.pseudo_inverse(J), tau_ext)

    def observer_torque(self, tau_payload: np.ndarray, terms: _Terms, steps: np.ndarray | None = None) -> np.ndarray:
        """Momentum-observer residual (N, 7) from the payload-stage joint torque residual (N, 7);
        ``steps`` (N,) s the period before each sample where they vary (:func:`observer_steps`)."""
        cfg = self.dynamics
        K, dt = cfg.observer_gain, cfg.dt
        u = tau_payload + terms.ctdq
        if steps is not None:
            r = np.empty_like(u)
            varstep_observer(np.ascontiguousarray(u), np.ascontiguousarray(terms.p, dtype=float),
                             np.ascontiguousarray(steps, dtype=float), float(K), False, r)
            return r
        x = np.empty_like(u)
        x[0] = dt * u[0]
        x[1:] = dt * u[:-1] - np.diff(terms.p, axis=0)
        a = 1.0 - K * dt
        r, _ = lfilter([K], [1.0, -a], x, axis=0, zi=(a * u[0])[None, :])
        return r

    def fast_observer_torque(self, tau_payload: np.ndarray, terms: _Terms, periods: np.ndarray | None = None
                             ) -> np.ndarray:
        """The transient stage's fast observer (N, 7): ``r_i = r_{i-1} + b (u_{i-1} - (p_i - p_{i-1}) / h_i
        - r_{i-1})``, ``b = 1 - exp(-K_f h_i)``, started at rest; ``periods`` (N,) s where they vary
        (:func:`sample_periods`)."""
        cfg = self.dynamics
        u = tau_payload + terms.ctdq
        if periods is not None:
            r = np.empty_like(u)
            varstep_observer(np.ascontiguousarray(u), np.ascontiguousarray(terms.p, dtype=float),
                             np.ascontiguousarray(periods, dtype=float), float(cfg.fast_gain), True, r)
            return r
        x = np.empty_like(u)
        x[0] = u[0]
        x[1:] = u[:-1] - np.diff(terms.p, axis=0) / cfg.dt
        b = FastObserverFilter(cfg.fast_gain, cfg.dt).b
        r, _ = lfilter([b], [1.0, -(1.0 - b)], x, axis=0, zi=((1.0 - b) * u[0])[None, :])
        return r

    def estimate(self, q: np.ndarray, dq: np.ndarray, tau_J: np.ndarray, *, hold: np.ndarray | None = None,
                 bias: np.ndarray | None = None, rff_axes: np.ndarray | None = None,
                 t: np.ndarray | None = None) -> WrenchStages:
        """All stages for a recording: ``q``, ``dq``, ``tau_J`` (N, 7), consecutive samples at the
        dynamics' period, or at the sample times ``t`` (N,) s where given (a real arm misses cycles:
        the observer's filters then step by each sample's own period, as online with ``dt``).

        The session bias is ``bias`` (6,) when given, else the mean of the fully corrected estimate
        (before any bias) over the samples selected by ``hold`` (bool (N,) or indices), else zero. ``rff_axes`` (6,) bool
        overrides ``stage_axes["rff"]``: the axes where the RFF correction measurably helped on
        held-out sweeps (the paper's Eq. 7 rule). The dynamics stages are causal filters over the
        samples in order (the observer starts at rest).
        """
        q = _check_joint("q", q)
        n = q.shape[0]
        dq = _check_joint("dq", dq, n)
        tau_J = _check_joint("tau_J", tau_J, n)
        if t is not None and np.asarray(t).shape != (n,):
            raise ValueError(f"t: expected shape ({n},) like q, found {np.asarray(t).shape}")
        steps = periods = None
        if self.dynamics is not None and self.dynamics.method == "observer":
            steps = observer_steps(t, self.dynamics)
            periods = sample_periods(t, self.dynamics)
        terms = self._terms(q, dq)
        P = terms.pinv
        raw = np.einsum("nij,nj->ni", P, tau_J - terms.g0)
        tau_pay = tau_J - terms.g0
        if self.payload is not None:
            tau_pay = tau_pay - self._payload_torque(terms.Jf, terms.R)
            pay = np.einsum("nij,nj->ni", P, tau_pay)
        else:
            pay = raw
        applied = {"variant": self.variant, "payload": self.payload is not None, "session_bias": True,
                   "dynamics": self.dynamics is not None, "friction": self.friction is not None,
                   "transient": self.transient_scale is not None, "rff": self.rff is not None}
        if bias is not None:
            b = np.asarray(bias, dtype=float)
            if b.shape != (6,):
                raise ValueError(f"bias: expected shape (6,), found {b.shape}")
        else:  # from the hold: set below, once the fully corrected estimate is known
            b = np.zeros(6)
            applied["session_bias"] = hold is not None
        sb = pay - b
        dyn = fric = trn = gap = None
        prev = sb
        if self.dynamics is not None:
            if self.dynamics.method == "observer":
                tau_dyn = self.observer_torque(tau_pay, terms, steps)
            else:
                tau_dyn = tau_pay - terms.tau_inertial
            ax_dyn = self.axes_of("dynamics")
            dyn = np.where(ax_dyn, np.einsum("nij,nj->ni", P, tau_dyn) - b, sb)
            applied["dynamics_axes"] = ax_dyn.tolist()
            prev = dyn
            tf_raw = tf = None
            if self.friction is not None:
                qdd = causal_acceleration(dq, periods, self.dynamics.dt) if self.friction.lead_s else None
                tf_raw = self.friction.torque(dq, qdd)
                tf = tf_raw
                if self.dynamics.method == "observer":
                    tf = ObserverFilter(self.dynamics.observer_gain, self.dynamics.dt).filter(tf_raw, steps)
                ax_fr = self.axes_of("friction")
                fric = dyn - np.einsum("nij,nj->ni", P, tf) * ax_fr
                applied["friction_axes"] = ax_fr.tolist()
                prev = fric
            if self.dynamics.transient:
                # the fast observer's estimate less the slow one's, on the axes of the stages before
                diff = self.fast_observer_torque(tau_pay, terms, periods) - tau_dyn
                gap = np.einsum("nij,nj->ni", P, diff) * ax_dyn
                if tf_raw is not None:
                    tf_fast = FastObserverFilter(self.dynamics.fast_gain, self.dynamics.dt).filter(tf_raw, periods)
                    gap -= np.einsum("nij,nj->ni", P, tf_fast - tf) * ax_fr
                if self.transient_scale is not None:
                    trn = prev + transient_correction(gap, self.transient_scale, self.dynamics, periods, slow=prev + b)
                    applied["transient_axes"] = (self.transient_scale > 0).tolist()
                    prev = trn
        if self.rff is not None:
            axes = self.axes_of("rff") if rff_axes is None else np.asarray(rff_axes, bool).reshape(6)
            # on no axis the stage is the previous one: skip the features (a third of the cost)
            rff = prev - self.rff.predict(np.hstack([q, dq])) * axes if axes.any() else prev.copy()
            applied["rff_axes"] = axes.tolist()
        else:
            rff = prev
        rff_at_hold = None
        if bias is None and hold is not None:
            # the paper's session bias: the mean estimated wrench over the still hold, here the fully
            # corrected one, so the estimate reads zero at rest; every stage after payload loses it
            b = session_bias(rff, hold)
            if self.rff is not None:
                rff_at_hold = session_bias(prev - rff, hold)
            sb = sb - b
            dyn = None if dyn is None else dyn - b
            fric = None if fric is None else fric - b
            trn = None if trn is None else trn - b
            rff = rff - b
        return WrenchStages(raw=raw, payload=pay, session_bias=sb, rff=rff, bias=b, applied=applied,
                            dynamics=dyn, friction=fric, transient=trn, transient_gap=gap, rff_at_hold=rff_at_hold)

    def online(self, bias: np.ndarray | None = None) -> OnlineWrenchEstimator:
        """The same estimator, causal, one 1 kHz sample at a time (see :class:`OnlineWrenchEstimator`)."""
        return OnlineWrenchEstimator(self, bias)


class OnlineWrenchEstimator:
    """:class:`WrenchEstimator` run causally, sample by sample, for control loops at 1 kHz.

    ``update(q, dq, tau_J)`` returns the final stage (6,) for that sample: the same numbers as the
    offline :meth:`WrenchEstimator.estimate` over the same sequence (tested). The session bias is
    ``bias`` or, when None, set later with :meth:`set_bias`: the mean of :meth:`update`'s output over
    an initial hold while no bias was set, as the offline estimate defines it. Only the ``"observer"``
    dynamics run online (``"rnea"``'s acceleration filter is the rejected alternative). A sample
    costs four pinocchio calls and one compiled kernel (:mod:`~compliance.identification.online_kernel`)
    for the filters, the damped pseudo-inverse and the stage mix; RFF, where selected, stays numpy.
    """

    def __init__(self, estimator: WrenchEstimator, bias: np.ndarray | None = None) -> None:
        dyn = estimator.dynamics
        if dyn is not None and dyn.method != "observer":
            raise ValueError(f"OnlineWrenchEstimator: dynamics method {dyn.method!r} does not run online; use 'observer'")
        self.est = estimator
        self.bias = np.zeros(6) if bias is None else np.asarray(bias, float).reshape(6).copy()
        self._ax = {k: estimator.axes_of(k).astype(float) for k in ("dynamics", "friction", "rff")}
        self._lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        self._zero = np.zeros(N_JOINTS)
        self._pm, self._pd = (estimator._pm, estimator._pd) if estimator._pm is not None else \
            payload_model(estimator.model, estimator.payload)
        self._tcp = estimator.model.tcp_frame_id
        self._pm_nog = pin.Model(self._pm)
        self._pm_nog.gravity.linear = np.zeros(3)
        self._pd_nog = self._pm_nog.createData()
        self._mu2 = estimator.damping**2
        # stages applied on no axis cost nothing online
        self._dyn_on = dyn is not None and bool(self._ax["dynamics"].any() or estimator.friction is not None)
        self._fric_on = self._dyn_on and estimator.friction is not None and bool(self._ax["friction"].any())
        self._rff_on = estimator.rff is not None and bool(self._ax["rff"].any())
        if self._rff_on:
            # The standardisation folded into the random projection, the feature scale and the axis
            # selection into the weights: one matvec, one cos and one small product per sample.
            rff = estimator.rff
            ax = self._ax["rff"]
            self._rff_omega = rff.omega_ / rff.scale_[:, None]
            self._rff_phase = rff.phase_ - (rff.mean_ / rff.scale_) @ rff.omega_
            self._rff_coef = np.sqrt(2.0 / rff.n_features) * rff.coef_ * ax
            self._rff_intercept = rff.intercept_ * ax
            self._x = np.empty(2 * N_JOINTS)
        # the per-sample arithmetic runs compiled (online_kernel): its state and settings live in
        # preallocated arrays, so a sample costs the pinocchio calls and one kernel call
        self._st = np.zeros((_kernel.N_ST, N_JOINTS))
        self._par = np.zeros(_kernel.N_PAR)
        self._par[_kernel.P_MU2] = self._mu2
        self._par[_kernel.P_DYN] = float(self._dyn_on)
        self._par[_kernel.P_FRIC] = float(self._fric_on)
        self._trn_on = self._dyn_on and estimator.transient_scale is not None and bool(np.any(estimator.transient_scale > 0))
        self._par[_kernel.P_TRN] = float(self._trn_on)
        self._tscale = np.zeros(6) if not self._trn_on else np.asarray(estimator.transient_scale, float).copy()
        self._tst = np.zeros((2, 6))
        win = None if dyn is None else dyn.transient_window_s
        self._inv_win = 0.0 if win is None else 1.0 / float(win)
        self._par[_kernel.P_WIN] = float(win is not None)
        self._par[_kernel.P_C2] = 0.0 if dyn is None else float(dyn.transient_sigmas) ** 2
        self._par[_kernel.P_CLIP] = TRANSIENT_CLIP
        self._fric = np.zeros((2, N_JOINTS))
        self._mix = np.zeros((6, 3))
        self._out = np.zeros((2, 6))
        self._nodyn = (np.zeros((N_JOINTS, N_JOINTS)), np.zeros(N_JOINTS))  # C and p without a dynamics stage
        self._custom_step = False  # par holds another period than the configured one
        if dyn is not None:
            self._k, self._dt = dyn.observer_gain, dyn.dt
            self._kf = dyn.fast_gain if dyn.fast_gain is not None else 0.0
            self._nominal = (1.0 - self._k * self._dt, self._k * self._dt, self._dt,
                             -float(np.expm1(-self._kf * self._dt)), self._dt,
                             -float(np.expm1(-self._inv_win * self._dt)))
            self._par[_kernel.P_K] = self._k
            self._set_steps(self._nominal)
        if self._dyn_on:
            ad = self._ax["dynamics"]
            self._mix[:, 0], self._mix[:, 1] = 1.0 - ad, ad  # per wrench axis: payload or dynamics stage
            if self._fric_on:
                self._mix[:, 2] = -self._ax["friction"]  # minus friction where selected
        if self._fric_on:
            fr = estimator.friction
            self._fric[0], self._fric[1] = fr.viscous, fr.coulomb
            self._par[_kernel.P_INV_VS] = 1.0 / float(fr.v_smooth)
            self._par[_kernel.P_LEAD] = float(fr.lead_s)
        self.reset()

    def _set_steps(self, v: tuple) -> None:
        par = self._par
        par[_kernel.P_A], par[_kernel.P_KDT], par[_kernel.P_STEP], par[_kernel.P_BF], par[_kernel.P_H], par[_kernel.P_BV] = v

    def reset(self) -> None:
        """Start again at rest (the next sample initialises the observer)."""
        self._st[:] = 0.0
        self._tst[:] = 0.0
        self._par[_kernel.P_FIRST] = 1.0
        self.payload_stage = np.zeros(6)
        self.n = 0

    def set_bias(self, bias: np.ndarray) -> None:
        self.bias = np.asarray(bias, float).reshape(6).copy()

    def update(self, q: np.ndarray, dq: np.ndarray, tau_J: np.ndarray, dt: float | None = None) -> np.ndarray:
        """Final-stage wrench (6,) N, N m for one sample; :attr:`payload_stage` (6,) is kept too.

        ``dt`` (s) the time since the previous sample where the loop's period varies (a real arm's
        missed cycles); None: the configured period, as offline.
        """
        q = np.asarray(q, float)
        dq = np.asarray(dq, float)
        tau_J = np.asarray(tau_J, float)
        if q.shape != (N_JOINTS,) or dq.shape != (N_JOINTS,) or tau_J.shape != (N_JOINTS,):
            raise ValueError(f"OnlineWrenchEstimator.update: expected q, dq, tau_J of shape ({N_JOINTS},), "
                             f"found {q.shape}, {dq.shape}, {tau_J.shape}")
        # one pinocchio model holds the arm and the payload (a point mass): its gravity torque is the
        # nominal one plus the payload's, as the offline payload stage subtracts
        pm, pd, par = self._pm, self._pd, self._par
        g = pin.computeGeneralizedGravity(pm, pd, q)
        Jt = pin.computeFrameJacobian(pm, pd, q, self._tcp, self._lwa)
        if self._dyn_on:
            C = pin.computeCoriolisMatrix(pm, pd, q, dq)
            p = pin.rnea(self._pm_nog, self._pd_nog, q, self._zero, dq)  # M dq (gravity-free copy of the model)
            if dt is not None:
                h = float(dt)
                step = min(h, 0.5 / self._k)  # a long gap: the filter settles, never overshoots
                self._set_steps((1.0 - self._k * step, self._k * step, step, -float(np.expm1(-self._kf * h)), h,
                                 -float(np.expm1(-self._inv_win * h))))
                self._custom_step = True
            elif self._custom_step:
                self._set_steps(self._nominal)
                self._custom_step = False
        else:
            C, p = self._nodyn
        out = self._out
        _kernel.online_step(Jt, C, p, tau_J, g, dq, self._st, par, self._fric, self._mix, self._tscale, self._tst,
                            self.bias, out)
        par[_kernel.P_FIRST] = 0.0
        self.payload_stage = out[1].copy()
        w = out[0].copy()
        if self._rff_on:
            x = self._x
            x[:N_JOINTS] = q
            x[N_JOINTS:] = dq
            w -= np.cos(x.dot(self._rff_omega) + self._rff_phase).dot(self._rff_coef) + self._rff_intercept
        self.n += 1
        return w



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
    sigma_per_session: np.ndarray | None = None
    """(S, 6) the same floor on each held-out session alone (the chosen side per axis), given a list;
    its spread is how far two sweeps pin the floor down."""
    samples_per_session: tuple[int, ...] | None = None

    def to_dict(self) -> dict:
        out = {"sigma": self.sigma.tolist(), "rms_raw": self.rms_raw.tolist(),
               "rms_corrected": self.rms_corrected.tolist(), "used_corrected": self.used_corrected.tolist(),
               "n_samples": self.n_samples}
        if self.sigma_per_session is not None:  # a class default: older pickles read None
            out["sigma_per_session"] = self.sigma_per_session.tolist()
            out["samples_per_session"] = list(self.samples_per_session)
        return out


def noise_floor(raw: np.ndarray | list[np.ndarray], corrected: np.ndarray | list[np.ndarray]) -> NoiseFloor:
    """Noise floor from held-out free-space residuals (any wrench there is error).

    ``raw``: estimate without the RFF correction, with its own session bias
    (:attr:`WrenchStages.without_rff`), (N, 6) or a list of per-session arrays; ``corrected``: the
    same samples after the RFF correction. Given lists, ``sigma_per_session`` holds the floor of
    each session alone (the side chosen on the pooled samples).
    """
    R = np.concatenate(raw, 0) if isinstance(raw, (list, tuple)) else np.asarray(raw, float)
    C = np.concatenate(corrected, 0) if isinstance(corrected, (list, tuple)) else np.asarray(corrected, float)
    if R.ndim != 2 or R.shape[1] != 6 or R.shape != C.shape or R.shape[0] == 0:
        raise ValueError(f"raw, corrected: expected equal shapes (N>0, 6), found {R.shape}, {C.shape}")
    rr = np.sqrt(np.mean(R**2, axis=0))
    rc = np.sqrt(np.mean(C**2, axis=0))
    used = rc < rr
    per, n_per = None, None
    if isinstance(raw, (list, tuple)) and isinstance(corrected, (list, tuple)):
        # one row per session, in order (NaN for an empty one), so rows line up with session ids
        per = np.array([np.sqrt(np.mean(np.where(used, np.asarray(c, float), np.asarray(r, float)) ** 2, axis=0))
                        if len(r) else np.full(6, np.nan) for r, c in zip(raw, corrected)])
        n_per = tuple(int(len(r)) for r in raw)
    return NoiseFloor(sigma=np.where(used, rc, rr), rms_raw=rr, rms_corrected=rc, used_corrected=used,
                      n_samples=int(R.shape[0]), sigma_per_session=per, samples_per_session=n_per)


def select_stage_axes(held_out: list[WrenchStages], stages: tuple[str, ...] = ("dynamics", "friction", "rff"),
                      base: str = "session_bias") -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Greedy per-axis stage selection on held-out free-space estimates (any wrench there is error).

    ``held_out`` estimates with every stage applied on every axis. Walking ``stages`` in order, a
    stage's correction (its difference to the previous stage) is kept on an axis only if it lowers
    the RMS there. Returns ``(axes, rms)``: per stage (6,) bool, and per stage the (6,) RMS of the
    selected chain up to it (``rms[base]`` for the starting stage).
    """
    if not held_out:
        raise ValueError("held_out: expected at least one estimate, found none")
    chain = [base, *stages]
    cat = {s: np.concatenate([h.stage(s) for h in held_out], 0) for s in chain}
    cur = cat[base]
    rms = {base: np.sqrt(np.mean(cur**2, 0))}
    axes = {}
    for prev, s in zip(chain[:-1], chain[1:]):
        cand = cur + (cat[s] - cat[prev])
        r_cand, r_cur = np.sqrt(np.mean(cand**2, 0)), np.sqrt(np.mean(cur**2, 0))
        axes[s] = r_cand < r_cur
        cur = np.where(axes[s], cand, cur)
        rms[s] = np.sqrt(np.mean(cur**2, 0))
    return axes, rms


@dataclass
class WrenchDynamicsModel:
    """The identified dynamics and friction stages of the estimator, and where they apply.

    ``config`` None is the paper's static estimator (no dynamics, no friction). ``stage_axes``
    {"dynamics", "friction"} -> (6,) bool selected on held-out sweeps; ``heldout_rms`` per stage
    (6,) RMS of the selected chain on the held-out sweeps; ``alternatives`` per rejected variant
    its held-out RMS of the friction stage on every axis (``"observer"``, ``"rnea"``).
    ``transient_scale`` (6,) the transient stage's switch-over scale per axis (0 where it is not
    applied), None: no transient stage; ``transient_gap_rms`` (6,) the held-out RMS of the
    fast-minus-slow difference it is set from. ``friction_widths`` {tanh width (rad/s): (6,)
    held-out RMS of the friction stage} for the widths tried (empty: the width was given);
    ``friction_leads`` the same for the Coulomb term's leads (s) tried at that width.
    """

    config: DynamicsConfig | None
    friction: JointFriction | None = None
    stage_axes: dict = field(default_factory=dict)
    heldout_rms: dict = field(default_factory=dict)
    alternatives: dict = field(default_factory=dict)
    transient_scale: np.ndarray | None = None
    transient_gap_rms: np.ndarray | None = None
    friction_widths: dict = field(default_factory=dict)
    friction_leads: dict = field(default_factory=dict)

    @property
    def variant(self) -> str:
        return "paper" if self.config is None else f"dynamic:{self.config.method}"

    def estimator(self, model: Fr3Model, payload: PayloadEstimate | None, rff: RffRidge | None = None,
                  rff_axes: np.ndarray | None = None) -> WrenchEstimator:
        """The estimator with these stages (``rff_axes`` from :class:`NoiseFloor.used_corrected`)."""
        axes = dict(self.stage_axes)
        if rff_axes is not None:
            axes["rff"] = np.asarray(rff_axes, bool)
        # models pickled before the transient stage existed carry no such attribute
        return WrenchEstimator(model, payload, rff, dynamics=self.config, friction=self.friction, stage_axes=axes,
                               transient_scale=getattr(self, "transient_scale", None))

    def to_dict(self) -> dict:
        return {"variant": self.variant, "config": None if self.config is None else self.config.to_dict(),
                "friction": None if self.friction is None else self.friction.to_dict(),
                "stage_axes": {k: np.asarray(v).tolist() for k, v in self.stage_axes.items()},
                "heldout_rms": {k: np.asarray(v).tolist() for k, v in self.heldout_rms.items()},
                "alternatives": {k: np.asarray(v).tolist() for k, v in self.alternatives.items()},
                # models pickled before the width was selected carry no such attribute
                "friction_widths": {str(k): np.asarray(v).tolist() for k, v in getattr(self, "friction_widths", {}).items()},
                "friction_leads": {str(k): np.asarray(v).tolist() for k, v in getattr(self, "friction_leads", {}).items()},
                **{k: None if getattr(self, k, None) is None else np.asarray(getattr(self, k)).tolist()
                   for k in ("transient_scale", "transient_gap_rms")}}


def _session(s) -> tuple:
    """``(q, dq, tau_J, hold, t)`` of a session tuple ``(q, dq, tau_J, hold)`` or ``(..., t)``."""
    if len(s) not in (4, 5):
        raise ValueError(f"session: expected (q, dq, tau_J, hold) or (q, dq, tau_J, hold, t), found {len(s)} items")
    return tuple(s) if len(s) == 5 else (*s, None)


#: Tanh widths (rad/s) of the smooth Coulomb term tried on the held-out sweeps. The simulated
#: joints' dry friction switches within about 1e-3 rad/s; a real arm's velocity noise may favour a
#: wider one, which the selection then picks.
FRICTION_WIDTHS = (0.0001, 0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02)


#: Leads (s) of the Coulomb term tried on the held-out sweeps, at the chosen width (module
#: docstring of :mod:`~compliance.identification.dynamics`: longer ones trade the in-contact fy).
FRICTION_LEADS = (0.0, 0.005)


def _fit_friction(data: tuple[list, list, list, list], config: DynamicsConfig, v_smooth: float,
                  lead_s: float = 0.0) -> JointFriction:
    """Joint friction of tanh width ``v_smooth`` and lead ``lead_s`` from :func:`_friction_data`'s ``data``."""
    dqs, residuals, steps, qdds = data
    lowpass = ObserverFilter(config.observer_gain, config.dt) if config.method == "observer" else None
    return fit_joint_friction(dqs, residuals, v_smooth=v_smooth, lowpass=lowpass, steps=steps, lead_s=lead_s,
                              qdd=qdds)


def _friction_data(model, payload, config, train) -> tuple[list, list, list, list]:
    """The friction fit's inputs from free-space sessions, per session: joint velocities (N, 7),
    dynamics residuals (N, 7), the observer's sample periods (N,) s or None, and the joint
    accelerations (N, 7) as the estimator computes them (:func:`causal_acceleration`)."""
    est = WrenchEstimator(model, payload, dynamics=config)
    dqs, residuals, steps, qdds = [], [], [], []
    for q, dq, tau, _, t in map(_session, train):
        terms = est._terms(_check_joint("q", q), _check_joint("dq", dq))
        tau_pay = _check_joint("tau_J", tau) - terms.g0
        if payload is not None:
            tau_pay = tau_pay - est._payload_torque(terms.Jf, terms.R)
        h = observer_steps(t, config) if config.method == "observer" else None
        if config.method == "observer":
            residuals.append(est.observer_torque(tau_pay, terms, h))
        else:
            residuals.append(tau_pay - terms.tau_inertial)
        dqs.append(dq)
        steps.append(h)
        qdds.append(causal_acceleration(dq, sample_periods(t, config), config.dt))
    return dqs, residuals, steps, qdds


def identify_wrench_dynamics(model: Fr3Model, payload: PayloadEstimate | None, train: list, held_out: list,
                             config: DynamicsConfig | None = None, *, v_smooth: float | None = None,
                             lead_s: float | None = None) -> WrenchDynamicsModel:
    """Fit joint friction on free-space ``train`` sessions and select the dynamics and friction
    stages per axis on ``held_out`` ones.

    Sessions are ``(q, dq, tau_J, hold)`` tuples ((N, 7) arrays and the initial-hold mask or None),
    or ``(q, dq, tau_J, hold, t)`` with the sample times (N,) s (see :meth:`WrenchEstimator.estimate`).
    ``config`` the dynamics (default the observer). ``v_smooth`` the friction's tanh width (rad/s);
    None: the one of ``FRICTION_WIDTHS`` whose friction stage has the smallest held-out mean squared
    force error (fx, fy, fz together: one width per arm moves every axis), each width's held-out RMS
    (6,) kept in ``friction_widths``. ``lead_s`` the Coulomb term's lead (s); None: the one of
    ``FRICTION_LEADS`` with the smallest held-out force error at that width (each lead's held-out RMS
    in ``friction_leads``). The other variant (``"rnea"`` beside the observer) is fitted
    the same way with the chosen width and its held-out RMS of the friction stage on every axis is
    reported beside the chosen one's in ``alternatives``.
    """
    config = config or DynamicsConfig()
    if not train or not held_out:
        raise ValueError(f"identify_wrench_dynamics: expected training and held-out free-space sessions, "
                         f"found {len(train)} and {len(held_out)}")
    if v_smooth is not None and not v_smooth > 0:
        raise ValueError(f"v_smooth: expected None or > 0 rad/s, found {v_smooth}")
    if lead_s is not None and not (lead_s >= 0 and np.isfinite(lead_s)):
        raise ValueError(f"lead_s: expected None or a finite lead >= 0 s, found {lead_s}")
    held_sessions = list(map(_session, held_out))

    def held_out_stages(cfg, friction):
        full = WrenchEstimator(model, payload, dynamics=cfg, friction=friction)
        return [full.estimate(q, dq, tau, hold=hold, t=t) for q, dq, tau, hold, t in held_sessions]

    def friction_rms(held):
        return np.sqrt(np.mean(np.concatenate([h.friction for h in held]) ** 2, 0))

    alternatives, widths, leads = {}, {}, {}
    chosen = None
    other = "rnea" if config.method == "observer" else "observer"

    def held_out_fit(cfg, data, width, lead):
        friction = _fit_friction(data, cfg, width, lead)
        return friction, held_out_stages(cfg, friction)

    def best_of(table, candidates, fit):
        """Each candidate's held-out RMS into ``table``; the (candidate, friction, held-out stages) with
        the least force error (fx, fy, fz together)."""
        best = None
        for c in candidates:
            friction, held = fit(c)
            table[c] = friction_rms(held)
            if best is None or np.sum(table[c][:3] ** 2) < np.sum(table[best[0]][:3] ** 2):
                best = c, friction, held
        return best

    for cfg in (config, DynamicsConfig(method=other, observer_gain=config.observer_gain, cutoff_hz=config.cutoff_hz,
                                       dt=config.dt)):
        data = _friction_data(model, payload, cfg, train)
        if chosen is None:
            lead = 0.0 if lead_s is None else lead_s
            if v_smooth is None:
                v_smooth, friction, held = best_of(widths, FRICTION_WIDTHS,
                                                   lambda w: held_out_fit(cfg, data, w, lead))
            else:
                friction, held = held_out_fit(cfg, data, v_smooth, lead)
            if lead_s is None:  # the lead after the width; the zero lead's fit is the one just made
                lead_s, friction, held = best_of(
                    leads, FRICTION_LEADS,
                    lambda t, zero=(friction, held): zero if t == 0.0 else held_out_fit(cfg, data, v_smooth, t))
            chosen = friction, held
        else:
            friction, held = held_out_fit(cfg, data, v_smooth, lead_s)
        alternatives[cfg.method] = friction_rms(held)
    friction, held = chosen
    axes, rms = select_stage_axes(held, stages=("dynamics", "friction"))
    dyn = WrenchDynamicsModel(config=config, friction=friction, stage_axes=axes, heldout_rms=rms,
                              alternatives=alternatives, friction_widths=widths, friction_leads=leads)
    if config.transient:
        _select_transient(dyn, model, payload, held_out)
    return dyn


def _select_transient(dyn: WrenchDynamicsModel, model, payload, held_out: list) -> None:
    """Set the transient stage of ``dyn`` from the held-out sweeps: its scale ``c`` times the RMS of
    the fast-minus-slow difference per axis, kept on an axis where the held-out RMS rises by at most
    ``TRANSIENT_MAX_RISE`` (free space shows only its cost: the fast observer's noise)."""
    base = dyn.estimator(model, payload)
    sessions = list(map(_session, held_out))
    held = [base.estimate(q, dq, tau, hold=hold, t=t) for q, dq, tau, hold, t in sessions]
    gap = np.concatenate([h.transient_gap for h in held])
    gap_rms = np.sqrt(np.mean(gap**2, 0))
    scale = dyn.config.transient_sigmas * gap_rms
    before = np.concatenate([h.friction for h in held])
    after = before + np.concatenate([transient_correction(h.transient_gap, scale, dyn.config,
                                                          sample_periods(s[4], dyn.config), slow=h.friction + h.bias)
                                     for h, s in zip(held, sessions)])
    r_before, r_after = np.sqrt(np.mean(before**2, 0)), np.sqrt(np.mean(after**2, 0))
    on = (gap_rms > 0) & (r_after <= (1.0 + TRANSIENT_MAX_RISE) * r_before)
    dyn.transient_scale = np.where(on, scale, 0.0)
    dyn.transient_gap_rms = gap_rms
    dyn.stage_axes["transient"] = on
    dyn.heldout_rms["transient"] = np.where(on, r_after, r_before)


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
                              hold=hold, t=recording.t)
