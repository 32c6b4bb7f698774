"""Nominal FR3 rigid-body model (pinocchio), the model every estimator and controller trusts.

The simulator deliberately differs from this model (perturbed inertials, friction, an unmodelled
eraser), exactly as a real arm differs from its datasheet model.

Frames: ``base`` is the arm's base frame, z up. The tool centre point (TCP) is the flange
(``link8``, 0.107 m past joint 7) plus ``tcp_offset`` along the flange z axis; for the eraser
rig the TCP is the centre of the eraser's wiping face. Poses are 6-vectors
``[x, y, z, rx, ry, rz]`` (metres, rotation vector in radians) or 4x4 homogeneous matrices.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np
import pinocchio as pin

N_JOINTS = 7
#: Gravity vector in the base frame (m/s^2).
GRAVITY = np.array([0.0, 0.0, -9.81])
#: Nominal home posture (rad), also the pinned nullspace posture.
Q_HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])


def fr3_urdf_path() -> Path:
    """Path of the FR3 arm URDF (franka_description, 7 revolute joints, ``link8`` flange)."""
    return Path(str(resources.files("franky_sim") / "assets" / "fr3_clean.urdf"))


def fr3_mjcf_path() -> Path:
    """Path of the MuJoCo Menagerie FR3 MJCF shipped by franky-sim (meshes in ``assets/``)."""
    return Path(str(resources.files("franky_sim") / "assets" / "fr3.xml"))


@lru_cache(maxsize=4)
def _load_urdf_model(path: str) -> pin.Model:
    return pin.buildModelFromUrdf(path)


@dataclass
class Fr3Model:
    """Kinematics and nominal dynamics of one FR3 arm, evaluated at the TCP.

    Not thread-safe: each instance owns one pinocchio ``Data``.
    """

    tcp_offset: float = 0.0
    """Distance (m) from the flange to the TCP along flange z."""

    def __post_init__(self) -> None:
        base = _load_urdf_model(str(fr3_urdf_path()))
        self.model = base.copy() if hasattr(base, "copy") else pin.buildModelFromUrdf(str(fr3_urdf_path()))
        self.model.gravity.linear = GRAVITY.copy()
        flange_id = self.model.getFrameId("link8")
        flange = self.model.frames[flange_id]
        placement = flange.placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, self.tcp_offset]))
        self.tcp_frame_id = self.model.addFrame(
            pin.Frame("tcp", flange.parentJoint, flange_id, placement, pin.FrameType.OP_FRAME)
        )
        self.flange_frame_id = flange_id
        self.data = self.model.createData()
        self.q_lower = self.model.lowerPositionLimit.copy()
        self.q_upper = self.model.upperPositionLimit.copy()
        self.tau_max = self.model.effortLimit.copy()

    # -- kinematics -------------------------------------------------------------------------
    def tcp_transform(self, q: np.ndarray) -> np.ndarray:
        """``base_T_tcp`` (4, 4) at joint positions ``q`` (7,) rad."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.tcp_frame_id].homogeneous.copy()

    def tcp_pose(self, q: np.ndarray) -> np.ndarray:
        """TCP pose ``[p (m), rotvec (rad)]`` (6,) in the base frame."""
        T = self.tcp_transform(q)
        return np.concatenate([T[:3, 3], pin.log3(T[:3, :3])])

    def tcp_jacobian(self, q: np.ndarray) -> np.ndarray:
        """Geometric Jacobian (6, 7) of the TCP, rows [v; w] expressed in the base frame."""
        J = pin.computeFrameJacobian(
            self.model, self.data, q, self.tcp_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        return np.array(J)

    # -- dynamics ---------------------------------------------------------------------------
    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Nominal gravity torque (7,) N m, without any payload."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def coriolis_torque(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Nominal Coriolis and centrifugal torque C(q, dq) dq (7,) N m."""
        C = pin.computeCoriolisMatrix(self.model, self.data, q, dq)
        return C @ dq

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Nominal joint-space inertia matrix (7, 7)."""
        M = pin.crba(self.model, self.data, q)
        return np.triu(M) + np.triu(M, 1).T
