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
        # The per-cycle frame changes run on Python floats (3-vectors): entries row by row.
        self._R_is_eye = bool(np.array_equal(R, np.eye(3)))
        self._Rl = tuple(R.reshape(9).tolist())
        self._R2l = tuple((R * R).reshape(9).tolist())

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

        One fused pass: what the gate and the shaper guarantee (finite, bounded k; a held, checked
        target) is not checked again, and 6-vectors travel between them as Python floats. Same
        results (to round-off) and errors as composing the public calls of the three parts.
        """
        gate, ctrl, shaper = self.gate, self.controller, self.shaper
        decision = gate.filter_target(x_eq, k_contact)
        kt = decision.k  # a fresh (6,) from the gate: finite, inside its bounds (> 0)
        ktl = kt.tolist()
        prev = ctrl.last
        if prev is None:
            k = shaper._step(kt, ktl, None, None)
        else:
            # Pose error and error rate into the contact frame (v @ R per 3-block), on floats.
            el = prev.pose_error.tolist()
            xdl = prev.xd.tolist()
            if xd_eq is None:
                edl = [-v for v in xdl]
            else:
                xa = np.asarray(xd_eq, dtype=float)
                if xa.shape == (6,):
                    edl = [a - b for a, b in zip(xa.tolist(), xdl)]
                else:  # raises here as it always did, or in the law, which names xd_eq
                    edl = (xa - prev.xd).reshape(2, 3).reshape(6).tolist()
            if not self._R_is_eye:
                el = self._to_contact(el)
                edl = self._to_contact(edl)
            k = shaper._step(kt, ktl, el, edl if shaper.config.tank else None, e_checked=True)
        kl = shaper._k_list  # the same values as k
        p_eq, R_eq = gate._p, gate._R  # the held target, validated by the gate
        if self.stiffness_mode == "diagonal":
            total = math.sumprod(kl, kl)  # ||R diag(k) R^T||_F^2 = sum k^2
            if self._R_is_eye:
                K = k.copy()
                off = 0.0
            else:
                # diag(R diag(k) R^T) per 3-block: K_j = sum_i R_ji^2 k_i
                a00, a01, a02, a10, a11, a12, a20, a21, a22 = self._R2l
                k0, k1, k2, k3, k4, k5 = kl
                Kl = [
                    a00 * k0 + a01 * k1 + a02 * k2,
                    a10 * k0 + a11 * k1 + a12 * k2,
                    a20 * k0 + a21 * k1 + a22 * k2,
                    a00 * k3 + a01 * k4 + a02 * k5,
                    a10 * k3 + a11 * k4 + a12 * k5,
                    a20 * k3 + a21 * k4 + a22 * k5,
                ]
                K = np.array(Kl)
                off = total - math.sumprod(Kl, Kl)
            frac = math.sqrt(max(off, 0.0) / total) if total > 0 else 0.0
            q, dq = ctrl._joint_state(q, dq)
            # K (6,) >= 0 and finite by construction: no re-check in compute_validated.
            tau = ctrl._law(q, dq, p_eq, R_eq, K, False, xd_eq)
        else:
            # K = blockdiag(R diag(k) R^T) and its damping 2 zeta sqrt(K) = blockdiag(R diag(2 zeta sqrt(k)) R^T):
            # the rotation was checked once (set_contact_frame), so no eigensolve and no symmetry test per cycle.
            R = self._R
            K = np.zeros((6, 6))
            K[:3, :3] = (R * k[:3]) @ R.T
            K[3:, 3:] = (R * k[3:]) @ R.T
            s = (2.0 * ctrl.config.damping_ratio) * np.sqrt(k)
            D = np.zeros((6, 6))
            D[:3, :3] = (R * s[:3]) @ R.T
            D[3:, 3:] = (R * s[3:]) @ R.T
            d = np.diag(K)
            total = float(k @ k)  # ||K||_F^2 = sum k^2 (R orthonormal)
            frac = math.sqrt(max(total - float(d @ d), 0.0) / total) if total > 0 else 0.0
            q, dq = ctrl._joint_state(q, dq)
            tau = ctrl._law(q, dq, p_eq, R_eq, K, True, xd_eq, D)  # K, D finite and symmetric by construction
        stopped = gate.check_force(f_est) if f_est is not None else gate.stopped
        self.last = LoopStep(tau, k.copy(), K, frac, decision, stopped)
        return tau

    def _to_contact(self, v: list[float]) -> list[float]:
        """``[R^T v[:3], R^T v[3:]]`` for 6 floats ``v`` (base -> contact frame)."""
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = self._Rl
        a, b, c, d, e, f = v
        return [
            a * r00 + b * r10 + c * r20,
            a * r01 + b * r11 + c * r21,
            a * r02 + b * r12 + c * r22,
            d * r00 + e * r10 + f * r20,
            d * r01 + e * r11 + f * r21,
            d * r02 + e * r12 + f * r22,
        ]
