"""``MujocoRig``: the embedded default hardware, a simulated bilateral FR3 wiping rig.

Construct with ``MujocoRig(MujocoRigConfig(...))``; everything has defaults. The step-by-step API
(``send_torques``/``step``/``read_state``) drives both arms with gravity-free torques exactly as a
real FR3 pair would be driven; ``record_session`` runs a whole session program (coupling, operator
or joint-space driver, sensing, ink, cameras) in a lean 1 kHz loop and streams it to a sink.

Cycle timing (both APIs): at cycle k the kinematics of state k are computed (``mj_step1``), the
controller reads q_k, dq_k and the torques measured at cycle k-1, commands are applied, and
``mj_step2`` integrates to k+1. The sample of cycle k holds q_k, dq_k, the command of cycle k, and
the joint torques and contact wrench that act at state k under that command.
"""

from __future__ import annotations

import datetime as _dt
import math
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from compliance.robot_model import Fr3Model
from compliance.session import (
    STATE_CHANNELS, TRUTH_CHANNELS, ChannelLayout, CouplingGains, PayloadTruth, Phase, RigSettings, SessionMetadata,
    SessionSpec, SimulatorTruth,
)
from hardware.mujoco_fr3.coupling import BilateralCoupling, CouplingConfig, EndEffectorLoad, FirmwareModel
from hardware.mujoco_fr3.ink import InkBoard
from hardware.mujoco_fr3.operator import OPERATORS
from hardware.mujoco_fr3.scene import TAU_MAX, TIMESTEP, ModelMismatch, SceneConfig, build_model
from hardware.mujoco_fr3.sessions import LEADER_KD, LEADER_KP, WORKSPACE_BOX, Postures, SessionProgram, build_program
from hardware.mujoco_fr3.torque_sensor import StreamingSensorError, TorqueSensorConfig, sensor_error, true_joint_torque
from hardware.rig import ArmState, BilateralState, CameraConfig, RigConfig, SimulatedRig, SinkFactory, software_versions

_XYZW = np.array([1, 2, 3, 0])  # MuJoCo wxyz -> xyzw
#: MuJoCo geom groups drawn without the arms: 0 (board, floor) and 1 (ink cells); arms are 2 and 3.
BOARD_GEOM_GROUPS = (1, 1, 0, 0, 0, 0)


def _software_version() -> str:
    import compliance

    return str(getattr(compliance, "__version__", "0.1.0"))


@dataclass
class MujocoRigConfig(RigConfig):
    """Settings of the simulated rig (SI units).

    ``mismatch_seed`` draws how the simulated arms differ from the nominal model
    (``model_mismatch=False`` makes them identical and frictionless, for tests).
    ``firmware_load`` is the end-effector load configured in the follower's firmware (it enters
    the firmware's external-torque estimate, not the true dynamics).
    """

    scene: SceneConfig = field(default_factory=SceneConfig)
    coupling: CouplingConfig = field(default_factory=CouplingConfig)
    torque_sensor: TorqueSensorConfig = field(default_factory=TorqueSensorConfig)
    model_mismatch: bool = True
    mismatch_seed: int = 7
    firmware_load: EndEffectorLoad = field(default_factory=lambda: EndEffectorLoad(0.4, (0.0, 0.0, 0.035)))
    ink_rate: float = 0.5  # per (N m): ink *= exp(-rate F_n ds)
    ink_hz: float = 100.0
    step_seed: int = 0  # sensor noise of the step-by-step API

    def __post_init__(self) -> None:
        if abs(self.control_hz - 1.0 / TIMESTEP) > 1e-9:
            raise ValueError(f"control_hz: the simulated rig runs at {1.0 / TIMESTEP:.0f} Hz, found {self.control_hz}")
        if not 0.0 < self.ink_hz <= self.control_hz:
            raise ValueError(f"ink_hz: expected in (0, {self.control_hz}], found {self.ink_hz}")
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
        self.mismatch = ModelMismatch.sample(config.mismatch_seed) if config.model_mismatch else ModelMismatch.none()
        self.dt = TIMESTEP
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self._renderers: dict[str, mujoco.Renderer] = {}
        self._view_renderers: dict[tuple[int, int], mujoco.Renderer] = {}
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
                "model_mismatch": self.mismatch.to_settings(),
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
        self.ink = InkBoard(
            index.ink_cells_uv, {m.name: m.rgba for m in self.scene.marks}, self.scene.eraser.pad_size, rate=self.config.ink_rate
        )
        self._leader_base = np.asarray(self.scene.leader_base, dtype=float)
        self._R_board = self.scene.base_R_board
        self._c_board = np.asarray(self.scene.board_center, dtype=float)
        yaw = np.deg2rad(self.scene.eraser.yaw_deg)
        self._pad_x = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        self._follower_geom = None
        self.reset_posture(self._postures.start, self._postures.start)

    def disconnect(self) -> None:
        for r in (*self._renderers.values(), *self._view_renderers.values()):
            r.close()
        self._renderers = {}
        self._view_renderers = {}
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
        self._drag = np.zeros(6)  # board on pad, about the TCP
        self._xfrc = np.zeros(6)
        self._drag_on = False
        self._wrench_last = np.zeros(6)
        self._vel6 = np.zeros(6)
        self._n_board = self.scene.base_R_board[:, 2].copy()
        self._n_tuple = tuple(float(x) for x in self._n_board)
        sc = self.scene
        self._friction_consts = (sc.board_friction, sc.friction_v0, sc.friction_torsion_radius, sc.friction_w0)
        self._normal_force = 0.0
        self.t = 0.0
        self.ink.reset()
        self._update_ink_geoms(self.ink.names)
        mujoco.mj_step1(m, d)

    # -- 1 kHz I/O ----------------------------------------------------------------------------------
    def _arm_state(self, role: str) -> ArmState:
        d = self.data
        s = slice(0, 7) if role == "follower" else slice(7, 14)
        b = self.index.tcp_body[role]
        p = d.xpos[b] - (self._leader_base if role == "leader" else 0.0)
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
        np.clip(self._tau_cmd, -np.tile(TAU_MAX, 2), np.tile(TAU_MAX, 2), out=d.ctrl[:14])
        self._pad_friction(self._normal_force)
        mujoco.mj_step2(m, d)
        a = self.index.contact_sensor_adr
        self._normal_force = -float(d.sensordata[a : a + 3] @ self._n_board)
        self._contact_wrench(self._wrench_last)
        true_joint_torque(m, d, out=self._tau_J_true)
        self._tau_J = self._tau_J_true + self._stream_err.next()
        self._check_warnings()
        mujoco.mj_step1(m, d)
        self.t += self.dt

    def _pad_friction(self, normal_force: float) -> None:
        """Friction of the board on the pad for this cycle, from the last normal force (N) and
        the current TCP twist; applied at the TCP through ``xfrc_applied``."""
        d = self.data
        drag = self._drag
        b = self.index.tcp_body["follower"]
        if normal_force <= 0.0:
            if self._drag_on:
                drag[:] = 0.0
                d.xfrc_applied[b] = 0.0
                self._drag_on = False
            return
        mu, v0f, rt, w0f = self._friction_consts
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
        self._drag_on = True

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

    def _contact_wrench(self, out: np.ndarray) -> np.ndarray:
        s = self.data.sensordata
        a = self.index.contact_sensor_adr
        F = s[a : a + 3]
        out[:3] = F
        if F[0] == 0.0 and F[1] == 0.0 and F[2] == 0.0:
            np.negative(self._drag, out=out)
            return out
        r = s[a + 6 : a + 9] - self.data.xpos[self.index.tcp_body["follower"]]
        out[3] = s[a + 3] + r[1] * F[2] - r[2] * F[1]
        out[4] = s[a + 4] + r[2] * F[0] - r[0] * F[2]
        out[5] = s[a + 5] + r[0] * F[1] - r[1] * F[0]
        # The rig's pad friction acts on the tool; the tool's reaction acts on the board.
        out -= self._drag
        return out

    def _check_warnings(self) -> None:
        w = self.data.warning
        if w.number.any():
            bad = [mujoco.mjtWarning(i).name for i in np.nonzero(w.number)[0]]
            raise RuntimeError(f"{self.name}: MuJoCo warnings {bad} at t={self.t:.3f} s")

    # -- cameras ------------------------------------------------------------------------------------
    def _renderer(self, cam: CameraConfig) -> mujoco.Renderer:
        r = self._renderers.get(cam.name)
        if r is None:
            r = mujoco.Renderer(self.model, height=cam.height, width=cam.width)
            # Shadows and reflections quadruple the CPU (Mesa) render time; the task needs neither.
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            self._renderers[cam.name] = r
        return r

    def capture_frames(self) -> dict[str, np.ndarray]:
        self._check_connected()
        out = {}
        for cam in self.config.cameras:
            r = self._renderer(cam)
            r.update_scene(self.data, camera=self.index.cameras[cam.name])
            out[cam.name] = r.render().copy()
        return out

    def render_camera(self, camera: str, height: int, width: int, *, show_arms: bool = True) -> np.ndarray:
        self._check_connected()
        if camera not in self.index.cameras:
            raise ValueError(f"camera: the rig has no {camera!r} camera (configured: {sorted(self.index.cameras)})")
        key = (int(height), int(width))
        r = self._view_renderers.get(key)
        if r is None:
            r = self._view_renderers[key] = mujoco.Renderer(self.model, height=key[0], width=key[1])
        opt = mujoco.MjvOption()
        if not show_arms:
            opt.geomgroup[:] = BOARD_GEOM_GROUPS
        r.update_scene(self.data, camera=self.index.cameras[camera], scene_option=opt)
        # Shadows and reflections quadruple the CPU (Mesa) render time; the task needs neither.
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return r.render().copy()

    def camera_pose(self, camera: str) -> tuple[np.ndarray, np.ndarray, float]:
        self._check_connected()
        if camera not in self.index.cameras:
            raise ValueError(f"camera: the rig has no {camera!r} camera (configured: {sorted(self.index.cameras)})")
        i = self.index.cameras[camera]
        return self.data.cam_xpos[i].copy(), self.data.cam_xmat[i].reshape(3, 3).copy(), float(self.model.cam_fovy[i])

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
        return self.ink.remaining()

    def ink_cells(self, mark: str) -> np.ndarray:
        self._check_connected()
        if mark not in self.ink.ink:
            raise ValueError(f"mark: expected one of {list(self.ink.names)}, found {mark!r}")
        return self.ink.ink[mark].copy()

    def set_ink_cells(self, mark: str, fraction: np.ndarray | float) -> None:
        self._check_connected()
        if mark not in self.ink.ink:
            raise ValueError(f"mark: expected one of {list(self.ink.names)}, found {mark!r}")
        f = np.broadcast_to(np.asarray(fraction, dtype=float), self.ink.ink[mark].shape)
        if not np.all((f >= 0.0) & (f <= 1.0)):
            raise ValueError(f"fraction: expected ink fractions in [0, 1] for {mark!r}, found {fraction!r}")
        self.ink.ink[mark][:] = f
        self._update_ink_geoms((mark,))

    def _update_ink_geoms(self, names) -> None:
        for k in names:
            ids = self.index.ink_geoms[k].ravel()
            self.model.geom_rgba[ids] = self.ink.colors(k)

    def wipe_ink(self, normal_force: float) -> None:
        d = self.data
        b = self.index.tcp_body["follower"]
        R = self._R_board
        uvw = (d.xpos[b] - self._c_board) @ R
        x_pad = d.xmat[b].reshape(3, 3) @ self._pad_x
        axis_uv = x_pad @ R[:, :2]
        if uvw[2] > 0.01:  # not at the board: only remember where the pad is
            normal_force = 0.0
        changed = self.ink.wipe(uvw[:2], axis_uv, normal_force)
        if changed:
            self._update_ink_geoms(changed)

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
        """The 1 kHz loop. Everything per cycle works on preallocated arrays."""
        m = self.model
        self.reset_posture(program.q0, program.q0, seed=spec.seed)
        d = self.data
        dt = self.dt
        n = program.n_steps
        rng = np.random.default_rng([int(spec.seed), 0x70C])
        err = sensor_error(self.config.torque_sensor, n, dt, rng)
        tau_true = self._tau_J_true
        tau_J = np.empty(14)
        np.add(tau_true, err[0], out=tau_J)
        coupling = BilateralCoupling(self.config.coupling, self.fw_leader, self.fw_follower, dt)
        coupling.reset(d.qpos[7:14], d.qpos[0:7], tau_J[7:14], tau_J[0:7])
        coupling.set_null_posture(program.null_posture)

        sl = layout.slices()
        sample = np.zeros(layout.width)
        ix = self.index
        b_f, b_l = ix.tcp_body["follower"], ix.tcp_body["leader"]
        base_l = self._leader_base
        qpos, qvel, xpos, xquat, xmat = d.qpos, d.qvel, d.xpos, d.xquat, d.xmat
        ctrl, qfrc_applied = d.ctrl, d.qfrc_applied
        armature = m.dof_armature[:14].copy()

        s_lq, s_ldq, s_ltj, s_ltc, s_lp = (sl[f"leader.{k}"] for k in ("q", "dq", "tau_J", "tau_cmd", "pose"))
        s_fq, s_fdq, s_ftj, s_ftc, s_fp = (sl[f"follower.{k}"] for k in ("q", "dq", "tau_J", "tau_cmd", "pose"))
        tJf, tJl = sample[s_ftj], sample[s_ltj]  # views: the coupling reads last cycle's values
        tJf[:] = tau_J[0:7]
        tJl[:] = tau_J[7:14]
        ctrl_f, ctrl_l = d.ctrl[0:7], d.ctrl[7:14]
        coupling.tau_f, coupling.tau_l = ctrl_f, ctrl_l
        i_phase, i_cal = sl["phase"].start, sl["calibration_pose"].start
        s_w, s_ip, s_hk, s_hd = sl["truth.contact_wrench"], sl["truth.intent_pose"], sl["truth.hand_stiffness"], sl["truth.hand_damping"]
        i_if, s_ink = sl["truth.intended_force"].start, sl["truth.ink_remaining"]
        lp_p = slice(s_lp.start, s_lp.start + 3)
        lp_q = slice(s_lp.start + 3, s_lp.stop)
        fp_p = slice(s_fp.start, s_fp.start + 3)
        fp_q = slice(s_fp.start + 3, s_fp.stop)
        ip_p = slice(s_ip.start, s_ip.start + 3)
        ip_q = slice(s_ip.start + 3, s_ip.stop)
        wrench = np.zeros(6)

        def rows() -> tuple:
            """Per-sample rows of the program; the operator's watch may shorten them mid-session."""
            pc = np.column_stack([program.phase, program.calibration_pose]).astype(float)
            kdf = np.column_stack([program.hand_K, program.hand_D, program.intended_force])
            wxyz = np.ascontiguousarray(program.intent_pose[:, [6, 3, 4, 5]])
            return program.phase, program.calibration_pose, program.intent_pose, wxyz, pc, kdf

        phase, cal, intent, intent_wxyz, phase_cal, hand_kdf = rows()
        watch = program.watch
        if watch is not None and watch.mark_names != self.ink.names:
            raise RuntimeError(f"{self.name}: the operator watches marks {watch.mark_names}, the board has {self.ink.names}")
        ip_off = np.zeros(3)
        q_off, q_int = np.zeros(4), np.zeros(4)
        q_int_xyzw = intent[0, 3:].copy()
        # Precomputed per-sample rows of the channels that are adjacent in the layout.
        if not (i_cal == i_phase + 1 and s_hd.start == s_hk.stop and i_if == s_hd.stop):
            raise RuntimeError(f"{self.name}: unexpected channel layout {layout.channels}")
        s_pc = slice(i_phase, i_cal + 1)
        s_kdf = slice(s_hk.start, i_if + 1)
        hand = program.hand
        joint_ref, joint_vel, kp, kd = program.joint_ref, program.joint_vel_ref, program.kp, program.kd
        tmp7 = np.zeros(7)
        # Operator geometry (board frame) for the hand driver.
        R = self.scene.base_R_board
        c_board = np.asarray(self.scene.board_center, dtype=float)
        R6T = np.zeros((6, 6))
        R6T[:3, :3] = R.T
        R6T[3:, 3:] = R.T
        jac = np.zeros((6, m.nv))
        jacp, jacr = jac[:3], jac[3:]
        Jb = np.zeros((6, 7))
        p_b = np.zeros(3)
        n_depth = R[:, 2].copy()
        n0, n1, n2 = (float(x) for x in n_depth)

        ink_every = self.ink_update_every
        sensor_adr = ix.contact_sensor_adr
        sensordata = d.sensordata
        cams = list(self.config.cameras) if spec.cameras else []
        next_frame = 0.0
        frame_dt = 1.0 / spec.camera_hz if cams else np.inf
        n_frames = {c.name: 0 for c in cams}
        for c in cams:
            self._renderer(c)
        last_phase = None
        max_force = 0.0
        ink_left = self.ink.remaining()
        write_state = sink.write_state
        null_every = 10
        fn = 0.0

        for k in range(n):
            if k >= n:  # the operator ended the session early
                break
            t = k * dt
            ph = phase[k]
            if ph != last_phase:
                payload = {"phase": Phase(int(ph)).name.lower(), "value": int(ph)}
                if cal[k] >= 0:
                    payload["calibration_pose"] = int(cal[k])
                sink.write_event(t, "phase", payload)
                last_phase = ph
            # state k (kinematics from mj_step1)
            ql, dql, qf, dqf = qpos[7:14], qvel[7:14], qpos[0:7], qvel[0:7]
            sample[s_lq] = ql
            sample[s_ldq] = dql
            sample[s_fq] = qf
            sample[s_fdq] = dqf
            sample[lp_p] = xpos[b_l]
            sample[lp_p] -= base_l
            sample[lp_q] = xquat[b_l][_XYZW]
            sample[fp_p] = xpos[b_f]
            sample[fp_q] = xquat[b_f][_XYZW]

            # leader driver
            if hand is not None:
                mujoco.mj_jacBody(m, d, jacp, jacr, b_l)
                np.matmul(R6T, jac[:, 7:14], out=Jb)
                np.subtract(xpos[b_l], base_l, out=p_b)
                p_b -= c_board
                pb = R.T @ p_b
                np.subtract(xpos[b_f], c_board, out=p_b)
                F = hand.wrench(k, pb, xmat[b_l].reshape(3, 3), Jb @ dql, R.T @ p_b)
                qfrc_applied[7:14] = Jb.T @ F
                if k % null_every == 0:
                    coupling.update_null_projector(jac[:, 7:14])
                sample[s_ip] = intent[k]
                if k % 10 == 0:  # the recorded hand equilibrium (plan + the operator's offsets)
                    dp, dr = hand.equilibrium_offset()
                    ip_off = R @ dp
                    rv = R @ dr
                    ang = float(np.sqrt(rv @ rv))
                    mujoco.mju_axisAngle2Quat(q_off, rv / ang if ang > 0 else np.array([1.0, 0.0, 0.0]), ang)
                    mujoco.mju_mulQuat(q_int, q_off, intent_wxyz[k])
                    q_int_xyzw[:] = q_int[_XYZW]
                sample[ip_p] += ip_off
                sample[ip_q] = q_int_xyzw
            else:
                np.subtract(joint_ref[k], ql, out=tmp7)
                tmp7 *= kp
                qfrc_applied[7:14] = tmp7
                np.subtract(joint_vel[k], dql, out=tmp7)
                tmp7 *= kd
                qfrc_applied[7:14] += tmp7
                sample[s_ip] = intent[k]

            # coupling, from the torques measured last cycle
            coupling.update_tau_ext(ql, tJl, qf, tJf)
            coupling.compute(ql, dql, qf, dqf)  # writes straight into ctrl (clamped by MuJoCo)
            sample[s_ftc] = ctrl_f
            sample[s_ltc] = ctrl_l
            if fn > 0.0 or self._drag_on:
                self._pad_friction(fn)

            mujoco.mj_step2(m, d)

            # measured torques at state k
            np.multiply(armature, d.qacc[:14], out=tau_true)
            np.subtract(d.qfrc_actuator[:14], tau_true, out=tau_true)
            e_k = err[k]
            np.add(tau_true[0:7], e_k[0:7], out=tJf)  # measured torques, straight into the sample
            np.add(tau_true[7:14], e_k[7:14], out=tJl)
            s0, s1, s2 = sensordata[sensor_adr], sensordata[sensor_adr + 1], sensordata[sensor_adr + 2]
            if s0 != 0.0 or s1 != 0.0 or s2 != 0.0:
                self._contact_wrench(wrench)
                fn = -(s0 * n0 + s1 * n1 + s2 * n2)
                if fn > max_force:
                    max_force = fn
            else:
                np.negative(self._drag, out=wrench)
                fn = 0.0
            sample[s_w] = wrench
            if k % ink_every == 0:
                self.wipe_ink(fn)
                ink_left = self.ink.remaining()
                if watch is not None and watch(k, ink_left):
                    n = program.n_steps
                    phase, cal, intent, intent_wxyz, phase_cal, hand_kdf = rows()
            sample[s_ink] = ink_left
            sample[s_pc] = phase_cal[k]
            sample[s_kdf] = hand_kdf[k]
            write_state(t, sample)
            if t + 1e-9 >= next_frame:
                for c in cams:
                    r = self._renderers[c.name]
                    r.update_scene(d, camera=ix.cameras[c.name])
                    sink.write_frame(c.name, t, r.render())
                    n_frames[c.name] += 1
                next_frame += frame_dt
            if k % 100 == 0:
                self._check_warnings()
            mujoco.mj_step1(m, d)
        self._check_warnings()
        self._tau_J = np.concatenate([tJf, tJl])
        self._tau_cmd[:] = ctrl[:14]
        self._normal_force = fn
        self._wrench_last[:] = wrench
        self.t = n * dt
        qfrc_applied[:] = 0.0
        result = None
        if watch is not None:  # the demonstration's own outcome, as the file's last event
            result = watch.result(self.ink.remaining())
            sink.write_event((n - 1) * dt, "demonstration_result", result)
        return {"frames": n_frames, "max_force": max_force, "demonstration": result}
