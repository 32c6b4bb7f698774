"""``MujocoRig``: the embedded default hardware, a simulated bilateral FR3 wiping rig.

Construct with ``MujocoRig(MujocoRigConfig(...))``; everything has defaults. The step-by-step API
(``send_torques``/``step``/``read_state``) drives both arms with gravity-free torques exactly as a
real FR3 pair would be driven; ``record_session`` runs a whole session program (coupling, operator
or joint-space driver, sensing, ink, cameras) in a lean 1 kHz loop and streams it to a sink.

The parts: :class:`~hardware.mujoco_fr3.pad.PadContact` (pad friction, sensed contact wrench),
:class:`~hardware.mujoco_fr3.ink.BoardInk` (ink state, its colours, the pad that wipes it),
:class:`~hardware.mujoco_fr3.cameras.RigCameras` (renderers) and the session loop
(:func:`~hardware.mujoco_fr3.session_loop.run_session`); this class holds them, the step API
and the settings.

Cycle timing (both APIs): at cycle k the kinematics of state k are computed (``mj_step1``), the
controller reads q_k, dq_k and the torques measured at cycle k-1, commands are applied, and
``mj_step2`` integrates to k+1. The sample of cycle k holds q_k, dq_k, the command of cycle k, and
the joint torques and contact wrench that act at state k under that command.
"""

from __future__ import annotations

import datetime as _dt
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from compliance.robot_model import Fr3Model
from compliance.session import (
    STATE_CHANNELS, TRUTH_CHANNELS, ChannelLayout, CouplingGains, PayloadTruth, RigSettings, SessionMetadata,
    SessionSpec, SimulatorTruth,
)
from hardware.mujoco_fr3.coupling import CouplingConfig, EndEffectorLoad, FirmwareModel
from hardware.mujoco_fr3.cameras import RigCameras
from hardware.mujoco_fr3.ink import BoardInk, InkBoard
from hardware.mujoco_fr3.operator import OPERATORS
from hardware.mujoco_fr3.pad import PadContact
from hardware.mujoco_fr3.scene import (MISMATCH_PARTS, TAU_MAX, TIMESTEP, ModelMismatch, SceneConfig, build_model,
                                       check_mismatch_parts)
from hardware.mujoco_fr3.session_loop import run_session
from hardware.mujoco_fr3.sessions import LEADER_KD, LEADER_KP, WORKSPACE_BOX, Postures, SessionProgram, build_program
from hardware.mujoco_fr3.torque_sensor import StreamingSensorError, TorqueSensorConfig, true_joint_torque
from hardware.rig import ArmState, BilateralState, RigConfig, SimulatedRig, SinkFactory, software_versions

_XYZW = np.array([1, 2, 3, 0])  # MuJoCo wxyz -> xyzw
_TAU_MAX_BOTH = np.tile(TAU_MAX, 2)  # (14,) follower then leader


def _software_version() -> str:
    import compliance

    return str(getattr(compliance, "__version__", "0.1.0"))


@dataclass
class MujocoRigConfig(RigConfig):
    """Settings of the simulated rig (SI units).

    ``mismatch_seed`` draws how the simulated arms differ from the nominal model
    (``model_mismatch=False`` makes them identical and frictionless, for tests).
    ``mismatch_parts`` names the parts of that draw the simulator applies (default all of
    ``MISMATCH_PARTS``; fewer give an estimator's error budget, see ``benchmarks/bench_wrench.py``).
    ``firmware_load`` is the end-effector load configured in the follower's firmware (it enters
    the firmware's external-torque estimate, not the true dynamics).
    """

    scene: SceneConfig = field(default_factory=SceneConfig)
    coupling: CouplingConfig = field(default_factory=CouplingConfig)
    torque_sensor: TorqueSensorConfig = field(default_factory=TorqueSensorConfig)
    model_mismatch: bool = True
    mismatch_seed: int = 7
    mismatch_parts: tuple[str, ...] = MISMATCH_PARTS
    firmware_load: EndEffectorLoad = field(default_factory=lambda: EndEffectorLoad(0.4, (0.0, 0.0, 0.035)))
    ink_rate: float = 0.5  # per (N m): ink *= exp(-rate F_n ds)
    ink_hz: float = 100.0
    step_seed: int = 0  # sensor noise of the step-by-step API

    def __post_init__(self) -> None:
        if abs(self.control_hz - 1.0 / TIMESTEP) > 1e-9:
            raise ValueError(f"control_hz: the simulated rig runs at {1.0 / TIMESTEP:.0f} Hz, found {self.control_hz}")
        if not 0.0 < self.ink_hz <= self.control_hz:
            raise ValueError(f"ink_hz: expected in (0, {self.control_hz}], found {self.ink_hz}")
        check_mismatch_parts(self.mismatch_parts)
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"cameras: duplicate names {names}")
        for c in self.cameras:
            if c.name not in self.scene.camera_poses:
                raise ValueError(f"cameras: no pose for {c.name!r}; known: {sorted(self.scene.camera_poses)}")


class MujocoRig(SimulatedRig):
    """Two simulated FR3 arms, a whiteboard with ink, an eraser on the follower, two cameras."""

    name = "mujoco_fr3"

    def __init__(self, config: MujocoRigConfig | None = None) -> None:
        config = config or MujocoRigConfig()
        if not isinstance(config, MujocoRigConfig):
            raise TypeError(f"config: expected MujocoRigConfig, found {type(config).__name__}")
        super().__init__(config)
        self.config: MujocoRigConfig = config
        self.scene = config.scene
        self.mismatch = (ModelMismatch.sample(config.mismatch_seed).only(tuple(config.mismatch_parts))
                         if config.model_mismatch else ModelMismatch.none())
        self.dt = TIMESTEP
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.cameras: RigCameras | None = None
        self._postures: Postures | None = None

    # -- descriptions -----------------------------------------------------------------------------
    @property
    def tcp_offset(self) -> float:
        return self.scene.tcp_offset

    @property
    def channel_layout(self) -> ChannelLayout:
        return ChannelLayout.of({**STATE_CHANNELS, **TRUTH_CHANNELS})

    @property
    def settings(self) -> RigSettings:
        c = self.config
        er = self.scene.eraser
        cp = c.coupling
        return RigSettings(
            kind="mujoco_fr3",
            control_hz=c.control_hz,
            tcp_offset_m=self.tcp_offset,
            coupling=CouplingGains(cp.K_q, cp.D_q, G_ff=cp.G_ff, G_fr=cp.G_fr, leader_slew_rad_s=cp.goal_slew),
            cameras=self.camera_settings(),
            software=software_versions("mujoco", "pinocchio", "franky-sim"),
            simulator_truth=SimulatorTruth(
                payload=PayloadTruth(er.mass, tuple(er.com_flange), tuple(er.inertia_diag())),
                base_R_board=self.scene.base_R_board,
                board_center_m=tuple(self.scene.board_center),
                mismatch_seed=c.mismatch_seed if c.model_mismatch else None,
            ),
            description={
                "physics_timestep_s": TIMESTEP,
                "integrator": "implicitfast",
                "flange_frame": "link8: 0.107 m along joint 7 axis, z along the flange axis",
                "firmware_load": c.firmware_load.to_settings(),
                "gravity_compensation": "exact (MuJoCo gravcomp through the actuators), incl. the eraser",
                "scene": self.scene.to_settings(),
                "coupling": cp.to_settings(),
                "torque_sensor": c.torque_sensor.to_settings(),
                "model_mismatch": self.mismatch.to_settings() | {"parts": list(c.mismatch_parts)},
                "leader_joint_driver": {"kp": LEADER_KP.tolist(), "kd": LEADER_KD.tolist()},
                "workspace_box_m": WORKSPACE_BOX.tolist(),
                "ink": {"rate_per_N_m": c.ink_rate, "update_hz": c.ink_hz, "min_force_N": 0.5},
                "operators": list(OPERATORS),
                "hand_impedance_axes": "board frame [u, v, n, rot_u, rot_v, rot_n] (see scene.base_R_board)",
                "leader_pose_frame": "leader base (coincides with the follower base for the task)",
                "camera_poses": {cam.name: self._camera_pose_settings(cam.name) for cam in c.cameras},
            },
        )

    def _camera_pose_settings(self, name: str) -> dict:
        p = self.scene.camera_poses[name]
        return {"mount": p.mount, "pos": list(p.pos), "target": list(p.target), "fovy_deg": p.fovy}

    # -- lifecycle ----------------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self.model is not None

    def connect(self) -> None:
        if self.is_connected:
            return
        model, index = build_model(self.scene, self.mismatch, self.config.cameras)
        self.model, self.index = model, index
        self.data = mujoco.MjData(model)
        self.fr3 = Fr3Model(self.tcp_offset)
        self._postures = Postures.for_scene(self.scene, self.fr3)
        self.fw_follower = FirmwareModel(self.config.firmware_load)
        self.fw_leader = FirmwareModel(EndEffectorLoad())
        sc = self.scene
        self.board_ink = BoardInk(
            InkBoard(index.ink_cells_uv, {m.name: m.rgba for m in sc.marks}, sc.eraser.pad_size, rate=self.config.ink_rate),
            model.geom_rgba, index.ink_geoms, index.tcp_body["follower"], sc.base_R_board, sc.board_center,
            sc.eraser.yaw_deg,
        )
        self.pad = PadContact(model, self.data, index.tcp_body["follower"], index.contact_sensor_adr, sc)
        self.cameras = RigCameras(model, self.data, index.cameras, self.config.cameras)
        self.leader_base = np.asarray(sc.leader_base, dtype=float)
        self._follower_geom = None
        self.reset_posture(self._postures.start, self._postures.start)

    def disconnect(self) -> None:
        if self.cameras is not None:
            self.cameras.close()
        self.cameras = None
        self.model = None
        self.data = None

    @property
    def postures(self) -> Postures:
        self._check_connected()
        return self._postures  # type: ignore[return-value]

    def reset_posture(self, q_leader: np.ndarray, q_follower: np.ndarray, seed: int | None = None) -> None:
        """Put both arms at rest at the given joint positions (7,) rad; clears ink and time."""
        self._check_connected()
        m, d = self.model, self.data
        for name, q in (("q_leader", q_leader), ("q_follower", q_follower)):
            q = np.asarray(q, dtype=float)
            if q.shape != (7,) or not np.all(np.isfinite(q)):
                raise ValueError(f"{name}: expected 7 finite joint positions, found {q}")
        mujoco.mj_resetData(m, d)
        d.qpos[0:7] = q_follower
        d.qpos[7:14] = q_leader
        mujoco.mj_forward(m, d)
        self._tau_J_true = true_joint_torque(m, d)
        self._stream_err = StreamingSensorError(
            self.config.torque_sensor, self.dt, np.random.default_rng([self.config.step_seed if seed is None else seed, 0x7A0])
        )
        self._tau_J = self._tau_J_true + self._stream_err.next()
        self._tau_cmd = np.zeros(14)
        self.pad.reset()
        self._wrench_last = np.zeros(6)
        self._normal_force = 0.0
        self.t = 0.0
        self.board_ink.reset()
        mujoco.mj_step1(m, d)

    @property
    def ink(self) -> InkBoard:
        """The ink state of the board (cells, per-mark fractions)."""
        return self.board_ink.state

    # -- 1 kHz I/O ----------------------------------------------------------------------------------
    def _arm_state(self, role: str) -> ArmState:
        d = self.data
        s = slice(0, 7) if role == "follower" else slice(7, 14)
        b = self.index.tcp_body[role]
        p = d.xpos[b] - (self.leader_base if role == "leader" else 0.0)
        return ArmState(
            q=d.qpos[s].copy(),
            dq=d.qvel[s].copy(),
            tau_J=self._tau_J[s].copy(),
            tau_cmd=self._tau_cmd[s].copy(),
            pose=np.concatenate([p, d.xquat[b][_XYZW]]),
        )

    def read_state(self) -> BilateralState:
        self._check_connected()
        return BilateralState(t=self.t, leader=self._arm_state("leader"), follower=self._arm_state("follower"))

    def send_torques(self, leader: np.ndarray, follower: np.ndarray) -> None:
        self._check_connected()
        for name, tau in (("leader", leader), ("follower", follower)):
            tau = np.asarray(tau, dtype=float)
            if tau.shape != (7,) or not np.all(np.isfinite(tau)):
                raise ValueError(f"{name}: expected 7 finite torques (N m), found {tau}")
        self._tau_cmd[0:7] = follower
        self._tau_cmd[7:14] = leader

    def step(self) -> None:
        self._check_connected()
        m, d = self.model, self.data
        np.clip(self._tau_cmd, -_TAU_MAX_BOTH, _TAU_MAX_BOTH, out=d.ctrl[:14])
        self.pad.friction(self._normal_force)
        mujoco.mj_step2(m, d)
        self._normal_force = self.pad.normal_force()
        self.pad.wrench(self._wrench_last)
        true_joint_torque(m, d, out=self._tau_J_true)
        self._tau_J = self._tau_J_true + self._stream_err.next()
        self.check_warnings()
        mujoco.mj_step1(m, d)
        self.t += self.dt

    def true_contact_wrench(self) -> np.ndarray:
        """Wrench (6,) of the eraser on the board during the last cycle (the state ``read_state``
        returned before the last ``step``), base frame, about the TCP (N, N m)."""
        self._check_connected()
        return self._wrench_last.copy()

    def contact_truth(self) -> tuple[tuple[str, ...], tuple[int, ...]]:
        """What touches what now, beyond the pad on the board: the names of follower geoms in any
        other contact, and the follower joints (0-based) within 1 mrad of a limit."""
        self._check_connected()
        m, d = self.model, self.data
        if self._follower_geom is None:
            fb = np.array([m.body(b).name.startswith("follower/") for b in range(m.nbody)])
            self._follower_geom = fb[m.geom_bodyid]
            adr = self.index.qpos["follower"]
            jnt = m.dof_jntid[self.index.dof["follower"]]
            self._follower_range = m.jnt_range[jnt].copy()
            self._follower_qadr = adr
        others = []
        pad, board = self.index.eraser_geom, self.index.board_geom
        for i in range(d.ncon):
            g1, g2 = int(d.contact[i].geom1), int(d.contact[i].geom2)
            if {g1, g2} == {pad, board}:
                continue
            for g in (g1, g2):
                if self._follower_geom[g]:
                    others.append(m.geom(g).name or f"geom{g}")
        q = d.qpos[self._follower_qadr]
        lo, hi = self._follower_range[:, 0], self._follower_range[:, 1]
        at_limit = tuple(int(j) for j in np.flatnonzero((q < lo + 1e-3) | (q > hi - 1e-3)))
        return tuple(sorted(set(others))), at_limit

    def true_joint_torque(self) -> np.ndarray:
        """Noise-free link-side joint torques (14,) N m of the last cycle, follower then leader."""
        self._check_connected()
        return self._tau_J_true.copy()

    def check_warnings(self) -> None:
        """Raise on any MuJoCo warning (instability, contact buffer overflow, ...)."""
        w = self.data.warning
        if w.number.any():
            bad = [mujoco.mjtWarning(i).name for i in np.nonzero(w.number)[0]]
            raise RuntimeError(f"{self.name}: MuJoCo warnings {bad} at t={self.t:.3f} s")

    # -- cameras ------------------------------------------------------------------------------------
    def capture_frames(self) -> dict[str, np.ndarray]:
        self._check_connected()
        return self.cameras.capture()

    def render_camera(self, camera: str, height: int, width: int, *, show_arms: bool = True) -> np.ndarray:
        self._check_connected()
        return self.cameras.view(camera, height, width, show_arms)

    def camera_pose(self, camera: str) -> tuple[np.ndarray, np.ndarray, float]:
        self._check_connected()
        return self.cameras.pose(camera)

    # -- simulator truth ----------------------------------------------------------------------------
    def follower_tcp_frame(self) -> tuple[np.ndarray, np.ndarray]:
        self._check_connected()
        b = self.index.tcp_body["follower"]
        return self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy()

    def apply_tcp_wrench(self, wrench: np.ndarray) -> None:
        self._check_connected()
        w = np.asarray(wrench, dtype=float)
        if w.shape != (6,) or not np.all(np.isfinite(w)):
            raise ValueError(f"wrench: expected 6 finite values (N, N m), found {wrench!r}")
        d = self.data
        b = self.index.tcp_body["follower"]
        # xfrc_applied acts at the body's CoM point (xipos): move the moment of the TCP force there.
        r = d.xpos[b] - d.xipos[b]
        xf = np.empty(6)
        xf[:3] = w[:3]
        xf[3:] = w[3:] + np.cross(r, w[:3])
        d.xfrc_applied[b] = xf

    # -- ink ----------------------------------------------------------------------------------------
    @property
    def ink_update_every(self) -> int:
        return max(1, int(round(1.0 / (self.config.ink_hz * self.dt))))

    def ink_remaining(self) -> np.ndarray:
        self._check_connected()
        return self.board_ink.state.remaining()

    def ink_cells(self, mark: str) -> np.ndarray:
        self._check_connected()
        return self.board_ink.cells(mark)

    def set_ink_cells(self, mark: str, fraction: np.ndarray | float) -> None:
        self._check_connected()
        self.board_ink.set_cells(mark, fraction)

    def wipe_ink(self, normal_force: float) -> None:
        self._check_connected()
        self.board_ink.wipe(self.data.xpos, self.data.xmat, normal_force)

    # -- sessions -----------------------------------------------------------------------------------
    def metadata_for(self, spec: SessionSpec, program: SessionProgram | None = None) -> SessionMetadata:
        created = _dt.datetime(2026, 1, 1, tzinfo=_dt.timezone.utc) + _dt.timedelta(seconds=int(spec.seed) % 86400)
        extra = {"program": program.info} if program is not None else {}
        return SessionMetadata(
            spec=spec, rig=self.settings, software_version=_software_version(),
            control_hz=float(self.config.control_hz), created_at=created.isoformat(), extra=extra,
        )

    def record_session(self, spec: SessionSpec, open_sink: SinkFactory) -> dict:
        self._check_connected()
        if not isinstance(spec, SessionSpec):
            raise TypeError(f"spec: expected SessionSpec, found {type(spec).__name__}")
        if spec.cameras and spec.camera_hz <= 0:
            raise ValueError(f"camera_hz: expected > 0 Hz, found {spec.camera_hz}")
        program = build_program(spec, self.scene, self.fr3, self.postures, self.dt)
        layout = self.channel_layout
        sink = open_sink(self.metadata_for(spec, program), layout)
        close = getattr(sink, "close", None)
        wall0 = time.perf_counter()
        try:
            stats = self._run(spec, program, sink, layout)
        except BaseException as exc:
            if callable(close):  # mark the recording aborted (the MCAP writer keeps the prefix)
                try:
                    close(complete=False, reason=f"{type(exc).__name__}: {exc}")
                except TypeError:
                    close()
            raise
        wall = time.perf_counter() - wall0
        n = program.n_steps
        if callable(close):  # the rig opens, writes and closes the sink
            close()
        return {
            "session_id": spec.session_id,
            "kind": spec.kind.value,
            "n_samples": n,
            "duration_s": n * self.dt,
            "wall_s": wall,
            "realtime_factor": n * self.dt / wall if wall > 0 else float("inf"),
            "frames": stats["frames"],
            "ink_remaining": self.ink.remaining().tolist(),
            "max_contact_force_N": stats["max_force"],
            **({"demonstration": stats["demonstration"]} if stats["demonstration"] is not None else {}),
        }

    def _run(self, spec: SessionSpec, program: SessionProgram, sink, layout: ChannelLayout) -> dict:
        """The 1 kHz loop (:func:`~hardware.mujoco_fr3.session_loop.run_session`); the step API
        continues from where it ends."""
        self.reset_posture(program.q0, program.q0, seed=spec.seed)
        end = run_session(self, spec, program, sink, layout)
        self._tau_J = end.tau_J
        self._tau_J_true[:] = end.tau_true
        self._tau_cmd[:] = self.data.ctrl[:14]
        self._normal_force = end.normal_force
        self._wrench_last[:] = end.wrench
        self.t = end.n_steps * self.dt
        return {"frames": end.frames, "max_force": end.max_force, "demonstration": end.demonstration}
