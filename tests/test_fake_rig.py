"""FakeRig: the BilateralRig contract, determinism, and the physical conventions of its signals."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from compliance.robot_model import Q_HOME, Fr3Model
from compliance.session import STATE_CHANNELS, Phase, SessionKind, SessionSpec
from hardware.fake import D_Q, K_Q, FakeRig, FakeRigConfig, MemorySink
from hardware.recording import mcap_sink_factory, read_session
from hardware.rig import BilateralRig, CameraConfig, RigConfig

DEMO = dict(operator="op1", referent="left", manner="firmly")


def _record(spec: SessionSpec, seed: int = 0, **cfg) -> tuple[MemorySink, dict]:
    rig = FakeRig(FakeRigConfig(seed=seed, **cfg))
    rig.connect()
    sink = MemorySink()
    summary = rig.record_session(spec, sink)
    return sink, summary


@pytest.fixture(scope="module")
def demo():
    spec = SessionSpec("d", SessionKind.DEMONSTRATION, seed=5, duration_s=5.0, cameras=False, **DEMO)
    sink, _ = _record(spec, seed=1)
    return sink.to_recording()


def test_contract_lifecycle_and_io():
    rig = FakeRig()
    assert isinstance(rig, BilateralRig)
    assert rig.state_features == STATE_CHANNELS
    assert rig.camera_features == {"scene": (224, 224, 3), "wrist": (224, 224, 3)}
    with pytest.raises(RuntimeError, match="fake: not connected"):
        rig.read_state()
    with rig:
        s = rig.read_state()
        assert s.t == 0.0
        for arm in (s.leader, s.follower):
            assert arm.q.shape == arm.dq.shape == arm.tau_J.shape == arm.tau_cmd.shape == (7,)
            assert arm.pose.shape == (7,)
            np.testing.assert_allclose(np.linalg.norm(arm.pose[3:]), 1.0, atol=1e-12)
        np.testing.assert_array_equal(s.leader.q, Q_HOME)
        with pytest.raises(ValueError, match=r"follower torques: expected shape \(7,\), found \(6,\)"):
            rig.send_torques(np.zeros(7), np.zeros(6))
        with pytest.raises(ValueError, match="leader torques: expected finite values"):
            rig.send_torques(np.full(7, np.nan), np.zeros(7))
        rig.send_torques(np.ones(7), 2 * np.ones(7))
        rig.step()
        s2 = rig.read_state()
        assert s2.t == pytest.approx(0.001)
        np.testing.assert_array_equal(s2.leader.tau_cmd, np.ones(7))
        np.testing.assert_array_equal(s2.follower.tau_cmd, 2 * np.ones(7))
        frames = rig.capture_frames()
        assert {k: (v.shape, v.dtype) for k, v in frames.items()} == {
            "scene": ((224, 224, 3), np.uint8),
            "wrist": ((224, 224, 3), np.uint8),
        }
        assert frames["scene"].std() > 10  # a gradient, not a blank image
    assert not rig.is_connected
    plain = FakeRig(RigConfig(cameras=[CameraConfig("scene", 32, 24)]))
    assert isinstance(plain.config, FakeRigConfig) and plain.camera_features == {"scene": (24, 32, 3)}
    with plain:
        assert plain.capture_frames()["scene"].shape == (24, 32, 3)
    with pytest.raises(ValueError, match="follower_time_constant_s: expected > 0"):
        FakeRigConfig(follower_time_constant_s=0.0)


def test_deterministic_for_a_seed():
    spec = SessionSpec("s", SessionKind.FREE_SPACE_SWEEP, seed=3, duration_s=1.0, speed="fast")
    a, _ = _record(spec, seed=2)
    b, _ = _record(spec, seed=2)
    c, _ = _record(SessionSpec("s", SessionKind.FREE_SPACE_SWEEP, seed=4, duration_s=1.0, speed="fast"), seed=2)
    assert np.array_equal(np.array(a.samples), np.array(b.samples))
    assert all(np.array_equal(fa, fb) for (_, fa), (_, fb) in zip(a.frames["scene"], b.frames["scene"]))
    assert not np.array_equal(np.array(a.samples), np.array(c.samples))


def test_follower_is_a_first_order_lag_and_velocities_are_consistent(demo):
    cfg = FakeRigConfig()
    alpha = 1.0 - np.exp(-0.001 / cfg.follower_time_constant_s)
    ql, qf = demo["leader.q"], demo["follower.q"]
    np.testing.assert_allclose(qf[1:] - qf[:-1], alpha * (ql[1:] - qf[:-1]), atol=1e-13)
    np.testing.assert_allclose(demo["follower.dq"][1:], (qf[1:] - qf[:-1]) / 0.001, atol=1e-9)
    # Leader velocity is the analytic derivative of its path (central differences agree).
    fd = (ql[2:] - ql[:-2]) / 0.002
    assert np.abs(fd - demo["leader.dq"][1:-1]).max() < 0.03 * max(1.0, np.abs(fd).max())


def test_poses_are_the_nominal_forward_kinematics(demo):
    model = Fr3Model(0.0)
    for i in (0, 1777, 4999):
        for arm in ("leader", "follower"):
            T = model.tcp_transform(demo[f"{arm}.q"][i])
            pose = demo[f"{arm}.pose"][i]
            np.testing.assert_allclose(pose[:3], T[:3, 3], atol=1e-12)
            R = pin.Quaternion(pose[6], *pose[3:6]).toRotationMatrix()
            np.testing.assert_allclose(R, T[:3, :3], atol=1e-12)


def test_torque_sensing_convention(demo):
    """tau_J - g(q) is white noise off contact, J^T f_tool_on_env in contact (f along -z)."""
    model = Fr3Model(0.0)
    cfg = FakeRigConfig()
    phase = demo["phase"][:, 0]
    free = np.flatnonzero(phase == Phase.HOLD)
    res = np.array([demo["leader.tau_J"][i] - model.gravity(demo["leader.q"][i]) for i in free])
    assert abs(res.std() / cfg.tau_noise_std - 1) < 0.05
    assert np.abs(res.mean(0)).max() < 4 * cfg.tau_noise_std / np.sqrt(len(free))
    wipe = np.flatnonzero(phase == Phase.WIPING)[::50]
    f_hat = []
    for i in wipe:
        q = demo["follower.q"][i]
        r = demo["follower.tau_J"][i] - model.gravity(q)
        f_hat.append(np.linalg.lstsq(model.tcp_jacobian(q).T, r, rcond=None)[0])
    f_hat = np.array(f_hat)
    np.testing.assert_allclose(f_hat[:, 2].mean(), -cfg.contact_force_n["firmly"], atol=0.3)
    # Friction: tangential, bounded by mu * N.
    assert np.linalg.norm(f_hat[:, :2], axis=1).max() < cfg.friction_coefficient * 12.0 + 1.0


def test_bilateral_coupling_commands(demo):
    model = Fr3Model(0.0)
    for i in (100, 3000):
        ext_l = demo["leader.tau_J"][i - 1] - model.gravity(demo["leader.q"][i - 1])
        ext_f = demo["follower.tau_J"][i - 1] - model.gravity(demo["follower.q"][i - 1])
        expected_f = K_Q * (demo["leader.q"][i - 1] - demo["follower.q"][i - 1]) - D_Q * demo["follower.dq"][i - 1] + ext_l
        np.testing.assert_allclose(demo["follower.tau_cmd"][i], expected_f, atol=1e-9)
        np.testing.assert_allclose(demo["leader.tau_cmd"][i], -ext_f, atol=1e-9)


def test_demonstration_phases_and_events(demo):
    phase = demo["phase"][:, 0]
    order = [int(p) for p in phase[np.r_[0, np.flatnonzero(np.diff(phase)) + 1]]]
    assert order == [Phase.HOLD, Phase.APPROACH, Phase.PRE_CONTACT, Phase.CONTACT, Phase.WIPING, Phase.RETRACT]
    assert [e[2]["phase"] for e in demo.events] == [Phase(p).name for p in order]
    hold = demo["leader.q"][phase == Phase.HOLD]
    np.testing.assert_array_equal(hold, np.broadcast_to(Q_HOME, hold.shape))
    np.testing.assert_allclose(demo["leader.q"][-1], Q_HOME, atol=1e-8)  # retracted home (last cycle 1 ms short)
    assert np.all(demo["calibration_pose"] == -1)
    with pytest.raises(ValueError, match=r"duration_s: expected >= 0\.45 s for a demonstration, found 0\.3"):
        FakeRig().plan(SessionSpec("x", SessionKind.DEMONSTRATION, seed=0, duration_s=0.3, **DEMO))


def test_short_demonstration_scales_every_phase():
    prog = FakeRig().plan(SessionSpec("x", SessionKind.DEMONSTRATION, seed=0, duration_s=2.25, **DEMO))
    counts = {Phase(int(p)): int(n) for p, n in zip(*np.unique(prog.phase, return_counts=True))}
    # Half the nominal 4.5 s program: HOLD 1 -> 0.5 s, ..., WIPING 0.5 -> 0.25 s.
    assert counts == {Phase.HOLD: 500, Phase.APPROACH: 500, Phase.PRE_CONTACT: 250,
                      Phase.CONTACT: 250, Phase.WIPING: 250, Phase.RETRACT: 500}
    assert prog.contact_force.max() == FakeRigConfig().contact_force_n["firmly"]


def test_static_calibration_holds_fifteen_poses():
    rig = FakeRig(FakeRigConfig(seed=0))
    prog = rig.plan(SessionSpec("c", SessionKind.STATIC_CALIBRATION, seed=1, duration_s=15 * 0.4))
    still = prog.phase == Phase.STILL
    idx = prog.calibration_pose
    assert sorted(set(idx[still].astype(int))) == list(range(15))
    assert np.all(idx[~still] == -1) and np.all(prog.phase[~still] == Phase.MOVING)
    for k in range(15):
        q_k = prog.q[idx == k]
        np.testing.assert_array_equal(q_k, np.broadcast_to(q_k[0], q_k.shape))
        assert np.all(prog.dq[idx == k] == 0)
    fd = (prog.q[2:] - prog.q[:-2]) / 0.002
    smooth = (prog.phase[1:-1] == prog.phase[2:]) & (prog.phase[1:-1] == prog.phase[:-2])
    assert np.abs(fd - prog.dq[1:-1])[smooth].max() < 0.02
    poses = np.array([prog.q[idx == k][0] for k in range(15)])
    assert np.linalg.matrix_rank(poses - poses.mean(0)) == 7  # diverse enough to identify a payload
    model = Fr3Model()
    assert np.all(poses >= model.q_lower) and np.all(poses <= model.q_upper)


def test_sweep_speeds_and_rest_at_both_ends():
    rig = FakeRig(FakeRigConfig(seed=0))
    slow = rig.plan(SessionSpec("a", SessionKind.FREE_SPACE_SWEEP, seed=2, duration_s=6.0, speed="slow"))
    fast = rig.plan(SessionSpec("a", SessionKind.FREE_SPACE_SWEEP, seed=2, duration_s=6.0, speed="fast"))
    mid = slice(1500, 4500)  # between the ramps
    assert np.sqrt((fast.dq[mid] ** 2).mean()) > 1.8 * np.sqrt((slow.dq[mid] ** 2).mean())
    for p in (slow, fast):
        np.testing.assert_allclose(p.q[0], Q_HOME, atol=1e-12)
        assert np.abs(p.dq[0]).max() < 1e-9 and np.abs(p.dq[-1]).max() < 1e-3
        assert np.abs(p.dq).max() < 2.0  # within FR3 joint speed limits
        assert np.all(p.phase == Phase.MOVING)
        fd = (p.q[2:] - p.q[:-2]) / 0.002  # dq is the analytic derivative of q
        assert np.abs(fd - p.dq[1:-1]).max() < 1e-3


@pytest.mark.parametrize(
    "kind,extra,duration",
    [
        (SessionKind.STATIC_CALIBRATION, {}, 15 * 0.2),
        (SessionKind.FREE_SPACE_SWEEP, {"speed": "slow", "held_out": True}, 1.0),
        (SessionKind.DEMONSTRATION, DEMO, 4.5),
    ],
)
def test_record_session_to_mcap_for_every_kind(tmp_path, kind, extra, duration):
    rig = FakeRig(FakeRigConfig(seed=3))
    rig.connect()
    spec = SessionSpec(f"k-{kind.value}", kind, seed=0, duration_s=duration, camera_hz=10.0, **extra)
    path = tmp_path / "s.mcap"
    summary = rig.record_session(spec, mcap_sink_factory(path))
    rec = read_session(path)
    assert rec.complete and rec.spec == spec
    assert sorted(rec.channels) == sorted(STATE_CHANNELS)  # no truth channels from a fake
    assert rec.n_samples == summary["n_samples"] == round(duration * 1000)
    assert summary["frames"] == {"scene": int(np.ceil(duration * 10)), "wrist": int(np.ceil(duration * 10))}
    assert rec.metadata.rig == rig.settings
    assert rec.metadata.rig.kind == "fake" and rec.metadata.rig.description["seed"] == 3
    assert rec.metadata.rig.simulator_truth is None  # a fake has no ground truth
    np.testing.assert_allclose(np.diff(rec.cameras["scene"].t), 0.1, atol=1e-9)
