"""The eraser pad on the board: its friction and the contact wrench the board senses.

MuJoCo's contact gives the normal force; the sliding and torsional friction of the felt on the
board is a smooth Coulomb law applied at the TCP (``xfrc_applied``): ``F_t = -mu F_n tanh(|v_t| /
v0) v_t / |v_t|`` and ``tau_n = -mu F_n r tanh(omega_n / w0)`` about the board normal, from the
last cycle's normal force. Wrenches are in the base frame, about the TCP (N, N m); the sensed one is
the force of the tool ON the board.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np


class PadContact:
    """Friction of the board on the pad and the sensed contact wrench, on preallocated arrays.

    ``tcp_body`` the follower TCP body id; ``sensor_adr`` the address of the board's contact
    sensor (force (3), torque (3), point (3)) in ``data.sensordata``.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, tcp_body: int, sensor_adr: int, scene) -> None:
        self.model, self.data = model, data
        self.body = tcp_body
        self.sensor_adr = sensor_adr
        self.n_board = scene.base_R_board[:, 2].copy()
        self._n_tuple = tuple(float(x) for x in self.n_board)
        self._consts = (scene.board_friction, scene.friction_v0, scene.friction_torsion_radius, scene.friction_w0)
        self.drag = np.zeros(6)  # board on pad, about the TCP
        self.drag_on = False
        self._xfrc = np.zeros(6)
        self._vel6 = np.zeros(6)

    def reset(self) -> None:
        """No friction (after ``mj_resetData``, which clears ``xfrc_applied``)."""
        self.drag[:] = 0.0
        self.drag_on = False

    def normal_force(self) -> float:
        """Normal force (N) of the pad on the board from the contact sensor (positive: pressing in)."""
        a = self.sensor_adr
        return -float(self.data.sensordata[a : a + 3] @ self.n_board)

    def friction(self, normal_force: float) -> None:
        """Friction for this cycle from the last normal force (N) and the current TCP twist."""
        d = self.data
        drag = self.drag
        b = self.body
        if normal_force <= 0.0:
            if self.drag_on:
                drag[:] = 0.0
                d.xfrc_applied[b] = 0.0
                self.drag_on = False
            return
        mu, v0f, rt, w0f = self._consts
        n0, n1, n2 = self._n_tuple
        vel = self._vel6
        mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_BODY, b, vel, 0)
        w0, w1, w2, v0, v1, v2 = vel
        vn = v0 * n0 + v1 * n1 + v2 * n2
        t0, t1, t2 = v0 - vn * n0, v1 - vn * n1, v2 - vn * n2
        speed = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        mu_n = mu * normal_force
        if speed > 1e-12:
            g = -mu_n * math.tanh(speed / v0f) / speed
            drag[0], drag[1], drag[2] = g * t0, g * t1, g * t2
        else:
            drag[0] = drag[1] = drag[2] = 0.0
        tq = -mu_n * rt * math.tanh((w0 * n0 + w1 * n1 + w2 * n2) / w0f)
        drag[3], drag[4], drag[5] = tq * n0, tq * n1, tq * n2
        # xfrc_applied acts at the body's CoM point (xipos), not at the TCP: move the moment.
        x = self._xfrc
        x[:] = drag
        r0, r1, r2 = d.xpos[b] - d.xipos[b]
        x[3] += r1 * drag[2] - r2 * drag[1]
        x[4] += r2 * drag[0] - r0 * drag[2]
        x[5] += r0 * drag[1] - r1 * drag[0]
        d.xfrc_applied[b] = x
        self.drag_on = True

    def wrench(self, out: np.ndarray) -> np.ndarray:
        """The sensed wrench (6,) of the tool on the board this cycle, written into ``out``."""
        s = self.data.sensordata
        a = self.sensor_adr
        F = s[a : a + 3]
        out[:3] = F
        if F[0] == 0.0 and F[1] == 0.0 and F[2] == 0.0:
            np.negative(self.drag, out=out)
            return out
        r = s[a + 6 : a + 9] - self.data.xpos[self.body]
        out[3] = s[a + 3] + r[1] * F[2] - r[2] * F[1]
        out[4] = s[a + 4] + r[2] * F[0] - r[0] * F[2]
        out[5] = s[a + 5] + r[0] * F[1] - r[1] * F[0]
        # The rig's pad friction acts on the tool; the tool's reaction acts on the board.
        out -= self.drag
        return out
