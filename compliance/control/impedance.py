"""CRISP-style Cartesian impedance controller (1 kHz), hardware-agnostic.

Law (paper Eq. controller-law), all task quantities in the arm's base frame at the TCP::

    tau = J^T [K e + D (xd_eq - xd)] + C(q, dq) dq + tau_null
    e   = [p_eq - p, log(R_eq R^T)]          (clipped: |e_p| <= 0.1 m, |e_r| <= 0.5 rad)
    D   = 2 zeta sqrt(K)                      (matrix square root for a full SPD K; zeta = 1)
    xd  = J dq                                (TCP linear velocity and angular velocity, base frame)

The orientation error is the rotation vector of ``R_eq R^T`` (base-frame axis-angle carrying the
current orientation onto the equilibrium); with LOCAL_WORLD_ALIGNED Jacobian rows ``[v; w]`` the
wrench ``[f; m]`` is a force at the TCP and a moment, both in base coordinates. The command is
gravity-free: the robot (Franka firmware, or the simulator) adds g(q).

Nullspace posture PD: ``tau_null = N^T (K_n (q_null - q) - D_n dq)`` with either the kinematic
projector ``N = I - J^+ J`` (``J^+`` the right pseudo-inverse, the default, as in CRISP) or the
dynamically consistent ``N = I - Jbar J`` with ``Jbar = M^-1 J^T (J M^-1 J^T)^-1``. The cap
(5 N m) scales the projected vector uniformly (by its 2-norm, or by its largest entry for
``nullspace_cap="max_abs"``), so the capped term stays in the nullspace: per-joint clipping
would leak into the task-space force.

The final command is clipped to the joint torque limits (optional) and then rate-limited to
0.5 N m per cycle relative to the previous command; since the previous command is inside the
limits, both bounds hold on every output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dposv

from compliance.control.rotations import as_position_rotation
from compliance.robot_model import N_JOINTS, Q_HOME, Fr3Model

__all__ = ["ImpedanceConfig", "ControllerDiagnostics", "CartesianImpedanceController", "damping_from_stiffness"]

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass
class ImpedanceConfig:
    """Settings of :class:`CartesianImpedanceController` (SI units, 1 kHz defaults)."""

    dt: float = 1e-3
    """Control period (s)."""
    damping_ratio: float = 1.0
    """zeta in D = 2 zeta sqrt(K) (critical damping of a unit mass)."""
    max_translation_error: float | None = 0.1
    """Clip of the translational error norm (m); None disables."""
    max_rotation_error: float | None = 0.5
    """Clip of the rotational error norm (rad); None disables."""
    nullspace_stiffness: float | np.ndarray = 10.0
    """Posture stiffness K_n (N m/rad), scalar or (7,)."""
    nullspace_damping: float | np.ndarray | None = None
    """Posture damping D_n (N m s/rad), scalar or (7,); None -> 2 sqrt(K_n)."""
    q_null: np.ndarray = field(default_factory=lambda: Q_HOME.copy())
    """Pinned nullspace posture (7,) rad."""
    nullspace_projector: str = "kinematic"
    """"kinematic" (I - J^+ J) or "dynamic" (I - Jbar J, dynamically consistent)."""
    nullspace_cap: float | None = 5.0
    """Cap of the nullspace torque (N m); None disables."""
    nullspace_cap_mode: str = "norm"
    """"norm": ||tau_null||_2 <= cap; "max_abs": max |tau_null,i| <= cap (uniform scaling)."""
    pinv_damping: float = 1e-6
    """lambda in J^+ = J^T (J J^T + lambda^2 I)^-1 (m, rad), keeps J^+ finite at singularities."""
    torque_rate_limit: float | None = 0.5
    """Max |tau_k - tau_{k-1}| per joint per cycle (N m); None disables."""
    torque_limits: np.ndarray | str | None = None
    """Joint torque saturation (7,) N m, "model" for the URDF effort limits, or None."""
    coriolis: bool = True
    """Add the nominal C(q, dq) dq."""

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first invalid field."""
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise ValueError(f"ImpedanceConfig.dt: expected a positive period in s, found {self.dt}")
        if not self.damping_ratio >= 0:
            raise ValueError(f"ImpedanceConfig.damping_ratio: expected >= 0, found {self.damping_ratio}")
        for name in ("max_translation_error", "max_rotation_error", "nullspace_cap", "torque_rate_limit"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"ImpedanceConfig.{name}: expected > 0 or None, found {v}")
        if self.nullspace_projector not in ("kinematic", "dynamic"):
            raise ValueError(
                f"ImpedanceConfig.nullspace_projector: expected 'kinematic' or 'dynamic', found {self.nullspace_projector!r}"
            )
        if self.nullspace_cap_mode not in ("norm", "max_abs"):
            raise ValueError(
                f"ImpedanceConfig.nullspace_cap_mode: expected 'norm' or 'max_abs', found {self.nullspace_cap_mode!r}"
            )
        if np.shape(self.q_null) != (N_JOINTS,):
            raise ValueError(f"ImpedanceConfig.q_null: expected shape (7,), found {np.shape(self.q_null)}")
        for name in ("nullspace_stiffness", "nullspace_damping"):
            v = getattr(self, name)
            if v is None:
                continue
            a = np.asarray(v, dtype=float)
            if a.shape not in ((), (N_JOINTS,)) or np.any(a < 0) or not np.all(np.isfinite(a)):
                raise ValueError(f"ImpedanceConfig.{name}: expected a scalar or (7,) of finite values >= 0, found {v!r}")
        if self.pinv_damping < 0:
            raise ValueError(f"ImpedanceConfig.pinv_damping: expected >= 0, found {self.pinv_damping}")
        if isinstance(self.torque_limits, str):
            if self.torque_limits != "model":
                raise ValueError(f"ImpedanceConfig.torque_limits: expected (7,), 'model' or None, found {self.torque_limits!r}")
        elif self.torque_limits is not None:
            a = np.asarray(self.torque_limits, dtype=float)
            if a.shape != (N_JOINTS,) or np.any(a <= 0):
                raise ValueError(f"ImpedanceConfig.torque_limits: expected (7,) positive N m, found {self.torque_limits!r}")


@dataclass(slots=True)
class ControllerDiagnostics:
    """What one :meth:`CartesianImpedanceController.compute` call did (arrays are fresh each cycle)."""

    x: np.ndarray
    """TCP pose [p, rotvec] (6,) in the base frame."""
    xd: np.ndarray
    """TCP twist [v, w] (6,) in the base frame (m/s, rad/s)."""
    pose_error_raw: np.ndarray
    """Unclipped error [p_eq - p, log(R_eq R^T)] (6,)."""
    pose_error: np.ndarray
    """Error after norm clipping (6,)."""
    translation_clipped: bool
    rotation_clipped: bool
    wrench: np.ndarray
    """Commanded task wrench K e + D (xd_eq - xd) (6,) N, N m."""
    tau_task: np.ndarray
    tau_coriolis: np.ndarray
    tau_null: np.ndarray
    nullspace_capped: bool
    tau_desired: np.ndarray
    """Sum before torque saturation and rate limiting (7,) N m."""
    torque_limited: bool
    rate_limited: bool
    tau: np.ndarray
    """Command sent (7,) N m, gravity-free."""


def damping_from_stiffness(K: np.ndarray, damping_ratio: float = 1.0) -> np.ndarray:
    """D = 2 zeta sqrt(K): elementwise for a (6,) diagonal, symmetric matrix square root for (6, 6) SPD."""
    K = np.asarray(K, dtype=float)
    if K.ndim == 1:
        return 2.0 * damping_ratio * np.sqrt(K)
    w, V = np.linalg.eigh(0.5 * (K + K.T))
    return (2.0 * damping_ratio) * (V * np.sqrt(np.maximum(w, 0.0))) @ V.T


def _nonneg_finite(K: np.ndarray) -> bool:
    """All of the (6,) ``K`` finite and >= 0 (Python floats: cheaper than ``K.min()`` on 6 entries)."""
    kl = K.tolist()
    return min(kl) >= 0 and math.isfinite(math.sumprod(kl, kl))  # overflows where K @ K does


def _clip_norm(v: np.ndarray, limit: float | None) -> tuple[np.ndarray, bool]:
    if limit is None:
        return v, False
    n = math.sqrt(float(v @ v))
    if n > limit:
        return v * (limit / n), True
    return v, False


class CartesianImpedanceController:
    """Variable Cartesian impedance controller for one FR3 (see the module docstring for the law).

    Usage: ``ctrl.reset(q)`` once, then every cycle ``tau = ctrl.compute(q, dq, x_eq, K)`` with
    ``K`` the base-frame stiffness, (6,) diagonal or (6, 6) SPD. ``ctrl.last`` holds the
    :class:`ControllerDiagnostics` of the latest call. Not thread-safe (own pinocchio Data).
    """

    def __init__(self, model: Fr3Model, config: ImpedanceConfig | None = None) -> None:
        self.config = config if config is not None else ImpedanceConfig()
        self.config.validate()
        c = self.config
        self.fr3 = model
        self._model = model.model
        self._data = self._model.createData()
        # A gravity-free copy: its nonLinearEffects is exactly C(q, dq) dq in one pass.
        self._model_nog = pin.Model(self._model)
        self._model_nog.gravity.linear = np.zeros(3)
        self._data_nog = self._model_nog.createData()
        self._fid = model.tcp_frame_id
        self._kn = np.broadcast_to(np.asarray(c.nullspace_stiffness, dtype=float), (N_JOINTS,)).copy()
        dn = 2.0 * np.sqrt(self._kn) if c.nullspace_damping is None else c.nullspace_damping
        self._dn = np.broadcast_to(np.asarray(dn, dtype=float), (N_JOINTS,)).copy()
        self._q_null = np.asarray(c.q_null, dtype=float).copy()
        if isinstance(c.torque_limits, str):
            self._tau_lim = np.asarray(model.tau_max, dtype=float).copy()
        elif c.torque_limits is not None:
            self._tau_lim = np.asarray(c.torque_limits, dtype=float).copy()
        else:
            self._tau_lim = None
        self._lam2I = (c.pinv_damping**2) * np.eye(6)
        self._eye7 = np.eye(N_JOINTS)
        self._tau_prev = np.zeros(N_JOINTS)
        self.last: ControllerDiagnostics | None = None
        self._tcp_views = self._live_tcp_views()

    def _live_tcp_views(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(p (3,), R (3, 3)) views of ``data.oMf[tcp]`` if pinocchio hands out references that
        computeFrameJacobian refreshes in place (saves indexing oMf every cycle); None otherwise."""
        M = self._data.oMf[self._fid]
        p, R = M.translation, M.rotation
        for q in (Q_HOME, Q_HOME + 0.1):
            pin.computeFrameJacobian(self._model, self._data, q, self._fid, _LWA)
            M_now = self._data.oMf[self._fid]
            if not (np.array_equal(p, M_now.translation) and np.array_equal(R, M_now.rotation)):
                return None
        self._oMf_tcp = M  # keeps the proxy alive along with the views
        return p, R

    # ---------------------------------------------------------------------------------------
    def reset(self, q: np.ndarray, tau_prev: np.ndarray | None = None) -> None:
        """Start a new control run at joint positions ``q`` (7,) rad.

        ``tau_prev`` (7,) N m is the command currently applied (zero by default); the torque
        rate limiter ramps from it.
        """
        self._check_joint_vector(q, "q")
        self._tau_prev = np.zeros(N_JOINTS) if tau_prev is None else self._check_joint_vector(tau_prev, "tau_prev").copy()
        self.last = None

    @property
    def previous_command(self) -> np.ndarray:
        """The last command (7,) N m (the rate limiter's reference)."""
        return self._tau_prev.copy()

    def current_pose(self, q: np.ndarray) -> np.ndarray:
        """TCP pose [p, rotvec] (6,) at ``q``: the hold target to start a run with zero error."""
        return self.fr3.tcp_pose(self._check_joint_vector(q, "q"))

    # ---------------------------------------------------------------------------------------
    def compute(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        x_eq: np.ndarray,
        K: np.ndarray,
        xd_eq: np.ndarray | None = None,
    ) -> np.ndarray:
        """Gravity-free joint torque command (7,) N m for one control cycle.

        Args:
            q, dq: joint positions (7,) rad and velocities (7,) rad/s.
            x_eq: equilibrium TCP pose in the base frame: (4, 4), [p, rotvec] (6,) or [p, quat xyzw] (7,).
            K: base-frame stiffness, (6,) diagonal [N/m x3, N m/rad x3] or (6, 6) symmetric PSD.
            xd_eq: equilibrium twist [v, w] (6,) m/s, rad/s in the base frame; None -> zero.
        """
        q, dq = self._joint_state(q, dq)
        if type(x_eq) is np.ndarray and x_eq.shape == (6,) and math.isfinite(x_eq.dot(x_eq)):
            p_eq, R_eq = x_eq[:3], pin.exp3(x_eq[3:])  # fast path for [p, rotvec]
        else:
            p_eq, R_eq = as_position_rotation(x_eq, "x_eq")
        K = np.asarray(K, dtype=float)
        full = K.ndim == 2
        if K.shape == (6,):
            if not _nonneg_finite(K):
                raise ValueError(f"K: expected finite stiffnesses >= 0, found {K}")
        elif K.shape == (6, 6):
            if not np.all(np.isfinite(K)) or not np.allclose(K, K.T, rtol=1e-9, atol=1e-9):
                raise ValueError("K: expected a finite symmetric (6, 6) matrix")
        else:
            raise ValueError(f"K: expected shape (6,) or (6, 6), found {K.shape}")

        return self._law(q, dq, p_eq, R_eq, K, full, xd_eq)

    def compute_validated(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        p_eq: np.ndarray,
        R_eq: np.ndarray,
        K: np.ndarray,
        xd_eq: np.ndarray | None = None,
        D: np.ndarray | None = None,
    ) -> np.ndarray:
        """:meth:`compute` for an equilibrium already split and checked: position (3,) m, rotation (3, 3).

        For callers that hold a validated target (the safety gate of
        :class:`~compliance.control.loop.VariableImpedanceLoop`): it skips the pose parsing and the
        exp/log round trip. ``q``, ``dq`` and ``K`` (6,) diagonal >= 0 are still checked. A full
        ``K`` (6, 6) comes with its damping ``D`` (6, 6) = 2 zeta sqrt(K), both symmetric by the
        caller's construction (e.g. rotated diagonals): only finiteness is checked, no eigensolve.
        """
        q, dq = self._joint_state(q, dq)
        if D is not None:
            if K.shape != (6, 6) or D.shape != (6, 6) or not math.isfinite(float(K.sum() + D.sum())):
                raise ValueError(f"K, D: expected finite (6, 6) matrices, found shapes {K.shape}, {D.shape}")
            return self._law(q, dq, p_eq, R_eq, K, True, xd_eq, D)
        if K.shape != (6,) or not _nonneg_finite(K):
            raise ValueError(f"K: expected (6,) finite stiffnesses >= 0, found {K}")
        return self._law(q, dq, p_eq, R_eq, K, False, xd_eq)

    def _joint_state(self, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``q``, ``dq`` as float (7,) arrays; ``ValueError`` naming the first bad one."""
        q = np.asarray(q, dtype=float)
        dq = np.asarray(dq, dtype=float)
        if q.shape != (N_JOINTS,) or dq.shape != (N_JOINTS,) or not math.isfinite(q.dot(q) + dq.dot(dq)):
            self._check_joint_vector(q, "q")
            self._check_joint_vector(dq, "dq")
        return q, dq

    def _law(self, q, dq, p_eq, R_eq, K, full, xd_eq, D=None) -> np.ndarray:
        """The control law on checked inputs (module docstring); one pass per pinocchio call.

        Small products use ``ndarray.dot`` (about half the call cost of ``@`` on these shapes)."""
        c = self.config
        J = pin.computeFrameJacobian(self._model, self._data, q, self._fid, _LWA)  # also updates oMf[tcp]
        if self._tcp_views is not None:
            p, R = self._tcp_views  # refreshed in place by the call above
        else:
            M_tcp = self._data.oMf[self._fid]
            p, R = M_tcp.translation, M_tcp.rotation
        e_raw = np.concatenate((p_eq - p, pin.log3(R_eq.dot(R.T))))
        # Norms on Python floats: cheaper than numpy reductions on 3-vectors.
        ex, ey, ez, erx, ery, erz = e_raw.tolist()
        e = e_raw
        clip_t = clip_r = False
        lim = c.max_translation_error
        if lim is not None:
            n = math.sqrt(ex * ex + ey * ey + ez * ez)
            if n > lim:
                e = e_raw.copy()
                e[:3] *= lim / n
                clip_t = True
        lim = c.max_rotation_error
        if lim is not None:
            n = math.sqrt(erx * erx + ery * ery + erz * erz)
            if n > lim:
                if e is e_raw:
                    e = e_raw.copy()
                e[3:] *= lim / n
                clip_r = True

        xd = J.dot(dq)
        if full:
            ed = -xd if xd_eq is None else self._check_6(xd_eq, "xd_eq") - xd
            wrench = K.dot(e) + (damping_from_stiffness(K, c.damping_ratio) if D is None else D).dot(ed)
        elif xd_eq is None:
            wrench = K * e - (2.0 * c.damping_ratio) * np.sqrt(K) * xd  # = K e + D (0 - xd), exactly
        else:
            wrench = K * e + (2.0 * c.damping_ratio) * np.sqrt(K) * (self._check_6(xd_eq, "xd_eq") - xd)
        tau_task = wrench.dot(J)  # J^T wrench

        # nonLinearEffects returns a fresh array (not a view of Data.nle): no copy needed.
        tau_cor = pin.nonLinearEffects(self._model_nog, self._data_nog, q, dq) if c.coriolis else np.zeros(N_JOINTS)

        tau_null, capped = self._nullspace(q, dq, J)
        tau_des = tau_task + tau_cor + tau_null

        tau = tau_des
        torque_limited = False
        if self._tau_lim is not None:
            lim = self._tau_lim
            if (np.abs(tau) > lim).any():
                tau = tau.clip(-lim, lim)
                torque_limited = True
        rate_limited = False
        if c.torque_rate_limit is not None:
            r = c.torque_rate_limit
            delta = tau - self._tau_prev
            dl = delta.tolist()
            if max(dl) > r or min(dl) < -r:
                tau = self._tau_prev + np.minimum(np.maximum(delta, -r), r)  # clip, at half the call cost
                rate_limited = True
        self._tau_prev = tau

        x = np.empty(6)
        x[:3] = p
        x[3:] = pin.log3(R)
        self.last = ControllerDiagnostics(
            x, xd, e_raw, e, clip_t, clip_r, wrench, tau_task, tau_cor, tau_null, capped, tau_des,
            torque_limited, rate_limited, tau,
        )
        return tau.copy()

    # ---------------------------------------------------------------------------------------
    def nullspace_projector(self, q: np.ndarray, J: np.ndarray | None = None) -> np.ndarray:
        """The (7, 7) matrix P with tau_null = P (K_n (q_null - q) - D_n dq) (before the cap).

        Kinematic: P = (I - J^+ J)^T; dynamic: P = I - J^T Jbar^T. In both cases the
        corresponding generalized inverse G (J^+ or Jbar) satisfies G^T P = 0, so the posture
        torque produces no task-space force.
        """
        if J is None:
            J = self.fr3.tcp_jacobian(q)
        return self._projector(q, J)

    def _projector(self, q: np.ndarray, J: np.ndarray) -> np.ndarray:
        return self._apply_projector(q, J, self._eye7)

    def _apply_projector(self, q: np.ndarray, J: np.ndarray, tau0: np.ndarray) -> np.ndarray:
        """P @ tau0 for a (7,) vector or (7, n) matrix, via Cholesky solves (no explicit inverse)."""
        if self.config.nullspace_projector == "kinematic":
            # (I - J^+ J)^T tau0 = tau0 - J^T (J J^T + lam^2 I)^-1 J tau0
            A = J.dot(J.T)
            A += self._lam2I
            _, y, info = dposv(A, J.dot(tau0), overwrite_a=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"J J^T is not positive definite (LAPACK info {info}); set pinv_damping > 0")
            return tau0 - J.T.dot(y)
        M = pin.crba(self._model, self._data, q)
        M = np.triu(M) + np.triu(M, 1).T
        _, Minv_Jt, info = dposv(M, J.T)
        if info != 0:
            raise np.linalg.LinAlgError(f"mass matrix is not positive definite (LAPACK info {info})")
        # Jbar^T tau0 = Lam J M^-1 tau0 with Lam = (J M^-1 J^T)^-1; tau_null = tau0 - J^T Jbar^T tau0
        _, y, info = dposv(J @ Minv_Jt + self._lam2I, Minv_Jt.T @ tau0)
        if info != 0:
            raise np.linalg.LinAlgError(f"J M^-1 J^T is not positive definite (LAPACK info {info}); set pinv_damping > 0")
        return tau0 - J.T @ y

    def _nullspace(self, q: np.ndarray, dq: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, bool]:
        c = self.config
        tau0 = self._kn * (self._q_null - q) - self._dn * dq
        tau_null = self._apply_projector(q, J, tau0)
        if c.nullspace_cap is None:
            return tau_null, False
        size = math.sqrt(tau_null.dot(tau_null)) if c.nullspace_cap_mode == "norm" else float(np.abs(tau_null).max())
        if size > c.nullspace_cap:
            return tau_null * (c.nullspace_cap / size), True
        return tau_null, False

    @staticmethod
    def _check_joint_vector(v: np.ndarray, name: str) -> np.ndarray:
        a = np.asarray(v, dtype=float)
        if a.shape != (N_JOINTS,):
            raise ValueError(f"{name}: expected shape (7,), found {a.shape}")
        if not math.isfinite(a.dot(a)):
            raise ValueError(f"{name}: expected finite values, found {a}")
        return a

    @staticmethod
    def _check_6(v: np.ndarray, name: str) -> np.ndarray:
        a = np.asarray(v, dtype=float)
        if a.shape != (6,):
            raise ValueError(f"{name}: expected shape (6,), found {a.shape}")
        if not math.isfinite(a @ a):
            raise ValueError(f"{name}: expected finite values, found {a}")
        return a
