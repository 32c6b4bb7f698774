"""Unit tests of hardware.franka that need no robot: config, safety, programs, state conversion, loop."""

import threading
import time
from types import SimpleNamespace

import numpy as np
import pinocchio as pin
import pytest

from compliance.control.rotations import quat_xyzw_from_matrix as quat_xyzw
from compliance.robot_model import Q_HOME, Fr3Model, fr3_urdf_path
from compliance.session import Phase
from hardware.franka.config import FrankaRigConfig
from hardware.franka.errors import FrankaConfigError, SameAddressError
from hardware.franka.loop import CommandMode, DualArmLoop, StateReader, TimingStats
from hardware.franka.programs import plan_calibration, plan_sweep
from hardware.franka.safety import (
    ContactMonitor,
    TorqueLimiter,
    Watchdog,
    error_names,
    realtime_report,
)


def cfg(**kw):
    base = dict(leader_address="127.0.0.1", follower_address="127.0.0.2", realtime="ignore")
    base.update(kw)
    return FrankaRigConfig(**base)


# -- config -------------------------------------------------------------------------------------
def test_same_address_rejected_before_connecting():
    with pytest.raises(SameAddressError, match=r"both at 10\.0\.0\.2") as err:
        FrankaRigConfig(leader_address="10.0.0.2", follower_address=" 10.0.0.2 ")
    assert err.value.address == "10.0.0.2"


@pytest.mark.parametrize("field,value,msg", [
    ("leader_address", "", "leader_address"),
    ("follower_address", "300.1.1.1", "follower_address"),
    ("realtime", "sometimes", "realtime"),
    ("k_q", (1.0,) * 6, "k_q: expected 7 values"),
    ("torque_limits", (90.0,) * 7, "torque_limits"),
    ("torque_rate_limit", 2000.0, "torque_rate_limit"),
    ("lower_force_thresholds", (90.0,) * 6, "lower_force_thresholds"),
    ("tau_ext_source", "magic", "tau_ext_source"),
    ("watchdog_timeout_ms", 0.0, "watchdog_timeout_ms"),
])
def test_config_errors_name_the_field(field, value, msg):
    with pytest.raises(FrankaConfigError, match=msg):
        cfg(**{field: value})


def test_config_from_plain_values_round_trip():
    c = cfg(k_q=[1, 2, 3, 4, 5, 6, 7], tcp_offset=0.05)
    d = c.to_dict()
    assert d["k_q"] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    again = FrankaRigConfig.from_dict(d)
    assert again.to_dict() == d
    with pytest.raises(FrankaConfigError, match="unknown settings"):
        FrankaRigConfig.from_dict({**d, "speed_of_light": 3e8})
    assert c.max_torque_step == pytest.approx(1.0)  # 1000 N m/s at 1 kHz


# -- safety ---------------------------------------------------------------------------------------
def test_torque_limiter_rate_then_magnitude():
    lim = TorqueLimiter(np.array([87, 87, 87, 87, 12, 12, 12.0]), max_step=1.0)
    out = lim(np.array([0.5, 5.0, -5.0, 0, 0, 0, 0]))
    np.testing.assert_allclose(out, [0.5, 1.0, -1.0, 0, 0, 0, 0])
    for _ in range(20):
        out = lim(np.array([0, 0, 0, 0, 30.0, 0, 0]))
    assert out[4] == 12.0 and lim.n_magnitude_clips > 0 and lim.n_rate_clips == 21
    # a non-finite request keeps the previous command
    out2 = lim(np.array([np.nan, 0, 0, 0, 12.0, 0, 0]))
    assert out2[0] == 0.0 and lim.n_nonfinite == 1


def test_contact_monitor_trips_above_threshold_and_latches():
    m = ContactMonitor(40.0)
    assert not m.check(np.array([30.0, 20.0, 0, 50, 50, 50]))  # 36.1 N; torques ignored
    assert m.check(np.array([0, 0, -40.5, 0, 0, 0]))
    assert m.trip_force_n == pytest.approx(40.5)
    assert m.check(np.zeros(6))


def test_watchdog_counts_trips():
    w = Watchdog(0.02)
    assert w.stale(0.0)
    w.feed(1.0)
    assert not w.stale(1.019)
    assert w.stale(1.021) and w.trips == 1
    assert w.stale(1.5) and w.trips == 1
    w.feed(1.6)
    assert not w.stale(1.6) and w.max_gap_s == pytest.approx(0.6)


def test_error_names_from_text_and_errors_object():
    pf = pytest.importorskip("pylibfranka")
    text = "libfranka: Move command aborted: motion aborted by reflex! [cartesian_reflex, joint_reflex]"
    assert error_names(text) == ["cartesian_reflex", "joint_reflex"]
    assert error_names(pf.Errors()) == []
    assert error_names("cartesian_motion_generator_joint_velocity_limits_violation") == [
        "cartesian_motion_generator_joint_velocity_limits_violation"]


def test_realtime_report_reads_sys_flag(tmp_path):
    flag = tmp_path / "realtime"
    flag.write_text("1\n")
    assert realtime_report(flag).preempt_rt
    r = realtime_report(tmp_path / "absent")
    assert r.preempt_rt == ("PREEMPT_RT" in r.kernel)


# -- state conversion -------------------------------------------------------------------------------
def _reference_gravity(q, m, com):
    """Slow reference: pinocchio RNEA on a model with the point mass appended to the flange joint."""
    model = pin.buildModelFromUrdf(str(fr3_urdf_path()))
    model.gravity.linear = np.array([0, 0, -9.81])
    fid = model.getFrameId("link8")
    fr = model.frames[fid]
    model.inertias[fr.parentJoint] += fr.placement.act(pin.Inertia(m, np.asarray(com), np.zeros((3, 3))))
    return pin.computeGeneralizedGravity(model, model.createData(), q)


def test_residual_gravity_matches_reference_model():
    r = StateReader(0.1, "residual", wrench=True)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = Q_HOME + rng.uniform(-0.5, 0.5, 7)
        com = rng.uniform(-0.05, 0.05, 3)
        np.testing.assert_allclose(r.gravity(q, 1.3, com), _reference_gravity(q, 1.3, com), atol=1e-9)


def _fake_state(q, tau_ext_true, wrench_true, tcp, m=0.73, com=(-0.01, 0, 0.03)):
    model = Fr3Model(tcp)
    ref = _reference_gravity(q, m, com)
    T_flange = Fr3Model(0.0).tcp_transform(q)
    F_T_EE = np.eye(4)
    F_T_EE[:3, :3] = pin.rpy.rpyToMatrix(0, 0, -np.pi / 4)
    F_T_EE[2, 3] = 0.1034
    tau_J_d = np.linspace(-1, 1, 7)
    tau_ext = tau_ext_true if wrench_true is None else model.tcp_jacobian(q).T @ wrench_true
    return SimpleNamespace(
        q=list(q), dq=[0.0] * 7, tau_J=list(tau_J_d + ref + tau_ext), tau_J_d=list(tau_J_d),
        tau_ext_hat_filtered=list(tau_ext), O_F_ext_hat_K=[1, 2, 3, 4, 5, 6], m_total=m, F_x_Ctotal=list(com),
        O_T_EE=list((T_flange @ F_T_EE).flatten(order="F")), F_T_EE=list(F_T_EE.flatten(order="F")),
    )


def test_residual_recovers_external_wrench_and_tcp_pose():
    q = Q_HOME + np.array([0.1, 0.2, -0.1, 0.3, 0.2, -0.2, 0.1])
    w = np.array([3.0, -2.0, 12.0, 0.5, -0.3, 0.2])
    st = _fake_state(q, None, w, 0.12)
    r = StateReader(0.12, "residual", wrench=True)
    tau_ext, wrench = r.external(st, q)
    np.testing.assert_allclose(wrench, w, atol=1e-6)
    T = Fr3Model(0.12).tcp_transform(q)
    pose = r.pose(st)
    np.testing.assert_allclose(pose[:3], T[:3, 3], atol=1e-9)
    np.testing.assert_allclose(pin.Quaternion(pose[3:7]).toRotationMatrix(), T[:3, :3], atol=1e-9)
    assert pose[6] >= 0
    s = StateReader(0.12, "state", wrench=True)
    tau_s, w_s = s.external(st, q)
    np.testing.assert_allclose(w_s, [1, 2, 3, 4, 5, 6])


def test_quat_xyzw_sign_convention():
    R = pin.rpy.rpyToMatrix(0.3, -0.2, 3.0)
    qv = quat_xyzw(R)
    assert qv[3] >= 0 and np.isclose(np.linalg.norm(qv), 1)


# -- programs -----------------------------------------------------------------------------------------
def test_calibration_plan_labels_limits_and_speed():
    m = Fr3Model()
    plan = plan_calibration(Q_HOME, n_poses=15, amplitude=0.4, hold_s=2.0, v_max=0.6, q_lower=m.q_lower,
                            q_upper=m.q_upper, margin=0.15, seed=3)
    s = np.arange(0.0, plan.duration, 1e-3)
    out = [plan(x) for x in s]
    q = np.array([o[0] for o in out])
    dq = np.array([o[1] for o in out])
    cal = np.array([o[3] for o in out])
    phase = np.array([o[2] for o in out])
    assert set(np.unique(cal)) == {-1.0, *map(float, range(15))}
    np.testing.assert_allclose(np.sum(cal >= 0) * 1e-3, 15 * 2.0, atol=0.02)
    assert np.all((phase == Phase.STILL) == (cal >= 0))
    assert np.abs(dq).max() <= 0.6 + 1e-9
    np.testing.assert_allclose(np.diff(q, axis=0) / 1e-3, dq[1:], atol=2e-3)  # dq is the derivative of q
    assert np.all(q >= m.q_lower + 0.15 - 1e-12) and np.all(q <= m.q_upper - 0.15 + 1e-12)
    assert np.all(dq[cal >= 0] == 0)
    with pytest.raises(ValueError, match="duration_s: expected >="):
        plan_calibration(Q_HOME, n_poses=15, amplitude=0.4, hold_s=2.0, v_max=0.6, q_lower=m.q_lower,
                         q_upper=m.q_upper, margin=0.15, seed=3, duration_s=3.0)


@pytest.mark.parametrize("band", [(0.05, 0.25), (0.15, 0.75)])
def test_sweep_plan_bounds(band):
    m = Fr3Model()
    plan = plan_sweep(Q_HOME, duration_s=10.0, band_hz=band, amplitude=0.3, v_max=0.6, q_lower=m.q_lower,
                      q_upper=m.q_upper, margin=0.15, seed=1)
    s = np.arange(0.0, 10.0, 1e-3)
    w, dw = plan.wave(s)
    assert np.abs(w).max() <= 0.3 + 1e-9 and np.abs(dw).max() <= 0.6 + 1e-9
    np.testing.assert_allclose(w[0], 0, atol=1e-12)
    np.testing.assert_allclose(dw[0], 0, atol=1e-9)
    np.testing.assert_allclose(np.diff(w, axis=0) / 1e-3, dw[1:], atol=3e-3)
    assert np.abs(w).max() > 0.05  # it does move


def test_timing_stats_missed_cycles():
    ts = TimingStats()
    t = 0.0
    for i in range(100):
        t += 0.003 if i == 50 else 0.001  # two lost packets at cycle 50
        ts.add(wall=t, t=t, compute=1e-4, peer_age=2e-4)
    s = ts.summary()
    assert s["missed_cycles"] == 2 and s["cycles"] == 100
    assert s["period_ms"]["max"] == pytest.approx(3.0)


# -- the loop on a scripted link ----------------------------------------------------------------------
class ScriptedLink:
    """An ArmLink double: a still arm at Q_HOME that reports a scripted external wrench."""

    def __init__(self, address, wrench_at):
        self.address = address
        self.wrench_at = wrench_at
        self.n = 0
        self.written = []
        self.finished = False
        I = np.eye(4)
        self._T = list(I.flatten(order="F"))

    def start(self):
        pass

    def read(self):
        time.sleep(0.001)
        self.n += 1
        w = self.wrench_at(self.n)
        return SimpleNamespace(q=list(Q_HOME), dq=[0.01] * 7, tau_J=[0.0] * 7, tau_J_d=[0.0] * 7,
                               tau_ext_hat_filtered=[0.0] * 7, O_F_ext_hat_K=list(w), O_T_EE=self._T,
                               F_T_EE=self._T, time=SimpleNamespace(to_sec=lambda n=self.n: n * 1e-3),
                               robot_mode="Move", m_total=0.0, F_x_Ctotal=[0.0] * 3)

    def write(self, tau):
        self.written.append(np.asarray(tau).copy())

    def finish(self):
        self.finished = True


def test_loop_protective_stop_and_watchdog_hold():
    c = cfg(tau_ext_source="state")
    links = {"leader": ScriptedLink("127.0.0.1", lambda n: np.zeros(6)),
             "follower": ScriptedLink("127.0.0.2", lambda n: [0, 0, 45.0 if n > 400 else 5.0, 0, 0, 0])}
    readers = {a: StateReader(0.0, "state", wrench=True) for a in links}
    loop = DualArmLoop(c, links, readers)
    loop.start()
    try:
        mode = CommandMode()
        loop.set_mode(mode)
        stop_at = time.monotonic() + 5.0
        while loop.protective_stop is None and time.monotonic() < stop_at:
            loop.post("follower", np.full(7, 0.5))
            loop.post("leader", np.full(7, -0.5))
            time.sleep(0.002)
        assert loop.protective_stop is not None
        assert loop.protective_stop[1] == pytest.approx(45.0)
        time.sleep(0.05)
        # after the stop the follower is held: -damping * dq, reached through the rate limiter
        np.testing.assert_allclose(links["follower"].written[-1], -np.asarray(c.hold_damping) * 0.01, atol=1e-12)
        np.testing.assert_allclose(links["leader"].written[-1], -np.asarray(c.hold_damping) * 0.01, atol=1e-12)
        # before the stop the posted command was applied
        assert any(np.allclose(w, 0.5) for w in links["follower"].written)
    finally:
        loop.stop()
    assert links["follower"].finished and links["leader"].finished
    assert not any(th.is_alive() for th in threading.enumerate() if th.name.startswith("fr3-"))


def test_loop_watchdog_falls_back_to_hold():
    # 50 ms: wide enough that a loaded CPU's scheduling gaps between posts do not trip it
    c = cfg(tau_ext_source="state", watchdog_timeout_ms=50.0)
    links = {a: ScriptedLink(addr, lambda n: np.zeros(6)) for a, addr in (("leader", "127.0.0.1"), ("follower", "127.0.0.2"))}
    loop = DualArmLoop(c, links, {a: StateReader(0.0, "state", wrench=True) for a in links})
    loop.start()
    try:
        applied = False
        for _ in range(100):
            loop.post("follower", np.full(7, 0.3))
            time.sleep(0.002)
            w = links["follower"].written
            applied = applied or (bool(w) and bool(np.allclose(w[-1], 0.3)))
        assert applied, "a fresh command is applied as posted"
        trips_before = loop.watchdogs["follower"].trips
        time.sleep(0.3)  # no fresh command: stale after 50 ms, one trip for the whole silence
        np.testing.assert_allclose(links["follower"].written[-1], -np.asarray(c.hold_damping) * 0.01, atol=1e-12)
        assert loop.watchdogs["follower"].trips == trips_before + 1
    finally:
        loop.stop()


def test_connect_warns_without_realtime_kernel(monkeypatch):
    from hardware.franka import safety
    from hardware.franka.safety import RealtimeReport, warn_if_not_realtime

    with pytest.warns(RuntimeWarning, match="not PREEMPT_RT.*realtime='ignore'"):
        warn_if_not_realtime(RealtimeReport(False, 0, "#1 SMP"), "ignore")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_if_not_realtime(RealtimeReport(True, 95, "#1 SMP PREEMPT_RT"), "enforce")
    assert safety.RealtimeReport(True, 95, "x").capable
