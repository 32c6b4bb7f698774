"""Payload (tool) identification from static poses: mass and centre of mass on the flange.

At rest the measured joint torque exceeds the nominal zero-payload gravity torque by

    tau_meas(q) - g_0(q) = A(q) [m, m c_x, m c_y, m c_z]

with ``c`` the payload's centre of mass in the flange frame (``link8``, m). For a point mass at
``p = p_flange + R c`` the potential is ``m g_d . p`` with ``g_d = (0, 0, +9.81)`` (a positive
mass pulls down), so ``A = [J_v^T g_d,  -J_w^T [g_d]_x R]`` where ``J_v, J_w`` are the flange's
linear and angular Jacobians in the base frame and ``R = base_R_flange``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from compliance.robot_model import N_JOINTS, Fr3Model

__all__ = [
    "PayloadEstimate",
    "PayloadIdentificationError",
    "StaticPoses",
    "gravity_regressor",
    "identify_payload",
    "payload_torque",
    "static_pose_means",
    "static_pose_means_from_recording",
]

UNKNOWN_NAMES = ("m", "m*c_x", "m*c_y", "m*c_z")


class PayloadIdentificationError(ValueError):
    """The static poses do not determine the payload parameters."""


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _check_q(name: str, q: np.ndarray, n_cols: int = N_JOINTS) -> np.ndarray:
    a = np.asarray(q, dtype=float)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != n_cols:
        raise ValueError(f"{name}: expected shape (N, {n_cols}) or ({n_cols},), found {np.shape(q)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values")
    return a


def gravity_regressor(model: Fr3Model, q: np.ndarray) -> np.ndarray:
    """Payload gravity regressor ``A(q)``: (7, 4) for q (7,), or (N, 7, 4) for q (N, 7).

    Columns multiply ``[m (kg), m c_x, m c_y, m c_z (kg m)]``; ``c`` in the flange frame.
    """
    qs = _check_q("q", q)
    g_d = -np.asarray(model.model.gravity.linear, dtype=float)
    gx = _skew(g_d)
    out = np.empty((qs.shape[0], N_JOINTS, 4))
    M, D, fid = model.model, model.data, model.flange_frame_id
    for n, qn in enumerate(qs):
        pin.computeJointJacobians(M, D, qn)
        pin.updateFramePlacements(M, D)
        J = pin.getFrameJacobian(M, D, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        R = D.oMf[fid].rotation
        out[n, :, 0] = J[:3].T @ g_d
        out[n, :, 1:] = -J[3:].T @ (gx @ R)
    return out[0] if np.ndim(q) == 1 else out


@dataclass
class PayloadEstimate:
    """Identified payload. ``com`` (3,) m in the flange frame; ``theta`` = [m, m c] (4,).

    ``residuals`` (P, 7) N m are ``tau_meas - g_0 - A theta`` per pose; ``condition_number`` is
    that of the stacked regressor (7P, 4), ``scaled_condition_number`` after scaling every
    column to unit norm (the one tested against ``cond_max``).
    """

    mass: float
    com: np.ndarray
    theta: np.ndarray
    residuals: np.ndarray
    rms_residual: float
    condition_number: float
    scaled_condition_number: float
    singular_values: np.ndarray
    n_poses: int

    def to_dict(self) -> dict:
        return {"mass": self.mass, "com": self.com.tolist(), "theta": self.theta.tolist(),
                "rms_residual": self.rms_residual, "condition_number": self.condition_number,
                "scaled_condition_number": self.scaled_condition_number,
                "singular_values": self.singular_values.tolist(), "n_poses": self.n_poses,
                "residuals": self.residuals.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> PayloadEstimate:
        return cls(mass=float(d["mass"]), com=np.asarray(d["com"], float), theta=np.asarray(d["theta"], float),
                   residuals=np.asarray(d["residuals"], float).reshape(-1, N_JOINTS),
                   rms_residual=float(d["rms_residual"]), condition_number=float(d["condition_number"]),
                   scaled_condition_number=float(d["scaled_condition_number"]),
                   singular_values=np.asarray(d["singular_values"], float), n_poses=int(d["n_poses"]))


def identify_payload(
    model: Fr3Model, q: np.ndarray, tau: np.ndarray, *, cond_max: float = 1e3
) -> PayloadEstimate:
    """Least-squares payload from static poses.

    Args:
        model: nominal arm model (its gravity torque is ``g_0``).
        q: joint positions (P, 7) rad, one row per static pose.
        tau: mean measured joint torque (P, 7) N m at those poses.
        cond_max: largest accepted column-scaled condition number of the stacked regressor.

    Raises:
        PayloadIdentificationError: the regressor is rank-deficient or ill-conditioned; the
            message names the unknowns the poses do not excite.
    """
    qs = _check_q("q", q)
    taus = _check_q("tau", tau)
    if taus.shape != qs.shape:
        raise ValueError(f"tau: expected shape {qs.shape} (as q), found {taus.shape}")
    A = gravity_regressor(model, qs).reshape(-1, 4)
    g0 = np.stack([model.gravity(qn) for qn in qs])
    b = (taus - g0).reshape(-1)
    col = np.linalg.norm(A, axis=0)
    dead = col <= 1e-9 * col.max()  # a numerically zero column would be blown up by the scaling
    if np.any(dead):
        names = [UNKNOWN_NAMES[i] for i in np.flatnonzero(dead)]
        raise PayloadIdentificationError(f"payload regressor rank-deficient: {names} not excited by any pose")
    As = A / col
    _, s, vt = np.linalg.svd(As, full_matrices=False)
    scaled_cond = float(s[0] / s[-1]) if s[-1] > 0 else float("inf")
    if scaled_cond > cond_max:
        weak = vt[-1]
        names = [UNKNOWN_NAMES[i] for i in np.flatnonzero(np.abs(weak) > 0.3)]
        combo = " + ".join(f"{w:+.2f}*{UNKNOWN_NAMES[i]}" for i, w in enumerate(weak) if abs(w) > 0.05)
        kind = "rank-deficient" if s[-1] <= 1e-10 * s[0] else f"ill-conditioned (scaled cond {scaled_cond:.3g} > {cond_max:.3g})"
        raise PayloadIdentificationError(
            f"payload regressor over {qs.shape[0]} poses is {kind}: the poses do not excite {names} "
            f"(weakest direction {combo}); add poses that tilt the flange differently against gravity")
    theta, *_ = np.linalg.lstsq(A, b, rcond=None)
    res = (b - A @ theta).reshape(qs.shape)
    sv = np.linalg.svd(A, compute_uv=False)
    m = float(theta[0])
    com = theta[1:] / m if abs(m) > 1e-9 else np.zeros(3)
    return PayloadEstimate(mass=m, com=com, theta=theta, residuals=res, rms_residual=float(np.sqrt(np.mean(res**2))),
                           condition_number=float(sv[0] / sv[-1]), scaled_condition_number=scaled_cond,
                           singular_values=sv, n_poses=int(qs.shape[0]))


def payload_torque(model: Fr3Model, q: np.ndarray, payload: PayloadEstimate) -> np.ndarray:
    """Gravity torque of the identified payload: (7,) for q (7,), (N, 7) for q (N, 7)."""
    return gravity_regressor(model, q) @ payload.theta


@dataclass
class StaticPoses:
    """Per-hold means of a static calibration: ``q``, ``tau`` (P, 7), ``tau_std`` (P, 7) N m,
    ``pose_id`` (P,) the recorded pose index, ``n_samples`` (P,) samples averaged."""

    q: np.ndarray
    tau: np.ndarray
    tau_std: np.ndarray
    pose_id: np.ndarray
    n_samples: np.ndarray = field(default_factory=lambda: np.zeros(0, int))


def static_pose_means(
    t: np.ndarray,
    q: np.ndarray,
    tau_J: np.ndarray,
    pose_index: np.ndarray,
    *,
    settle_s: float = 0.3,
    min_samples: int = 50,
) -> StaticPoses:
    """Average ``q`` and ``tau_J`` over each still hold of a static calibration.

    A hold is a contiguous run of equal ``pose_index >= 0`` (-1 while moving); its first
    ``settle_s`` seconds are skipped. ``t`` (N,) s, ``q``/``tau_J`` (N, 7), ``pose_index`` (N,)
    or (N, 1). Holds with fewer than ``min_samples`` samples left are an error.
    """
    t = np.asarray(t, dtype=float)
    n = t.shape[0]
    qs = _check_q("q", q)
    taus = _check_q("tau_J", tau_J)
    idx = np.asarray(pose_index).reshape(-1)
    if qs.shape[0] != n or taus.shape[0] != n or idx.shape[0] != n:
        raise ValueError(f"t, q, tau_J, pose_index: expected {n} samples each, found "
                         f"{qs.shape[0]}, {taus.shape[0]}, {idx.shape[0]}")
    idx = np.rint(idx).astype(int)
    change = np.flatnonzero(np.diff(idx)) + 1
    starts = np.concatenate([[0], change])
    stops = np.concatenate([change, [n]])
    rows = []
    for a, b in zip(starts, stops):
        pid = idx[a]
        if pid < 0:
            continue
        keep = np.flatnonzero(t[a:b] >= t[a] + settle_s - 1e-9) + a
        if keep.size < min_samples:
            raise ValueError(f"calibration pose {pid} (t={t[a]:.3f} s): expected >= {min_samples} samples "
                             f"after the {settle_s} s settle, found {keep.size}")
        rows.append((pid, qs[keep].mean(0), taus[keep].mean(0), taus[keep].std(0), keep.size))
    if not rows:
        raise ValueError("pose_index: no still hold found (every sample is -1)")
    return StaticPoses(q=np.stack([r[1] for r in rows]), tau=np.stack([r[2] for r in rows]),
                       tau_std=np.stack([r[3] for r in rows]), pose_id=np.array([r[0] for r in rows]),
                       n_samples=np.array([r[4] for r in rows]))


def static_pose_means_from_recording(recording, *, arm: str = "follower", settle_s: float = 0.3,
                                     min_samples: int = 50) -> StaticPoses:
    """:func:`static_pose_means` on a static-calibration ``SessionRecording`` (channels
    ``{arm}.q``, ``{arm}.tau_J``, ``calibration_pose``)."""
    return static_pose_means(recording.t, recording[f"{arm}.q"], recording[f"{arm}.tau_J"],
                             recording["calibration_pose"], settle_s=settle_s, min_samples=min_samples)
