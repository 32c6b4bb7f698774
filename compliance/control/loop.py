"""One 1 kHz variable-impedance cycle: safety gate -> stiffness shaping -> impedance law.

:class:`VariableImpedanceLoop` is what label replay, policy rollouts and the real-arm adapter
call every control cycle with the current joint state, the target pose (base frame) and the
per-axis target stiffness in the contact frame. It returns the gravity-free torque command (7,).

Order per cycle:

1. :class:`~compliance.control.safety.SafetyGate` clips k to the realizable range and refuses
   non-finite or jumping targets (holding the last accepted one);
2. :class:`~compliance.control.shaping.StiffnessShaper` rate-limits and tank-gates k in the
   contact frame; the tank prices increases with the controller's pose error and is refilled with
   its error rate, both from the previous cycle (1 ms old) and rotated into the contact frame;
3. ``K_base = R diag(k) R^T`` per 3x3 block. ``stiffness_mode="diagonal"`` (default, as the
   authors' CRISP stack takes diagonal gains) sends its diagonal and reports the dropped
   off-diagonal fraction ``||offdiag||_F / ||K_base||_F``; ``"full"`` sends the full matrix;
4. :class:`~compliance.control.impedance.CartesianImpedanceController` computes the torque;
5. an optional estimated contact wrench updates the protective-stop latch (``last.stopped``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from compliance.control.impedance import CartesianImpedanceController, ImpedanceConfig
from compliance.control.rotations import check_rotation
from compliance.control.safety import GateDecision, SafetyConfig, SafetyGate
from compliance.control.shaping import (
    ShapingConfig,
    StiffnessShaper,
)
from compliance.robot_model import Fr3Model

__all__ = ["LoopStep", "VariableImpedanceLoop"]


@dataclass(slots=True)
class LoopStep:
    """Diagnostics of one :meth:`VariableImpedanceLoop.step`."""

    tau: np.ndarray
    """Torque command (7,) N m, gravity-free."""
    k_applied: np.ndarray
    """Shaped stiffness (6,), contact frame."""
    K_base: np.ndarray
    """Stiffness sent to the controller: (6,) diagonal or (6, 6) full, base frame."""
    dropped_fraction: float
    """||offdiag(K_base)||_F / ||K_base||_F of the full base-frame matrix (dropped in diagonal mode)."""
    gate: GateDecision
    stopped: bool
    """Protective stop latched (estimated force above the limit at some cycle)."""


class VariableImpedanceLoop:
    """Safety gate + stiffness shaper + Cartesian impedance controller for one arm."""

    def __init__(
        self,
        model: Fr3Model,
        impedance: ImpedanceConfig | None = None,
        shaping: ShapingConfig | None = None,
        safety: SafetyConfig | None = None,
        stiffness_mode: str = "diagonal",
    ) -> None:
        if stiffness_mode not in ("diagonal", "full"):
            raise ValueError(f"stiffness_mode: expected 'diagonal' or 'full', found {stiffness_mode!r}")
        self.stiffness_mode = stiffness_mode
        self.controller = CartesianImpedanceController(model, impedance)
        self.shaper = StiffnessShaper(shaping)
        self.gate = SafetyGate(safety)
        self.last: LoopStep | None = None
        self.set_contact_frame(np.eye(3))

    def set_contact_frame(self, base_R_contact: np.ndarray) -> None:
        """Set the contact frame (3, 3) (columns: contact x, y, z in base coordinates)."""
        R = check_rotation(base_R_contact, "base_R_contact").copy()
        self._R = R
        self._R2T = (R * R).T  # diag(R diag(k) R^T) = (R * R) @ k = k @ (R * R)^T

    @property
    def base_R_contact(self) -> np.ndarray:
        return self._R.copy()

    def reset(
        self,
        q: np.ndarray,
        k0: np.ndarray | None = None,
        base_R_contact: np.ndarray | None = None,
        x_eq: np.ndarray | None = None,
        tau_prev: np.ndarray | None = None,
    ) -> None:
        """Start a run at ``q`` (7,): shaper at ``k0`` (6,) (default k_min), gate seeded with ``x_eq``
        (default the current TCP pose) and ``k0``, torque rate limiter from ``tau_prev``."""
        if base_R_contact is not None:
            self.set_contact_frame(base_R_contact)
        self.controller.reset(q, tau_prev)
        self.shaper.reset(k0)
        x0 = self.controller.current_pose(q) if x_eq is None else x_eq
        self.gate.reset(x0, self.shaper.k)
        self.last = None

    def step(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        x_eq: np.ndarray,
        k_contact: np.ndarray,
        f_est: np.ndarray | None = None,
        xd_eq: np.ndarray | None = None,
    ) -> np.ndarray:
        """Torque command (7,) N m for target pose ``x_eq`` (base frame) and stiffness ``k_contact`` (6,).

        ``f_est`` (3,) or (6,) is the estimated contact wrench for the protective stop (optional).
        """
        decision = self.gate.filter_target(x_eq, k_contact)
        prev = self.controller.last
        if prev is None:
            k = self.shaper.step(decision.k)
        else:
            # Pose error and error rate into the contact frame in one product: rows are 3-blocks.
            v = np.empty((4, 3))
            v[:2] = prev.pose_error.reshape(2, 3)
            if xd_eq is None:
                np.negative(prev.xd.reshape(2, 3), out=v[2:])
            else:
                v[2:] = (np.asarray(xd_eq, dtype=float) - prev.xd).reshape(2, 3)
            vc = (v @ self._R).reshape(2, 6)
            k = self.shaper.step(decision.k, vc[0], vc[1])
        if self.stiffness_mode == "diagonal":
            K = (k.reshape(2, 3) @ self._R2T).reshape(6)  # diag(R diag(k) R^T) per 3-block
            total = float(k @ k)  # ||R diag(k) R^T||_F^2 = sum k^2
            off = total - float(K @ K)
            frac = math.sqrt(max(off, 0.0) / total) if total > 0 else 0.0
            p_eq, R_eq = self.gate.held_position_rotation
            tau = self.controller.compute_validated(q, dq, p_eq, R_eq, K, xd_eq)
        else:
            # K = blockdiag(R diag(k) R^T) and its damping 2 zeta sqrt(K) = blockdiag(R diag(2 zeta sqrt(k)) R^T):
            # the rotation was checked once (set_contact_frame), so no eigensolve and no symmetry test per cycle.
            R = self._R
            K = np.zeros((6, 6))
            K[:3, :3] = (R * k[:3]) @ R.T
            K[3:, 3:] = (R * k[3:]) @ R.T
            s = (2.0 * self.controller.config.damping_ratio) * np.sqrt(k)
            D = np.zeros((6, 6))
            D[:3, :3] = (R * s[:3]) @ R.T
            D[3:, 3:] = (R * s[3:]) @ R.T
            d = np.diag(K)
            total = float(k @ k)  # ||K||_F^2 = sum k^2 (R orthonormal)
            frac = math.sqrt(max(total - float(d @ d), 0.0) / total) if total > 0 else 0.0
            p_eq, R_eq = self.gate.held_position_rotation
            tau = self.controller.compute_validated(q, dq, p_eq, R_eq, K, xd_eq, D=D)
        stopped = self.gate.check_force(f_est) if f_est is not None else self.gate.stopped
        self.last = LoopStep(tau, k, K, frac, decision, stopped)
        return tau
