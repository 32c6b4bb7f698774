"""Session programs of the simulated rig: static calibration, free-space sweep, demonstration.

A program is everything a session needs precomputed before the 1 kHz loop runs: the initial
posture, the per-sample phase and calibration-pose channels, and the leader's driver, either a
joint-space PD reference (calibration and sweeps: someone moves the leader through the poses, the
follower follows through the coupling) or the simulated operator's hand (demonstrations).
Programs are deterministic functions of the session spec and the scene.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from compliance.robot_model import Fr3Model
from compliance.session import Phase, SessionKind, SessionSpec
from hardware.mujoco_fr3.operator import CLEAN_FRACTION, DEFAULT_DEMO_S, HandPlan, OperatorHand, OperatorStyle, min_jerk, plan_demonstration
from hardware.mujoco_fr3.scene import SceneConfig, _rot_z

# Joint-space PD with which the leader is moved through calibration poses and sweeps.
LEADER_KP = np.array([300.0, 300.0, 300.0, 300.0, 60.0, 60.0, 30.0])
LEADER_KD = np.array([45.0, 45.0, 30.0, 30.0, 5.0, 5.0, 3.0])
N_CALIBRATION_POSES = 15
CALIBRATION_MOVE_S = 2.5
CALIBRATION_SETTLE_S = 0.5
CALIBRATION_HOLD_S = 2.0
SWEEP_DEFAULT_S = 20.0
SWEEP_HOLD_S = 1.0
#: Intended hand positions are clamped to this box in the base frame (m): [min xyz, max xyz].
WORKSPACE_BOX = np.array([[0.30, -0.40, 0.12], [0.85, 0.40, 0.85]])
START_UVW = np.array([0.0, -0.02, 0.10])  # hover pose the demonstrations start from
SWEEP_CENTER_UVW = np.array([0.0, 0.0, 0.20])
#: Follower hold-backs (disturbance injection in the demonstrations, as DART does, Laskey et al.
#: 2017): for a moment the follower's goal keeps only a fraction of the leader's motion, so the
#: follower slows while the operator wipes on, then catches up. The data then show the leader
#: leading a slowed follower, the state a learned policy stalls in. Drawn uniformly: the slowed
#: interval (s) and the fraction of the motion held back; the catch-up time (s) and the largest
#: offset (m).
HOLDBACK_S = (0.3, 0.8)
HOLDBACK_FRACTION = (0.7, 1.0)
HOLDBACK_RELEASE_S = 0.4
HOLDBACK_MAX_M = 0.03


def solve_ik(fr3: Fr3Model, T_target: np.ndarray, q0: np.ndarray, q_pref: np.ndarray, iters: int = 400) -> np.ndarray:
    """Damped least-squares IK for the TCP pose ``T_target`` (4, 4), nullspace pulled to
    ``q_pref`` (7,); raises if it does not converge to 1e-7 (m, rad)."""
    q = np.asarray(q0, dtype=float).copy()
    lo, hi = fr3.q_lower + 0.05, fr3.q_upper - 0.05
    err = np.inf
    for it in range(iters):
        T = fr3.tcp_transform(q)
        e = np.concatenate([T_target[:3, 3] - T[:3, 3], pin.log3(T_target[:3, :3] @ T[:3, :3].T)])
        err = float(np.linalg.norm(e))
        if err < 1e-10:
            break
        J = fr3.tcp_jacobian(q)
        JJt = J @ J.T + 1e-6 * np.eye(6)
        dq = J.T @ np.linalg.solve(JJt, e)
        if it < iters // 2:  # posture preference first, then polish the task alone
            N = np.eye(7) - J.T @ np.linalg.solve(JJt, J)
            dq += N @ (0.2 * (q_pref - q))
        q = np.clip(q + dq, lo, hi)
    if err > 1e-7:
        raise RuntimeError(f"IK: no solution within joint limits for target {T_target[:3, 3]} (residual {err:.2e})")
    return q


def tool_orientation(scene: SceneConfig) -> np.ndarray:
    """TCP orientation (3, 3) with the pad flat on the board, its long axis up the slope."""
    R = scene.base_R_board
    u, v, n = R[:, 0], R[:, 1], R[:, 2]
    R_pad = np.column_stack([-u, v, -n])
    return R_pad @ _rot_z(np.deg2rad(scene.eraser.yaw_deg)).T


def tcp_target(scene: SceneConfig, uvw: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = tool_orientation(scene)
    T[:3, 3] = scene.board_to_base(np.asarray(uvw, dtype=float))
    return T


#: Elbow posture preference for the working postures (q1 = q3 = 0: the arm in its vertical plane).
Q_PREF = np.array([0.0, 0.0, 0.0, -2.2, 0.0, 3.0, -0.7])


@dataclass(frozen=True)
class Postures:
    """Working postures of the rig (rad): the pinned nullspace posture, where demonstrations
    start, and the centre of the free-space sweeps."""

    null: np.ndarray
    start: np.ndarray
    sweep_center: np.ndarray

    @classmethod
    def for_scene(cls, scene: SceneConfig, fr3: Fr3Model) -> Postures:
        null = solve_ik(fr3, tcp_target(scene, np.zeros(3)), Q_PREF, Q_PREF)
        start = solve_ik(fr3, tcp_target(scene, START_UVW), null, null)
        sweep = solve_ik(fr3, tcp_target(scene, SWEEP_CENTER_UVW), null, null)
        return cls(null, start, sweep)


# -- clearance ------------------------------------------------------------------------------------
_CHAIN_FRAMES = ("link3", "link4", "link5", "link6", "link7", "link8", "tcp")


class Clearance:
    """Distance of the follower's body (sampled along its links) from the board and the floor."""

    def __init__(self, scene: SceneConfig, fr3: Fr3Model) -> None:
        self.scene = scene
        self.fr3 = fr3
        self.ids = [fr3.model.getFrameId(n) for n in _CHAIN_FRAMES]

    def points(self, q: np.ndarray) -> np.ndarray:
        pin.framesForwardKinematics(self.fr3.model, self.fr3.data, q)
        P = np.array([self.fr3.data.oMf[i].translation for i in self.ids])
        s = np.linspace(0.0, 1.0, 4)[:-1]
        seg = P[:-1, None, :] + s[None, :, None] * (P[1:] - P[:-1])[:, None, :]
        return np.concatenate([seg.reshape(-1, 3), P[-1:]])

    def board_distance(self, q: np.ndarray) -> float:
        """Smallest height (m) above the board plane of any body point over the board (+margin)."""
        uvw = self.scene.base_to_board(self.points(q))
        hu, hv = self.scene.board_size[0] / 2 + 0.08, self.scene.board_size[1] / 2 + 0.08
        over = (np.abs(uvw[:, 0]) < hu) & (np.abs(uvw[:, 1]) < hv) & (uvw[:, 2] > -0.3)
        return float(uvw[over, 2].min()) if over.any() else np.inf

    def floor_distance(self, q: np.ndarray) -> float:
        return float(self.points(q)[:, 2].min())

    def ok(self, q: np.ndarray, board_margin: float, floor_margin: float = 0.10) -> bool:
        return self.board_distance(q) > board_margin and self.floor_distance(q) > floor_margin


# -- programs -------------------------------------------------------------------------------------
@dataclass
class SessionProgram:
    """Precomputed session: N samples at the control rate.

    ``phase`` (N,) and ``calibration_pose`` (N,) are recorded as channels. The leader is driven by
    exactly one of ``joint_ref``/``joint_vel_ref`` (N, 7) with ``kp``/``kd`` (7,) or ``hand``.
    ``intent_pose`` (N, 7) is the driver's intended TCP pose ``[p, quat xyzw]`` (leader base frame);
    for the hand it is completed per cycle with the operator's depth adjustment. ``watch``
    (demonstrations) sees the ink and may end the wiping early, which shortens every row array.
    """

    kind: SessionKind
    q0: np.ndarray
    phase: np.ndarray
    calibration_pose: np.ndarray
    intent_pose: np.ndarray
    hand_K: np.ndarray
    hand_D: np.ndarray
    intended_force: np.ndarray
    joint_ref: np.ndarray | None = None
    joint_vel_ref: np.ndarray | None = None
    kp: np.ndarray | None = None
    kd: np.ndarray | None = None
    hand: OperatorHand | None = None
    null_posture: np.ndarray | None = None
    info: dict = field(default_factory=dict)
    watch: WipeWatch | None = None
    #: (N, 3) offset (m, base frame) of the follower's goal from the leader's TCP during the
    #: wiping, the follower hold-backs (None: none).
    follower_offset: np.ndarray | None = None
    #: (N,) share of the operator's in-plane force the coupling does not feed forward to the
    #: follower during the hold-backs (with ``follower_offset``).
    follower_share_withheld: np.ndarray | None = None

    @property
    def n_steps(self) -> int:
        return int(self.phase.shape[0])


class WipeWatch:
    """The operator's eye on the instructed mark: ends the wiping once the mark is clean.

    Call with the sample index and the ink left on every mark (``mark_names`` order) whenever the
    ink changes; returns True when the hand re-planned, after which the program's row arrays
    are the new, shorter ones. :meth:`result` is the demonstration's own outcome.
    """

    def __init__(
        self, program: SessionProgram, plan: HandPlan, scene: SceneConfig, intent_quat: np.ndarray, time_limit_s: float, dt: float
    ) -> None:
        self.program = program
        self.intent_quat = np.asarray(intent_quat, dtype=float)  # (4,) xyzw, base frame
        self.plan = plan
        self.mark_names = tuple(m.name for m in scene.marks)
        self.instructed = self.mark_names.index(plan.referent)
        self._to_base = scene.board_to_base
        self._to_board = scene.base_to_board
        self.time_limit_s = float(time_limit_s)
        self.dt = dt
        self.refresh()

    def refresh(self) -> None:
        """Row arrays of the program from the (re-)planned hand."""
        plan, prog = self.plan, self.program
        # Keep the intent inside the working volume (base frame box).
        p = np.clip(self._to_base(plan.intent_uvw), WORKSPACE_BOX[0], WORKSPACE_BOX[1])
        plan.intent_uvw = self._to_board(p)
        n = plan.n_steps
        intent = np.empty((n, 7))
        intent[:, :3] = p
        intent[:, 3:] = self.intent_quat
        prog.intent_pose = intent
        prog.phase = plan.phase
        prog.calibration_pose = np.full(n, -1)
        prog.hand_K, prog.hand_D, prog.intended_force = plan.K, plan.D, plan.force

    def __call__(self, k: int, ink_remaining: np.ndarray) -> bool:
        hand = self.program.hand
        if hand is None or not hand.look(k, float(ink_remaining[self.instructed])):
            return False
        self.refresh()
        return True

    def result(self, ink_remaining: np.ndarray) -> dict:
        """The outcome (JSON-ready): how the wiping ended, its duration (s), and the ink-grid
        removal (1 - remaining fraction) of the instructed and of the other mark."""
        plan = self.plan
        left = {name: float(ink_remaining[i]) for i, name in enumerate(self.mark_names)}
        other = [name for name in self.mark_names if name != plan.referent]
        return {
            "referent": plan.referent,
            "manner": plan.manner,
            "ended_by": plan.ended_by,
            "clean_fraction": CLEAN_FRACTION,
            "seen_clean_s": plan.seen_clean_s,
            "time_limit_s": self.time_limit_s,
            "wiping_start_s": plan.wiping_start_s,
            "wiping_s": plan.wiping_s,
            "passes": plan.n_passes,
            "duration_s": plan.n_steps * self.dt,
            "ink_remaining": left,
            "instructed_removal": 1.0 - left[plan.referent],
            "other_removal": float(np.mean([1.0 - left[name] for name in other])) if other else 0.0,
        }


def _pose_rows(fr3: Fr3Model, Q: np.ndarray, every: int = 1) -> np.ndarray:
    """TCP poses ``[p, quat xyzw]`` (N, 7) of joint rows Q (N, 7), evaluated every ``every``
    samples and held in between (the reference is smooth)."""
    from scipy.spatial.transform import Rotation

    n = Q.shape[0]
    idx = np.arange(0, n, every)
    out = np.empty((len(idx), 7))
    for j, i in enumerate(idx):
        T = fr3.tcp_transform(Q[i])
        out[j, :3] = T[:3, 3]
        out[j, 3:] = Rotation.from_matrix(T[:3, :3]).as_quat()
    return np.repeat(out, every, axis=0)[:n]


def payload_regressor(fr3_flange: Fr3Model, q: np.ndarray) -> np.ndarray:
    """A(q) (7, 4) with tau_payload = A [m, m cx, m cy, m cz] (flange-frame CoM, g = +9.81 z)."""
    g = np.array([0.0, 0.0, 9.81])
    T = fr3_flange.tcp_transform(q)
    J = fr3_flange.tcp_jacobian(q)
    gx = np.array([[0.0, -g[2], g[1]], [g[2], 0.0, -g[0]], [-g[1], g[0], 0.0]])
    return np.column_stack([J[:3].T @ g, -J[3:].T @ gx @ T[:3, :3]])


def calibration_poses(scene: SceneConfig, fr3: Fr3Model, start: np.ndarray, seed: int, n_poses: int = N_CALIBRATION_POSES) -> np.ndarray:
    """``n_poses`` (n, 7) distinct static poses that excite the payload parameters well.

    Candidates are drawn (seeded) over a wide joint box, kept if they and the straight joint path
    from the previous pose clear the board and the floor, and chosen greedily to maximise the
    smallest singular value of the stacked, column-scaled payload regressor.
    """
    rng = np.random.default_rng([int(seed), 0xCA1])
    clear = Clearance(scene, fr3)
    flange = Fr3Model(0.0)
    lo = np.array([-1.0, -0.9, -0.9, -2.7, -2.2, 0.9, -2.5])
    hi = np.array([1.0, 0.4, 0.9, -1.2, 2.2, 3.6, 2.5])
    cands, regs = [], []
    while len(cands) < 160:
        q = lo + rng.random(7) * (hi - lo)
        if clear.ok(q, board_margin=0.12):
            cands.append(q)
            regs.append(payload_regressor(flange, q))
    cands = np.array(cands)
    scale = np.array([1.0, 10.0, 10.0, 10.0])  # m vs m*c (c ~ 0.1 m)
    chosen: list[int] = []
    prev = np.asarray(start, dtype=float)
    path_s = np.linspace(0.0, 1.0, 12)
    for _ in range(n_poses):
        best, best_val = -1, -np.inf
        for i in range(len(cands)):
            if i in chosen:
                continue
            if chosen and min(np.abs(cands[i] - cands[j]).max() for j in chosen) < 0.3:
                continue
            A = np.concatenate([regs[j] for j in chosen + [i]]) * scale
            val = np.linalg.svd(A, compute_uv=False)[-1] if len(chosen) >= 1 else np.linalg.norm(A)
            if val > best_val and all(clear.ok(prev + s * (cands[i] - prev), board_margin=0.08) for s in path_s):
                best, best_val = i, val
        if best < 0:
            raise RuntimeError(f"calibration: only {len(chosen)} poses with a clear path; need {n_poses}")
        chosen.append(best)
        prev = cands[best]
    return cands[chosen]


def static_calibration_program(spec: SessionSpec, scene: SceneConfig, fr3: Fr3Model, postures: Postures, dt: float) -> SessionProgram:
    """Move the leader (joint PD) through 15 poses; each: move, settle, hold still 2 s."""
    poses = calibration_poses(scene, fr3, postures.sweep_center, spec.seed)
    seg_move = int(round((CALIBRATION_MOVE_S + CALIBRATION_SETTLE_S) / dt))
    seg_hold = int(round(CALIBRATION_HOLD_S / dt))
    if spec.duration_s is not None:
        # Stretch or shrink the hold; the moves keep their length (they must stay gentle).
        seg_hold = max(int(round(0.5 / dt)), int(round(spec.duration_s / dt / len(poses))) - seg_move)
    n_move = int(round(CALIBRATION_MOVE_S / dt))
    rows, vel, phase, cal = [], [], [], []
    prev = postures.sweep_center
    s = np.arange(seg_move) * dt / CALIBRATION_MOVE_S
    blend = min_jerk(s)
    dblend = np.gradient(blend, dt)
    for i, q in enumerate(poses):
        rows.append(prev + blend[:, None] * (q - prev))
        vel.append(dblend[:, None] * (q - prev))
        rows.append(np.repeat(q[None], seg_hold, axis=0))
        vel.append(np.zeros((seg_hold, 7)))
        phase += [np.full(seg_move, int(Phase.MOVING)), np.full(seg_hold, int(Phase.STILL))]
        cal += [np.full(seg_move, -1), np.full(seg_hold, i)]
        prev = q
    ref = np.concatenate(rows)
    n = ref.shape[0]
    return SessionProgram(
        kind=SessionKind.STATIC_CALIBRATION,
        q0=postures.sweep_center.copy(),
        phase=np.concatenate(phase),
        calibration_pose=np.concatenate(cal),
        intent_pose=_pose_rows(fr3, ref, every=10),
        hand_K=np.zeros((n, 6)),
        hand_D=np.zeros((n, 6)),
        intended_force=np.zeros(n),
        joint_ref=ref,
        joint_vel_ref=np.concatenate(vel),
        kp=LEADER_KP.copy(),
        kd=LEADER_KD.copy(),
        info={"calibration_poses": poses.tolist(), "move_s": CALIBRATION_MOVE_S, "settle_s": CALIBRATION_SETTLE_S, "hold_s": seg_hold * dt, "n_move_steps": n_move},
    )


SWEEP_SPEEDS = {
    # frequency band (Hz) and per-joint amplitude (rad)
    "slow": ((0.05, 0.25), np.array([0.30, 0.22, 0.30, 0.25, 0.45, 0.35, 0.6])),
    # "fast" stays near wiping speeds: faster sweeps are dominated by the inertial torque the
    # gravity-only estimator leaves in, and would set a noise floor no demonstration sees.
    "fast": ((0.15, 0.45), np.array([0.30, 0.22, 0.30, 0.25, 0.45, 0.35, 0.6])),
}


def free_space_sweep_program(spec: SessionSpec, scene: SceneConfig, fr3: Fr3Model, postures: Postures, dt: float) -> SessionProgram:
    """Sums of sinusoids (3 per joint, seeded) around the sweep centre, never touching the board."""
    speed = spec.speed or "slow"
    if speed not in SWEEP_SPEEDS:
        raise ValueError(f"speed: expected one of {sorted(SWEEP_SPEEDS)}, found {spec.speed!r}")
    (f_lo, f_hi), amp = SWEEP_SPEEDS[speed]
    duration = spec.duration_s if spec.duration_s is not None else SWEEP_DEFAULT_S
    if duration < SWEEP_HOLD_S + 3.0:
        raise ValueError(f"duration_s: a sweep needs >= {SWEEP_HOLD_S + 3.0} s, found {duration}")
    rng = np.random.default_rng([int(spec.seed), 0x5EE9])
    n = int(round(duration / dt))
    t = np.arange(n) * dt
    tm = np.clip(t - SWEEP_HOLD_S, 0.0, None)
    freqs = rng.uniform(f_lo, f_hi, (3, 7))
    phases = rng.uniform(0.0, 2.0 * np.pi, (3, 7))
    weights = rng.dirichlet(np.ones(3), 7).T  # (3, 7)
    ramp = min_jerk(tm / 1.0) * min_jerk((duration - t) / 1.0)
    base = np.zeros((n, 7))
    for i in range(3):
        # sin(w t + p) - sin(p): zero at the start of the motion, so the ramp is smooth.
        base += weights[i] * (np.sin(2 * np.pi * freqs[i] * tm[:, None] + phases[i]) - np.sin(phases[i]))
    base *= ramp[:, None]
    clear = Clearance(scene, fr3)
    qc = postures.sweep_center
    lo, hi = fr3.q_lower + 0.1, fr3.q_upper - 0.1
    scale = 1.0
    for _ in range(30):
        ref = qc + scale * amp * base
        check = ref[:: int(0.05 / dt)]
        if np.all(ref >= lo) and np.all(ref <= hi) and all(clear.ok(q, board_margin=0.05) for q in check):
            break
        scale *= 0.85
    else:
        raise RuntimeError("free-space sweep: no amplitude keeps the arm clear of the board")
    vel = np.gradient(ref, dt, axis=0)
    phase = np.where(t < SWEEP_HOLD_S, int(Phase.HOLD), int(Phase.MOVING))
    return SessionProgram(
        kind=SessionKind.FREE_SPACE_SWEEP,
        q0=qc.copy(),
        phase=phase.astype(np.int64),
        calibration_pose=np.full(n, -1),
        intent_pose=_pose_rows(fr3, ref, every=10),
        hand_K=np.zeros((n, 6)),
        hand_D=np.zeros((n, 6)),
        intended_force=np.zeros(n),
        joint_ref=ref,
        joint_vel_ref=vel,
        kp=LEADER_KP.copy(),
        kd=LEADER_KD.copy(),
        info={"speed": speed, "amplitude_scale": scale, "frequencies_hz": freqs.tolist(), "max_joint_speed": float(np.abs(vel).max())},
    )


def demonstration_program(spec: SessionSpec, scene: SceneConfig, fr3: Fr3Model, postures: Postures, dt: float) -> SessionProgram:
    """The operator wipes ``spec.referent`` ``spec.manner`` until the mark is clean, within the time
    limit ``spec.duration_s``; begins with a 1 s still hold."""
    from scipy.spatial.transform import Rotation

    style = OperatorStyle.from_name(spec.operator or "")
    rng = np.random.default_rng([int(spec.seed), 0xDE70])
    mark = scene.mark(spec.referent or "")
    R_tool = tool_orientation(scene)
    duration = spec.duration_s if spec.duration_s is not None else DEFAULT_DEMO_S
    start_uvw = scene.base_to_board(fr3.tcp_transform(postures.start)[:3, 3])
    plan: HandPlan = plan_demonstration(
        style, spec.referent, spec.manner, mark.center_uv, mark.size_uv, start_uvw, R_tool, duration, dt, rng
    )
    program = SessionProgram(
        kind=SessionKind.DEMONSTRATION,
        q0=postures.start.copy(),
        phase=plan.phase,
        calibration_pose=np.full(plan.n_steps, -1),
        intent_pose=np.empty((0, 7)),  # filled by the watch
        hand_K=plan.K,
        hand_D=plan.D,
        intended_force=plan.force,
        null_posture=postures.null.copy(),
        info={"operator_style": style.to_settings(), "referent": spec.referent, "manner": spec.manner,
              "time_limit_s": duration, "clean_fraction": CLEAN_FRACTION, "pass_s": plan.pass_s,
              "max_passes": plan.n_passes},
    )
    program.watch = WipeWatch(program, plan, scene, Rotation.from_matrix(R_tool).as_quat(), duration, dt)
    program.hand = OperatorHand(plan, style, scene.base_R_board, dt)
    if spec.holdbacks_per_s > 0.0:
        events = holdback_events(spec.seed, spec.holdbacks_per_s, plan.wiping_start_s, plan.wiping_s)
        offset_uv, share = holdback_offsets(events, plan.intent_vel[:, :2], dt)
        program.follower_offset = offset_uv @ scene.base_R_board[:, :2].T
        program.follower_share_withheld = share
        program.info["holdbacks"] = [[round(a, 4), round(b, 4), round(f, 4)] for a, b, f in events]
    return program


def holdback_events(seed: int, rate_per_s: float, start_s: float, wiping_s: float) -> list[tuple[float, float, float]]:
    """Follower hold-backs ``(t0, t1, fraction)`` (s, s, -) in a demonstration's wiping ``[start_s,
    start_s + wiping_s)``: a Poisson process of ``rate_per_s``, apart from each other by at least
    the catch-up time, lengths in :data:`HOLDBACK_S`, fractions in :data:`HOLDBACK_FRACTION` (seeded;
    a stream of its own, so the operator's plan is the same with or without them)."""
    rng = np.random.default_rng([int(seed), 0x401D])
    out: list[tuple[float, float, float]] = []
    t = start_s + float(rng.exponential(1.0 / rate_per_s))
    while t < start_s + wiping_s:
        length = float(rng.uniform(*HOLDBACK_S))
        fraction = float(rng.uniform(*HOLDBACK_FRACTION))
        out.append((t, min(t + length, start_s + wiping_s), fraction))
        t += length + HOLDBACK_RELEASE_S + float(rng.exponential(1.0 / rate_per_s))
    return out


def holdback_offsets(events: list[tuple[float, float, float]], intent_vel_uv: np.ndarray,
                     dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The follower goal's in-plane offset (N, 2) m, board axes, and the share (N,) of the
    operator's in-plane force withheld from the follower, from hold-back events and the operator's
    intended in-plane velocity ``intent_vel_uv`` (N, 2) m/s: during ``[t0, t1)`` the offset
    accumulates ``-fraction`` of the intended motion (at most :data:`HOLDBACK_MAX_M` long) and the
    share is ``fraction``; then both return to 0 (min-jerk) within :data:`HOLDBACK_RELEASE_S`."""
    n = intent_vel_uv.shape[0]
    off = np.zeros((n, 2))
    share = np.zeros(n)
    release = int(round(HOLDBACK_RELEASE_S / dt))
    for t0, t1, fraction in events:
        i0, i1 = int(round(t0 / dt)), min(int(round(t1 / dt)), n)
        if i1 <= i0:
            continue
        acc = -fraction * np.cumsum(intent_vel_uv[i0:i1], axis=0) * dt
        norm = np.linalg.norm(acc, axis=1, keepdims=True)
        off[i0:i1] = acc * np.minimum(1.0, HOLDBACK_MAX_M / np.maximum(norm, 1e-12))
        i2 = min(i1 + release, n)
        s = min_jerk((np.arange(i1, i2) - i1 + 1) / release)
        off[i1:i2] = off[i1 - 1] * (1.0 - s)[:, None]
        share[i0:i1] = fraction
        share[i1:i2] = fraction * (1.0 - s)
    return off, share


PROGRAMS = {
    SessionKind.STATIC_CALIBRATION: static_calibration_program,
    SessionKind.FREE_SPACE_SWEEP: free_space_sweep_program,
    SessionKind.DEMONSTRATION: demonstration_program,
}


def build_program(spec: SessionSpec, scene: SceneConfig, fr3: Fr3Model, postures: Postures, dt: float) -> SessionProgram:
    return PROGRAMS[spec.kind](spec, scene, fr3, postures, dt)
