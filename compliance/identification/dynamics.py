"""Rigid-body dynamics and joint friction for the sensorless wrench (beyond the paper).

The FR3's link-side torque sensors read

    tau_J = g(q) + M(q) qdd + C(q, dq) dq + tau_fric(dq) + J^T w

(``w`` the wrench by the tool on the environment). The paper's static estimator removes only
``g``; wiping excites the inertial and friction terms, which it reads as contact. Two ways to
remove the dynamics from the nominal model (with the identified payload added to link 7):

* ``"observer"`` (default): the generalized-momentum observer of sensorless collision detection.
  With ``p = M dq`` and ``dp/dt = M qdd + (C + C^T) dq``, the residual
  ``r_k = a r_{k-1} + K (dt u_{k-1} - (p_k - p_{k-1}))``, ``u = tau_J - g + C^T dq``,
  ``a = 1 - K dt``, is a first-order low-pass (gain ``K`` rad/s) of ``J^T w + tau_fric``. It needs no
  joint acceleration, and its one gain sets the bandwidth.
* ``"rnea"``: ``tau_J - g - M qdd_f - C dq`` with ``qdd_f`` the causal second-order Butterworth
  low-pass (``cutoff_hz``) of the backward difference of ``dq``. The filter lag of ``qdd_f`` against
  the instantaneous torque shows as error in fast motion; it is kept as the alternative measured
  against the observer (``benchmarks/bench_wrench.py``).

Joint friction ``tau_fric,j = f_v,j dq_j + f_c,j tanh((dq_j + T qdd_j) / v_s)`` (viscous, smooth
Coulomb) is identified by linear least squares on free-space sweeps, where ``w = 0``: the dynamics
residual is friction plus a per-session constant offset (the torque sensors' drift), both fitted
together. Under the observer the friction regressors pass through the same low-pass as the residual.
The width ``v_s`` is chosen on the held-out sweeps (:data:`~compliance.identification.wrench.FRICTION_WIDTHS`,
0.1 to 20 mrad/s): a width wider than the joints' own stick-slip transition reads the Coulomb
torque as missing at every slow joint and stroke reversal (measured on the simulated rig: 0.2
mrad/s against the former fixed 20 lowers the in-contact error by a quarter on fx and fz).

The lead ``T`` (s; ``qdd`` the causal backward difference of ``dq``) lets the Coulomb term turn with
the velocity ``T`` ahead: a dry friction that holds a joint until the load turns it (stiction, and
MuJoCo's soft friction constraint, which flips with the load 10-15 ms before the velocity does)
changes sign before the velocity. It is chosen on the held-out sweeps from
:data:`~compliance.identification.wrench.FRICTION_LEADS` (0 or 5 ms), after the width. Measured on
the simulated rig (``benchmarks/bench_wrench.py``'s campaign and the demo campaign, 10 ms means): 5
ms lowers the held-out error on every axis, in contact fx by 4-7 % and fz by 2 %, raises fy in
contact by 4 %, and takes the demo's learned rollouts' free motion above 2 N from 8 settled 10 ms
steps to none; 10 ms reads the held-out sweeps slightly better still but raises fy in contact by 12-15
% (the lead then turns loaded joints at the stroke reversals too early), so the candidates stop at 5.

Beyond the issue's stages, the transient stage (``DynamicsConfig.fast_gain``): a second, fast
observer (gain ``fast_gain``, per-step factor ``1 - exp(-K h)``, stable at any period) runs beside
the slow one on the same inputs. Their difference ``d`` (friction stage, per wrench axis) is the
slow observer's lag plus the fast one's extra noise and model error; the transient stage adds
``(1 - exp(-d^2 / (2 S^2))) d`` to the final estimate, with the switch-over ``S^2 = c^2 (s^2 +
v)``: ``s`` the RMS of ``d`` on held-out free-space sweeps, ``c`` ``transient_sigmas`` and ``v``
the running mean of the previous ``d^2`` over ``transient_window_s``. Where the two agree to the
noise (free space, steady contact) the slow, quiet estimate stands; at a contact transient after a
quiet spell (touch-down, lift-off, a stroke reversal's friction flip) the estimate follows the
fast one. The running term keeps it off in jerky free motion, where the fast observer reads the
model's inertia error at accelerations the sweeps never reach (a rollout's chunk switches: 12-22
rad/s^2 against the sweeps' 1-3). It applies only where the fast observer reads more force than the
slow one: following it toward less force cannot read free motion as contact, and after a lift-off
from a rough contact the raised switch-over would leave the slow observer's decay in the estimate.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import pinocchio as pin
from scipy.signal import butter, lfilter

from compliance.identification.online_kernel import varstep_lowpass
from compliance.identification.payload import PayloadEstimate
from compliance.robot_model import N_JOINTS, Fr3Model

__all__ = [
    "DYNAMICS_METHODS",
    "DynamicsConfig",
    "JointFriction",
    "fit_joint_friction",
    "payload_model",
    "ObserverFilter",
    "FastObserverFilter",
    "sample_periods",
    "causal_acceleration",
]

DYNAMICS_METHODS = ("observer", "rnea")


@dataclass(frozen=True)
class DynamicsConfig:
    """How the rigid-body dynamics are removed.

    ``method`` ``"observer"`` or ``"rnea"``; ``observer_gain`` K (1/s) of the momentum observer:
    100 /s, a 10 ms time constant (16 Hz), a thirtieth of the 300 ms label window. Measured on the
    simulated rig (two demonstrations, in-contact RMSE fx fy fz against the true wrench, and the
    held-out free-space RMS): K = 50: 0.95 0.56 0.94 N, 0.25 0.23 0.20 N; K = 100: 0.88 0.50 0.92,
    0.26 0.23 0.21; K = 200: 0.82 0.47 0.89, 0.27 0.24 0.22. A faster observer follows the stroke
    reversals better and lets more sensor noise through. ``cutoff_hz`` of the ``"rnea"``
    acceleration filter; ``dt`` the sample period (s).

    ``fast_gain`` (1/s) the transient stage's fast observer (None: no transient stage; observer
    only), ``transient_sigmas`` its switch-over ``c`` in held-out RMS of the fast-slow difference,
    ``transient_window_s`` (s) the time constant of the running mean that raises the switch-over
    while the difference stays large, where the fast observer reads more force (None: the held-out
    scale alone). Measured on ``benchmarks/bench_wrench.py``'s campaign (slow gain 100 /s; in-contact
    RMSE fx fy fz at 1 kHz against the true eraser wrench, then the held-out noise floor): no transient stage
    0.55 0.36 0.46 N, 0.27 0.12 0.21 N; fast 2000 /s, c = 3, window 0.3 s: 0.42 0.29 0.33 N, 0.28
    0.12 0.21 N; no window: 0.42 0.28 0.32 N, 0.28 0.12 0.22 N, but in the demo's jerky rollouts it
    reads free motion as contact 1.1-4.8 times as often as the slow observer (the window: less often
    than it); fast 500 /s: 0.45 0.30 0.36 N; 4000 /s as 2000; c = 2: 0.42 0.28 0.32 N, 0.28 0.12 0.22 N;
    c = 4: 0.43 0.30 0.34 N; the window only where the fast observer reads more force (the default
    since it was measured): 0.41 0.28 0.32 N, 0.28 0.12 0.21 N (``docs/results/wrench/README.md``).
    """

    method: str = "observer"
    observer_gain: float = 100.0
    cutoff_hz: float = 10.0
    dt: float = 1e-3
    fast_gain: float | None = 2000.0
    transient_sigmas: float = 3.0
    transient_window_s: float | None = 0.3

    def __post_init__(self) -> None:
        if self.method not in DYNAMICS_METHODS:
            raise ValueError(f"DynamicsConfig.method: expected one of {DYNAMICS_METHODS}, found {self.method!r}")
        if not 0 < self.observer_gain * self.dt < 1:
            raise ValueError(f"DynamicsConfig.observer_gain: expected 0 < K dt < 1, found K = {self.observer_gain} "
                             f"1/s at dt = {self.dt} s")
        if not 0 < self.cutoff_hz < 0.5 / self.dt:
            raise ValueError(f"DynamicsConfig.cutoff_hz: expected in (0, {0.5 / self.dt}) Hz, found {self.cutoff_hz}")
        if self.fast_gain is not None and not self.fast_gain > self.observer_gain:
            raise ValueError(f"DynamicsConfig.fast_gain: expected None or above observer_gain "
                             f"({self.observer_gain} 1/s), found {self.fast_gain}")
        if not self.transient_sigmas > 0:
            raise ValueError(f"DynamicsConfig.transient_sigmas: expected > 0, found {self.transient_sigmas}")
        if self.transient_window_s is not None and not self.transient_window_s > 0:
            raise ValueError(f"DynamicsConfig.transient_window_s: expected None or > 0 s, found {self.transient_window_s}")

    def __setstate__(self, state: dict) -> None:
        # a config pickled before a field existed takes that field's default
        for f in fields(self):
            object.__setattr__(self, f.name, f.default)
        for k, v in state.items():
            object.__setattr__(self, k, v)

    @property
    def transient(self) -> bool:
        """Whether the transient stage runs (the observer with a fast gain)."""
        return self.method == "observer" and self.fast_gain is not None

    def to_dict(self) -> dict:
        return {"method": self.method, "observer_gain": self.observer_gain, "cutoff_hz": self.cutoff_hz, "dt": self.dt,
                "fast_gain": self.fast_gain, "transient_sigmas": self.transient_sigmas,
                "transient_window_s": self.transient_window_s}


def payload_model(model: Fr3Model, payload: PayloadEstimate | None) -> tuple[pin.Model, pin.Data]:
    """A copy of the nominal pinocchio model with the identified payload added to link 7.

    The payload is a point mass at its identified CoM (its own rotational inertia is unknown from
    static poses and negligible against the arm's at wiping speeds).
    """
    pm = model.model.copy()
    if payload is not None:
        flange = model.model.frames[model.flange_frame_id]
        c_joint = flange.placement.act(np.asarray(payload.com, float))
        jid = flange.parentJoint
        pm.inertias[jid] = pm.inertias[jid] + pin.Inertia(float(payload.mass), c_joint, np.zeros((3, 3)))
    return pm, pm.createData()


class ObserverFilter:
    """The observer's low-pass ``y_k = a y_{k-1} + K dt x_{k-1}`` (one-sample delay, unit DC gain),
    started at rest (``y_{-1} = x_{-1} = x_0``). Offline on (N, d) arrays; the online form is
    :meth:`step`."""

    def __init__(self, gain: float, dt: float) -> None:
        self.gain = float(gain)
        self.k_dt = float(gain) * float(dt)
        self.a = 1.0 - self.k_dt

    def filter(self, x: np.ndarray, steps: np.ndarray | None = None) -> np.ndarray:
        """``x`` (N, d) filtered; ``steps`` (N,) s the period before each sample where they vary
        (:func:`observer_steps`; ``steps[0]`` unused), None: the configured one."""
        return _first_order(x, self.k_dt, self.gain, steps, exact=False)

    def step(self, y_prev: np.ndarray, x_prev: np.ndarray) -> np.ndarray:
        return self.a * y_prev + self.k_dt * x_prev


class FastObserverFilter:
    """The fast observer's low-pass ``y_k = y_{k-1} + b_k (x_{k-1} - y_{k-1})``, ``b = 1 - exp(-K h)``
    (exact for a constant input over the period, stable at any period ``h``), started at rest.
    Offline on (N, d) arrays with the configured period or each sample's own
    (:func:`sample_periods`)."""

    def __init__(self, gain: float, dt: float) -> None:
        self.gain = float(gain)
        self.b = -float(np.expm1(-float(gain) * float(dt)))

    def filter(self, x: np.ndarray, periods: np.ndarray | None = None) -> np.ndarray:
        return _first_order(x, self.b, self.gain, periods, exact=True)


def _first_order(x: np.ndarray, b: float, gain: float, periods: np.ndarray | None, *, exact: bool) -> np.ndarray:
    """``y_k = (1 - b) y_{k-1} + b x_{k-1}`` over (N, d) ``x`` from ``y_0 = x_0``; where ``periods``
    (N,) s vary, ``b`` per sample from ``gain`` (Euler ``K h`` or, ``exact``, ``1 - exp(-K h)``)."""
    x = np.asarray(x, float)
    if x.shape[0] == 0:
        return x.copy()
    if periods is not None:
        flat = np.ascontiguousarray(x.reshape(x.shape[0], -1))
        out = np.empty_like(flat)
        varstep_lowpass(flat, np.ascontiguousarray(periods, dtype=float), float(gain), exact, out)
        return out.reshape(x.shape)
    prev = np.empty_like(x)
    prev[0] = x[0]
    prev[1:] = x[:-1]
    a = 1.0 - b
    y, _ = lfilter([b], [1.0, -a], prev, axis=0, zi=(a * x[0])[None, ...])
    return y


def sample_periods(t: np.ndarray | None, config: DynamicsConfig) -> np.ndarray | None:
    """The period before each sample (N,) s of a recording with sample times ``t``, unclipped (the
    fast observer's factor ``1 - exp(-K h)`` is stable at any period); None where ``t`` is None or
    every period is the configured one (to 1e-6 s). Times must not go back (:func:`observer_steps`)."""
    h = observer_steps(t, config)
    if h is None:
        return None
    return np.concatenate([[config.dt], np.diff(np.asarray(t, float).reshape(-1))])


def observer_steps(t: np.ndarray | None, config: DynamicsConfig) -> np.ndarray | None:
    """The period before each sample (N,) s of a recording with sample times ``t`` (N,) s, for the
    observer's filters: each clipped to 0.5 / K as online (a long gap settles the filter, never
    overshoots). None where ``t`` is None or every period is the configured ``dt`` (to 1e-6 s): the
    constant-coefficient filters apply, bit for bit as before. Raises on times that go back."""
    if t is None:
        return None
    t = np.asarray(t, float).reshape(-1)
    if t.size < 2:
        return None
    d = np.diff(t)
    if not np.all(np.isfinite(d)) or np.any(d < 0):
        i = int(np.flatnonzero(~(d >= 0))[0])
        raise ValueError(f"t: expected non-decreasing finite sample times, found {t[i]!r} then {t[i + 1]!r} "
                         f"at sample {i + 1}")
    if np.all(np.abs(d - config.dt) < 1e-6):
        return None
    return np.concatenate([[config.dt], np.minimum(d, 0.5 / config.observer_gain)])


def rnea_acceleration(dq: np.ndarray, cutoff_hz: float, dt: float) -> np.ndarray:
    """Causal filtered joint acceleration (N, 7): Butterworth(2) low-pass of the backward difference."""
    d = np.zeros_like(dq)
    d[1:] = np.diff(dq, axis=0) / dt
    b, a = butter(2, cutoff_hz * 2.0 * dt)
    return lfilter(b, a, d, axis=0)


@dataclass
class JointFriction:
    """Per-joint viscous and smooth Coulomb friction (link side), fitted on free-space sweeps.

    ``viscous`` (7,) N m s/rad, ``coulomb`` (7,) N m, ``v_smooth`` rad/s (tanh width);
    ``rms_before``/``rms_after`` (7,) N m the fit's training residual; ``n_samples``.
    """

    viscous: np.ndarray
    coulomb: np.ndarray
    v_smooth: float
    rms_before: np.ndarray
    rms_after: np.ndarray
    n_samples: int
    lead_s: float = 0.0
    """The Coulomb term's lead T (s); 0: none (a class default, so models pickled before it read 0)."""

    def regressors(self, dq: np.ndarray, qdd: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Viscous and Coulomb regressors (..., 7) at ``dq`` (rad/s) and ``qdd`` (rad/s^2, None: 0)."""
        dq = np.asarray(dq, float)
        v = dq if qdd is None or self.lead_s == 0.0 else dq + self.lead_s * np.asarray(qdd, float)
        return dq, np.tanh(v / self.v_smooth)

    def torque(self, dq: np.ndarray, qdd: np.ndarray | None = None) -> np.ndarray:
        """Friction torque (..., 7) N m at joint velocities ``dq`` (..., 7) rad/s and accelerations
        ``qdd`` (..., 7) rad/s^2 (:func:`causal_acceleration`; None: at zero acceleration)."""
        v, s = self.regressors(dq, qdd)
        return self.viscous * v + self.coulomb * s

    def to_dict(self) -> dict:
        return {"viscous": self.viscous.tolist(), "coulomb": self.coulomb.tolist(), "v_smooth": self.v_smooth,
                "lead_s": float(self.lead_s), "rms_before": self.rms_before.tolist(),
                "rms_after": self.rms_after.tolist(), "n_samples": self.n_samples}


def causal_acceleration(dq: np.ndarray, periods: np.ndarray | None = None, dt: float = 1e-3) -> np.ndarray:
    """Backward difference of ``dq`` (N, 7) rad/s: ``(dq_i - dq_{i-1}) / h_i`` (N, 7) rad/s^2, 0 at
    the first sample; ``h_i`` the period before sample i (``periods`` (N,) s, :func:`sample_periods`)
    or ``dt``. What the online estimator computes from the previous sample."""
    dq = np.asarray(dq, float)
    out = np.zeros_like(dq)
    if dq.shape[0] > 1:
        h = dt if periods is None else np.asarray(periods, float)[1:, None]
        out[1:] = np.diff(dq, axis=0) / h
    return out


def fit_joint_friction(dq: list[np.ndarray], residual: list[np.ndarray], *, v_smooth: float = 0.02,
                       lowpass: ObserverFilter | None = None, steps: list | None = None, lead_s: float = 0.0,
                       qdd: list[np.ndarray] | None = None) -> JointFriction:
    """Least-squares friction from free-space sessions.

    ``dq`` and ``residual`` lists of per-session (N_s, 7) arrays: joint velocities (rad/s) and the
    dynamics-stage joint torque residual (N m), where friction and a constant offset per session
    are all that is left. ``lowpass`` the filter the residual went through (the observer's), applied
    to the regressors too; None for an unfiltered residual. ``steps`` per session the periods
    (:func:`observer_steps`, None: the configured one) the filter ran with. ``lead_s`` the Coulomb
    term's lead (s) with ``qdd`` per session the accelerations (N_s, 7) it needs
    (:func:`causal_acceleration`).
    """
    if len(dq) != len(residual) or not dq:
        raise ValueError(f"dq, residual: expected equal non-empty lists of sessions, found {len(dq)} and {len(residual)}")
    if not v_smooth > 0:
        raise ValueError(f"v_smooth: expected > 0 rad/s, found {v_smooth}")
    if not (lead_s >= 0 and np.isfinite(lead_s)):
        raise ValueError(f"lead_s: expected a finite lead >= 0 s, found {lead_s}")
    if lead_s > 0 and (qdd is None or len(qdd) != len(dq)):
        raise ValueError(f"qdd: a lead needs one acceleration array per session, found "
                         f"{None if qdd is None else len(qdd)} for {len(dq)} sessions")
    n_s = len(dq)
    regs, ys = [], []
    for i, (v, r) in enumerate(zip(dq, residual)):
        v, r = np.asarray(v, float), np.asarray(r, float)
        if v.ndim != 2 or v.shape[1] != N_JOINTS or r.shape != v.shape:
            raise ValueError(f"session {i}: expected dq and residual of shape (N, {N_JOINTS}), found {v.shape} and {r.shape}")
        v_c = v
        if lead_s > 0:
            a = np.asarray(qdd[i], float)
            if a.shape != v.shape:
                raise ValueError(f"session {i}: expected qdd of shape {v.shape} like dq, found {a.shape}")
            v_c = v + lead_s * a
        a_v, a_c = v, np.tanh(v_c / v_smooth)
        if lowpass is not None:
            h = None if steps is None else steps[i]
            a_v, a_c = lowpass.filter(a_v, h), lowpass.filter(a_c, h)
        regs.append((a_v, a_c, i))
        ys.append(r)
    n = sum(y.shape[0] for y in ys)
    viscous, coulomb = np.zeros(N_JOINTS), np.zeros(N_JOINTS)
    before, after = np.zeros(N_JOINTS), np.zeros(N_JOINTS)
    for j in range(N_JOINTS):
        A = np.zeros((n, 2 + n_s))
        y = np.empty(n)
        s = 0
        for (a_v, a_c, i), r in zip(regs, ys):
            e = s + r.shape[0]
            A[s:e, 0], A[s:e, 1], A[s:e, 2 + i], y[s:e] = a_v[:, j], a_c[:, j], 1.0, r[:, j]
            s = e
        x = np.linalg.lstsq(A, y, rcond=None)[0]
        viscous[j], coulomb[j] = x[0], x[1]
        offsets = A[:, 2:] @ x[2:]
        before[j] = np.sqrt(np.mean((y - offsets) ** 2))
        after[j] = np.sqrt(np.mean((y - A @ x) ** 2))
    return JointFriction(viscous=viscous, coulomb=coulomb, v_smooth=float(v_smooth), rms_before=before,
                         rms_after=after, n_samples=int(n), lead_s=float(lead_s))
