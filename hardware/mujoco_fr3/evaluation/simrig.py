"""Small helpers for driving the simulated follower from the evaluation code.

They use only the :class:`hardware.rig.SimulatedRig` contract, so that replay and rollouts do
not depend on the rig's private session loop:

* :class:`LeaderHold`: joint PD that keeps the (unused) leader arm where it started;
* :class:`InkWiper`: the rig's wiping model (``rig.wipe_ink`` every ink period) driven by the
  normal force averaged over each period (the simulated contact force is impulsive at 1 kHz, so a
  single sample per period would be a random pick among spikes);
* the board's contact frame and the normal force in it.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "LeaderHold",
    "InkWiper",
    "board_contact_frame",
    "normal_force",
]

#: Joint PD of the idle leader (N m/rad, N m s/rad): firm enough to hold still, gravity is compensated.
LEADER_HOLD_KP = np.array([300.0, 300.0, 300.0, 300.0, 60.0, 60.0, 30.0])
LEADER_HOLD_KD = np.array([45.0, 45.0, 30.0, 30.0, 5.0, 5.0, 3.0])


class LeaderHold:
    """Gravity-free joint torque (7,) N m holding the leader at ``q_hold`` (7,) rad."""

    def __init__(self, q_hold: np.ndarray, kp: np.ndarray = LEADER_HOLD_KP, kd: np.ndarray = LEADER_HOLD_KD) -> None:
        q = np.asarray(q_hold, dtype=float)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q_hold: expected 7 finite joint positions (rad), found {q_hold!r}")
        self.q_hold = q.copy()
        self.kp = np.asarray(kp, dtype=float)
        self.kd = np.asarray(kd, dtype=float)

    def torque(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        return self.kp * (self.q_hold - q) - self.kd * dq


def board_contact_frame(scene) -> np.ndarray:
    """``contact_R_base`` (3, 3) of the board: rows ``[u, -v, -n]`` (z into the board).

    The labels' contact frame has z along the mean contact force (the tool pushing into the
    board); its in-plane axes come from an SVD and are arbitrary, so prefer the frame of the
    demonstrations when it is available.
    """
    R = scene.base_R_board
    return np.stack([R[:, 0], -R[:, 1], -R[:, 2]])


def normal_force(wrench: np.ndarray, contact_R_base: np.ndarray) -> np.ndarray:
    """Contact-frame z force (...,) N of base-frame wrenches (..., 6) (positive: pressing in)."""
    return np.asarray(wrench, dtype=float)[..., :3] @ np.asarray(contact_R_base, dtype=float)[2]


class InkWiper:
    """Ink removal on a connected :class:`hardware.rig.SimulatedRig` driven from an external control loop.

    Call :meth:`add` once per control cycle with the true contact wrench (6,) (base frame); every
    ``rig.ink_update_every`` cycles the normal force averaged over the period goes to
    ``rig.wipe_ink``, as in the rig's own session loop.
    """

    def __init__(self, rig) -> None:
        self.rig = rig
        self.every = int(rig.ink_update_every)
        self._n = rig.scene.base_R_board[:, 2].copy()  # board normal, towards the robot
        self._acc = 0.0
        self._count = 0

    def reset(self) -> None:
        self._acc = 0.0
        self._count = 0

    def add(self, wrench: np.ndarray) -> None:
        self._acc += max(-float(wrench[0] * self._n[0] + wrench[1] * self._n[1] + wrench[2] * self._n[2]), 0.0)
        self._count += 1
        if self._count >= self.every:
            self.rig.wipe_ink(self._acc / self._count)
            self._acc = 0.0
            self._count = 0
