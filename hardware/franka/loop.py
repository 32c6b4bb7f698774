"""The 1 kHz dual-arm control loop of the real rig.

Design: libfranka runs one control loop per robot (``readOnce`` blocks until that robot's next
1 ms state packet, ``writeOnce`` must answer it within the same cycle), and the two controllers'
clocks are not synchronised. So each arm gets its own thread running ``readOnce -> law ->
limits -> writeOnce``; after every write the thread *publishes* an immutable
:class:`ArmSnapshot` of its state by a single reference assignment (atomic in CPython, no lock on
the 1 kHz path). Each arm's law reads the other arm's freshest snapshot: the follower's coupling
uses the leader state at most one cycle old (plus the leader's compute time), and vice versa.
The measured age of that leader state is reported as ``leader_age_ms``. pylibfranka releases the
GIL while it waits in ``readOnce``; the loop lowers the interpreter's thread switch interval to
0.2 ms while it runs so that neither thread waits for the GIL for long.

The *higher level* (the rig's main thread: session programs, a policy's ``step_fn``,
``send_torques``) never runs inside the 1 kHz threads. It installs a :class:`Mode` (the control
law) or posts torque commands, and drains the per-cycle samples the follower thread queues for
recording. Commands older than the watchdog timeout, or a peer arm state older than that, make
the affected arm fall back to holding.
"""

from __future__ import annotations

import collections
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np
import pinocchio as pin

from compliance.control.rotations import quat_xyzw_from_matrix
from compliance.robot_model import Fr3Model
from compliance.session import Phase
from hardware.franka.config import FrankaRigConfig
from hardware.franka.safety import ContactMonitor, TorqueLimiter, Watchdog, hold_torque

ARMS = ("leader", "follower")
_G = 9.81
_SWITCH_INTERVAL_S = 0.0002


# -- poses ------------------------------------------------------------------------------------
def column_major(values: Any) -> np.ndarray:
    """A libfranka column-major 16-vector as a (4, 4) matrix."""
    return np.asarray(values, dtype=float).reshape(4, 4, order="F")


def flange_transform(O_T_EE: np.ndarray, F_T_EE: np.ndarray) -> np.ndarray:
    """``O_T_F`` (4, 4) from the robot's end-effector pose and its flange-to-EE transform."""
    return O_T_EE @ np.linalg.inv(F_T_EE)


# -- per-arm state --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ArmSnapshot:
    """One arm at one control cycle, published by its thread. Vectors are new arrays, never mutated.

    ``t`` is the robot's clock (s, 1 ms steps, gaps where packets were lost); ``wall`` the
    ``time.monotonic()`` at which the state arrived. ``tau_ext`` (7,) N m is the external joint
    torque estimate, ``wrench`` (6,) the estimated external wrench on the robot in its base frame
    (``O_F_ext_hat_K`` or the residual's least-squares wrench at the TCP).
    """

    seq: int
    t: float
    wall: float
    q: np.ndarray
    dq: np.ndarray
    tau_J: np.ndarray
    tau_J_d: np.ndarray
    tau_ext: np.ndarray
    wrench: np.ndarray
    pose: np.ndarray  # TCP [p, quat xyzw] (7,)
    tau_cmd: np.ndarray  # command written this cycle (7,)
    robot_mode: str


class StateReader:
    """Turns a ``pylibfranka.RobotState`` into the fields of an :class:`ArmSnapshot`.

    ``tau_ext_source="state"`` takes ``tau_ext_hat_filtered`` and ``O_F_ext_hat_K`` from the
    robot. ``"residual"`` computes ``tau_ext = tau_J - tau_J_d - g(q)`` (libfranka's definition)
    with ``g`` the nominal FR3 gravity plus the end-effector and load the robot reports
    (``m_total`` at ``F_x_Ctotal``), and the wrench as the least-squares solution of
    ``J_tcp^T w = tau_ext``. Owns its pinocchio data: one reader per thread.
    """

    def __init__(self, tcp_offset: float, tau_ext_source: str, wrench: bool) -> None:
        self.model = Fr3Model(tcp_offset)
        self.tcp_offset = float(tcp_offset)
        self.source = tau_ext_source
        self.want_wrench = wrench
        self._ft_key: tuple | None = None
        self._EE_T_F = np.eye(4)
        self._F_T_TCP = np.eye(4)
        self._F_T_TCP[2, 3] = self.tcp_offset

    def pose(self, state: Any) -> np.ndarray:
        key = tuple(state.F_T_EE)
        if key != self._ft_key:
            self._EE_T_F = np.linalg.inv(column_major(key))
            self._ft_key = key
        T = column_major(state.O_T_EE) @ self._EE_T_F @ self._F_T_TCP
        return np.concatenate([T[:3, 3], quat_xyzw_from_matrix(T[:3, :3])])

    def gravity(self, q: np.ndarray, m_total: float, com_flange: np.ndarray) -> np.ndarray:
        """Gravity torque (7,) N m of the arm plus a point mass ``m_total`` at ``com_flange`` (m)."""
        g = self.model.gravity(q).copy()
        if m_total > 0:
            m, d = self.model.model, self.model.data
            J = pin.computeFrameJacobian(m, d, q, self.model.flange_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            r = d.oMf[self.model.flange_frame_id].rotation @ com_flange
            # z row of the point-mass Jacobian J_v - [r]x J_w
            jz = J[2] + r[1] * J[3] - r[0] * J[4]
            g += m_total * _G * jz
        return g

    def external(self, state: Any, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(tau_ext (7,), wrench (6,))`` per the configured source."""
        if self.source == "state":
            return np.asarray(state.tau_ext_hat_filtered, dtype=float), np.asarray(state.O_F_ext_hat_K, dtype=float)
        tau_ext = (np.asarray(state.tau_J, dtype=float) - np.asarray(state.tau_J_d, dtype=float)
                   - self.gravity(q, float(state.m_total), np.asarray(state.F_x_Ctotal, dtype=float)[:3]))
        if not self.want_wrench:
            return tau_ext, np.zeros(6)
        # least squares J^T w = tau_ext via the normal equations (J J^T is 6x6, regular off singularities)
        J = self.model.tcp_jacobian(q)
        w = np.linalg.solve(J @ J.T + 1e-9 * np.eye(6), J @ tau_ext)
        return tau_ext, w


# -- the arm I/O --------------------------------------------------------------------------------
class ArmLink(Protocol):
    """One robot's torque-control channel (pylibfranka in production, a scripted double in tests)."""

    address: str

    def start(self) -> None:
        """Enter torque control."""

    def read(self) -> Any:
        """Block until the next state; returns a RobotState-like object."""

    def write(self, tau: np.ndarray) -> None:
        """Answer the last state with a gravity-free torque command (7,) N m."""

    def finish(self) -> None:
        """Answer the last state with zero torque and ``motion_finished`` (ends control cleanly)."""


class PylibfrankaLink:
    """:class:`ArmLink` over a connected ``pylibfranka.Robot``."""

    def __init__(self, robot: Any, address: str) -> None:
        import pylibfranka

        self._pf = pylibfranka
        self.robot = robot
        self.address = address
        self._ctrl = None

    def start(self) -> None:
        self._ctrl = self.robot.start_torque_control()

    def read(self) -> Any:
        state, _ = self._ctrl.readOnce()
        return state

    def write(self, tau: np.ndarray) -> None:
        self._ctrl.writeOnce(self._pf.Torques(tau.tolist()))

    def finish(self) -> None:
        cmd = self._pf.Torques([0.0] * 7)
        cmd.motion_finished = True
        self._ctrl.writeOnce(cmd)
        self._ctrl = None


# -- timing -------------------------------------------------------------------------------------
class TimingStats:
    """Per-cycle timing of one arm's loop: wall period, robot-clock steps, compute time, peer age."""

    def __init__(self, capacity: int = 3_600_000) -> None:
        self.capacity = capacity
        self.period: list[float] = []  # s, wall time between consecutive state arrivals
        self.robot_step: list[float] = []  # s, robot clock step (1 ms nominal)
        self.compute: list[float] = []  # s, from state arrival to command written
        self.peer_age: list[float] = []  # s, age of the other arm's state used this cycle
        self.n_cycles = 0
        self._last_wall: float | None = None
        self._last_t: float | None = None

    def add(self, wall: float, t: float, compute: float, peer_age: float | None) -> None:
        self.n_cycles += 1
        if len(self.period) >= self.capacity:
            return
        if self._last_wall is not None:
            self.period.append(wall - self._last_wall)
            self.robot_step.append(t - self._last_t)
        self.compute.append(compute)
        if peer_age is not None:
            self.peer_age.append(peer_age)
        self._last_wall, self._last_t = wall, t

    def summary(self) -> dict[str, Any]:
        """Rate (Hz), period / compute / peer-age percentiles (ms), missed cycles (lost packets)."""
        per = np.asarray(self.period)
        steps = np.rint(np.asarray(self.robot_step) * 1000.0)
        out: dict[str, Any] = {"cycles": self.n_cycles}
        if per.size:
            out["rate_hz"] = float(per.size / per.sum()) if per.sum() > 0 else float("nan")
            out["period_ms"] = _pct(per)
            out["jitter_ms"] = float(np.std(per) * 1e3)
            out["missed_cycles"] = int(np.sum(np.maximum(steps - 1, 0)))
            out["overrun_cycles"] = int(np.sum(per > 1.5e-3))
        if self.compute:
            out["compute_ms"] = _pct(np.asarray(self.compute))
        if self.peer_age:
            out["peer_age_ms"] = _pct(np.asarray(self.peer_age))
        return out


def _pct(x: np.ndarray) -> dict[str, float]:
    return {"p50": float(np.percentile(x, 50) * 1e3), "p99": float(np.percentile(x, 99) * 1e3),
            "max": float(x.max() * 1e3)}


# -- control laws ---------------------------------------------------------------------------------
class Mode:
    """A control law for both arms. ``leader``/``follower`` run in the arm threads (1 kHz).

    ``s`` is the mode's own time (s since its first follower cycle), advanced by the follower
    thread (:meth:`clock`) before the laws run; recorded rows are stamped with it. ``labels`` gives the recorded
    ``(phase, calibration_pose)`` at the current follower cycle; ``done`` is set by the follower
    thread when the program has run its course.
    """

    name = "mode"
    duration: float | None = None

    def __init__(self) -> None:
        self.t0: float | None = None
        self.s = 0.0
        self.done = threading.Event()
        self.q_hold: dict[str, np.ndarray] = {}

    def clock(self, f: ArmSnapshot) -> float:
        if self.t0 is None:
            self.t0 = f.t
        self.s = f.t - self.t0
        if self.duration is not None and self.s >= self.duration:
            self.done.set()
        return self.s

    def hold_posture(self, arm: str, x: ArmSnapshot, loop: DualArmLoop) -> np.ndarray:
        """PD hold of the posture ``arm`` had when this mode first ran."""
        q0 = self.q_hold.get(arm)
        if q0 is None:
            q0 = self.q_hold[arm] = x.q.copy()
        return loop.k_q * (q0 - x.q) - loop.d_q * x.dq

    def labels(self) -> tuple[float, float]:
        return float(Phase.MOVING), -1.0

    def leader(self, loop: DualArmLoop, l: ArmSnapshot, f: ArmSnapshot | None) -> np.ndarray:
        return loop.hold(l)

    def follower(self, loop: DualArmLoop, f: ArmSnapshot, l: ArmSnapshot | None) -> np.ndarray:
        return loop.hold(f)


class HoldMode(Mode):
    """Both arms: zero torque on top of gravity compensation, with damping."""

    name = "hold"


class CommandMode(Mode):
    """Torques posted by the higher level (``send_torques`` / a policy), guarded by the watchdog.

    ``leader_source``: ``"command"`` (posted) or ``"posture"`` (PD hold of the start posture, used
    while a policy drives the follower).
    """

    name = "command"

    def __init__(self, leader_source: str = "command", duration: float | None = None) -> None:
        super().__init__()
        if leader_source not in ("command", "posture"):
            raise ValueError(f"leader_source: expected 'command' or 'posture', found {leader_source!r}")
        self.leader_source = leader_source
        self.duration = duration

    def leader(self, loop, l, f):
        if self.leader_source == "posture":
            return self.hold_posture("leader", l, loop)
        return loop.commanded("leader", l)

    def follower(self, loop, f, l):
        return loop.commanded("follower", f)


class TeleopMode(Mode):
    """Demonstration: a still hold (both arms PD-held, phase HOLD), then the four-channel coupling.

    Follower: ``K_q (q_goal - q_f) - D_q dq_f + G_ff tau_ext,l`` with ``q_goal`` slewing towards
    ``q_l`` at most ``leader_slew_rad_s``; leader: ``-G_fr tau_ext,f``. A peer state older than
    the watchdog timeout makes the arm hold instead.
    """

    name = "teleoperation"

    def __init__(self, hold_s: float, duration_s: float) -> None:
        super().__init__()
        self.hold_s = float(hold_s)
        self.duration = float(hold_s + duration_s)
        self.q_goal: np.ndarray | None = None
        self._last_t: float | None = None

    def labels(self):
        return (float(Phase.HOLD) if self.s < self.hold_s else float(Phase.MOVING)), -1.0

    def leader(self, loop, l, f):
        if self.t0 is None or self.s < self.hold_s:
            return self.hold_posture("leader", l, loop)
        if f is None or loop.peer_stale(f):
            return loop.hold(l)
        return -loop.cfg.g_fr * f.tau_ext

    def follower(self, loop, f, l):
        s = self.s
        if s < self.hold_s or l is None:
            return self.hold_posture("follower", f, loop)
        if loop.peer_stale(l):
            self.q_goal = None  # re-slew from the follower's posture once the leader is back
            return loop.hold(f)
        if self.q_goal is None:
            self.q_goal, self._last_t = f.q.copy(), f.t
        dt = max(f.t - self._last_t, 0.0)
        self._last_t = f.t
        step = loop.cfg.leader_slew_rad_s * dt
        self.q_goal = self.q_goal + np.clip(l.q - self.q_goal, -step, step)
        return loop.k_q * (self.q_goal - f.q) - loop.d_q * f.dq + loop.cfg.g_ff * l.tau_ext


class TrajectoryMode(Mode):
    """Follower tracks a joint-space plan ``plan(s) -> (q_ref, dq_ref, phase, cal)``; leader PD-held."""

    name = "trajectory"

    def __init__(self, plan: Callable[[float], tuple], duration: float) -> None:
        super().__init__()
        self.plan = plan
        self.duration = float(duration)
        self._labels = (float(Phase.MOVING), -1.0)

    def labels(self):
        return self._labels

    def leader(self, loop, l, f):
        return self.hold_posture("leader", l, loop)

    def follower(self, loop, f, l):
        s = self.s
        q_ref, dq_ref, phase, cal = self.plan(min(s, self.duration))
        self._labels = (phase, cal)
        return loop.k_q * (q_ref - f.q) + loop.d_q * (dq_ref - f.dq)


# -- the loop ---------------------------------------------------------------------------------------
class DualArmLoop:
    """Runs both arms' 1 kHz threads. See the module docstring for the design.

    ``sample_fn(f, l, mode) -> (t, sample)`` builds a recording row in the follower thread while
    :meth:`start_recording` is active; rows are queued for the main thread (:meth:`drain`).
    """

    def __init__(self, cfg: FrankaRigConfig, links: dict[str, ArmLink], readers: dict[str, StateReader],
                 sample_fn: Callable[[ArmSnapshot, ArmSnapshot, Mode], np.ndarray] | None = None) -> None:
        self.cfg = cfg
        self.links = links
        self.readers = readers
        self.k_q = np.asarray(cfg.k_q)
        self.d_q = np.asarray(cfg.d_q)
        self.damping = np.asarray(cfg.hold_damping)
        self.timeout_s = cfg.watchdog_timeout_ms / 1000.0
        self.sample_fn = sample_fn
        self.mode: Mode = CommandMode()
        self.latest: dict[str, ArmSnapshot | None] = {a: None for a in ARMS}
        self.limiters = {a: TorqueLimiter(np.asarray(cfg.torque_limits), cfg.max_torque_step) for a in ARMS}
        self.watchdogs = {a: Watchdog(self.timeout_s) for a in ARMS}
        self.commands: dict[str, tuple[float, np.ndarray] | None] = {a: None for a in ARMS}
        self.contact = ContactMonitor(cfg.protective_stop_force_n)
        self.timing = {a: TimingStats() for a in ARMS}
        self.peer_stale_cycles = {a: 0 for a in ARMS}
        self.stop_event = threading.Event()
        self.error: tuple[str, BaseException] | None = None
        self.protective_stop: tuple[float, float] | None = None  # (robot t, force N)
        self._queue: collections.deque = collections.deque()
        self._recording = False
        self._rec_mode: Mode | None = None
        self._cond = threading.Condition()
        self._threads: dict[str, threading.Thread] = {}
        self._started = {a: threading.Event() for a in ARMS}
        self._switch_interval: float | None = None

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self, timeout_s: float = 3.0) -> None:
        """Start both threads and wait until each arm has published a state."""
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(_SWITCH_INTERVAL_S)
        for arm in ARMS:
            th = threading.Thread(target=self._run, args=(arm,), name=f"fr3-{arm}", daemon=True)
            self._threads[arm] = th
            th.start()
        deadline = time.monotonic() + timeout_s
        for arm in ARMS:
            while not self._started[arm].wait(0.01):
                if self.error is not None or time.monotonic() > deadline:
                    self.stop()
                    if self.error is not None:
                        raise self.error[1]
                    raise TimeoutError(f"{arm} at {self.links[arm].address}: no robot state within {timeout_s} s "
                                       "of starting torque control")

    def stop(self, timeout_s: float = 3.0) -> None:
        """Finish control on both arms and join the threads (bounded wait)."""
        self.stop_event.set()
        for th in self._threads.values():
            if th is not threading.current_thread():
                th.join(timeout_s)
        if self._switch_interval is not None:
            sys.setswitchinterval(self._switch_interval)
            self._switch_interval = None

    @property
    def running(self) -> bool:
        return any(th.is_alive() for th in self._threads.values()) and not self.stop_event.is_set()

    # -- higher-level interface ------------------------------------------------------------------
    def set_mode(self, mode: Mode) -> None:
        self.mode = mode

    def post(self, arm: str, tau: np.ndarray) -> None:
        """A fresh command for ``arm`` (feeds its watchdog)."""
        self.commands[arm] = (time.monotonic(), np.asarray(tau, dtype=float).copy())

    def clear_commands(self) -> None:
        self.commands = {a: None for a in ARMS}

    def start_recording(self, mode: Mode) -> None:
        """Install ``mode`` and record every follower cycle it runs, stamped with the mode's time."""
        self._queue.clear()
        self._rec_mode = mode
        self._recording = True
        self.mode = mode

    def stop_recording(self) -> None:
        self._recording = False

    def drain(self) -> list[tuple[float, np.ndarray]]:
        out = []
        q = self._queue
        while q:
            out.append(q.popleft())
        return out

    def wait_follower(self, after_seq: int, timeout_s: float) -> int:
        """Block until the follower publishes a cycle after ``after_seq``; returns its seq (or the old one)."""
        with self._cond:
            self._cond.wait_for(lambda: (self.latest["follower"] is not None and self.latest["follower"].seq > after_seq)
                                or self.stop_event.is_set(), timeout_s)
        f = self.latest["follower"]
        return after_seq if f is None else f.seq

    def reset_safety(self) -> None:
        self.contact = ContactMonitor(self.cfg.protective_stop_force_n)
        self.protective_stop = None

    def reset_timing(self) -> None:
        self.timing = {a: TimingStats() for a in ARMS}
        for a in ARMS:
            self.peer_stale_cycles[a] = 0

    # -- helpers used by the laws (arm threads) ---------------------------------------------------
    def hold(self, x: ArmSnapshot) -> np.ndarray:
        return hold_torque(x.dq, self.damping)

    def peer_stale(self, peer: ArmSnapshot) -> bool:
        return time.monotonic() - peer.wall > self.timeout_s

    def commanded(self, arm: str, x: ArmSnapshot) -> np.ndarray:
        cmd = self.commands[arm]
        wd = self.watchdogs[arm]
        if cmd is not None and (wd.last_feed is None or cmd[0] != wd.last_feed):
            wd.feed(cmd[0])
        if cmd is None or wd.stale(time.monotonic()):
            return self.hold(x)
        return cmd[1]

    # -- the arm thread -------------------------------------------------------------------------
    def _run(self, arm: str) -> None:
        link, reader = self.links[arm], self.readers[arm]
        other = "follower" if arm == "leader" else "leader"
        limiter = self.limiters[arm]
        try:
            link.start()
            limiter.reset()
            seq = 0
            while True:
                state = link.read()
                wall = time.monotonic()
                if self.stop_event.is_set():
                    link.finish()
                    return
                q = np.asarray(state.q, dtype=float)
                dq = np.asarray(state.dq, dtype=float)
                tau_ext, wrench = reader.external(state, q)
                snap = ArmSnapshot(
                    seq=seq, t=float(state.time.to_sec()), wall=wall, q=q, dq=dq,
                    tau_J=np.asarray(state.tau_J, dtype=float), tau_J_d=np.asarray(state.tau_J_d, dtype=float),
                    tau_ext=tau_ext, wrench=wrench, pose=reader.pose(state), tau_cmd=limiter.prev,
                    robot_mode=str(state.robot_mode),
                )
                peer = self.latest[other]
                mode = self.mode
                if arm == "follower":
                    mode.clock(snap)
                    if self.contact.check(wrench) and self.protective_stop is None:
                        self.protective_stop = (snap.t, self.contact.trip_force_n)
                    tau = self.hold(snap) if self.protective_stop else mode.follower(self, snap, peer)
                else:
                    stopped = self.protective_stop is not None
                    tau = self.hold(snap) if stopped else mode.leader(self, snap, peer)
                if peer is not None and self.peer_stale(peer):
                    self.peer_stale_cycles[arm] += 1
                cmd = limiter(tau)
                link.write(cmd)
                done = time.monotonic()
                snap = _with_cmd(snap, cmd)
                self.latest[arm] = snap
                self.timing[arm].add(wall, snap.t, done - wall, None if peer is None else wall - peer.wall)
                if arm == "follower":
                    if (self._recording and mode is self._rec_mode and peer is not None and self.sample_fn is not None
                            and not mode.done.is_set()):
                        self._queue.append((mode.s, self.sample_fn(snap, peer, mode)))
                    with self._cond:
                        self._cond.notify_all()
                if seq == 0:
                    self._started[arm].set()
                seq += 1
        except BaseException as exc:  # surfaced by the main thread
            if self.error is None:
                self.error = (arm, exc)
            self.stop_event.set()
            with self._cond:
                self._cond.notify_all()


def _with_cmd(s: ArmSnapshot, cmd: np.ndarray) -> ArmSnapshot:
    return ArmSnapshot(s.seq, s.t, s.wall, s.q, s.dq, s.tau_J, s.tau_J_d, s.tau_ext, s.wrench, s.pose, cmd,
                       s.robot_mode)
