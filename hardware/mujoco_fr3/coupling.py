"""Four-channel joint-space bilateral coupling (the authors' law) and the arms' firmware estimates.

Follower:  tau_f = K_q (q_goal - q_f) - D_q dq_f + G_ff tau_ext,l
Leader:    tau_l = -G_fr tau_ext,f  (+ the leader's nullspace posture task)

``q_goal`` follows the leader's joint positions slew-limited to ``goal_slew`` rad/s.
``tau_ext`` is each arm's firmware external-torque estimate, like the FR3's ``tau_ext_hat_filtered``:
the measured link-side torque minus the firmware's model gravity (nominal links plus the
configured end-effector load), first-order low-pass filtered. It is computed from the *measured*
torques, so it carries the sensor noise, drift and the model mismatch. With the
robot-on-environment sign convention of ``tau_J`` the follower's contact is rendered on the leader
as a push back towards the operator.

All per-cycle work is on preallocated (7,) arrays; one pinocchio gravity call per arm per cycle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy._core.umath import clip as _clip  # the ufunc: no Python wrapper per call

from compliance.robot_model import Fr3Model

# np.dot makes the same BLAS calls as ``@`` on these small operands (same bits) at less overhead.
_dot = np.dot


KQ_DEFAULT = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)
DQ_DEFAULT = (30.0, 30.0, 30.0, 30.0, 10.0, 10.0, 5.0)


@dataclass(frozen=True)
class CouplingConfig:
    """Gains of the bilateral coupling (N m/rad, N m s/rad, -, rad/s, Hz)."""

    K_q: tuple[float, ...] = KQ_DEFAULT
    D_q: tuple[float, ...] = DQ_DEFAULT
    G_ff: float = 1.0
    G_fr: float = 1.0
    goal_slew: float = 2.0
    tau_ext_cutoff_hz: float = 30.0
    # Leader nullspace posture task (elbow pinned): PD gains and torque cap.
    null_K: float = 8.0
    null_D: float = 0.8
    null_cap: float = 5.0

    def __post_init__(self) -> None:
        for name in ("K_q", "D_q"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (7,) or np.any(v < 0):
                raise ValueError(f"{name}: expected 7 non-negative gains, found {getattr(self, name)}")
        if self.goal_slew <= 0:
            raise ValueError(f"goal_slew: expected > 0 rad/s, found {self.goal_slew}")
        if self.tau_ext_cutoff_hz <= 0:
            raise ValueError(f"tau_ext_cutoff_hz: expected > 0 Hz, found {self.tau_ext_cutoff_hz}")

    def to_settings(self) -> dict:
        return {
            "law": "joint_space_4ch",
            "K_q": list(self.K_q),
            "D_q": list(self.D_q),
            "G_ff": self.G_ff,
            "G_fr": self.G_fr,
            "goal_slew_rad_s": self.goal_slew,
            "tau_ext_cutoff_hz": self.tau_ext_cutoff_hz,
            "leader_null_K": self.null_K,
            "leader_null_D": self.null_D,
            "leader_null_cap_Nm": self.null_cap,
        }


@dataclass(frozen=True)
class EndEffectorLoad:
    """A load as configured in the arm's firmware: mass (kg) and CoM (m) in the flange frame."""

    mass: float = 0.0
    com_flange: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def to_settings(self) -> dict:
        return {"mass_kg": self.mass, "com_flange_m": list(self.com_flange)}


class FirmwareModel:
    """The gravity model an arm's firmware subtracts: nominal FR3 links plus a configured load."""

    def __init__(self, load: EndEffectorLoad) -> None:
        nominal = Fr3Model(0.0)
        self.model = nominal.model.copy()
        if load.mass > 0.0:
            flange = self.model.frames[nominal.flange_frame_id]
            com = flange.placement.act(np.asarray(load.com_flange, dtype=float))
            # A point-like load (its rotational inertia does not enter gravity).
            inertia = pin.Inertia(load.mass, com, np.eye(3) * 1e-6)
            self.model.appendBodyToJoint(flange.parentJoint, inertia, pin.SE3.Identity())
        self.data = self.model.createData()

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Model gravity torque (7,) N m; the returned array is reused by the next call."""
        return pin.computeGeneralizedGravity(self.model, self.data, q)


class BilateralCoupling:
    """Stateful 1 kHz coupling of one leader/follower pair."""

    def __init__(self, config: CouplingConfig, fw_leader: FirmwareModel, fw_follower: FirmwareModel, dt: float) -> None:
        self.config = config
        self.fw_leader = fw_leader
        self.fw_follower = fw_follower
        self.dt = dt
        self.K = np.asarray(config.K_q, dtype=float)
        self.D = np.asarray(config.D_q, dtype=float)
        self.alpha = 1.0 - np.exp(-2.0 * np.pi * config.tau_ext_cutoff_hz * dt)
        self.max_step = config.goal_slew * dt
        # Per-cycle work as (2, 7) ops on both arms at once: the follower's PD on the goal and
        # the leader's nullspace PD have the same form, (target - q) * P - D * dq.
        self._goal_null = np.zeros((2, 7))  # [q_goal, q_null]
        self.q_goal, self.q_null = self._goal_null[0], self._goal_null[1]
        self._gain_P = np.stack([self.K, np.full(7, float(config.null_K))])
        self._gain_D = np.stack([self.D, np.full(7, float(config.null_D))])
        self._pd = np.zeros((2, 7))
        self._pd_f, self._pd_l = self._pd[0], self._pd[1]
        self._pd2 = np.zeros((2, 7))
        self._q_buf, self._dq_buf = np.zeros((2, 7)), np.zeros((2, 7))
        # Both estimates in one (2, 7) array (leader, follower): the filter runs as 14-vector ops.
        self._tau_ext = np.zeros((2, 7))
        self.tau_ext_l, self.tau_ext_f = self._tau_ext[0], self._tau_ext[1]
        self._tmp_lf = np.zeros((2, 7))
        self._tmp_l, self._tmp_f = self._tmp_lf[0], self._tmp_lf[1]
        self.tau_l = np.zeros(7)
        self.tau_f = np.zeros(7)
        self.null_projector = np.zeros((7, 7))  # leader N^T
        self.null_enabled = False
        self._tmp = np.zeros(7)
        self._eye6_reg = 1e-6 * np.eye(6)
        self._eye7 = np.eye(7)
        self._null_K, self._null_D, self._null_cap = config.null_K, config.null_D, config.null_cap
        self._G_ff, self._G_fr = float(config.G_ff), float(config.G_fr)
        self._neg_G_fr = -self._G_fr

    def reset(self, q_leader: np.ndarray, q_follower: np.ndarray, tau_J_leader: np.ndarray, tau_J_follower: np.ndarray) -> None:
        """Start from rest: goal at the follower, filters at the current estimates."""
        self.q_goal[:] = q_follower
        self.tau_ext_l[:] = tau_J_leader - self.fw_leader.gravity(q_leader)
        self.tau_ext_f[:] = tau_J_follower - self.fw_follower.gravity(q_follower)
        self.tau_l[:] = 0.0
        self.tau_f[:] = 0.0

    def set_null_posture(self, q_null: np.ndarray | None) -> None:
        """Pin the leader's nullspace to ``q_null`` (7,) rad, or disable the task with None."""
        self.null_enabled = q_null is not None
        if q_null is not None:
            self.q_null[:] = q_null

    def update_null_projector(self, J_leader: np.ndarray) -> None:
        """Recompute the leader nullspace projector N^T = I - J^T (J J^T)^-1 J from its TCP
        Jacobian (6, 7); called at a fraction of the control rate (the posture varies slowly)."""
        JJt = _dot(J_leader, J_leader.T)
        JJt += self._eye6_reg
        np.subtract(self._eye7, _dot(J_leader.T, np.linalg.solve(JJt, J_leader)), out=self.null_projector)

    def update_tau_ext(self, q_l: np.ndarray, tau_J_l: np.ndarray, q_f: np.ndarray, tau_J_f: np.ndarray) -> None:
        """Filter the firmware external-torque estimates from the latest measured torques."""
        t = self._tmp_lf
        np.subtract(tau_J_l, self.fw_leader.gravity(q_l), out=self._tmp_l)
        np.subtract(tau_J_f, self.fw_follower.gravity(q_f), out=self._tmp_f)
        te = self._tau_ext
        t -= te
        t *= self.alpha
        te += t

    def compute(self, q_l: np.ndarray, dq_l: np.ndarray, q_f: np.ndarray, dq_f: np.ndarray) -> None:
        """Commands into ``tau_l`` and ``tau_f`` (gravity-free, N m)."""
        q, dq = self._q_buf, self._dq_buf
        q[0], q[1], dq[0], dq[1] = q_f, q_l, dq_f, dq_l
        self.compute_pair(q, dq, q[1])

    def compute_pair(self, q: np.ndarray, dq: np.ndarray, q_l: np.ndarray) -> None:
        """:meth:`compute` from both arms' joint positions and velocities ``q``, ``dq`` (2, 7)
        rad, rad/s, follower then leader (e.g. views of MuJoCo's ``qpos[:14]``); ``q_l`` is
        ``q[1]``."""
        t = self._tmp
        q_goal = self.q_goal
        np.subtract(q_l, q_goal, out=t)
        _clip(t, -self.max_step, self.max_step, out=t)
        q_goal += t
        pd, pd2 = self._pd, self._pd2
        np.subtract(self._goal_null, q, out=pd)
        pd *= self._gain_P
        np.multiply(self._gain_D, dq, out=pd2)
        pd -= pd2
        if self._G_ff == 1.0:
            np.add(self._pd_f, self.tau_ext_l, out=self.tau_f)
        else:
            np.add(self._pd_f, self._G_ff * self.tau_ext_l, out=self.tau_f)
        tl = self.tau_l
        np.multiply(self.tau_ext_f, self._neg_G_fr, out=tl)
        if self.null_enabled:
            _clip(self._pd_l, -self._null_cap, self._null_cap, out=t)
            tl += _dot(self.null_projector, t)
