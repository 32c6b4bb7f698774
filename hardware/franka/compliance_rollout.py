"""Policy rollout mode on a real follower: the variable-impedance loop as the rollout's step function."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from compliance.control import ImpedanceConfig, SafetyConfig, ShapingConfig, VariableImpedanceLoop
from compliance.robot_model import Fr3Model
from hardware.rig import BilateralState

Target = Callable[[float], tuple[np.ndarray, np.ndarray]]


def compliance_step_fn(model: Fr3Model, target: Target, *, state: BilateralState,
                       base_R_contact: np.ndarray | None = None, k0: np.ndarray | None = None,
                       impedance: ImpedanceConfig | None = None, shaping: ShapingConfig | None = None,
                       safety: SafetyConfig | None = None, stiffness_mode: str = "full"):
    """A ``FrankaRig.run_policy_rollout`` step function driving the follower through
    :class:`~compliance.control.VariableImpedanceLoop` (error clipping, nullspace posture, torque-rate
    limit, log-space stiffness rate limit, energy tank, safety gate).

    ``target(t) -> (x_eq (6,) [m, rotvec] base frame, k_contact (6,))`` is sampled every cycle, e.g.
    a :class:`compliance.control.PolicyRunner`'s setpoint stream. ``state`` is the rig state at the
    start (the loop's posture, gate and torque-rate limiter are seeded from it). Returns the step
    function and the loop (its ``last`` holds the applied K, tank energy and stop flag).
    """
    imp = impedance if impedance is not None else ImpedanceConfig(q_null=np.asarray(state.follower.q, float).copy())
    loop = VariableImpedanceLoop(model, imp, shaping or ShapingConfig(record=False), safety or SafetyConfig(),
                                 stiffness_mode=stiffness_mode)
    loop.reset(np.asarray(state.follower.q, float), k0=k0, base_R_contact=base_R_contact,
               tau_prev=np.asarray(state.follower.tau_cmd, float))

    def step_fn(s: BilateralState) -> np.ndarray:
        x_eq, k = target(s.t)
        return loop.step(s.follower.q, s.follower.dq, x_eq, k)

    return step_fn, loop
