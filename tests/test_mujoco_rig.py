"""The MuJoCo bilateral FR3 rig: model, physics truth, sensing convention, sessions, contract."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from compliance.robot_model import Fr3Model
from compliance.session import STATE_CHANNELS, TRUTH_CHANNELS, Phase, SessionSpec
from hardware.mujoco_fr3 import MujocoRig, MujocoRigConfig
from hardware.mujoco_fr3.ink import InkBoard
from hardware.mujoco_fr3.scene import ModelMismatch, SceneConfig, build_model
from hardware.mujoco_fr3.sessions import payload_regressor
from hardware.mujoco_fr3.torque_sensor import TorqueSensorConfig
from hardware.rig import CameraConfig

NOISE_FREE = TorqueSensorConfig((0.0,) * 7, (0.0,) * 7)


class MemorySink:
    """Collects a session in memory (what the MCAP writer would store)."""

    def __init__(self, metadata, layout) -> None:
        self.metadata = metadata
        self.layout = layout
        self.t: list[float] = []
        self.rows: list[np.ndarray] = []
        self.events: list[tuple[float, str, dict]] = []
        self.frames: list[tuple[str, float, tuple]] = []

    def write_state(self, t, sample) -> None:
        self.t.append(t)
        self.rows.append(np.array(sample, copy=True))

    def write_frame(self, camera, t, rgb) -> None:
        assert rgb.dtype == np.uint8
        self.frames.append((camera, t, rgb.shape))

    def write_event(self, t, name, payload) -> None:
        self.events.append((t, name, payload))

    def channels(self) -> dict[str, np.ndarray]:
        X = np.array(self.rows)
        return {k: X[:, s] for k, s in self.layout.slices().items()}


def record(rig: MujocoRig, spec: SessionSpec) -> tuple[MemorySink, dict]:
    sinks = []

    def open_sink(metadata, layout):
        sinks.append(MemorySink(metadata, layout))
        return sinks[-1]

    summary = rig.record_session(spec, open_sink)
    assert len(sinks) == 1
    return sinks[0], summary


def demo_spec(manner: str, seed: int = 3, duration: float = 13.0) -> SessionSpec:
    return SessionSpec(
        f"demo-{manner}-{seed}", "demonstration", seed=seed, duration_s=duration, operator="op1",
        referent="left", manner=manner, cameras=False,
    )


@pytest.fixture(scope="module")
def rig():
    r = MujocoRig(MujocoRigConfig(cameras=[]))
    r.connect()
    yield r
    r.disconnect()


@pytest.fixture(scope="module")
def demos(rig):
    return {m: record(rig, demo_spec(m)) for m in ("normally", "firmly")}


def _board_axes(rig):
    return rig.scene.base_R_board


# -- model -------------------------------------------------------------------------------------------
def test_model_compiles_and_steps_without_warnings():
    model, index = build_model(SceneConfig(), ModelMismatch.sample(3), [CameraConfig("scene", 64, 48)])
    data = mujoco.MjData(model)
    data.qpos[:14] = np.tile([0.0, -0.3, 0.0, -2.0, 0.0, 2.4, -0.78], 2)
    for _ in range(500):
        mujoco.mj_step(model, data)
    assert model.opt.timestep == 0.001
    assert model.nu == 14 and model.nv == 14
    assert np.all(data.warning.number == 0), data.warning.number
    assert np.all(np.isfinite(data.qpos))
    # every arm joint compensates gravity through its actuator
    assert np.all(model.jnt_actgravcomp[:14] == 1)


def test_mismatch_parts_remove_exactly_their_part():
    full = ModelMismatch.sample(3)
    no_inertials = full.only(("viscous", "coulomb"))
    assert np.all(no_inertials.mass_scale == 1.0) and np.all(no_inertials.com_shift == 0.0)
    assert np.array_equal(no_inertials.viscous, full.viscous) and np.array_equal(no_inertials.coulomb, full.coulomb)
    no_coulomb = full.only(("inertials", "viscous"))
    assert np.all(no_coulomb.coulomb == 0.0) and np.array_equal(no_coulomb.mass_scale, full.mass_scale)
    assert np.array_equal(no_coulomb.viscous, full.viscous) and not np.all(full.coulomb == 0.0)
    model, _ = build_model(SceneConfig(), no_coulomb, [])
    assert np.all(model.dof_frictionloss[:14] == 0.0) and np.allclose(model.dof_damping[:7], full.viscous[0])
    with pytest.raises(ValueError, match="mismatch_parts.*masses"):
        MujocoRigConfig(cameras=[], mismatch_parts=("masses",))
    rig_ = MujocoRig(MujocoRigConfig(cameras=[], mismatch_parts=("coulomb",)))
    assert rig_.settings.description["model_mismatch"]["parts"] == ["coulomb"]
    assert np.all(rig_.mismatch.mass_scale == 1.0) and np.array_equal(rig_.mismatch.coulomb, ModelMismatch.sample(7).coulomb)


def test_simulated_kinematics_match_the_nominal_model():
    rig_ = MujocoRig(MujocoRigConfig(cameras=[]))
    rig_.connect()
    fr3 = Fr3Model(rig_.tcp_offset)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = fr3.q_lower + 0.1 + rng.random(7) * (fr3.q_upper - fr3.q_lower - 0.2)
        rig_.reset_posture(q, q)
        s = rig_.read_state()
        T = fr3.tcp_transform(q)
        for arm in (s.follower, s.leader):
            np.testing.assert_allclose(arm.pose[:3], T[:3, 3], atol=1e-9)
            R = pin.Quaternion(arm.pose[6], *arm.pose[3:6]).toRotationMatrix()
            np.testing.assert_allclose(R, T[:3, :3], atol=1e-9)


def test_gravity_compensation_holds_both_arms_still(rig):
    q0 = rig.postures.start
    rig.reset_posture(q0, q0)
    for _ in range(1000):
        rig.send_torques(np.zeros(7), np.zeros(7))
        rig.step()
    s = rig.read_state()
    drift = max(np.abs(s.leader.q - q0).max(), np.abs(s.follower.q - q0).max())
    print(f"gravity compensation: joint drift after 1 s at zero torque = {drift:.2e} rad")
    assert drift < 1e-4


# -- sensing convention ------------------------------------------------------------------------------
def _payload_model(rig: MujocoRig) -> tuple[pin.Model, pin.Data, int]:
    """Nominal links plus the true eraser inertia on joint 7: the simulator without mismatch."""
    fr3 = Fr3Model(rig.tcp_offset)
    model = fr3.model.copy()
    er = rig.scene.eraser
    flange = model.frames[fr3.flange_frame_id]
    c, s = np.cos(np.deg2rad(er.yaw_deg)), np.sin(np.deg2rad(er.yaw_deg))
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    I_com = R @ np.diag(er.inertia_diag()) @ R.T
    inertia = pin.Inertia(er.mass, flange.placement.act(np.asarray(er.com_flange)), flange.placement.rotation @ I_com @ flange.placement.rotation.T)
    model.appendBodyToJoint(flange.parentJoint, inertia, pin.SE3.Identity())
    return model, model.createData(), fr3.tcp_frame_id


def test_torque_sensing_convention_against_the_true_contact_wrench():
    """tau_J = g + M qdd + C dq + J^T f_tool_on_env, with f the simulator's true contact wrench."""
    rig_ = MujocoRig(MujocoRigConfig(cameras=[], model_mismatch=False, torque_sensor=NOISE_FREE))
    rig_.connect()
    from hardware.mujoco_fr3.sessions import solve_ik, tcp_target

    sc = rig_.scene
    fr3 = rig_.fr3
    q_air = solve_ik(fr3, tcp_target(sc, np.array([-0.1, 0.0, 0.003])), rig_.postures.null, rig_.postures.null)
    q_in = solve_ik(fr3, tcp_target(sc, np.array([-0.1, 0.0, -0.01])), q_air, q_air)
    rig_.reset_posture(q_air, q_air)
    K = np.array([600.0, 600, 600, 600, 250, 150, 50])
    D = np.array([30.0, 30, 30, 30, 10, 10, 5])
    model, data, tcp = _payload_model(rig_)
    checked = 0
    for k in range(1500):
        s = rig_.read_state()
        goal = q_air + min(1.0, k / 500) * (q_in - q_air)
        tau = K * (goal - s.follower.q) - D * s.follower.dq
        rig_.send_torques(np.zeros(7), tau)
        rig_.step()
        if k >= 800 and k % 50 == 0:
            f = rig_.true_contact_wrench()
            assert -f[:3] @ sc.base_R_board[:, 2] > 5.0  # pressing into the board
            qacc = rig_.data.qacc[:7].copy()
            tau_model = pin.rnea(model, data, s.follower.q, s.follower.dq, qacc)
            J = pin.computeFrameJacobian(model, data, s.follower.q, tcp, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            tau_J = rig_.true_joint_torque()[:7]
            np.testing.assert_allclose(tau_J, tau_model + J.T @ f, atol=2e-3)
            # the leader (no contact, no payload) obeys the same law
            tau_l = pin.rnea(Fr3Model(rig_.tcp_offset).model, Fr3Model(rig_.tcp_offset).data, s.leader.q, s.leader.dq, rig_.data.qacc[7:14].copy())
            np.testing.assert_allclose(rig_.true_joint_torque()[7:], tau_l, atol=2e-3)
            checked += 1
    assert checked == 14


def test_static_calibration_recovers_the_payload_without_noise_or_mismatch():
    rig_ = MujocoRig(MujocoRigConfig(cameras=[], model_mismatch=False, torque_sensor=NOISE_FREE))
    rig_.connect()
    spec = SessionSpec("cal", "static_calibration", seed=4, cameras=False)
    sink, _ = record(rig_, spec)
    ch = sink.channels()
    cal = ch["calibration_pose"][:, 0]
    assert sorted(set(cal.astype(int))) == list(range(-1, 15))
    assert np.all(ch["phase"][cal >= 0, 0] == Phase.STILL)
    assert np.all(ch["phase"][cal < 0, 0] == Phase.MOVING)
    flange = Fr3Model(0.0)
    A, y = [], []
    for i in range(15):
        idx = np.nonzero(cal == i)[0][1000:]  # the second half of the 2 s hold
        q = ch["follower.q"][idx].mean(axis=0)
        assert np.abs(ch["follower.dq"][idx]).max() < 0.01  # actually still
        A.append(payload_regressor(flange, q))
        y.append(ch["follower.tau_J"][idx].mean(axis=0) - flange.gravity(q))
    x = np.linalg.lstsq(np.concatenate(A), np.concatenate(y), rcond=None)[0]
    truth = rig_.settings.simulator_truth.payload
    assert x[0] == pytest.approx(truth.mass_kg, abs=0.01)
    np.testing.assert_allclose(x[1:] / x[0], truth.com_flange_m, atol=3e-3)


# -- sessions: tracking, contact, labels, ink ---------------------------------------------------------
def test_free_space_follower_tracks_leader(rig):
    sink, _ = record(rig, SessionSpec("sweep", "free_space_sweep", seed=2, duration_s=8.0, speed="slow", cameras=False))
    ch = sink.channels()
    e = np.linalg.norm(ch["leader.pose"][:, :3] - ch["follower.pose"][:, :3], axis=1)
    rms, mx = 1000 * np.sqrt(np.mean(e**2)), 1000 * e.max()
    print(f"free-space tracking (slow sweep): RMS {rms:.1f} mm, max {mx:.1f} mm")
    assert rms < 15.0 and mx < 40.0
    assert np.all(ch["truth.contact_wrench"] == 0.0)  # never touches the board
    assert np.abs(ch["follower.dq"]).max() > 0.2  # it did move


def test_contact_force_follows_the_operators_intent(demos, rig):
    n = _board_axes(rig)[:, 2]
    for manner, (sink, _) in demos.items():
        ch = sink.channels()
        wiping = ch["phase"][:, 0] == Phase.WIPING
        fn = -ch["truth.contact_wrench"][:, :3] @ n
        intended = ch["truth.intended_force"][:, 0]
        print(f"{manner}: normal force while wiping {fn[wiping].mean():.2f} N (std {fn[wiping].std():.2f}), intended {intended[wiping].mean():.2f} N")
        assert np.mean(fn[wiping] > 0.0) > 0.995  # continuous contact, no chatter
        assert fn[wiping].mean() == pytest.approx(intended[wiping].mean(), rel=0.2)
        assert fn.max() < 40.0  # never a protective stop
    f_normally = -demos["normally"][0].channels()["truth.contact_wrench"][:, :3] @ n
    f_firmly = -demos["firmly"][0].channels()["truth.contact_wrench"][:, :3] @ n
    assert f_firmly.max() > f_normally.max()


def _in_plane_label(ch, R, axis: int) -> float:
    """Least-squares k = f/e on the wiping samples along board axis ``axis`` (0 = stroke)."""
    wiping = ch["phase"][:, 0] == Phase.WIPING
    e = (ch["leader.pose"][wiping, :3] - ch["follower.pose"][wiping, :3]) @ R[:, axis]
    f = ch["truth.contact_wrench"][wiping, :3] @ R[:, axis]
    if axis == 2:  # pressing: force and deflection both along -n
        e, f = -e, -f
    return float(e @ f / (e @ e))


def test_stiffness_labels_in_bounds_and_firmly_stiffer_in_plane(demos, rig):
    R = _board_axes(rig)
    k = {m: [_in_plane_label(s.channels(), R, a) for a in (0, 2)] for m, (s, _) in demos.items()}
    print(f"k = f/e (stroke, normal) N/m: normally {k['normally']}, firmly {k['firmly']}")
    for m in k:
        assert all(50.0 <= x <= 1500.0 for x in k[m]), k
    assert k["firmly"][0] > 1.1 * k["normally"][0]


def test_ink_is_wiped_from_the_instructed_mark_only(demos):
    for manner, (sink, summary) in demos.items():
        ink = sink.channels()["truth.ink_remaining"]
        assert ink[0].tolist() == [1.0, 1.0]
        assert ink[-1, 0] < 0.8  # left mark partly wiped in this short demonstration
        assert ink[-1, 1] == 1.0  # right mark untouched
        assert np.all(np.diff(ink[:, 0]) <= 0.0)
        assert summary["ink_remaining"] == pytest.approx(ink[-1].tolist())
    assert demos["firmly"][0].channels()["truth.ink_remaining"][-1, 0] < demos["normally"][0].channels()["truth.ink_remaining"][-1, 0]


def test_ink_removed_only_under_a_pressing_pad():
    cells = {"m": np.stack(np.meshgrid(np.arange(10) * 0.01, np.arange(4) * 0.01, indexing="xy"), axis=-1)}
    ink = InkBoard(cells, {"m": (1.0, 0.0, 0.0, 1.0)}, pad_size=(0.02, 0.1), rate=0.5)
    ink.wipe(np.array([0.0, 0.015]), np.array([1.0, 0.0]), 5.0)  # first call only places the pad
    ink.wipe(np.array([0.02, 0.015]), np.array([1.0, 0.0]), 5.0)  # slid 2 cm pressing 5 N
    left = ink.ink["m"].reshape(4, 10)
    under = np.abs(cells["m"][..., 0] - 0.02) <= 0.01
    np.testing.assert_allclose(left[under], np.exp(-0.5 * 5.0 * 0.02))
    np.testing.assert_allclose(left[~under], 1.0)
    before = ink.ink["m"].copy()
    ink.wipe(np.array([0.06, 0.015]), np.array([1.0, 0.0]), 0.0)  # lifted: slides, removes nothing
    ink.wipe(np.array([0.08, 0.015]), np.array([1.0, 0.0]), 0.0)
    np.testing.assert_array_equal(ink.ink["m"], before)
    assert ink.remaining()[0] == pytest.approx(before.mean())


def test_demonstration_starts_with_a_still_hold_and_logs_phases(demos):
    sink, _ = demos["normally"]
    ch = sink.channels()
    phase = ch["phase"][:, 0]
    assert np.all(phase[:1000] == Phase.HOLD)
    assert np.abs(ch["follower.dq"][:1000]).max() < 1e-2
    order = [p for i, p in enumerate(phase) if i == 0 or p != phase[i - 1]]
    assert order == [Phase.HOLD, Phase.APPROACH, Phase.PRE_CONTACT, Phase.CONTACT, Phase.WIPING, Phase.RETRACT]
    assert [e[2]["value"] for e in sink.events if e[1] == "phase"] == [int(p) for p in order]
    # hand impedance recorded in the bounds a person can produce, stiffer in contact
    K = ch["truth.hand_stiffness"]
    assert np.all(K[:, :3] > 50.0) and np.all(K[:, :3] < 3000.0)
    assert K[phase == Phase.WIPING, 0].mean() > K[phase == Phase.APPROACH, 0].mean()


def test_layout_metadata_and_settings(demos, rig):
    sink, _ = demos["firmly"]
    assert [n for n, _ in sink.layout.channels] == list(STATE_CHANNELS) + list(TRUTH_CHANNELS)
    md = sink.metadata
    assert md.rig == rig.settings
    json.dumps(md.to_record())
    assert md.spec.manner == "firmly"
    ch = sink.channels()
    assert sink.t[1] - sink.t[0] == pytest.approx(0.001)
    np.testing.assert_allclose(np.linalg.norm(ch["leader.pose"][:, 3:], axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(ch["truth.intent_pose"][:, 3:], axis=1), 1.0, atol=1e-6)
    st = rig.settings
    assert st.kind == "mujoco_fr3" and st.control_hz == 1000.0
    assert st.tcp_offset_m == pytest.approx(rig.scene.eraser.adapter_length + rig.scene.eraser.block_height)
    assert st.simulator_truth.payload.mass_kg == rig.scene.eraser.mass
    np.testing.assert_allclose(st.simulator_truth.board_rotation, rig.scene.base_R_board)
    assert st.simulator_truth.mismatch_seed == rig.config.mismatch_seed
    assert st.coupling.K_q == (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)
    assert set(st.description["scene"]["ink_marks_uv"]) == {"left", "right"}
    assert type(st).from_dict(json.loads(json.dumps(st.to_dict()))) == st


def test_recording_is_deterministic_for_a_seed(rig):
    a, _ = record(rig, demo_spec("normally", seed=11, duration=12.0))
    b, _ = record(rig, demo_spec("normally", seed=11, duration=12.0))
    c, _ = record(rig, demo_spec("normally", seed=12, duration=12.0))
    A, B, C = (np.array(x.rows) for x in (a, b, c))
    assert A.shape == B.shape
    assert np.array_equal(A, B)
    assert not np.array_equal(A, C)
    assert a.events == b.events


def test_sweep_speeds_differ(rig):
    slow, _ = record(rig, SessionSpec("s", "free_space_sweep", seed=5, duration_s=6.0, speed="slow", cameras=False))
    fast, _ = record(rig, SessionSpec("f", "free_space_sweep", seed=5, duration_s=6.0, speed="fast", cameras=False))
    v_slow = np.sqrt(np.mean(slow.channels()["follower.dq"] ** 2))
    v_fast = np.sqrt(np.mean(fast.channels()["follower.dq"] ** 2))
    assert v_fast > 1.5 * v_slow
    with pytest.raises(ValueError, match="speed"):
        record(rig, SessionSpec("x", "free_space_sweep", seed=5, duration_s=6.0, speed="medium", cameras=False))


# -- contract ---------------------------------------------------------------------------------------
def test_contract_features_while_disconnected_and_errors_when_not_connected():
    rig_ = MujocoRig(MujocoRigConfig(cameras=[CameraConfig("scene", 96, 64), CameraConfig("wrist")]))
    assert not rig_.is_connected
    assert rig_.state_features == STATE_CHANNELS
    assert rig_.camera_features == {"scene": (64, 96, 3), "wrist": (224, 224, 3)}
    assert [(c.name, c.width, c.height) for c in rig_.settings.cameras] == [("scene", 96, 64), ("wrist", 224, 224)]
    json.dumps(rig_.settings.to_dict())
    spec = SessionSpec("x", "free_space_sweep", seed=0, duration_s=5.0, cameras=False)
    for call in (rig_.read_state, rig_.step, rig_.capture_frames, lambda: rig_.send_torques(np.zeros(7), np.zeros(7)),
                 lambda: rig_.record_session(spec, MemorySink)):
        with pytest.raises(RuntimeError, match="not connected"):
            call()


def test_contract_validates_inputs(rig):
    with pytest.raises(ValueError, match="leader"):
        rig.send_torques(np.zeros(6), np.zeros(7))
    with pytest.raises(ValueError, match="follower"):
        rig.send_torques(np.zeros(7), np.full(7, np.nan))
    with pytest.raises(ValueError, match="control_hz"):
        MujocoRigConfig(control_hz=500.0)
    with pytest.raises(ValueError, match="cameras"):
        MujocoRigConfig(cameras=[CameraConfig("ceiling")])
    with pytest.raises(ValueError, match="duration_s"):
        record(rig, SessionSpec("d", "demonstration", seed=0, duration_s=5.0, operator="op0", referent="left", manner="normally", cameras=False))


def test_cameras_render_scene_and_wrist():
    try:
        rig_ = MujocoRig(MujocoRigConfig(cameras=[CameraConfig("scene", 64, 48), CameraConfig("wrist", 32, 32)]))
        rig_.connect()
        frames = rig_.capture_frames()
    except Exception as exc:  # pragma: no cover - machines without EGL/OSMesa
        pytest.skip(f"offscreen rendering unavailable: {exc}")
    assert frames["scene"].shape == (48, 64, 3) and frames["scene"].dtype == np.uint8
    assert frames["wrist"].shape == (32, 32, 3)
    assert frames["scene"].std() > 5.0  # not a blank image
    sink, summary = record(rig_, SessionSpec("c", "free_space_sweep", seed=0, duration_s=5.0, cameras=True, camera_hz=4.0))
    assert summary["frames"] == {"scene": 20, "wrist": 20}
    assert [f[0] for f in sink.frames[:2]] == ["scene", "wrist"]
    rig_.disconnect()


def test_hidden_leader_meshes_change_no_session_camera_pixel():
    """The leader's visual meshes are out of every session camera's view: drawing them changes no
    pixel (at the start posture and in contact), so hiding them only saves render time."""
    from hardware.mujoco_fr3.scene import LEADER_VISUAL_GROUP

    try:
        rig_ = MujocoRig(MujocoRigConfig(cameras=[CameraConfig("scene", 96, 96), CameraConfig("wrist", 96, 96)]))
        rig_.connect()
    except Exception as exc:  # pragma: no cover - machines without EGL/OSMesa
        pytest.skip(f"offscreen rendering unavailable: {exc}")
    m = rig_.model
    leader = [i for i in range(m.ngeom) if m.body(m.geom_bodyid[i]).name.startswith("leader/")
              and m.geom_group[i] == LEADER_VISUAL_GROUP]
    assert len(leader) >= 8 and all(m.geom_type[i] == mujoco.mjtGeom.mjGEOM_MESH for i in leader)
    renderer = mujoco.Renderer(m, 96, 96)
    shown, hidden = mujoco.MjvOption(), mujoco.MjvOption()
    shown.geomgroup[LEADER_VISUAL_GROUP] = 1
    assert hidden.geomgroup[LEADER_VISUAL_GROUP] == 0  # MuJoCo's default hides it
    for q in (rig_.postures.start, rig_.postures.null):
        rig_.reset_posture(q, q, seed=0)
        for cam in range(m.ncam):
            imgs = []
            for opt in (shown, hidden):
                renderer.update_scene(rig_.data, camera=cam, scene_option=opt)
                imgs.append(renderer.render().copy())
            assert np.array_equal(imgs[0], imgs[1]), m.camera(cam).name
    renderer.close()
    rig_.disconnect()
