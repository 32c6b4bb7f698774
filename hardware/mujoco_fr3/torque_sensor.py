"""FR3-style link-side joint torque sensing for the simulated arms.

Where the sensor sits: between the drive (motor, rotor inertia, gearbox) and the link. The drive
produces the commanded torque plus the firmware's gravity compensation; the rotor inertia
(MuJoCo ``armature``) consumes ``armature * qdd`` before the sensor. Everything after the sensor,
the link inertia, Coriolis, gravity, link-side friction (MuJoCo joint ``damping`` and
``frictionloss``) and external wrenches, is what the sensor reads. From MuJoCo's joint-space
equation of motion

    (M + A) qdd + c(q, dq) = qfrc_actuator + qfrc_passive + qfrc_constraint + qfrc_applied + J^T xfrc

the true link-side torque is ``tau_J = qfrc_actuator - A qdd``, which equals

    tau_J = g(q) + M(q) qdd + C(q, dq) dq + J_tcp^T f_tool_on_env + tau_friction - J_hand^T f_hand_on_arm

with the simulator's (mismatched) inertials. ``qfrc_actuator`` includes the gravity compensation
routed through the actuators (``actuatorgravcomp``). The measured signal adds white noise and a
slow offset drift (an Ornstein-Uhlenbeck process, started from its stationary distribution so
every session begins with a different offset).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.signal import lfilter

N_ARM_DOFS = 14  # follower (0..6) then leader (7..13)


def true_joint_torque(model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray | None = None) -> np.ndarray:
    """Link-side joint torque (14,) N m of both arms after ``mj_forward``/``mj_step2``.

    Valid for the state whose accelerations are in ``data.qacc`` (after ``mj_step`` that is the
    state the step started from).
    """
    if out is None:
        out = np.empty(N_ARM_DOFS)
    np.multiply(model.dof_armature[:N_ARM_DOFS], data.qacc[:N_ARM_DOFS], out=out)
    np.subtract(data.qfrc_actuator[:N_ARM_DOFS], out, out=out)
    return out


@dataclass(frozen=True)
class TorqueSensorConfig:
    """Noise model of the FR3 joint torque sensors (per joint, same for both arms).

    ``noise_std`` (7,) N m white noise per 1 kHz sample; ``drift_std`` (7,) N m stationary
    standard deviation of the offset drift; ``drift_tau_s`` its correlation time (s).
    """

    noise_std: tuple[float, ...] = (0.08, 0.08, 0.08, 0.08, 0.04, 0.04, 0.03)
    drift_std: tuple[float, ...] = (0.10, 0.10, 0.08, 0.08, 0.04, 0.04, 0.03)
    drift_tau_s: float = 40.0

    def __post_init__(self) -> None:
        for name in ("noise_std", "drift_std"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (7,) or np.any(v < 0):
                raise ValueError(f"{name}: expected 7 non-negative values (N m), found {getattr(self, name)}")
        if self.drift_tau_s <= 0:
            raise ValueError(f"drift_tau_s: expected > 0 s, found {self.drift_tau_s}")

    def to_settings(self) -> dict:
        return {
            "noise_std_Nm": list(self.noise_std),
            "drift_std_Nm": list(self.drift_std),
            "drift_tau_s": self.drift_tau_s,
        }


def sensor_error(config: TorqueSensorConfig, n_steps: int, dt: float, rng: np.random.Generator) -> np.ndarray:
    """Additive sensor error (n_steps, 14) N m for both arms: white noise plus OU offset drift."""
    if n_steps < 0:
        raise ValueError(f"n_steps: expected >= 0, found {n_steps}")
    noise_std = np.tile(np.asarray(config.noise_std), 2)
    drift_std = np.tile(np.asarray(config.drift_std), 2)
    white = rng.standard_normal((n_steps, N_ARM_DOFS)) * noise_std
    a = np.exp(-dt / config.drift_tau_s)
    x0 = rng.standard_normal(N_ARM_DOFS) * drift_std
    xi = rng.standard_normal((n_steps, N_ARM_DOFS)) * (drift_std * np.sqrt(1.0 - a * a))
    # x[k] = a x[k-1] + xi[k], x[-1] = x0
    drift, _ = lfilter([1.0], [1.0, -a], xi, axis=0, zi=(a * x0)[None, :])
    return white + drift


class StreamingSensorError:
    """The same error process drawn one sample at a time (for the step-by-step rig API)."""

    def __init__(self, config: TorqueSensorConfig, dt: float, rng: np.random.Generator) -> None:
        self._noise_std = np.tile(np.asarray(config.noise_std), 2)
        drift_std = np.tile(np.asarray(config.drift_std), 2)
        self._a = np.exp(-dt / config.drift_tau_s)
        self._xi_std = drift_std * np.sqrt(1.0 - self._a**2)
        self._rng = rng
        self._drift = rng.standard_normal(N_ARM_DOFS) * drift_std

    def next(self) -> np.ndarray:
        """Error (14,) N m for the next sample."""
        self._drift = self._a * self._drift + self._rng.standard_normal(N_ARM_DOFS) * self._xi_std
        return self._drift + self._rng.standard_normal(N_ARM_DOFS) * self._noise_std
