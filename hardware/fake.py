"""A physics-free bilateral rig: the reference implementation of the :class:`BilateralRig` contract.

The leader follows an analytic, seeded joint trajectory per session kind; the follower lags it
through a first-order filter (time constant ``follower_time_constant_s``). Measured joint torques
follow the project's sensing convention with the nominal model and no dynamics:
``tau_J = g(q) + J_tcp(q)^T f_tool_on_env + noise``, where ``f_tool_on_env`` is a synthetic contact
wrench applied to the follower during the CONTACT and WIPING phases of a demonstration (a downward
normal force plus Coulomb-like friction opposing the TCP velocity; zero otherwise). Cameras return
synthetic gradient images that move with the arms. Only :data:`STATE_CHANNELS` are recorded: a fake
rig has no ground truth to offer.

Everything is a deterministic function of ``(config.seed, spec.seed)``.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np

from compliance.control.rotations import pose7_from_transform
from compliance.robot_model import Q_HOME, Fr3Model
from compliance.session import (
    CameraStream,
    ChannelLayout,
    CouplingGains,
    RigSettings,
    Phase,
    SessionKind,
    SessionMetadata,
    SessionRecording,
    SessionSpec,
)
from hardware.rig import N_JOINTS, ArmState, BilateralRig, BilateralState, RigConfig, SinkFactory, software_versions

#: Bilateral coupling gains (joint space, from the authors' release).
K_Q = np.array([600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0])
D_Q = np.array([30.0, 30.0, 30.0, 30.0, 10.0, 10.0, 5.0])

N_CALIBRATION_POSES = 15
#: Default session durations (s) of the fake's programs.
DEFAULT_DURATION_S = {
    SessionKind.STATIC_CALIBRATION: 15 * 1.6,
    SessionKind.FREE_SPACE_SWEEP: 10.0,
    SessionKind.DEMONSTRATION: 8.0,
}
# Demonstration phase lengths (s); WIPING takes the rest of the duration.
_DEMO_FIXED = ((Phase.HOLD, 1.0), (Phase.APPROACH, 1.0), (Phase.PRE_CONTACT, 0.5), (Phase.CONTACT, 0.5))
_DEMO_RETRACT_S = 1.0
_MIN_WIPING_S = 0.5


def _software_version() -> str:
    try:
        return version("free-compliance")
    except PackageNotFoundError:
        return "0+unknown"


@dataclass
class FakeRigConfig(RigConfig):
    """Settings of :class:`FakeRig`."""

    seed: int = 0
    follower_time_constant_s: float = 0.02
    tau_noise_std: float = 0.05  # N m, white noise on every measured joint torque
    tcp_offset: float = 0.0  # m past the flange
    contact_force_n: dict[str, float] = field(default_factory=lambda: {"normally": 6.0, "firmly": 12.0})
    friction_coefficient: float = 0.3
    created_at: str | None = None  # ISO time stored in session metadata; None: now (UTC)

    def __post_init__(self) -> None:
        if not self.follower_time_constant_s > 0:
            raise ValueError(f"follower_time_constant_s: expected > 0, found {self.follower_time_constant_s}")
        if not self.tau_noise_std >= 0:
            raise ValueError(f"tau_noise_std: expected >= 0, found {self.tau_noise_std}")
        if not self.control_hz > 0:
            raise ValueError(f"control_hz: expected > 0, found {self.control_hz}")


def _min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk blend 0 -> 1 over s in [0, 1] and its derivative d/ds."""
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4


@dataclass
class _Program:
    """A planned session: leader trajectory and labels at every control cycle."""

    q: np.ndarray  # (N, 7) rad
    dq: np.ndarray  # (N, 7) rad/s
    phase: np.ndarray  # (N,) Phase values
    calibration_pose: np.ndarray  # (N,) index of the held static pose, -1 otherwise
    contact_force: np.ndarray  # (N,) synthetic normal force magnitude on the follower (N)


class FakeRig(BilateralRig):
    """Analytic leader/follower pair with synthetic cameras. See the module docstring."""

    name = "fake"

    def __init__(self, config: RigConfig | None = None) -> None:
        """``config``: a :class:`FakeRigConfig`, or a plain :class:`RigConfig` (fake defaults for the rest)."""
        if config is None:
            config = FakeRigConfig()
        elif not isinstance(config, FakeRigConfig):
            if not isinstance(config, RigConfig):
                raise TypeError(f"config: expected FakeRigConfig or RigConfig, found {type(config).__name__}")
            config = FakeRigConfig(control_hz=config.control_hz, cameras=list(config.cameras))
        super().__init__(config)
        self._connected = False
        self._model: Fr3Model | None = None
        self._dt = 1.0 / self.config.control_hz
        self._grids: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    # -- contract ---------------------------------------------------------------------------------
    @property
    def settings(self) -> RigSettings:
        c = self.config
        return RigSettings(
            kind="fake",
            control_hz=c.control_hz,
            tcp_offset_m=c.tcp_offset,
            coupling=CouplingGains(K_Q, D_Q, G_ff=1.0, G_fr=1.0),
            cameras=self.camera_settings(),
            software=software_versions("pinocchio"),
            description={
                "seed": c.seed,
                "follower_time_constant_s": c.follower_time_constant_s,
                "tau_noise_std_Nm": c.tau_noise_std,
                "contact_force_N": dict(c.contact_force_n),
                "friction_coefficient": c.friction_coefficient,
            },
        )

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        if self._connected:
            return
        self._model = Fr3Model(self.config.tcp_offset)
        self._reset(Q_HOME.copy(), np.random.default_rng(self.config.seed))
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def read_state(self) -> BilateralState:
        self._check_connected()
        return BilateralState(
            t=self._t,
            leader=ArmState(
                self._ql.copy(), self._dql.copy(), self._tau_l.copy(), self._cmd_l.copy(), self._pose_l.copy()
            ),
            follower=ArmState(
                self._qf.copy(), self._dqf.copy(), self._tau_f.copy(), self._cmd_f.copy(), self._pose_f.copy()
            ),
        )

    def send_torques(self, leader: np.ndarray, follower: np.ndarray) -> None:
        self._check_connected()
        for label, v in (("leader", leader), ("follower", follower)):
            a = np.asarray(v, dtype=np.float64)
            if a.shape != (N_JOINTS,):
                raise ValueError(f"{label} torques: expected shape ({N_JOINTS},), found {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{label} torques: expected finite values, found {a}")
        self._cmd_l = np.array(leader, dtype=np.float64)
        self._cmd_f = np.array(follower, dtype=np.float64)

    def step(self) -> None:
        """Advance one cycle outside a session: the leader holds its posture."""
        self._check_connected()
        self._advance(self._ql, np.zeros(N_JOINTS), 0.0)

    def capture_frames(self) -> dict[str, np.ndarray]:
        self._check_connected()
        return {c.name: self._frame(c.name, c.height, c.width) for c in self.config.cameras}

    # -- internals --------------------------------------------------------------------------------
    def _reset(self, q0: np.ndarray, rng: np.random.Generator) -> None:
        self._rng = rng
        self._t = 0.0
        self._ql, self._dql = q0.copy(), np.zeros(N_JOINTS)
        self._qf, self._dqf = q0.copy(), np.zeros(N_JOINTS)
        self._cmd_l, self._cmd_f = np.zeros(N_JOINTS), np.zeros(N_JOINTS)
        self._measure(0.0)

    def _advance(self, ql: np.ndarray, dql: np.ndarray, normal_force: float) -> None:
        """Move the leader to ``ql`` and let the follower lag one cycle behind it."""
        alpha = 1.0 - np.exp(-self._dt / self.config.follower_time_constant_s)
        qf_new = self._qf + alpha * (ql - self._qf)
        self._dqf = (qf_new - self._qf) / self._dt
        self._qf = qf_new
        self._ql, self._dql = np.array(ql, dtype=np.float64), np.array(dql, dtype=np.float64)
        self._t += self._dt
        self._measure(normal_force)

    def _measure(self, normal_force: float) -> None:
        model = self._model
        assert model is not None
        std = self.config.tau_noise_std
        noise = self._rng.normal(0.0, std, (2, N_JOINTS)) if std > 0 else np.zeros((2, N_JOINTS))
        self._pose_l = pose7_from_transform(model.tcp_transform(self._ql))
        self._tau_l = model.gravity(self._ql) + noise[0]
        self._pose_f = pose7_from_transform(model.tcp_transform(self._qf))
        self._wrench_f = np.zeros(6)
        tau_f = model.gravity(self._qf)
        if normal_force > 0:
            J = model.tcp_jacobian(self._qf)
            v = J[:2] @ self._dqf  # in-plane TCP velocity
            friction = -self.config.friction_coefficient * normal_force * v / (np.linalg.norm(v) + 1e-3)
            self._wrench_f = np.array([friction[0], friction[1], -normal_force, 0.0, 0.0, 0.0])
            tau_f = tau_f + J.T @ self._wrench_f
        self._tau_f = tau_f + noise[1]

    def _frame(self, name: str, h: int, w: int) -> np.ndarray:
        key = f"{name}:{h}x{w}"
        if key not in self._grids:
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            self._grids[key] = (xx / max(w - 1, 1), yy / max(h - 1, 1))
        u, v = self._grids[key]
        p = self._pose_f[:3] if name != "wrist" else self._pose_f[3:6]
        phase = 2 * np.pi * (self._t * 0.25) + 5.0 * float(p[0])
        img = np.empty((h, w, 3), dtype=np.uint8)
        img[..., 0] = (255 * u).astype(np.uint8)
        img[..., 1] = (127.5 * (1 + np.sin(2 * np.pi * v + phase))).astype(np.uint8)
        img[..., 2] = (255 * np.clip(0.5 + 2.0 * float(p[1]) + 0.3 * (u - v), 0, 1)).astype(np.uint8)
        return img

    # -- session programs ---------------------------------------------------------------------------
    def plan(self, spec: SessionSpec) -> _Program:
        """The leader trajectory and labels of ``spec`` at every control cycle (deterministic)."""
        duration = DEFAULT_DURATION_S[spec.kind] if spec.duration_s is None else float(spec.duration_s)
        if not duration > 0:
            raise ValueError(f"session {spec.session_id}: duration_s: expected > 0, found {spec.duration_s}")
        rng = np.random.default_rng([self.config.seed, spec.seed, 1])
        n = int(round(duration * self.config.control_hz))
        t = np.arange(n) / self.config.control_hz
        model = self._model or Fr3Model(self.config.tcp_offset)
        lo, hi = model.q_lower + 0.2, model.q_upper - 0.2
        phase = np.full(n, float(Phase.MOVING))
        cal = np.full(n, -1.0)
        force = np.zeros(n)
        if spec.kind is SessionKind.STATIC_CALIBRATION:
            poses = np.clip(Q_HOME + rng.uniform(-0.35, 0.35, (N_CALIBRATION_POSES, N_JOINTS)), lo, hi)
            seg = duration / N_CALIBRATION_POSES
            k = np.minimum((t // seg).astype(int), N_CALIBRATION_POSES - 1)
            s = (t - k * seg) / (0.5 * seg)  # move over the first half, hold the second
            prev = np.vstack([Q_HOME, poses[:-1]])[k]
            b, db = _min_jerk(s)
            q = prev + b[:, None] * (poses[k] - prev)
            dq = (db / (0.5 * seg))[:, None] * (poses[k] - prev) * (s < 1)[:, None]
            still = s >= 1.0
            phase[still] = float(Phase.STILL)
            cal[still] = k[still]
        elif spec.kind is SessionKind.FREE_SPACE_SWEEP:
            fast = 2.5 if spec.speed == "fast" else 1.0
            amp = rng.uniform(0.05, 0.2, (3, N_JOINTS))
            freq = fast * rng.uniform(0.05, 0.25, (3, N_JOINTS))
            ph0 = rng.uniform(0, 2 * np.pi, (3, N_JOINTS))
            arg = 2 * np.pi * freq[None] * t[:, None, None] + ph0[None]
            wave = (amp[None] * (np.sin(arg) - np.sin(ph0)[None])).sum(1)
            dwave = (amp[None] * 2 * np.pi * freq[None] * np.cos(arg)).sum(1)
            # Ramp in and out (slowly: the wave is not zero at the end) to start and end at rest.
            r = min(1.5, duration / 4)
            env, denv = _min_jerk(np.minimum(t, duration - t) / r)
            denv = denv / r * np.where(t < duration / 2, 1.0, -1.0)
            q = np.clip(Q_HOME + env[:, None] * wave, lo, hi)
            dq = env[:, None] * dwave + denv[:, None] * wave
        else:
            q, dq, phase, force = self._plan_demo(spec, t, duration, rng, lo, hi)
        return _Program(q=q, dq=dq, phase=phase, calibration_pose=cal, contact_force=force)

    def _plan_demo(self, spec, t, duration, rng, lo, hi):
        fixed = sum(d for _, d in _DEMO_FIXED) + _DEMO_RETRACT_S
        nominal_min = fixed + _MIN_WIPING_S
        if duration < 0.1 * nominal_min:
            raise ValueError(
                f"session {spec.session_id}: duration_s: expected >= {0.1 * nominal_min:.2f} s "
                f"for a demonstration, found {duration}"
            )
        # Below the nominal minimum every phase shrinks in proportion (short test sessions).
        scale = min(1.0, duration / nominal_min)
        wipe_s = duration - scale * fixed
        side = 1.0 if spec.referent == "left" else -1.0
        q_above = np.clip(Q_HOME + np.array([0.25 * side, 0.25, 0, 0.15, 0, -0.1, 0]) + rng.uniform(-0.05, 0.05, 7), lo, hi)
        q_down = np.clip(q_above + np.array([0.0, 0.12, 0.0, -0.05, 0.0, 0.15, 0.0]), lo, hi)
        segments = [*((ph, scale * d) for ph, d in _DEMO_FIXED), (Phase.WIPING, wipe_s), (Phase.RETRACT, scale * _DEMO_RETRACT_S)]
        targets = {Phase.HOLD: Q_HOME, Phase.APPROACH: q_above, Phase.PRE_CONTACT: q_down,
                   Phase.CONTACT: q_down, Phase.WIPING: q_down, Phase.RETRACT: Q_HOME}
        n = t.shape[0]
        q = np.empty((n, N_JOINTS))
        dq = np.empty((n, N_JOINTS))
        phase = np.empty(n)
        force = np.zeros(n)
        f_n = self.config.contact_force_n[spec.manner]
        start, q_prev = 0.0, Q_HOME
        wipe_f = rng.uniform(0.4, 0.7)
        for ph, d in segments:
            idx = (t >= start - 1e-12) & (t < start + d - 1e-12)
            s = (t[idx] - start) / d
            b, db = _min_jerk(s)
            goal = targets[ph]
            q[idx] = q_prev + b[:, None] * (goal - q_prev)
            dq[idx] = (db / d)[:, None] * (goal - q_prev)
            if ph is Phase.CONTACT:
                force[idx] = f_n * b
            elif ph is Phase.WIPING:
                ts = t[idx] - start
                w = 2 * np.pi * wipe_f
                r = min(0.25, d / 4)
                env, denv = _min_jerk(np.minimum(ts, d - ts) / r)
                denv = denv / r * np.where(ts < d / 2, 1.0, -1.0)
                q[idx, 0] += 0.08 * env * np.sin(w * ts)
                dq[idx, 0] += 0.08 * (env * w * np.cos(w * ts) + denv * np.sin(w * ts))
                force[idx] = f_n
            phase[idx] = float(ph)
            start, q_prev = start + d, goal
        return q, dq, phase, force

    def record_session(self, spec: SessionSpec, open_sink: SinkFactory) -> dict:
        """Run ``spec``'s program and stream it to ``open_sink(metadata, layout)``.

        The sink is closed with ``close(complete=True)`` when it has a ``close`` method, or
        ``close(complete=False, reason=...)`` if the session is interrupted by an exception.
        Returns ``{"session_id", "n_samples", "duration_s", "frames": {camera: count}, "events"}``.
        """
        self._check_connected()
        if not isinstance(spec, SessionSpec):
            raise TypeError(f"spec: expected SessionSpec, found {type(spec).__name__}")
        prog = self.plan(spec)
        created = self.config.created_at or _dt.datetime.now(_dt.UTC).isoformat(timespec="microseconds")
        metadata = SessionMetadata(
            spec=spec,
            rig=self.settings,
            software_version=_software_version(),
            control_hz=self.config.control_hz,
            created_at=created,
        )
        layout = ChannelLayout.of(self.state_features)
        self._reset(prog.q[0].copy(), np.random.default_rng([self.config.seed, spec.seed, 2]))
        sink = open_sink(metadata, layout)
        try:
            summary = self._run(spec, prog, layout, sink)
        except BaseException as exc:
            if hasattr(sink, "close"):
                sink.close(complete=False, reason=f"{type(exc).__name__}: {exc}")
            raise
        if hasattr(sink, "close"):
            sink.close(complete=True)
        return summary

    def _run(self, spec: SessionSpec, prog: _Program, layout: ChannelLayout, sink: Any) -> dict:
        sl = layout.slices()
        sample = np.zeros(layout.width)
        n = prog.q.shape[0]
        hz = self.config.control_hz
        cams = self.config.cameras if spec.cameras else []
        frame_every = hz / spec.camera_hz if cams else np.inf
        next_frame = 0.0
        frames = {c.name: 0 for c in cams}
        n_events = 0
        last_phase = None
        last_cal = -1.0
        g_l = g_f = None
        for i in range(n):
            if i > 0:
                # Bilateral coupling on the previous cycle's measurements, then advance.
                ext_l = self._tau_l - g_l
                ext_f = self._tau_f - g_f
                cmd_f = K_Q * (self._ql - self._qf) - D_Q * self._dqf + ext_l
                self.send_torques(-ext_f, cmd_f)
                self._advance(prog.q[i], prog.dq[i], prog.contact_force[i])
            t = i / hz
            self._t = t
            g_l = self._model.gravity(self._ql)
            g_f = self._model.gravity(self._qf)
            ph, cal = prog.phase[i], prog.calibration_pose[i]
            if ph != last_phase:
                sink.write_event(t, "phase", {"phase": Phase(int(ph)).name, "value": int(ph)})
                n_events += 1
                last_phase = ph
            if cal != last_cal and cal >= 0:
                sink.write_event(t, "calibration_pose", {"index": int(cal)})
                n_events += 1
            last_cal = cal
            sample[sl["leader.q"]] = self._ql
            sample[sl["leader.dq"]] = self._dql
            sample[sl["leader.tau_J"]] = self._tau_l
            sample[sl["leader.tau_cmd"]] = self._cmd_l
            sample[sl["leader.pose"]] = self._pose_l
            sample[sl["follower.q"]] = self._qf
            sample[sl["follower.dq"]] = self._dqf
            sample[sl["follower.tau_J"]] = self._tau_f
            sample[sl["follower.tau_cmd"]] = self._cmd_f
            sample[sl["follower.pose"]] = self._pose_f
            sample[sl["phase"]] = ph
            sample[sl["calibration_pose"]] = cal
            sink.write_state(t, sample)
            if i >= next_frame:
                for c in cams:
                    sink.write_frame(c.name, t, self._frame(c.name, c.height, c.width))
                    frames[c.name] += 1
                next_frame += frame_every
        return {
            "session_id": spec.session_id,
            "n_samples": n,
            "duration_s": n / hz,
            "frames": frames,
            "events": n_events,
        }


class MemorySink:
    """An in-memory :class:`hardware.rig.SessionSink` (and sink factory) for tests and dry runs.

    Use ``rig.record_session(spec, sink)``: calling the sink with ``(metadata, layout)`` opens it.
    :meth:`to_recording` returns the session as a :class:`SessionRecording`, with camera frames
    JPEG-encoded as the MCAP writer stores them.
    """

    def __init__(self) -> None:
        self.metadata: SessionMetadata | None = None
        self.layout: ChannelLayout | None = None
        self.t: list[float] = []
        self.samples: list[np.ndarray] = []
        self.frames: dict[str, list[tuple[float, np.ndarray]]] = {}
        self.events: list[tuple[float, str, dict]] = []
        self.closed: tuple[bool, str] | None = None

    def __call__(self, metadata: SessionMetadata, layout: ChannelLayout) -> MemorySink:
        self.metadata, self.layout = metadata, layout
        return self

    def write_state(self, t: float, sample: np.ndarray) -> None:
        self.t.append(float(t))
        self.samples.append(np.array(sample, dtype=np.float64))

    def write_frame(self, camera: str, t: float, rgb: np.ndarray) -> None:
        self.frames.setdefault(camera, []).append((float(t), np.array(rgb)))

    def write_event(self, t: float, name: str, payload: dict) -> None:
        self.events.append((float(t), name, dict(payload)))

    def close(self, complete: bool = True, reason: str = "") -> None:
        self.closed = (complete, reason)

    def to_recording(self) -> SessionRecording:
        """The written session as aligned (N, width) float64 arrays."""
        if self.metadata is None or self.layout is None:
            raise RuntimeError("MemorySink: nothing recorded (the sink was never opened)")
        import cv2

        data = np.array(self.samples).reshape(len(self.samples), self.layout.width)
        channels = {k: np.ascontiguousarray(data[:, s]) for k, s in self.layout.slices().items()}
        cameras = {}
        for name, frames in self.frames.items():
            jpeg = [cv2.imencode(".jpg", np.ascontiguousarray(f[:, :, ::-1]))[1].tobytes() for _, f in frames]
            cameras[name] = CameraStream(t=np.array([t for t, _ in frames]), jpeg=jpeg)
        return SessionRecording(
            metadata=self.metadata,
            t=np.array(self.t),
            channels=channels,
            cameras=cameras,
            complete=self.closed is not None and self.closed[0],
            events=list(self.events),
        )
