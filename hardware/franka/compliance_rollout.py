"""Policy rollout mode on a real follower: the variable-impedance loop as the rollout's step function."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from compliance.control import ImpedanceConfig, SafetyConfig, ShapingConfig, VariableImpedanceLoop
from compliance.identification.wrench import WrenchEstimator
from compliance.robot_model import Fr3Model
from hardware.rig import BilateralState

#: ``t -> (x_eq, k_contact)`` or ``t -> (x_eq, k_contact, xd_eq)`` (module function docstring).
Target = Callable[[float], tuple]


def compliance_step_fn(model: Fr3Model, target: Target, *, state: BilateralState,
                       base_R_contact: np.ndarray | None = None, k0: np.ndarray | None = None,
                       impedance: ImpedanceConfig | None = None, shaping: ShapingConfig | None = None,
                       safety: SafetyConfig | None = None, stiffness_mode: str = "full",
                       estimator: WrenchEstimator | None = None, bias_hold_s: float = 1.0):
    """A ``FrankaRig.run_policy_rollout`` step function driving the follower through
    :class:`~compliance.control.VariableImpedanceLoop` (error clipping, nullspace posture, torque-rate
    limit, log-space stiffness rate limit, energy tank, safety gate).

    ``target(t) -> (x_eq (6,) [m, rotvec] base frame, k_contact (6,))`` is sampled every cycle, e.g.
    a :class:`compliance.control.PolicyRunner`'s setpoint stream; a third element ``xd_eq`` (6,)
    [m/s, rad/s] base frame (the runner's ``setpoint_rate[:6]``) makes the loop damp the velocity
    error of the paper's law, without it the TCP velocity is damped. ``state`` is the rig state at the
    start (the loop's posture, gate and torque-rate limiter are seeded from it). Returns the step
    function and the loop (its ``last`` holds the applied K, tank energy and stop flag).

    ``estimator``: the project's wrench estimator (the one the training data were labelled with),
    run online each cycle with the real period; its session bias is its mean estimate over the
    first ``bias_hold_s``, after which the estimate feeds the loop's protective stop. The step
    function then exposes ``step_fn.estimate`` (6,) and ``step_fn.fr3_estimate`` (6,), the arm's
    own ``O_F_ext_hat_K`` (or residual) wrench from the state, as a second opinion.
    """
    imp = impedance if impedance is not None else ImpedanceConfig(q_null=np.asarray(state.follower.q, float).copy())
    loop = VariableImpedanceLoop(model, imp, shaping or ShapingConfig(record=False), safety or SafetyConfig(),
                                 stiffness_mode=stiffness_mode)
    loop.reset(np.asarray(state.follower.q, float), k0=k0, base_R_contact=base_R_contact,
               tau_prev=np.asarray(state.follower.tau_cmd, float))

    online = estimator.online() if estimator is not None else None
    mon = {"t0": None, "t_prev": None, "acc": np.zeros(6), "n": 0, "biased": False}

    def step_fn(s: BilateralState) -> np.ndarray:
        x_eq, k, *rest = target(s.t)
        xd_eq = rest[0] if rest else None
        f_est = None
        if online is not None:
            f = s.follower
            dt = None if mon["t_prev"] is None else max(float(s.t - mon["t_prev"]), 1e-4)
            mon["t0"] = s.t if mon["t0"] is None else mon["t0"]
            mon["t_prev"] = s.t
            w = online.update(f.q, f.dq, f.tau_J, dt=dt)
            if not mon["biased"]:
                if s.t - mon["t0"] < bias_hold_s:
                    mon["acc"] += w
                    mon["n"] += 1
                else:
                    online.set_bias(mon["acc"] / max(mon["n"], 1))
                    mon["biased"] = True
                    w = w - online.bias
            step_fn.estimate = w
            step_fn.fr3_estimate = None if f.wrench_ext is None else np.asarray(f.wrench_ext, float)
            f_est = w if mon["biased"] else None
        return loop.step(s.follower.q, s.follower.dq, x_eq, k, f_est=f_est, xd_eq=xd_eq)

    step_fn.estimate = np.zeros(6)
    step_fn.fr3_estimate = None
    return step_fn, loop
