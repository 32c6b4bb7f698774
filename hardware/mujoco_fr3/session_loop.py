"""The 1 kHz loop of a recorded session on :class:`hardware.mujoco_fr3.MujocoRig`.

Per cycle k (see the rig module for the timing): record state k, drive the leader (the simulated
operator's hand, or the joint-space driver of calibrations and sweeps), run the bilateral coupling
from last cycle's measured torques, apply the pad friction, integrate, measure the torques and the
contact wrench, wipe ink, write the sample, render the cameras when due. Everything per cycle works
on preallocated arrays; the parts below keep their buffers between cycles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from compliance.session import ChannelLayout, Phase, SessionSpec
from hardware.mujoco_fr3.coupling import BilateralCoupling
from hardware.mujoco_fr3.sessions import SessionProgram
from hardware.mujoco_fr3.torque_sensor import sensor_error

_XYZW = np.array([1, 2, 3, 0])  # MuJoCo wxyz -> xyzw
# ``np.dot`` makes the same BLAS call as ``@`` on these small operands (same bits) at less overhead.
dot = np.dot
_X_AXIS = np.array([1.0, 0.0, 0.0])
#: Cycles between updates of the coupling's nullspace projector (the leader Jacobian changes slowly).
NULL_EVERY = 10
#: Cycles between updates of the recorded hand equilibrium.
INTENT_EVERY = 10


@dataclass(frozen=True)
class SampleSlices:
    """Where each recorded channel sits in the flat sample of a session's channel layout.

    The loop writes the sample through views: ``arms`` (2, 5, 7) for leader then follower, each
    ``[q, dq, tau_J, tau_cmd, pose]``, and ``rows`` (the per-sample program columns from
    ``phase`` to ``truth.intended_force``, one copy per cycle; the contact wrench inside it is
    written after)."""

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
    arms: slice
    """Both arms' state channels, leader then follower, 5 x 7 each."""
    rows: slice
    """``phase`` .. ``truth.intended_force`` (program rows, with the contact wrench inside)."""

    @classmethod
    def of(cls, layout: ChannelLayout) -> SampleSlices:
        sl = layout.slices()
        lp, fp, ip = sl["leader.pose"], sl["follower.pose"], sl["truth.intent_pose"]
        i_phase, i_cal = sl["phase"].start, sl["calibration_pose"].start
        s_hk, s_hd, i_if = sl["truth.hand_stiffness"], sl["truth.hand_damping"], sl["truth.intended_force"].start
        arm_keys = [f"{arm}.{c}" for arm in ("leader", "follower") for c in ("q", "dq", "tau_J", "tau_cmd", "pose")]
        wr = sl["truth.contact_wrench"]
        # Adjacent channels are written through one view per cycle.
        if not (i_cal == i_phase + 1 and s_hd.start == s_hk.stop and i_if == s_hd.stop
                and [sl[k].start for k in arm_keys] == list(range(sl["leader.q"].start, sl["leader.q"].start + 70, 7))
                and wr.start == i_cal + 1 and ip.start == wr.stop and s_hk.start == ip.stop):
            raise RuntimeError(f"mujoco_fr3: unexpected channel layout {layout.channels}")

        def split(s: slice) -> tuple[slice, slice]:
            return slice(s.start, s.start + 3), slice(s.start + 3, s.stop)

        a0 = sl["leader.q"].start
        return cls(
            lq=sl["leader.q"], ldq=sl["leader.dq"], ltj=sl["leader.tau_J"], ltc=sl["leader.tau_cmd"],
            lp_p=split(lp)[0], lp_q=split(lp)[1],
            fq=sl["follower.q"], fdq=sl["follower.dq"], ftj=sl["follower.tau_J"], ftc=sl["follower.tau_cmd"],
            fp_p=split(fp)[0], fp_q=split(fp)[1],
            wrench=wr, intent=ip, intent_p=split(ip)[0], intent_q=split(ip)[1],
            ink=sl["truth.ink_remaining"], phase_cal=slice(i_phase, i_cal + 1), hand_kdf=slice(s_hk.start, i_if + 1),
            arms=slice(a0, a0 + 70), rows=slice(i_phase, i_if + 1),
        )


@dataclass(frozen=True)
class ProgramRows:
    """Per-sample rows of a program; rebuilt when the operator's watch shortens the program.

    ``block`` (N, width of ``SampleSlices.rows``) holds the recorded program columns of each
    sample (zeros where the contact wrench goes); ``phase`` is a list of ints (per-cycle lookup)."""

    phase: list
    cal: np.ndarray
    intent: np.ndarray
    intent_wxyz: np.ndarray
    block: np.ndarray

    @classmethod
    def of(cls, program: SessionProgram, sl: SampleSlices) -> ProgramRows:
        n, o = program.n_steps, sl.rows.start
        block = np.zeros((n, sl.rows.stop - o))
        block[:, sl.phase_cal.start - o] = program.phase
        block[:, sl.phase_cal.start - o + 1] = program.calibration_pose
        block[:, sl.intent.start - o : sl.intent.stop - o] = program.intent_pose
        block[:, sl.hand_kdf.start - o : sl.hand_kdf.stop - o] = np.column_stack(
            [program.hand_K, program.hand_D, program.intended_force])
        wxyz = np.ascontiguousarray(program.intent_pose[:, [6, 3, 4, 5]])
        return cls(program.phase.tolist(), program.calibration_pose, program.intent_pose, wxyz, block)


class HandDriver:
    """The simulated operator's hand on the leader: the hand's board-frame wrench through the
    leader's Jacobian, and the recorded hand equilibrium (plan plus the operator's offsets)."""

    def __init__(self, hand, model, data, tcp_bodies: tuple[int, int], leader_base: np.ndarray, scene,
                 coupling: BilateralCoupling, sl: SampleSlices, sample: np.ndarray) -> None:
        self.hand, self.m, self.d = hand, model, data
        self.b_f, self.b_l = tcp_bodies
        self.base_l = leader_base
        self.R = scene.base_R_board
        self.RT = self.R.T  # the same (transposed) operand as ``R.T @ x``: same BLAS call, same bits
        self.c_board = np.asarray(scene.board_center, dtype=float)
        self.R6T = np.zeros((6, 6))
        self.R6T[:3, :3] = self.R.T
        self.R6T[3:, 3:] = self.R.T
        self.jac = np.zeros((6, model.nv))
        self.jacp, self.jacr = self.jac[:3], self.jac[3:]
        self.jac_l = self.jac[:, 7:14]
        self.Jb = np.zeros((6, 7))
        self.JbT = self.Jb.T
        self.p_b = np.zeros(3)
        self.pb, self.ps, self.vb = np.zeros(3), np.zeros(3), np.zeros(6)
        # Views into MuJoCo's arrays (their buffers live as long as the data).
        self.x_l, self.x_f = data.xpos[self.b_l], data.xpos[self.b_f]
        self.R_l = data.xmat[self.b_l].reshape(3, 3)
        self.qfrc_l = data.qfrc_applied[7:14]
        self.coupling = coupling
        self.sl = sl
        self.intent_p, self.intent_q = sample[sl.intent_p], sample[sl.intent_q]
        self.ip_off = np.zeros(3)
        self.q_off, self.q_int = np.zeros(4), np.zeros(4)
        self.q_int_xyzw: np.ndarray | None = None

    def drive(self, k: int, ql: np.ndarray, dql: np.ndarray, sample: np.ndarray, rows: ProgramRows) -> None:
        """Apply the hand's wrench of cycle ``k``; completes the intent pose in ``sample`` (the
        program's intent there already)."""
        Jb, p_b, R, RT = self.Jb, self.p_b, self.R, self.RT
        if self.q_int_xyzw is None:
            self.q_int_xyzw = rows.intent[0, 3:].copy()
        mujoco.mj_jacBody(self.m, self.d, self.jacp, self.jacr, self.b_l)
        dot(self.R6T, self.jac_l, out=Jb)
        np.subtract(self.x_l, self.base_l, out=p_b)
        p_b -= self.c_board
        pb = dot(RT, p_b, out=self.pb)
        np.subtract(self.x_f, self.c_board, out=p_b)
        F = self.hand.wrench(k, pb, self.R_l, dot(Jb, dql, out=self.vb), dot(RT, p_b, out=self.ps))
        dot(self.JbT, F, out=self.qfrc_l)
        if k % NULL_EVERY == 0:
            self.coupling.update_null_projector(self.jac_l)
        if k % INTENT_EVERY == 0:
            dp, dr = self.hand.equilibrium_offset()
            self.ip_off = dot(R, dp)
            rv = dot(R, dr)
            ang = math.sqrt(dot(rv, rv))  # correctly rounded, as np.sqrt
            mujoco.mju_axisAngle2Quat(self.q_off, rv / ang if ang > 0 else _X_AXIS, ang)
            mujoco.mju_mulQuat(self.q_int, self.q_off, rows.intent_wxyz[k])
            self.q_int_xyzw[:] = self.q_int[_XYZW]
        self.intent_p += self.ip_off
        self.intent_q[...] = self.q_int_xyzw


class JointDriver:
    """Joint-space PD of the leader along the program's reference (calibrations and sweeps)."""

    def __init__(self, program: SessionProgram, data, sl: SampleSlices) -> None:
        self.ref, self.vel, self.kp, self.kd = program.joint_ref, program.joint_vel_ref, program.kp, program.kd
        self.qfrc = data.qfrc_applied[7:14]
        self.sl = sl
        self.tmp7 = np.zeros(7)

    def drive(self, k: int, ql: np.ndarray, dql: np.ndarray, sample: np.ndarray, rows: ProgramRows) -> None:
        tmp7, qfrc = self.tmp7, self.qfrc
        np.subtract(self.ref[k], ql, out=qfrc)
        qfrc *= self.kp
        np.subtract(self.vel[k], dql, out=tmp7)
        tmp7 *= self.kd
        qfrc += tmp7


class FollowerHoldback:
    """A follower hold-back (:func:`hardware.mujoco_fr3.sessions.holdback_offsets`) in the
    follower's command: its joint goal moved so that its TCP goal is offset from the leader's by
    ``dx`` (3,) m, base frame (``q_l + J^T (J J^T + lam I)^-1 dx``), and the ``share`` of the
    operator's in-plane force that the coupling feeds forward withheld (``J^T P F``, ``F`` the
    feed-forward torque's TCP force by the same damped inverse, ``P`` the board-plane projector).
    Both are commands, not external forces: the wrench the torques measure stays the contact's."""

    LAM = 1e-4

    def __init__(self, model, data, tcp_body: int, board_normal: np.ndarray) -> None:
        self.m, self.d, self.body = model, data, tcp_body
        self.jacp = np.zeros((3, model.nv))
        self.q_goal = np.zeros(7)
        self.withheld = np.zeros(7)
        self._lam = self.LAM * np.eye(3)
        n = np.asarray(board_normal, float)
        self._P = np.eye(3) - np.outer(n, n)

    def goal(self, q_l: np.ndarray, dx: np.ndarray, share: float, tau_ff: np.ndarray) -> np.ndarray:
        """The follower's joint goal (7,) for the leader's ``q_l``; sets :attr:`withheld` (7,) N m,
        the torque to take off the follower's command."""
        mujoco.mj_jacBody(self.m, self.d, self.jacp, None, self.body)
        J = self.jacp[:, 0:7]
        A = J.dot(J.T) + self._lam
        np.add(q_l, J.T.dot(np.linalg.solve(A, dx)), out=self.q_goal)
        F = np.linalg.solve(A, J.dot(tau_ff))  # translational TCP force of the feed-forward torque
        np.multiply(J.T.dot(self._P.dot(F)), share, out=self.withheld)
        return self.q_goal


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


def _pair(a: np.ndarray, i_l: int, i_f: int) -> np.ndarray:
    """View of rows ``i_l`` then ``i_f`` of ``a`` (a strided slice, no copy)."""
    step = i_f - i_l
    stop = i_f + (1 if step > 0 else -1)
    return a[i_l : stop if stop >= 0 else None : step]


def run_session(rig, spec: SessionSpec, program: SessionProgram, sink, layout: ChannelLayout) -> LoopEnd:
    """Run ``program`` on the connected ``rig`` (reset at the program's start posture) into ``sink``."""
    m, d, ix = rig.model, rig.data, rig.index
    dt = rig.dt
    n = program.n_steps
    rng = np.random.default_rng([int(spec.seed), 0x70C])
    err = sensor_error(rig.config.torque_sensor, n, dt, rng)
    err_f, err_l = err[:, 0:7], err[:, 7:14]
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
    # Views, made once: MuJoCo's buffers stay put; ``arms`` is the sample's (2, 5, 7) state part,
    # and (2, 7) views of MuJoCo's follower-then-leader arrays read leader first.
    qpos, qvel, xpos, xquat, xmat = d.qpos, d.qvel, d.xpos, d.xquat, d.xmat
    ql, dql, qf = qpos[7:14], qvel[7:14], qpos[0:7]
    arms = sample[sl.arms].reshape(2, 5, 7)
    s_q, s_dq, s_tc, s_pose = arms[:, 0], arms[:, 1], arms[:, 3], arms[:, 4]
    s_pos, s_quat_xyz, s_quat_w, s_pos_l = s_pose[:, :3], s_pose[:, 3:6], s_pose[:, 6], s_pose[0, :3]
    q_fl, dq_fl = qpos[:14].reshape(2, 7), qvel[:14].reshape(2, 7)
    q_lf, dq_lf = q_fl[::-1], dq_fl[::-1]
    ctrl_lf = d.ctrl[:14].reshape(2, 7)[::-1]
    x_lf, quat_lf = _pair(xpos, b_l, b_f), _pair(xquat, b_l, b_f)
    quat_xyz_lf, quat_w_lf = quat_lf[:, 1:4], quat_lf[:, 0]
    qacc, qfrc_act = d.qacc[:14], d.qfrc_actuator[:14]
    armature = m.dof_armature[:14].copy()
    tau_true_f, tau_true_l = tau_true[0:7], tau_true[7:14]
    s_rows = sample[sl.rows]
    n_phase_cal = sl.phase_cal.stop - sl.rows.start  # phase and calibration_pose in ``s_rows``
    s_kdf = slice(sl.hand_kdf.start - sl.rows.start, sl.hand_kdf.stop - sl.rows.start)
    tJf, tJl = sample[sl.ftj], sample[sl.ltj]  # views: the coupling reads last cycle's values
    tJf[:] = tau_J[0:7]
    tJl[:] = tau_J[7:14]
    ctrl_f, ctrl_l = d.ctrl[0:7], d.ctrl[7:14]
    coupling.tau_f, coupling.tau_l = ctrl_f, ctrl_l
    wrench = sample[sl.wrench]  # the pad writes the sensed wrench straight into the sample

    rows = ProgramRows.of(program, sl)
    phases, block = rows.phase, rows.block
    watch = program.watch
    ink, pad, cameras = rig.board_ink, rig.pad, rig.cameras
    if watch is not None and watch.mark_names != ink.state.names:
        raise RuntimeError(f"{rig.name}: the operator watches marks {watch.mark_names}, the board has {ink.state.names}")
    driver = (HandDriver(program.hand, m, d, (b_f, b_l), base_l, rig.scene, coupling, sl, sample)
              if program.hand is not None else JointDriver(program, d, sl))
    drive = driver.drive
    update_tau_ext, compute_pair = coupling.update_tau_ext, coupling.compute_pair
    n0, n1, n2 = (float(x) for x in rig.scene.base_R_board[:, 2])

    ink_every = rig.ink_update_every
    sensor_adr = ix.contact_sensor_adr
    contact_f = d.sensordata[sensor_adr : sensor_adr + 3]
    cams = list(rig.config.cameras) if spec.cameras else []
    next_frame = 0.0
    frame_dt = 1.0 / spec.camera_hz if cams else np.inf
    n_frames = {c.name: 0 for c in cams}
    for c in cams:
        cameras.renderer(c)
    last_phase = None
    max_force = 0.0
    ink_left = ink.state.remaining()
    s_ink = sample[sl.ink]
    s_ink[:] = ink_left  # rewritten only when the ink changes
    write_state = sink.write_state
    mj_step1, mj_step2 = mujoco.mj_step1, mujoco.mj_step2
    fn = 0.0
    off, wiping = program.follower_offset, int(Phase.WIPING)
    holdback = FollowerHoldback(m, d, b_f, rig.scene.base_R_board[:, 2]) if off is not None else None
    share = program.follower_share_withheld
    held = (np.any(off != 0.0, axis=1) | (share != 0.0)) if off is not None else None
    n_off = 0 if off is None else off.shape[0]

    for k in range(n):
        if k >= n:  # the operator ended the session early
            break
        t = k * dt
        ph = phases[k]
        if ph != last_phase:
            payload = {"phase": Phase(ph).name.lower(), "value": ph}
            if rows.cal[k] >= 0:
                payload["calibration_pose"] = int(rows.cal[k])
            sink.write_event(t, "phase", payload)
            last_phase = ph
        # state k (kinematics from mj_step1), and the program's row k
        s_rows[...] = block[k]
        s_q[...] = q_lf
        s_dq[...] = dq_lf
        s_pos[...] = x_lf
        s_pos_l -= base_l
        s_quat_xyz[...] = quat_xyz_lf
        s_quat_w[...] = quat_w_lf

        drive(k, ql, dql, sample, rows)

        # coupling, from the torques measured last cycle
        update_tau_ext(ql, tJl, qf, tJf)
        if holdback is not None and ph == wiping and k < n_off and held[k]:  # the follower held back
            compute_pair(q_fl, dq_fl, holdback.goal(ql, off[k], share[k], coupling.tau_ext_l))
            ctrl_f -= holdback.withheld
        else:
            compute_pair(q_fl, dq_fl, ql)  # writes straight into ctrl (clamped by MuJoCo)
        s_tc[...] = ctrl_lf
        if fn > 0.0 or pad.drag_on:
            pad.friction(fn)

        mj_step2(m, d)

        # measured torques at state k, straight into the sample
        np.multiply(armature, qacc, out=tau_true)
        np.subtract(qfrc_act, tau_true, out=tau_true)
        np.add(tau_true_f, err_f[k], out=tJf)  # (1-D ops: cheaper than one on strided (2, 7) views)
        np.add(tau_true_l, err_l[k], out=tJl)
        s0, s1, s2 = contact_f.tolist()
        if s0 != 0.0 or s1 != 0.0 or s2 != 0.0:
            pad.wrench(wrench)
            fn = -(s0 * n0 + s1 * n1 + s2 * n2)
            if fn > max_force:
                max_force = fn
        else:
            np.negative(pad.drag, out=wrench)
            fn = 0.0
        if k % ink_every == 0:
            if ink.wipe(xpos, xmat, fn):
                ink_left = ink.state.remaining()
                s_ink[:] = ink_left
            if watch is not None and watch(k, ink_left):
                n = program.n_steps
                rows = ProgramRows.of(program, sl)
                phases, block = rows.phase, rows.block
                # as before the re-plan: this cycle's phase and hand columns from the new rows
                s_rows[:n_phase_cal] = block[k, :n_phase_cal]
                s_rows[s_kdf] = block[k, s_kdf]
        write_state(t, sample)
        if t + 1e-9 >= next_frame:
            for c in cams:
                sink.write_frame(c.name, t, cameras.frame(c))
                n_frames[c.name] += 1
            next_frame += frame_dt
        if k % 100 == 0:
            rig.check_warnings()
        mj_step1(m, d)
    rig.check_warnings()
    d.qfrc_applied[:] = 0.0
    result = None
    if watch is not None:  # the demonstration's own outcome, as the file's last event
        result = watch.result(ink.state.remaining())
        sink.write_event((n - 1) * dt, "demonstration_result", result)
    return LoopEnd(tau_J=np.concatenate([tJf, tJl]), tau_true=tau_true, normal_force=fn, wrench=wrench.copy(), n_steps=n,
                   frames=n_frames, max_force=max_force, demonstration=result)
