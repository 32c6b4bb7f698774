"""The 1 kHz loop of a recorded session on :class:`hardware.mujoco_fr3.MujocoRig`.

Per cycle k (see the rig module for the timing): record state k, drive the leader (the simulated
operator's hand, or the joint-space driver of calibrations and sweeps), run the bilateral coupling
from last cycle's measured torques, apply the pad friction, integrate, measure the torques and the
contact wrench, wipe ink, write the sample, render the cameras when due. Everything per cycle works
on preallocated arrays; the parts below keep their buffers between cycles.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from compliance.session import ChannelLayout, Phase, SessionSpec
from hardware.mujoco_fr3.coupling import BilateralCoupling
from hardware.mujoco_fr3.sessions import SessionProgram
from hardware.mujoco_fr3.torque_sensor import sensor_error

_XYZW = np.array([1, 2, 3, 0])  # MuJoCo wxyz -> xyzw
#: Cycles between updates of the coupling's nullspace projector (the leader Jacobian changes slowly).
NULL_EVERY = 10
#: Cycles between updates of the recorded hand equilibrium.
INTENT_EVERY = 10


@dataclass(frozen=True)
class SampleSlices:
    """Where each recorded channel sits in the flat sample of a session's channel layout."""

    lq: slice
    ldq: slice
    ltj: slice
    ltc: slice
    lp_p: slice
    lp_q: slice
    fq: slice
    fdq: slice
    ftj: slice
    ftc: slice
    fp_p: slice
    fp_q: slice
    wrench: slice
    intent: slice
    intent_p: slice
    intent_q: slice
    ink: slice
    phase_cal: slice
    """``phase`` and ``calibration_pose``, adjacent in the layout."""
    hand_kdf: slice
    """``truth.hand_stiffness``, ``truth.hand_damping`` and ``truth.intended_force``, adjacent."""

    @classmethod
    def of(cls, layout: ChannelLayout) -> SampleSlices:
        sl = layout.slices()
        lp, fp, ip = sl["leader.pose"], sl["follower.pose"], sl["truth.intent_pose"]
        i_phase, i_cal = sl["phase"].start, sl["calibration_pose"].start
        s_hk, s_hd, i_if = sl["truth.hand_stiffness"], sl["truth.hand_damping"], sl["truth.intended_force"].start
        # Rows of adjacent channels are precomputed per sample and written in one slice.
        if not (i_cal == i_phase + 1 and s_hd.start == s_hk.stop and i_if == s_hd.stop):
            raise RuntimeError(f"mujoco_fr3: unexpected channel layout {layout.channels}")

        def split(s: slice) -> tuple[slice, slice]:
            return slice(s.start, s.start + 3), slice(s.start + 3, s.stop)

        return cls(
            lq=sl["leader.q"], ldq=sl["leader.dq"], ltj=sl["leader.tau_J"], ltc=sl["leader.tau_cmd"],
            lp_p=split(lp)[0], lp_q=split(lp)[1],
            fq=sl["follower.q"], fdq=sl["follower.dq"], ftj=sl["follower.tau_J"], ftc=sl["follower.tau_cmd"],
            fp_p=split(fp)[0], fp_q=split(fp)[1],
            wrench=sl["truth.contact_wrench"], intent=ip, intent_p=split(ip)[0], intent_q=split(ip)[1],
            ink=sl["truth.ink_remaining"], phase_cal=slice(i_phase, i_cal + 1), hand_kdf=slice(s_hk.start, i_if + 1),
        )


@dataclass(frozen=True)
class ProgramRows:
    """Per-sample rows of a program; rebuilt when the operator's watch shortens the program."""

    phase: np.ndarray
    cal: np.ndarray
    intent: np.ndarray
    intent_wxyz: np.ndarray
    phase_cal: np.ndarray
    hand_kdf: np.ndarray

    @classmethod
    def of(cls, program: SessionProgram) -> ProgramRows:
        pc = np.column_stack([program.phase, program.calibration_pose]).astype(float)
        kdf = np.column_stack([program.hand_K, program.hand_D, program.intended_force])
        wxyz = np.ascontiguousarray(program.intent_pose[:, [6, 3, 4, 5]])
        return cls(program.phase, program.calibration_pose, program.intent_pose, wxyz, pc, kdf)


class HandDriver:
    """The simulated operator's hand on the leader: the hand's board-frame wrench through the
    leader's Jacobian, and the recorded hand equilibrium (plan plus the operator's offsets)."""

    def __init__(self, hand, model, data, tcp_bodies: tuple[int, int], leader_base: np.ndarray, scene,
                 coupling: BilateralCoupling, sl: SampleSlices) -> None:
        self.hand, self.m, self.d = hand, model, data
        self.b_f, self.b_l = tcp_bodies
        self.base_l = leader_base
        self.R = scene.base_R_board
        self.c_board = np.asarray(scene.board_center, dtype=float)
        self.R6T = np.zeros((6, 6))
        self.R6T[:3, :3] = self.R.T
        self.R6T[3:, 3:] = self.R.T
        self.jac = np.zeros((6, model.nv))
        self.jacp, self.jacr = self.jac[:3], self.jac[3:]
        self.Jb = np.zeros((6, 7))
        self.p_b = np.zeros(3)
        self.coupling = coupling
        self.sl = sl
        self.ip_off = np.zeros(3)
        self.q_off, self.q_int = np.zeros(4), np.zeros(4)
        self.q_int_xyzw: np.ndarray | None = None

    def drive(self, k: int, ql: np.ndarray, dql: np.ndarray, sample: np.ndarray, rows: ProgramRows) -> None:
        m, d, jac, Jb, p_b, R = self.m, self.d, self.jac, self.Jb, self.p_b, self.R
        xpos = d.xpos
        if self.q_int_xyzw is None:
            self.q_int_xyzw = rows.intent[0, 3:].copy()
        mujoco.mj_jacBody(m, d, self.jacp, self.jacr, self.b_l)
        np.matmul(self.R6T, jac[:, 7:14], out=Jb)
        np.subtract(xpos[self.b_l], self.base_l, out=p_b)
        p_b -= self.c_board
        pb = R.T @ p_b
        np.subtract(xpos[self.b_f], self.c_board, out=p_b)
        F = self.hand.wrench(k, pb, d.xmat[self.b_l].reshape(3, 3), Jb @ dql, R.T @ p_b)
        d.qfrc_applied[7:14] = Jb.T @ F
        if k % NULL_EVERY == 0:
            self.coupling.update_null_projector(jac[:, 7:14])
        sl = self.sl
        sample[sl.intent] = rows.intent[k]
        if k % INTENT_EVERY == 0:
            dp, dr = self.hand.equilibrium_offset()
            self.ip_off = R @ dp
            rv = R @ dr
            ang = float(np.sqrt(rv @ rv))
            mujoco.mju_axisAngle2Quat(self.q_off, rv / ang if ang > 0 else np.array([1.0, 0.0, 0.0]), ang)
            mujoco.mju_mulQuat(self.q_int, self.q_off, rows.intent_wxyz[k])
            self.q_int_xyzw[:] = self.q_int[_XYZW]
        sample[sl.intent_p] += self.ip_off
        sample[sl.intent_q] = self.q_int_xyzw


class JointDriver:
    """Joint-space PD of the leader along the program's reference (calibrations and sweeps)."""

    def __init__(self, program: SessionProgram, data, sl: SampleSlices) -> None:
        self.ref, self.vel, self.kp, self.kd = program.joint_ref, program.joint_vel_ref, program.kp, program.kd
        self.qfrc = data.qfrc_applied
        self.sl = sl
        self.tmp7 = np.zeros(7)

    def drive(self, k: int, ql: np.ndarray, dql: np.ndarray, sample: np.ndarray, rows: ProgramRows) -> None:
        tmp7, qfrc = self.tmp7, self.qfrc
        np.subtract(self.ref[k], ql, out=tmp7)
        tmp7 *= self.kp
        qfrc[7:14] = tmp7
        np.subtract(self.vel[k], dql, out=tmp7)
        tmp7 *= self.kd
        qfrc[7:14] += tmp7
        sample[self.sl.intent] = rows.intent[k]


@dataclass
class LoopEnd:
    """The rig's state when the loop ends, and what it reports."""

    tau_J: np.ndarray
    """Measured joint torques (14,) N m of the last cycle, follower then leader."""
    tau_true: np.ndarray
    """Noise-free joint torques (14,) N m of the last cycle."""
    normal_force: float
    wrench: np.ndarray
    """Contact wrench (6,) of the last cycle."""
    n_steps: int
    frames: dict[str, int]
    max_force: float
    demonstration: dict | None


def run_session(rig, spec: SessionSpec, program: SessionProgram, sink, layout: ChannelLayout) -> LoopEnd:
    """Run ``program`` on the connected ``rig`` (reset at the program's start posture) into ``sink``."""
    m, d, ix = rig.model, rig.data, rig.index
    dt = rig.dt
    n = program.n_steps
    rng = np.random.default_rng([int(spec.seed), 0x70C])
    err = sensor_error(rig.config.torque_sensor, n, dt, rng)
    tau_true = rig.true_joint_torque()
    tau_J = np.empty(14)
    np.add(tau_true, err[0], out=tau_J)
    coupling = BilateralCoupling(rig.config.coupling, rig.fw_leader, rig.fw_follower, dt)
    coupling.reset(d.qpos[7:14], d.qpos[0:7], tau_J[7:14], tau_J[0:7])
    coupling.set_null_posture(program.null_posture)

    sl = SampleSlices.of(layout)
    sample = np.zeros(layout.width)
    b_f, b_l = ix.tcp_body["follower"], ix.tcp_body["leader"]
    base_l = rig.leader_base
    qpos, qvel, xpos, xquat, xmat = d.qpos, d.qvel, d.xpos, d.xquat, d.xmat
    armature = m.dof_armature[:14].copy()
    tJf, tJl = sample[sl.ftj], sample[sl.ltj]  # views: the coupling reads last cycle's values
    tJf[:] = tau_J[0:7]
    tJl[:] = tau_J[7:14]
    ctrl_f, ctrl_l = d.ctrl[0:7], d.ctrl[7:14]
    coupling.tau_f, coupling.tau_l = ctrl_f, ctrl_l
    wrench = np.zeros(6)

    rows = ProgramRows.of(program)
    watch = program.watch
    ink, pad, cameras = rig.board_ink, rig.pad, rig.cameras
    if watch is not None and watch.mark_names != ink.state.names:
        raise RuntimeError(f"{rig.name}: the operator watches marks {watch.mark_names}, the board has {ink.state.names}")
    driver = (HandDriver(program.hand, m, d, (b_f, b_l), base_l, rig.scene, coupling, sl) if program.hand is not None
              else JointDriver(program, d, sl))
    n0, n1, n2 = (float(x) for x in rig.scene.base_R_board[:, 2])

    ink_every = rig.ink_update_every
    sensor_adr = ix.contact_sensor_adr
    sensordata = d.sensordata
    cams = list(rig.config.cameras) if spec.cameras else []
    next_frame = 0.0
    frame_dt = 1.0 / spec.camera_hz if cams else np.inf
    n_frames = {c.name: 0 for c in cams}
    for c in cams:
        cameras.renderer(c)
    last_phase = None
    max_force = 0.0
    ink_left = ink.state.remaining()
    write_state = sink.write_state
    fn = 0.0

    for k in range(n):
        if k >= n:  # the operator ended the session early
            break
        t = k * dt
        ph = rows.phase[k]
        if ph != last_phase:
            payload = {"phase": Phase(int(ph)).name.lower(), "value": int(ph)}
            if rows.cal[k] >= 0:
                payload["calibration_pose"] = int(rows.cal[k])
            sink.write_event(t, "phase", payload)
            last_phase = ph
        # state k (kinematics from mj_step1)
        ql, dql, qf, dqf = qpos[7:14], qvel[7:14], qpos[0:7], qvel[0:7]
        sample[sl.lq] = ql
        sample[sl.ldq] = dql
        sample[sl.fq] = qf
        sample[sl.fdq] = dqf
        sample[sl.lp_p] = xpos[b_l]
        sample[sl.lp_p] -= base_l
        sample[sl.lp_q] = xquat[b_l][_XYZW]
        sample[sl.fp_p] = xpos[b_f]
        sample[sl.fp_q] = xquat[b_f][_XYZW]

        driver.drive(k, ql, dql, sample, rows)

        # coupling, from the torques measured last cycle
        coupling.update_tau_ext(ql, tJl, qf, tJf)
        coupling.compute(ql, dql, qf, dqf)  # writes straight into ctrl (clamped by MuJoCo)
        sample[sl.ftc] = ctrl_f
        sample[sl.ltc] = ctrl_l
        if fn > 0.0 or pad.drag_on:
            pad.friction(fn)

        mujoco.mj_step2(m, d)

        # measured torques at state k
        np.multiply(armature, d.qacc[:14], out=tau_true)
        np.subtract(d.qfrc_actuator[:14], tau_true, out=tau_true)
        e_k = err[k]
        np.add(tau_true[0:7], e_k[0:7], out=tJf)  # measured torques, straight into the sample
        np.add(tau_true[7:14], e_k[7:14], out=tJl)
        s0, s1, s2 = sensordata[sensor_adr], sensordata[sensor_adr + 1], sensordata[sensor_adr + 2]
        if s0 != 0.0 or s1 != 0.0 or s2 != 0.0:
            pad.wrench(wrench)
            fn = -(s0 * n0 + s1 * n1 + s2 * n2)
            if fn > max_force:
                max_force = fn
        else:
            np.negative(pad.drag, out=wrench)
            fn = 0.0
        sample[sl.wrench] = wrench
        if k % ink_every == 0:
            ink.wipe(xpos, xmat, fn)
            ink_left = ink.state.remaining()
            if watch is not None and watch(k, ink_left):
                n = program.n_steps
                rows = ProgramRows.of(program)
        sample[sl.ink] = ink_left
        sample[sl.phase_cal] = rows.phase_cal[k]
        sample[sl.hand_kdf] = rows.hand_kdf[k]
        write_state(t, sample)
        if t + 1e-9 >= next_frame:
            for c in cams:
                sink.write_frame(c.name, t, cameras.frame(c))
                n_frames[c.name] += 1
            next_frame += frame_dt
        if k % 100 == 0:
            rig.check_warnings()
        mujoco.mj_step1(m, d)
    rig.check_warnings()
    d.qfrc_applied[:] = 0.0
    result = None
    if watch is not None:  # the demonstration's own outcome, as the file's last event
        result = watch.result(ink.state.remaining())
        sink.write_event((n - 1) * dt, "demonstration_result", result)
    return LoopEnd(tau_J=np.concatenate([tJf, tJl]), tau_true=tau_true, normal_force=fn, wrench=wrench, n_steps=n,
                   frames=n_frames, max_force=max_force, demonstration=result)
