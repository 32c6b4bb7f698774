"""The real FR3 bilateral rig: two Franka Research 3 arms under pylibfranka torque control.

:class:`FrankaRig` implements :class:`hardware.rig.BilateralRig` on a leader and a follower arm
(addresses in :class:`hardware.franka.config.FrankaRigConfig`). While connected, both arms run in
torque control at 1 kHz (:mod:`hardware.franka.loop`); when nothing else drives them they hold
(zero gravity-free torque, with damping). Sessions record exactly :data:`compliance.session.STATE_CHANNELS`.

pylibfranka is imported only inside this package, and only when connecting.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import signal
import socket
import threading
import time
from importlib.metadata import PackageNotFoundError, version
from typing import Any, Callable

import numpy as np

from compliance.robot_model import Fr3Model
from compliance.session import (
    ChannelLayout, CouplingGains, Phase, RigSettings, SessionKind, SessionMetadata, SessionSpec,
)
from hardware.franka.config import FrankaRigConfig
from hardware.franka.errors import (
    ConnectionLostError,
    FciNotEnabledError,
    FrankaRigError,
    ProtectiveStopError,
    RealtimeUnavailableError,
    RobotControlError,
    RobotUnreachableError,
    SessionInterrupted,
    WrongRobotModelError,
)
from hardware.franka.loop import (
    ARMS,
    ArmSnapshot,
    CommandMode,
    DualArmLoop,
    HoldMode,
    Mode,
    PylibfrankaLink,
    StateReader,
    TeleopMode,
    TrajectoryMode,
    column_major,
    flange_transform,
)
from hardware.franka.programs import plan_calibration, plan_sweep
from hardware.franka.safety import error_names, realtime_report, warn_if_not_realtime
from hardware.rig import ArmState, BilateralRig, BilateralState, SessionSink, SinkFactory, software_versions

FCI_PORT = 1337
DESK_PORT = 443
#: How the two arms share the 1 kHz loop (stored in every session's rig settings).
LOOP_DESIGN = ("one thread per arm (readOnce/writeOnce); each arm's law uses the other arm's latest "
               "published state (at most one cycle plus compute old, measured as peer_age_ms)")


def _software_version() -> str:
    try:
        return version("free-compliance")
    except PackageNotFoundError:
        return "0+unknown"


def probe_fci(address: str, role: str, timeout_s: float) -> None:
    """Fail fast, with the reason, when ``address`` offers no FCI: unreachable or FCI not enabled."""
    try:
        with socket.create_connection((address, FCI_PORT), timeout=timeout_s):
            return
    except ConnectionRefusedError:
        if _port_open(address, DESK_PORT, timeout_s):
            raise FciNotEnabledError(
                f"{role} robot at {address}: Desk answers but the FCI port {FCI_PORT} is closed; "
                "activate FCI in Desk (and release the brakes) before connecting", address) from None
        raise RobotUnreachableError(
            f"{role} robot at {address}: connection refused on the FCI port {FCI_PORT} and no Desk on port "
            f"{DESK_PORT}; no Franka controller runs at this address", address) from None
    except (socket.timeout, TimeoutError):
        raise RobotUnreachableError(
            f"{role} robot at {address}: no answer on the FCI port {FCI_PORT} within {timeout_s:.1f} s; "
            "check the address, the Ethernet link to the controller and that it is switched on", address) from None
    except OSError as exc:
        raise RobotUnreachableError(f"{role} robot at {address}: unreachable ({exc.strerror or exc})", address) from None


def _port_open(address: str, port: int, timeout_s: float) -> bool:
    try:
        with socket.create_connection((address, port), timeout=timeout_s):
            return True
    except OSError:
        return False


class _SignalStop:
    """While active in the main thread, SIGINT/SIGTERM request a clean stop instead of raising."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._prev: dict[int, Any] = {}

    def __enter__(self) -> _SignalStop:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._prev[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        self.signum = signum

    def __exit__(self, *exc) -> None:
        for sig, prev in self._prev.items():
            signal.signal(sig, prev)


class FrankaRig(BilateralRig):
    """Leader and follower FR3 over pylibfranka. See the module docstring.

    ``frame_source`` (optional) returns camera name -> RGB uint8 (H, W, 3) for the configured
    cameras; it is called from the main thread at ``spec.camera_hz`` during sessions.
    """

    name = "franka_fr3"

    def __init__(self, config: FrankaRigConfig, frame_source: Callable[[], dict[str, np.ndarray]] | None = None) -> None:
        if not isinstance(config, FrankaRigConfig):
            raise TypeError(f"config: expected FrankaRigConfig, found {type(config).__name__}")
        super().__init__(config)
        self.config: FrankaRigConfig = config
        self.frame_source = frame_source
        self._robots: dict[str, Any] = {}
        self._loop: DualArmLoop | None = None
        self._model = Fr3Model(config.tcp_offset)
        self._t0 = 0.0
        self._busy = False
        self._realtime = None
        self._slices = ChannelLayout.of(self.state_features).slices()
        self._width = ChannelLayout.of(self.state_features).width
        self.last_connect_info: dict[str, Any] = {}

    # -- descriptions ------------------------------------------------------------------------------
    @property
    def settings(self) -> RigSettings:
        c = self.config
        return RigSettings(
            kind="franka_fr3",
            control_hz=c.control_hz,
            tcp_offset_m=c.tcp_offset,
            coupling=CouplingGains(c.k_q, c.d_q, G_ff=c.g_ff, G_fr=c.g_fr, leader_slew_rad_s=c.leader_slew_rad_s),
            cameras=self.camera_settings(),
            software=software_versions("pylibfranka", "pinocchio"),
            description={"config": c.to_dict(), "loop": LOOP_DESIGN, "robots": self.last_connect_info},
        )

    # -- lifecycle ---------------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._loop is not None and self._loop.running

    def connect(self) -> None:
        """Connect both arms, check them, set collision behaviour and start the 1 kHz hold loop."""
        if self.is_connected:
            return
        self._teardown()
        import pylibfranka as pf

        c = self.config
        self._realtime = realtime_report()
        warn_if_not_realtime(self._realtime, c.realtime)
        rt = pf.RealtimeConfig.kEnforce if c.realtime == "enforce" else pf.RealtimeConfig.kIgnore
        addresses = {"leader": c.leader_address, "follower": c.follower_address}
        info: dict[str, Any] = {}
        try:
            for arm in ARMS:
                probe_fci(addresses[arm], arm, c.connect_timeout_s)
            for arm in ARMS:
                self._robots[arm] = self._open_robot(pf, arm, addresses[arm], rt)
                info[arm] = self._check_robot(arm, addresses[arm], self._robots[arm])
            links = {a: PylibfrankaLink(self._robots[a], addresses[a]) for a in ARMS}
            readers = {a: StateReader(c.tcp_offset, c.tau_ext_source, wrench=(a == "follower")) for a in ARMS}
            self._loop = DualArmLoop(c, links, readers, sample_fn=self._sample)
            try:
                self._loop.start()
            except BaseException as exc:
                raise self._map_error(exc, "follower") from exc
        except BaseException:
            self._teardown()
            raise
        self.last_connect_info = info
        self._t0 = self._loop.latest["follower"].t

    def _open_robot(self, pf: Any, arm: str, address: str, rt: Any) -> Any:
        try:
            return pf.Robot(address, rt)
        except pf.RealtimeException as exc:
            raise RealtimeUnavailableError(
                f"{arm} robot at {address}: libfranka cannot get real-time scheduling ({exc}); run on a "
                f"PREEMPT_RT kernel with an rtprio limit, or set realtime='ignore' for simulators", address) from exc
        except Exception as exc:
            text = str(exc)
            if "ncompatible" in text or "version" in text.lower():
                raise WrongRobotModelError(
                    f"{arm} robot at {address}: the controller speaks another protocol version than "
                    f"libfranka {pf.__version__} ({text}); is it an FR3 with a matching system image?", address) from exc
            if "refused" in text.lower() or "FCI" in text:
                raise FciNotEnabledError(f"{arm} robot at {address}: {text}", address) from exc
            raise RobotUnreachableError(f"{arm} robot at {address}: {type(exc).__name__}: {text}", address) from exc

    def _check_robot(self, arm: str, address: str, robot: Any) -> dict[str, Any]:
        """Model and mode checks on the first state; set the collision behaviour."""
        c = self.config
        state = robot.read_once()
        q = np.asarray(state.q, dtype=float)
        mode = str(state.robot_mode)
        if "UserStopped" in mode:
            raise RobotControlError(f"{arm} robot at {address}: the user stop is engaged (robot mode {mode}); "
                                    "release it before connecting", address)
        if "Reflex" in mode:
            robot.automatic_error_recovery()
        O_T_F = flange_transform(column_major(state.O_T_EE), column_major(state.F_T_EE))
        expected = Fr3Model(0.0).tcp_transform(q)
        err = float(np.linalg.norm(O_T_F[:3, 3] - expected[:3, 3]))
        if not err <= c.model_check_tolerance_m:
            raise WrongRobotModelError(
                f"{arm} robot at {address}: its reported flange pose is {err * 1000:.1f} mm from FR3 kinematics "
                f"at q = {np.round(q, 3).tolist()} (tolerance {c.model_check_tolerance_m * 1000:.1f} mm); "
                "not an FR3, or a wrong kinematic configuration", address)
        robot.set_collision_behavior(list(c.lower_torque_thresholds), list(c.upper_torque_thresholds),
                                     list(c.lower_force_thresholds), list(c.upper_force_thresholds))
        return {"address": address, "robot_mode": mode, "model_check_error_m": err,
                "m_ee": float(state.m_ee), "m_load": float(state.m_load),
                "F_T_EE": column_major(state.F_T_EE).round(6).tolist()}

    def disconnect(self) -> None:
        self._teardown()

    def _teardown(self) -> None:
        if self._loop is not None:
            self._loop.stop()
            self._loop = None
        for arm in list(self._robots):
            robot = self._robots.pop(arm)
            del robot
        self._busy = False

    # -- 1 kHz I/O -----------------------------------------------------------------------------------
    def _check_loop(self) -> DualArmLoop:
        loop = self._loop
        if loop is None:
            raise RuntimeError(f"{self.name}: not connected; call connect() first")
        if loop.error is not None:
            exc = self._map_error(loop.error[1], loop.error[0])
            self._teardown()
            raise exc
        if not loop.running:
            raise RuntimeError(f"{self.name}: the control loop has stopped; call connect() again")
        return loop

    def read_state(self) -> BilateralState:
        loop = self._check_loop()
        l, f = loop.latest["leader"], loop.latest["follower"]
        return BilateralState(t=f.t - self._t0, leader=_arm_state(l), follower=_arm_state(f))

    def send_torques(self, leader: np.ndarray, follower: np.ndarray) -> None:
        """Post gravity-free torques (7,) N m for both arms; they hold after the watchdog timeout."""
        loop = self._check_loop()
        if self._busy:
            raise RuntimeError(f"{self.name}: a session is running; send_torques is for direct control only")
        loop.post("leader", _torque("leader", leader))
        loop.post("follower", _torque("follower", follower))

    def step(self) -> None:
        """Wait for the follower's next control cycle (at most 0.1 s)."""
        loop = self._check_loop()
        f = loop.latest["follower"]
        seq = loop.wait_follower(f.seq, 0.1)
        if seq == f.seq:
            self._check_loop()
            raise ConnectionLostError(f"follower robot at {self.config.follower_address}: no control cycle "
                                      "within 0.1 s", self.config.follower_address)

    def capture_frames(self) -> dict[str, np.ndarray]:
        return {} if self.frame_source is None else dict(self.frame_source())

    # -- sessions --------------------------------------------------------------------------------------
    def record_session(self, spec: SessionSpec, open_sink: SinkFactory) -> dict:
        """Run the program of ``spec.kind`` and stream it to ``open_sink(metadata, layout)``.

        static_calibration: the follower visits ``calibration_poses`` poses around its start posture
        and holds each ``calibration_hold_s`` (channel ``calibration_pose`` = index while held, -1
        while moving). free_space_sweep: a seeded joint-space multi-sine around the start posture
        (``spec.speed`` slow/fast). demonstration: ``demo_hold_s`` still hold (phase HOLD), then the
        bilateral coupling for ``spec.duration_s``. The leader is PD-held except during teleoperation.

        The sink is closed ``complete=True`` at the end, or ``complete=False`` with the reason on a
        protective stop (raises :class:`ProtectiveStopError`), a robot error (raises the mapped
        :class:`FrankaRigError`) or Ctrl+C (stops control, raises ``KeyboardInterrupt``).
        Returns ``{"session_id", "n_samples", "duration_s", "frames", "events", "timing", "safety"}``.
        """
        if not isinstance(spec, SessionSpec):
            raise TypeError(f"spec: expected SessionSpec, found {type(spec).__name__}")
        loop = self._check_loop()
        mode = self._mode_for(spec, loop.latest["follower"].q.copy())
        created = _dt.datetime.now(_dt.UTC).isoformat(timespec="microseconds")
        metadata = SessionMetadata(
            spec=spec, rig=self.settings, software_version=_software_version(),
            control_hz=self.config.control_hz, created_at=created,
            extra={"realtime": self._realtime.to_dict() if self._realtime else None,
                   "program": {"mode": mode.name, "duration_s": mode.duration},
                   "tau_ext_source": self.config.tau_ext_source},
        )
        sink = open_sink(metadata, ChannelLayout.of(self.state_features))
        summary = self._drive(mode, sink, spec.session_id, cameras=spec.cameras, camera_hz=spec.camera_hz,
                              close_sink=True, raise_on_protective_stop=True)
        return summary

    def run_policy_rollout(self, step_fn: Callable[[BilateralState], np.ndarray], duration_s: float,
                           sink: SessionSink | None = None, *, camera_hz: float = 30.0) -> dict:
        """Drive the follower with ``step_fn(state) -> tau (7,)`` (gravity-free, N m) for ``duration_s``.

        ``step_fn`` runs in the calling thread once per follower cycle; its torque is applied from
        the next cycle, through the torque limits. If it is late by more than the watchdog timeout
        the follower holds until fresh commands arrive. The leader holds its posture. A protective
        stop ends the rollout early (no exception: ``summary["protective_stop"]``). Rows go to
        ``sink`` (laid out as ``state_features``) if given; the caller closes it.
        """
        if not callable(step_fn):
            raise TypeError(f"step_fn: expected a callable state -> tau (7,), found {type(step_fn).__name__}")
        if not (np.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"duration_s: expected > 0, found {duration_s}")
        self._check_loop()
        mode = CommandMode(leader_source="posture", duration=float(duration_s))
        return self._drive(mode, sink, "policy_rollout", cameras=sink is not None and bool(self.config.cameras),
                           camera_hz=camera_hz, close_sink=False, raise_on_protective_stop=False, step_fn=step_fn)

    def _mode_for(self, spec: SessionSpec, q0: np.ndarray) -> Mode:
        c = self.config
        lim = dict(q_lower=self._model.q_lower, q_upper=self._model.q_upper, margin=c.joint_limit_margin_rad,
                   v_max=c.max_joint_velocity_rad_s, seed=spec.seed)
        if spec.kind is SessionKind.STATIC_CALIBRATION:
            plan = plan_calibration(q0, n_poses=c.calibration_poses, amplitude=c.calibration_amplitude_rad,
                                    hold_s=c.calibration_hold_s, duration_s=spec.duration_s, **lim)
            return TrajectoryMode(plan, plan.duration)
        if spec.kind is SessionKind.FREE_SPACE_SWEEP:
            speed = spec.speed or "slow"
            if speed not in c.sweep_frequencies_hz:
                raise ValueError(f"session {spec.session_id}: speed: expected one of "
                                 f"{sorted(c.sweep_frequencies_hz)}, found {speed!r}")
            duration = c.default_sweep_duration_s if spec.duration_s is None else float(spec.duration_s)
            plan = plan_sweep(q0, duration_s=duration, band_hz=c.sweep_frequencies_hz[speed],
                              amplitude=c.sweep_amplitude_rad, **lim)
            return TrajectoryMode(plan, plan.duration)
        duration = c.default_demo_duration_s if spec.duration_s is None else float(spec.duration_s)
        if not duration > 0:
            raise ValueError(f"session {spec.session_id}: duration_s: expected > 0, found {spec.duration_s}")
        return TeleopMode(c.demo_hold_s, duration)

    def _sample(self, f: ArmSnapshot, l: ArmSnapshot, mode: Mode) -> np.ndarray:
        """One STATE_CHANNELS row (built in the follower thread)."""
        sl = self._slices
        row = np.empty(self._width)
        for prefix, x in (("leader.", l), ("follower.", f)):
            row[sl[prefix + "q"]] = x.q
            row[sl[prefix + "dq"]] = x.dq
            row[sl[prefix + "tau_J"]] = x.tau_J
            row[sl[prefix + "tau_cmd"]] = x.tau_cmd
            row[sl[prefix + "pose"]] = x.pose
        phase, cal = mode.labels()
        row[sl["phase"]] = phase
        row[sl["calibration_pose"]] = cal
        return row

    def _drive(self, mode: Mode, sink: SessionSink | None, session_id: str, *, cameras: bool, camera_hz: float,
               close_sink: bool, raise_on_protective_stop: bool,
               step_fn: Callable[[BilateralState], np.ndarray] | None = None) -> dict:
        loop = self._check_loop()
        if self._busy:
            raise RuntimeError(f"{self.name}: a session is already running")
        self._busy = True
        c = self.config
        sl = self._slices
        i_phase, i_cal = sl["phase"].start, sl["calibration_pose"].start
        n = 0
        n_events = 0
        frames: dict[str, int] = {}
        last_phase: float | None = None
        last_cal = -1.0
        t_last = 0.0
        trips = {a: 0 for a in ARMS}
        stop_reason = "completed"
        frame_every = 1.0 / camera_hz if (cameras and self.frame_source is not None and camera_hz > 0) else None
        next_frame = 0.0

        def event(t: float, name: str, payload: dict) -> None:
            nonlocal n_events
            if sink is not None:
                sink.write_event(t, name, payload)
                n_events += 1

        def flush() -> None:
            nonlocal n, last_phase, last_cal, t_last
            for t, row in loop.drain():
                ph, cal = row[i_phase], row[i_cal]
                if ph != last_phase:
                    event(t, "phase", {"phase": Phase(int(ph)).name, "value": int(ph)})
                    last_phase = ph
                if cal != last_cal and cal >= 0:
                    event(t, "calibration_pose", {"index": int(cal)})
                last_cal = cal
                if sink is not None:
                    sink.write_state(t, row)
                n += 1
                t_last = t

        loop.reset_safety()
        loop.reset_timing()
        loop.clear_commands()
        for wd in loop.watchdogs.values():
            wd.trips = 0
        loop.start_recording(mode)
        stopper = _SignalStop()
        failure: BaseException | None = None
        try:
            with stopper:
                seq = loop.latest["follower"].seq
                while True:
                    if step_fn is not None:
                        new = loop.wait_follower(seq, 0.05)
                        if new != seq and not mode.done.is_set() and loop.protective_stop is None:
                            seq = new
                            tau = _torque("step_fn result", step_fn(self.read_state()))
                            loop.post("follower", tau)
                    else:
                        time.sleep(0.002)
                    flush()
                    if frame_every is not None and t_last >= next_frame:
                        for cam, rgb in self.capture_frames().items():
                            sink.write_frame(cam, t_last, rgb)
                            frames[cam] = frames.get(cam, 0) + 1
                        next_frame += frame_every
                    for a in ARMS:
                        if loop.watchdogs[a].trips > trips[a]:
                            trips[a] = loop.watchdogs[a].trips
                            event(t_last, "watchdog_trip", {"arm": a, "trips": trips[a],
                                                            "timeout_ms": c.watchdog_timeout_ms})
                    if loop.error is not None:
                        raise self._map_error(loop.error[1], loop.error[0])
                    if loop.protective_stop is not None:
                        stop_reason = "protective_stop"
                        break
                    if stopper.signum is not None:
                        stop_reason = "interrupted"
                        break
                    if mode.done.is_set():
                        break
        except BaseException as exc:
            failure = exc
            stop_reason = "error"
        loop.set_mode(HoldMode() if (failure is not None or stop_reason != "completed") else CommandMode())
        loop.clear_commands()
        loop.stop_recording()
        if failure is None:
            try:
                flush()
            except BaseException as exc:
                failure, stop_reason = exc, "error"
        timing = {a: loop.timing[a].summary() for a in ARMS}
        safety = {
            "peak_force_n": loop.contact.peak_force_n,
            "protective_stop": loop.protective_stop is not None,
            "protective_stop_force_n": c.protective_stop_force_n,
            "watchdog_trips": {a: loop.watchdogs[a].trips for a in ARMS},
            "peer_stale_cycles": dict(loop.peer_stale_cycles),
            "torque_limits": {a: loop.limiters[a].report() for a in ARMS},
        }
        reason = stop_reason
        if loop.protective_stop is not None:
            t_stop, force = loop.protective_stop
            reason = (f"protective_stop: estimated contact force {force:.1f} N > "
                      f"{c.protective_stop_force_n:.1f} N")
        elif stopper.signum is not None:
            reason = f"interrupted by {signal.Signals(stopper.signum).name}"
        elif failure is not None:
            reason = f"{type(failure).__name__}: {failure}"
        if sink is not None:
            with contextlib.suppress(Exception):
                event(t_last, "loop_timing", timing)
                event(t_last, "safety", safety)
                if stop_reason != "completed":
                    event(t_last, "session_stop", {"reason": reason})
            if close_sink and hasattr(sink, "close"):
                sink.close(complete=(stop_reason == "completed"), reason="" if stop_reason == "completed" else reason)
        self._busy = False
        if failure is not None or stopper.signum is not None:
            self._teardown()  # stop control on both arms, join the threads
        if failure is not None:
            raise failure
        if stopper.signum == signal.SIGINT:
            raise KeyboardInterrupt(f"session {session_id}: {reason}")
        if stopper.signum is not None:
            raise SessionInterrupted(f"session {session_id}: {reason}")
        if loop.protective_stop is not None and raise_on_protective_stop:
            raise ProtectiveStopError(f"session {session_id}: follower at {c.follower_address}: {reason}; "
                                      "the arms are holding", c.follower_address, loop.protective_stop[1])
        return {
            "session_id": session_id,
            "n_samples": n,
            "duration_s": t_last,
            "frames": frames,
            "events": n_events,
            "stop_reason": stop_reason,
            "protective_stop": loop.protective_stop is not None,
            "timing": timing,
            "safety": safety,
        }

    def _map_error(self, exc: BaseException, arm: str) -> BaseException:
        """A libfranka exception from ``arm``'s thread as a :class:`FrankaRigError` naming the address."""
        if isinstance(exc, FrankaRigError):
            return exc
        address = self.config.leader_address if arm == "leader" else self.config.follower_address
        text = str(exc)
        kind = type(exc).__name__
        names = error_names(text)
        robot = self._robots.get(arm)
        if not names and robot is not None and kind != "NetworkException":
            with contextlib.suppress(Exception):
                state = robot.read_once()
                names = error_names(state.last_motion_errors) or error_names(state.current_errors)
        if kind == "NetworkException" or "UDP" in text or "Net Exception" in text or isinstance(exc, TimeoutError):
            return ConnectionLostError(f"{arm} robot at {address}: connection lost during control ({kind}: {text})",
                                       address)
        if kind in ("ControlException", "CommandException") or names:
            flags = f" [{', '.join(names)}]" if names else ""
            return RobotControlError(f"{arm} robot at {address}: libfranka {kind}{flags}: {text}", address, names)
        return RobotControlError(f"{arm} robot at {address}: control thread failed ({kind}: {text})", address, names)


def _arm_state(x: ArmSnapshot) -> ArmState:
    return ArmState(q=x.q.copy(), dq=x.dq.copy(), tau_J=x.tau_J.copy(), tau_cmd=x.tau_cmd.copy(), pose=x.pose.copy(),
                    wrench_ext=x.wrench.copy())


def _torque(name: str, tau: Any) -> np.ndarray:
    arr = np.asarray(tau, dtype=float)
    if arr.shape != (7,):
        raise ValueError(f"{name}: expected a torque vector of shape (7,) N m, found {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite torques, found {arr.tolist()}")
    return arr
