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

_OBJ_BODY = mujoco.mjtObj.mjOBJ_BODY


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
        self._vel6 = np.zeros(6)
        # Views into MuJoCo's arrays, made once (the buffers live as long as the data).
        self._xpos, self._xipos = data.xpos[tcp_body], data.xipos[tcp_body]
        self._xfrc = data.xfrc_applied[tcp_body]
        self._sensor = data.sensordata[sensor_adr : sensor_adr + 9]

    def reset(self) -> None:
        """No friction (after ``mj_resetData``, which clears ``xfrc_applied``)."""
        self.drag[:] = 0.0
        self.drag_on = False

    def normal_force(self) -> float:
        """Normal force (N) of the pad on the board from the contact sensor (positive: pressing in)."""
        return -float(self._sensor[:3] @ self.n_board)

    def friction(self, normal_force: float) -> None:
        """Friction for this cycle from the last normal force (N) and the current TCP twist."""
        drag = self.drag
        if normal_force <= 0.0:
            if self.drag_on:
                drag[:] = 0.0
                self._xfrc[:] = 0.0
                self.drag_on = False
            return
        mu, v0f, rt, w0f = self._consts
        n0, n1, n2 = self._n_tuple
        vel = self._vel6
        mujoco.mj_objectVelocity(self.model, self.data, _OBJ_BODY, self.body, vel, 0)
        # Python floats: the same IEEE operations as on numpy scalars, without their overhead.
        w0, w1, w2, v0, v1, v2 = vel.tolist()
        vn = v0 * n0 + v1 * n1 + v2 * n2
        t0, t1, t2 = v0 - vn * n0, v1 - vn * n1, v2 - vn * n2
        speed = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        mu_n = mu * normal_force
        if speed > 1e-12:
            g = -mu_n * math.tanh(speed / v0f) / speed
            d0, d1, d2 = g * t0, g * t1, g * t2
        else:
            d0 = d1 = d2 = 0.0
        tq = -mu_n * rt * math.tanh((w0 * n0 + w1 * n1 + w2 * n2) / w0f)
        d3, d4, d5 = tq * n0, tq * n1, tq * n2
        drag[0], drag[1], drag[2], drag[3], drag[4], drag[5] = d0, d1, d2, d3, d4, d5
        # xfrc_applied acts at the body's CoM point (xipos), not at the TCP: move the moment.
        x0, x1, x2 = self._xpos.tolist()
        i0, i1, i2 = self._xipos.tolist()
        r0, r1, r2 = x0 - i0, x1 - i1, x2 - i2
        x = self._xfrc
        x[0], x[1], x[2] = d0, d1, d2
        x[3] = d3 + (r1 * d2 - r2 * d1)
        x[4] = d4 + (r2 * d0 - r0 * d2)
        x[5] = d5 + (r0 * d1 - r1 * d0)
        self.drag_on = True

    def wrench(self, out: np.ndarray) -> np.ndarray:
        """The sensed wrench (6,) of the tool on the board this cycle, written into ``out``."""
        F0, F1, F2, s3, s4, s5, c0, c1, c2 = self._sensor.tolist()
        if F0 == 0.0 and F1 == 0.0 and F2 == 0.0:
            np.negative(self.drag, out=out)
            return out
        x0, x1, x2 = self._xpos.tolist()
        r0, r1, r2 = c0 - x0, c1 - x1, c2 - x2
        # The rig's pad friction acts on the tool; the tool's reaction acts on the board.
        d0, d1, d2, d3, d4, d5 = self.drag.tolist()
        out[0] = F0 - d0
        out[1] = F1 - d1
        out[2] = F2 - d2
        out[3] = s3 + r1 * F2 - r2 * F1 - d3
        out[4] = s4 + r2 * F0 - r0 * F2 - d4
        out[5] = s5 + r0 * F1 - r1 * F0 - d5
        return out
