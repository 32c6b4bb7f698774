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
        self.q_goal = np.zeros(7)
        self.tau_ext_l = np.zeros(7)
        self.tau_ext_f = np.zeros(7)
        self.tau_l = np.zeros(7)
        self.tau_f = np.zeros(7)
        self.null_projector = np.zeros((7, 7))  # leader N^T
        self.q_null = np.zeros(7)
        self.null_enabled = False
        self._tmp = np.zeros(7)
        self._tmp2 = np.zeros(7)
        self._eye6_reg = 1e-6 * np.eye(6)
        self._eye7 = np.eye(7)
        self._null_K, self._null_D, self._null_cap = config.null_K, config.null_D, config.null_cap
        self._G_ff, self._G_fr = float(config.G_ff), float(config.G_fr)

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
        JJt = J_leader @ J_leader.T
        JJt += self._eye6_reg
        self.null_projector[:] = self._eye7 - J_leader.T @ np.linalg.solve(JJt, J_leader)

    def update_tau_ext(self, q_l: np.ndarray, tau_J_l: np.ndarray, q_f: np.ndarray, tau_J_f: np.ndarray) -> None:
        """Filter the firmware external-torque estimates from the latest measured torques."""
        a = self.alpha
        t = self._tmp
        np.subtract(tau_J_l, self.fw_leader.gravity(q_l), out=t)
        t -= self.tau_ext_l
        t *= a
        self.tau_ext_l += t
        np.subtract(tau_J_f, self.fw_follower.gravity(q_f), out=t)
        t -= self.tau_ext_f
        t *= a
        self.tau_ext_f += t

    def compute(self, q_l: np.ndarray, dq_l: np.ndarray, q_f: np.ndarray, dq_f: np.ndarray) -> None:
        """Commands into ``tau_l`` and ``tau_f`` (gravity-free, N m)."""
        t = self._tmp
        np.subtract(q_l, self.q_goal, out=t)
        _clip(t, -self.max_step, self.max_step, out=t)
        self.q_goal += t
        tf = self.tau_f
        np.subtract(self.q_goal, q_f, out=tf)
        tf *= self.K
        np.multiply(self.D, dq_f, out=t)
        tf -= t
        if self._G_ff == 1.0:
            tf += self.tau_ext_l
        else:
            tf += self._G_ff * self.tau_ext_l
        tl = self.tau_l
        np.multiply(self.tau_ext_f, -self._G_fr, out=tl)
        if self.null_enabled:
            np.subtract(self.q_null, q_l, out=t)
            t *= self._null_K
            np.multiply(dq_l, self._null_D, out=self._tmp2)
            t -= self._tmp2
            _clip(t, -self._null_cap, self._null_cap, out=t)
            tl += self.null_projector @ t
