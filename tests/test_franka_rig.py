"""FrankaRig against a real libfranka-protocol peer: franky-sim's MuJoCo FR3 server, two arms.

The server runs in its own process (killed at teardown). franky-sim reports tau_J as the applied
torque and no external-torque estimate, so the rig runs with ``tau_ext_source="residual"``; the
simulated arms carry no contact, so the residual stays near zero.
"""

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("pylibfranka")
pytest.importorskip("franky_sim")

from compliance.robot_model import Fr3Model  # noqa: E402
from compliance.session import STATE_CHANNELS, Phase, SessionSpec  # noqa: E402
from hardware.franka.config import FrankaRigConfig  # noqa: E402
from hardware.franka.errors import ConnectionLostError, FciNotEnabledError, RobotUnreachableError  # noqa: E402
from hardware.franka.rig import FrankaRig  # noqa: E402
from hardware.recording import mcap_sink_factory, read_session  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:FR3 control host is not real-time capable")

Q_LEADER = (0.2, -0.3, 0.0, -2.0, 0.0, 1.9, 0.785)
Q_FOLLOWER = (0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785)

SERVER = r"""
import signal, sys
import franky_sim
from franky_sim.mujoco_simulator import MujocoSimulator
sim = MujocoSimulator()
sim.init()
sim.add_robot(initial_q=%r)
sim.add_robot(initial_q=%r, position=(0.0, 1.0, 0.0))
server = franky_sim.SimulationServer(sim, hostname_candidates=sys.argv[1:])
server.init()
print("READY", *[r.hostname for r in sim.robots], flush=True)
signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))
server.run_forever()
""" % (Q_LEADER, Q_FOLLOWER)


def _candidates(salt: int) -> list[str]:
    base = (os.getpid() * 7 + salt * 131) % 60000
    return [f"127.{100 + (base + k) // 250 % 150}.{(base + k) % 250 + 1}.{j}" for k in range(8) for j in (1, 2)]


def _start_server(salt: int):
    proc = subprocess.Popen([sys.executable, "-c", SERVER, *_candidates(salt)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    line = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(60.0)
    if not line or not line[0].startswith("READY"):
        proc.kill()
        proc.wait(5)
        pytest.fail(f"franky-sim server did not start: {line!r}")
    _, leader, follower = line[0].split()
    return proc, leader, follower


def _kill(proc):
    if proc.poll() is None:
        proc.kill()
    proc.wait(10)


def _config(leader, follower, **kw):
    base = dict(leader_address=leader, follower_address=follower, realtime="ignore", tau_ext_source="residual",
                tcp_offset=0.1, calibration_hold_s=0.1, calibration_amplitude_rad=0.025,
                max_joint_velocity_rad_s=1.0, default_demo_duration_s=1.0)
    base.update(kw)
    return FrankaRigConfig(**base)


@pytest.fixture(scope="module")
def server():
    proc, leader, follower = _start_server(0)
    yield leader, follower
    _kill(proc)


@pytest.fixture(scope="module")
def rig(server):
    r = FrankaRig(_config(*server))
    r.connect()
    yield r
    r.disconnect()


@pytest.fixture
def connected(rig):
    if not rig.is_connected:
        rig.connect()
    return rig


class MemorySink:
    def __init__(self):
        self.rows, self.t, self.events = [], [], []
        self.closed = None

    def write_state(self, t, sample):
        self.t.append(t)
        self.rows.append(np.array(sample))

    def write_frame(self, camera, t, rgb):
        pass

    def write_event(self, t, name, payload):
        self.events.append((t, name, payload))

    def close(self, complete=True, reason=""):
        self.closed = (complete, reason)


# -- tests -------------------------------------------------------------------------------------------
def test_connect_reads_state_and_pose_convention(connected):
    s = connected.read_state()
    for arm in (s.leader, s.follower):
        assert arm.q.shape == arm.dq.shape == arm.tau_J.shape == arm.tau_cmd.shape == (7,)
        assert arm.pose.shape == (7,) and np.isclose(np.linalg.norm(arm.pose[3:]), 1.0) and arm.pose[6] >= 0
    np.testing.assert_allclose(s.follower.q, Q_FOLLOWER, atol=0.01)
    np.testing.assert_allclose(s.leader.q, Q_LEADER, atol=0.01)
    T = Fr3Model(0.1).tcp_transform(s.follower.q)
    np.testing.assert_allclose(s.follower.pose[:3], T[:3, 3], atol=1e-5)  # float32 state on the wire
    # measured torque includes gravity (libfranka convention), the command does not
    assert abs(s.follower.tau_J[1]) > 5.0
    info = connected.settings.description["robots"]
    assert info["follower"]["model_check_error_m"] < 1e-4 and info["leader"]["address"] != info["follower"]["address"]


def test_hold_still_with_gravity_compensation(connected):
    q0 = connected.read_state().follower.q
    ql0 = connected.read_state().leader.q
    for _ in range(500):
        connected.send_torques(np.zeros(7), np.zeros(7))
        connected.step()
    s = connected.read_state()
    assert np.abs(s.follower.q - q0).max() < 2e-3
    assert np.abs(s.leader.q - ql0).max() < 2e-3
    assert np.abs(s.follower.tau_cmd).max() < 1e-6


def test_record_static_calibration_through_mcap(connected, tmp_path):
    spec = SessionSpec("calib-s000", "static_calibration", seed=4, duration_s=3.0)
    path = tmp_path / "calib.mcap"
    summary = connected.record_session(spec, mcap_sink_factory(path))
    rec = read_session(path)
    assert rec.complete and rec.n_samples == summary["n_samples"] > 1000
    assert dict(STATE_CHANNELS) == {k: v.shape[1] for k, v in rec.channels.items()}
    cal = rec["calibration_pose"][:, 0]
    assert set(np.unique(cal)) == {-1.0, *map(float, range(15))}
    assert np.all((rec["phase"][:, 0] == Phase.STILL) == (cal >= 0))
    # while a pose is held, the follower settles and stays still: its last quarter of the hold (the
    # first half may still be settling when the loop drops cycles on a loaded machine)
    for k in range(15):
        held = rec["follower.q"][cal == k]
        assert np.abs(held[-1] - held[3 * len(held) // 4]).max() < 0.01
    # the leader holds still meanwhile
    assert np.ptp(rec["leader.q"], axis=0).max() < 0.01
    names = [e[1] for e in rec.events]
    assert names.count("calibration_pose") == 15 and "loop_timing" in names
    assert rec.metadata.rig.kind == "franka_fr3" and rec.metadata.rig.simulator_truth is None
    assert rec.metadata.rig.tcp_offset_m == pytest.approx(0.1) and rec.metadata.extra["tau_ext_source"] == "residual"
    timing = summary["timing"]["follower"]
    assert timing["rate_hz"] > 100 and timing["period_ms"]["p50"] > 0


@pytest.mark.parametrize("speed", ["slow", "fast"])
def test_record_free_space_sweep(connected, speed):
    sink = MemorySink()
    spec = SessionSpec(f"sweep-{speed}-s001", "free_space_sweep", seed=5, speed=speed, duration_s=1.5)
    summary = connected.record_session(spec, lambda m, l: sink)
    assert sink.closed == (True, "")
    t = np.array(sink.t)
    X = np.array(sink.rows)
    assert np.all(np.diff(t) > 0) and t[-1] == pytest.approx(1.5, abs=0.01)
    assert summary["n_samples"] == len(t)
    qf = X[:, 35:42]
    assert np.ptp(qf, axis=0).max() > 0.01  # it sweeps
    assert np.abs(qf[-1] - qf[0]).max() < 0.02  # starts and ends at the start posture (ramped)
    assert np.all(X[:, 70] == Phase.MOVING) and np.all(X[:, 71] == -1)


def test_record_demonstration_coupling_slews_follower_to_leader(connected, tmp_path):
    s0 = connected.read_state()
    spec = SessionSpec("demo-op0-left-firmly-e00", "demonstration", seed=6, operator="op0", referent="left",
                       manner="firmly", duration_s=1.5)
    path = tmp_path / "demo.mcap"
    connected.record_session(spec, mcap_sink_factory(path))
    rec = read_session(path)
    phase = rec["phase"][:, 0]
    hold = phase == Phase.HOLD
    assert rec.t[hold][-1] == pytest.approx(1.0, abs=0.01) and np.all(phase[~hold] == Phase.MOVING)
    # still during the hold (the bias window), then the follower goal slews to the leader at <= 2 rad/s
    settled = hold & (rec.t > 0.2)  # the previous session may leave a little motion to damp out
    # still to within what the simulator's timing jitter leaves on a loaded machine (seen up to 0.013 rad/s)
    assert np.abs(rec["follower.dq"][settled]).max() < 0.03
    assert np.abs(s0.leader.q - s0.follower.q).max() > 0.05  # the sim starts the arms 0.2 rad apart
    qf, ql = rec["follower.q"], rec["leader.q"]
    assert np.abs(qf[-1] - ql[-1]).max() < 0.02
    assert np.abs(rec["follower.dq"]).max() < 2.0 * 1.2
    assert rec.complete


def test_policy_rollout_and_watchdog_trip(connected):
    q_goal = connected.read_state().follower.q + np.array([0.05, 0, 0, 0, 0, 0, 0])
    k, d = np.array(connected.config.k_q), np.array(connected.config.d_q)
    calls = []

    def step_fn(state):
        calls.append(state.t)
        if len(calls) == 300:
            time.sleep(0.08)  # a stall of the higher level: the watchdog must take over
        return k * (q_goal - state.follower.q) - d * state.follower.dq

    sink = MemorySink()
    summary = connected.run_policy_rollout(step_fn, 2.0, sink)
    assert summary["stop_reason"] == "completed" and not summary["protective_stop"]
    assert summary["safety"]["watchdog_trips"]["follower"] >= 1
    assert any(e[1] == "watchdog_trip" and e[2]["arm"] == "follower" for e in sink.events)
    assert sink.closed is None  # the caller owns the sink
    X = np.array(sink.rows)
    np.testing.assert_allclose(X[-1, 35:42], q_goal, atol=0.01)
    assert len(calls) > 300


def test_ctrl_c_stops_cleanly_and_marks_incomplete(connected, tmp_path):
    spec = SessionSpec("demo-op1-right-normally-e00", "demonstration", seed=7, operator="op1", referent="right",
                       manner="normally", duration_s=30.0)
    path = tmp_path / "sigint.mcap"
    timer = threading.Timer(1.5, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt, match="interrupted by SIGINT"):
            connected.record_session(spec, mcap_sink_factory(path))
    finally:
        timer.cancel()
    assert not connected.is_connected
    assert not any(th.name.startswith("fr3-") and th.is_alive() for th in threading.enumerate())
    rec = read_session(path)
    assert not rec.complete and rec.n_samples > 100
    connected.connect()  # the robots can be taken again
    assert connected.is_connected


def test_unreachable_address_fails_fast(server):
    leader, _ = server
    unused = leader.rsplit(".", 1)[0] + ".250"
    rig = FrankaRig(_config(leader, unused))
    t0 = time.monotonic()
    with pytest.raises(RobotUnreachableError, match=unused.replace(".", r"\.")) as err:
        rig.connect()
    assert time.monotonic() - t0 < 3.0 and err.value.address == unused
    assert not rig.is_connected


def test_fci_not_enabled_when_desk_answers(server, monkeypatch):
    import socket

    import hardware.franka.rig as rigmod

    leader, _ = server
    host = leader.rsplit(".", 1)[0] + ".251"
    desk = socket.socket()
    desk.bind((host, 0))
    desk.listen(4)
    monkeypatch.setattr(rigmod, "DESK_PORT", desk.getsockname()[1])
    try:
        with pytest.raises(FciNotEnabledError, match=f"{host}.*activate FCI"):
            FrankaRig(_config(host, leader)).connect()
    finally:
        desk.close()


@pytest.mark.slow
def test_server_killed_mid_session_leaves_readable_incomplete_file(tmp_path):
    proc, leader, follower = _start_server(1)
    try:
        # This test is about the kill, so the protective stop is out of reach. On a starved CPU the
        # loop misses cycles while franky-sim keeps applying the last torque; the coupling can swing
        # into the 87 N m limits, where the simulator clips command plus gravity and the residual
        # reads the clipped part as contact (45.6 N once, 1049.5 N once; 0.05 N on a quiet machine),
        # and the stop fired before the kill. The stop has its own tests.
        rig = FrankaRig(_config(leader, follower, protective_stop_force_n=1e12))
        rig.connect()
        spec = SessionSpec("demo-op0-right-firmly-e01", "demonstration", seed=8, operator="op0", referent="right",
                           manner="firmly", duration_s=30.0)
        path = tmp_path / "killed.mcap"
        threading.Timer(2.0, proc.kill).start()
        t0 = time.monotonic()
        with pytest.raises(ConnectionLostError, match="connection lost") as err:
            rig.record_session(spec, mcap_sink_factory(path))
        assert time.monotonic() - t0 < 10.0
        assert err.value.address in (leader, follower)
        assert not rig.is_connected
        rec = read_session(path)
        assert not rec.complete and rec.n_samples > 200
        assert rec.spec.session_id == spec.session_id
        assert any(e[1] == "session_stop" for e in rec.events)
    finally:
        _kill(proc)


def test_compliance_controller_rollout_holds_the_target_pose(connected):
    from compliance.control.rotations import pose6_from_pose7_one
    from hardware.franka.compliance_rollout import compliance_step_fn

    s0 = connected.read_state()
    model = Fr3Model(connected.config.tcp_offset)
    x0 = model.tcp_pose(s0.follower.q)
    x_eq = x0 + np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0])  # 2 cm along base x
    k = np.array([600.0, 600.0, 600.0, 30.0, 30.0, 30.0])
    step_fn, loop = compliance_step_fn(model, lambda t: (x_eq, k), state=s0, k0=k)
    sink = MemorySink()
    summary = connected.run_policy_rollout(step_fn, 2.0, sink)
    assert summary["stop_reason"] == "completed" and not summary["protective_stop"]
    from compliance.session import ChannelLayout

    x_end = pose6_from_pose7_one(np.array(sink.rows)[-1, ChannelLayout.of(STATE_CHANNELS).slices()["follower.pose"]])
    # The simulated joints carry friction, so a 600 N/m spring stops short of the target: it must
    # move most of the way along x and stay put on the other axes.
    assert x_end[0] - x0[0] > 0.01 and np.abs(x_end[1:3] - x0[1:3]).max() < 0.005
    assert loop.last is not None and np.allclose(loop.last.k_applied, k) and not loop.last.stopped


def test_compliance_rollout_runs_the_project_wrench_estimator_online(connected):
    from compliance.identification import DynamicsConfig, WrenchEstimator
    from hardware.franka.compliance_rollout import compliance_step_fn

    s0 = connected.read_state()
    model = Fr3Model(connected.config.tcp_offset)
    x0 = model.tcp_pose(s0.follower.q)
    k = np.array([600.0, 600.0, 600.0, 30.0, 30.0, 30.0])
    est = WrenchEstimator(model, dynamics=DynamicsConfig())
    seen = []

    def target(t):
        seen.append((step_fn.estimate.copy(), step_fn.fr3_estimate))
        return x0 + np.array([0.02 * min(t, 1.0), 0.0, 0.0, 0.0, 0.0, 0.0]), k

    step_fn, loop = compliance_step_fn(model, target, state=s0, k0=k, estimator=est, bias_hold_s=0.5)
    summary = connected.run_policy_rollout(step_fn, 2.0, MemorySink())
    assert summary["stop_reason"] == "completed" and not summary["protective_stop"]
    ours = np.array([e for e, _ in seen[5:]])
    assert np.all(np.isfinite(ours)) and ours.shape[0] > 100
    # the simulator has no contact: after the bias hold our estimate reads (near) zero force
    late = ours[len(ours) // 2:, :3]
    assert np.linalg.norm(late, axis=1).max() < 5.0  # measured 3.4 N: franky-sim's arm is not our nominal model
    fr3 = [w for _, w in seen[5:] if w is not None]
    assert fr3 and np.asarray(fr3[-1]).shape == (6,)  # the arm's own estimate beside ours


def test_compliance_rollout_with_the_equilibrium_twist_lags_a_moving_target_less(connected):
    from compliance.control.rotations import pose6_from_pose7_one
    from compliance.session import ChannelLayout
    from hardware.franka.compliance_rollout import compliance_step_fn

    model = Fr3Model(connected.config.tcp_offset)
    k = np.array([600.0, 600.0, 600.0, 30.0, 30.0, 30.0])
    v = np.array([0.08, 0.0, 0.0, 0.0, 0.0, 0.0])  # 8 cm/s along base x for 0.8 s
    lags = {}
    for with_twist in (False, True):
        s0 = connected.read_state()
        x0 = model.tcp_pose(s0.follower.q)

        def target(t, x0=x0, t0=[]):
            t0.append(t) if not t0 else None
            tau = min(t - t0[0], 0.8)
            x = x0 + v * tau
            return (x, k, v if tau < 0.8 else np.zeros(6)) if with_twist else (x, k)

        step_fn, _ = compliance_step_fn(model, target, state=s0, k0=k)
        sink = MemorySink()
        connected.run_policy_rollout(step_fn, 0.7, sink)
        rows = np.array(sink.rows)[-1]
        x_end = pose6_from_pose7_one(rows[ChannelLayout.of(STATE_CHANNELS).slices()["follower.pose"]])
        lags[with_twist] = (x0[0] + v[0] * 0.7) - x_end[0]
    # D v / K = 2 sqrt(600) 0.08 / 600 = 6.5 mm of the lag comes from damping the TCP's own velocity.
    assert lags[True] < lags[False] - 0.003, lags
