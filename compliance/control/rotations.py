"""Rotation helpers for the controller stack: pose parsing, rotation vectors, slerp, averaging.

Conventions: rotation vectors ``r`` (3,) rad with ``R = exp([r]x)``; quaternions ``[x, y, z, w]``
(scalar last, as stored in recordings); poses as ``[p (m), rotvec (rad)]`` (6,), ``[p, quat]`` (7,)
or homogeneous ``base_T_tcp`` (4, 4). Single-rotation maps go through pinocchio's ``exp3``/``log3``
(about 0.5 us each), batch maps through scipy.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from scipy.spatial.transform import Rotation

__all__ = [
    "check_rotation",
    "as_position_rotation",
    "pose_from_position_rotation",
    "rotvec_to_matrix",
    "matrix_to_rotvec",
    "rotation_error",
    "unwrap_rotvec",
    "slerp_rotvec",
    "average_quaternions",
    "average_rotvecs",
    "rotate_6d",
    "pose6_from_pose7",
    "pose6_from_pose7_one",
    "pose7_from_pose6_one",
    "pose7_from_transform",
    "quat_xyzw_from_matrix",
]


def rotvec_to_matrix(r: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of the rotation vector ``r`` (3,) rad."""
    return pin.exp3(np.asarray(r, dtype=float))


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) rad of ``R`` (3, 3), norm in [0, pi]."""
    return pin.log3(np.asarray(R, dtype=float))


def as_position_rotation(x: np.ndarray, name: str = "x_eq") -> tuple[np.ndarray, np.ndarray]:
    """Split a pose into position (3,) m and rotation matrix (3, 3).

    Accepts a homogeneous transform (4, 4), ``[p, rotvec]`` (6,) or ``[p, qx, qy, qz, qw]`` (7,).
    Raises ``ValueError`` naming ``name`` for any other shape, a non-finite entry, or a
    non-unit quaternion.
    """
    a = np.asarray(x, dtype=float)
    flat = a.reshape(-1)
    if not math.isfinite(flat @ flat):
        raise ValueError(f"{name}: expected finite values, found {a!r}")
    if a.shape == (4, 4):
        return a[:3, 3].copy(), a[:3, :3].copy()
    if a.shape == (6,):
        return a[:3].copy(), pin.exp3(a[3:])
    if a.shape == (7,):
        qn = float(np.linalg.norm(a[3:]))
        if abs(qn - 1.0) > 1e-3:
            raise ValueError(f"{name}: expected a unit quaternion [qx, qy, qz, qw], found norm {qn:.6g}")
        return a[:3].copy(), Rotation.from_quat(a[3:] / qn).as_matrix()
    raise ValueError(f"{name}: expected shape (4, 4), (6,) or (7,), found {a.shape}")


def pose_from_position_rotation(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``[p, rotvec]`` (6,) from position (3,) and rotation matrix (3, 3)."""
    out = np.empty(6)
    out[:3] = p
    out[3:] = pin.log3(R)
    return out


def rotation_error(R_eq: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Orientation error (3,) rad: the rotation vector of ``R_eq R^T``, expressed in the base frame.

    This is the axis-angle rotation that, applied in the base frame, carries the current
    orientation ``R`` onto ``R_eq``; to first order it equals the angular displacement
    ``integral(omega dt)`` needed, so it pairs with base-frame angular velocity and torque.
    """
    return pin.log3(R_eq @ R.T)


def unwrap_rotvec(r: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The rotation vector equivalent to ``r`` (same rotation) that is closest to ``reference``.

    ``r`` (..., 3) and ``reference`` (3,) or (..., 3). Equivalent vectors are
    ``r_hat (|r| + 2 pi k)`` for integer ``k``; near ``|r| = pi`` this picks the branch on the
    reference's side, which linear blending of rotation vectors needs.
    """
    r = np.asarray(r, dtype=float)
    ref = np.broadcast_to(np.asarray(reference, dtype=float), r.shape)
    theta = np.linalg.norm(r, axis=-1, keepdims=True)
    small = theta[..., 0] < 1e-12
    axis = np.where(theta > 1e-12, r / np.where(theta > 1e-12, theta, 1.0), 0.0)
    # Projection of the reference on the axis sets the best angle on the branch r_hat * phi.
    proj = np.sum(ref * axis, axis=-1, keepdims=True)
    k = np.round((proj - theta) / (2.0 * math.pi))
    out = axis * (theta + 2.0 * math.pi * k)
    # A zero rotation is only equivalent to multiples of 2 pi about any axis: keep it as is.
    return np.where(small[..., None], r, out)


def slerp_rotvec(r0: np.ndarray, r1: np.ndarray, alpha: float) -> np.ndarray:
    """Spherical interpolation between rotation vectors ``r0`` and ``r1`` (3,) at ``alpha`` in [0, 1].

    Returns the rotation vector (3,) of ``R0 exp(alpha log(R0^T R1))`` (the shorter geodesic).
    """
    R0 = pin.exp3(r0)
    R1 = pin.exp3(r1)
    return pin.log3(R0 @ pin.exp3(alpha * pin.log3(R0.T @ R1)))


def average_quaternions(quats: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted mean rotation (Markley et al. 2007), unit quaternion ``[x, y, z, w]`` (4,).

    ``quats`` (N, 4) unit quaternions (sign-free: q and -q are the same rotation), ``weights``
    (N,) non-negative. The mean is the principal eigenvector of ``sum w_i q_i q_i^T``, the
    rotation minimising the weighted sum of squared chordal distances.
    """
    q = np.asarray(quats, dtype=float)
    w = np.asarray(weights, dtype=float)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"quats: expected shape (N, 4), found {q.shape}")
    if w.shape != (q.shape[0],):
        raise ValueError(f"weights: expected shape ({q.shape[0]},), found {w.shape}")
    A = (q * w[:, None]).T @ q
    _, vecs = np.linalg.eigh(A)
    mean = vecs[:, -1]
    return mean if mean[3] >= 0 else -mean


def average_rotvecs(rotvecs: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted mean rotation of rotation vectors (N, 3) by quaternion averaging; returns (3,)."""
    quats = Rotation.from_rotvec(np.asarray(rotvecs, dtype=float)).as_quat()
    return Rotation.from_quat(average_quaternions(quats, weights)).as_rotvec()


def rotate_6d(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Apply ``R`` (3, 3) to both 3-blocks of a 6-vector (e.g. a twist or pose error); returns (6,)."""
    out = np.empty(6)
    out[:3] = R @ v[:3]
    out[3:] = R @ v[3:]
    return out


def pose6_from_pose7(poses: np.ndarray) -> np.ndarray:
    """``[p, rotvec]`` (N, 6) from recorded ``[p, qx, qy, qz, qw]`` (N, 7)."""
    a = np.asarray(poses, dtype=float)
    if a.ndim != 2 or a.shape[1] != 7:
        raise ValueError(f"poses: expected shape (N, 7) [x, y, z, qx, qy, qz, qw], found {a.shape}")
    qn = np.linalg.norm(a[:, 3:], axis=1)
    if np.any(np.abs(qn - 1.0) > 1e-3):
        raise ValueError(f"poses: expected unit quaternions, found norms in [{qn.min():.4g}, {qn.max():.4g}]")
    return np.hstack([a[:, :3], Rotation.from_quat(a[:, 3:] / qn[:, None]).as_rotvec()])


def pose6_from_pose7_one(pose7: np.ndarray) -> np.ndarray:
    """``[p, rotvec]`` (6,) from ``[p, qx, qy, qz, qw]`` (7,); a few microseconds, for 1 kHz loops."""
    p = np.asarray(pose7, dtype=float)
    x, y, z, w = p[3:7] / math.sqrt(float(p[3:7] @ p[3:7]))
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    return np.concatenate([p[:3], pin.log3(R)])


def pose7_from_pose6_one(pose6: np.ndarray) -> np.ndarray:
    """``[p, qx, qy, qz, qw]`` (7,) from ``[p, rotvec]`` (6,)."""
    p = np.asarray(pose6, dtype=float)
    r = p[3:6]
    a = math.sqrt(float(r @ r))
    if a < 1e-12:
        q = np.array([0.5 * r[0], 0.5 * r[1], 0.5 * r[2], 1.0])
    else:
        s = math.sin(0.5 * a) / a
        q = np.array([s * r[0], s * r[1], s * r[2], math.cos(0.5 * a)])
    q /= math.sqrt(float(q @ q))
    return np.concatenate([p[:3], q])


def quat_xyzw_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[x, y, z, w]`` (4,) of a rotation matrix (3, 3), with ``w >= 0``."""
    q = pin.Quaternion(np.ascontiguousarray(R)).coeffs()
    return -q if q[3] < 0 else q


def pose7_from_transform(T: np.ndarray) -> np.ndarray:
    """``[x, y, z, qx, qy, qz, qw]`` (7,) of a homogeneous transform (4, 4), ``qw >= 0``."""
    return np.concatenate([T[:3, 3], quat_xyzw_from_matrix(T[:3, :3])])


def check_rotation(R: np.ndarray, name: str = "R", tol: float = 1e-6) -> np.ndarray:
    """``R`` as a float (3, 3) array; ``ValueError`` naming ``name`` unless orthonormal with det +1."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"{name}: expected shape (3, 3), found {R.shape}")
    err = float(np.abs(R.T @ R - np.eye(3)).max()) if np.all(np.isfinite(R)) else math.inf
    det = float(np.linalg.det(R)) if math.isfinite(err) else math.nan
    if not (err <= tol and det > 0):
        raise ValueError(f"{name}: expected a rotation matrix, found max|R^T R - I| = {err:.3g}, det = {det:.6g}")
    return R
