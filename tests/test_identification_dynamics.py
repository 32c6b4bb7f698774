"""Dynamics (momentum observer, filtered RNEA) and joint friction stages of the wrench estimate."""

import numpy as np
import pinocchio as pin
import pytest

from compliance.identification.dynamics import (
    DynamicsConfig,
    JointFriction,
    ObserverFilter,
    causal_acceleration,
    fit_joint_friction,
    payload_model,
)
from compliance.identification.payload import PayloadEstimate
from compliance.identification.wrench import (
    FRICTION_LEADS,
    FRICTION_WIDTHS,
    WrenchEstimator,
    WrenchStages,
    identify_wrench_dynamics,
    initial_hold_mask,
    select_stage_axes,
)
from compliance.robot_model import Q_HOME, Fr3Model

DT = 1e-3


def _payload(mass=0.42, com=(0.012, -0.008, 0.04)):
    com = np.asarray(com)
    theta = np.concatenate([[mass], mass * com])
    return PayloadEstimate(mass=mass, com=com, theta=theta, residuals=np.zeros((1, 7)), rms_residual=0.0,
                           condition_number=1.0, scaled_condition_number=1.0, singular_values=np.ones(4), n_poses=15)


def _trajectory(n, seed=0, amp=0.3):
    """Smooth joint motion: q, dq, qdd (N, 7), analytic."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    w = 2 * np.pi * rng.uniform(0.3, 1.2, 7)
    ph = rng.uniform(0, 2 * np.pi, 7)
    q = Q_HOME + amp * np.sin(w * t[:, None] + ph)
    dq = amp * w * np.cos(w * t[:, None] + ph)
    qdd = -amp * w**2 * np.sin(w * t[:, None] + ph)
    return t, q, dq, qdd


def _link_torque(model, payload, q, dq, qdd, wrench, friction=None):
    """What link-side sensors read: rigid-body dynamics with the payload, friction and J^T w."""
    pm, pd = payload_model(model, payload)
    tau = np.empty_like(q)
    for i in range(q.shape[0]):
        J = pin.computeFrameJacobian(pm, pd, q[i], model.tcp_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        tau[i] = pin.rnea(pm, pd, q[i], dq[i], qdd[i]) + J.T @ wrench[i]
    if friction is not None:
        tau += friction.torque(dq)
    return tau


def _friction(viscous=0.1, coulomb=0.1, lead_s=0.0):
    return JointFriction(viscous=np.full(7, viscous), coulomb=np.full(7, coulomb), v_smooth=0.02,
                         rms_before=np.zeros(7), rms_after=np.zeros(7), n_samples=0, lead_s=lead_s)


def _measured(model, payload, n, seed, noise_seed, wrench=None):
    """q, dq and the link torque (N, 7) of a trajectory, with 0.05 N m of sensor noise."""
    _, q, dq, qdd = _trajectory(n, seed=seed)
    w = np.zeros((n, 6)) if wrench is None else wrench
    tau = _link_torque(model, payload, q, dq, qdd, w) + np.random.default_rng(noise_seed).normal(0, 0.05, (n, 7))
    return q, dq, tau


@pytest.fixture(scope="module")
def model():
    return Fr3Model(tcp_offset=0.065)


def test_observer_filter_is_a_unit_gain_lowpass_and_steps_like_the_offline_filter():
    f = ObserverFilter(gain=50.0, dt=DT)
    x = np.zeros((400, 2))
    x[100:] = [1.0, -2.0]
    y = f.filter(x)
    assert np.all(y[:101] == 0.0)  # one-sample delay: nothing before the step has passed
    # first order with time constant 1/K = 20 ms: 63 % after 20 samples, ~1 after 10 time constants
    np.testing.assert_allclose(y[120], [1 - (1 - 0.05) ** 20, -2 * (1 - (1 - 0.05) ** 20)], rtol=1e-12)
    np.testing.assert_allclose(y[-1], [1.0, -2.0], atol=1e-6)
    on = [x[0].copy()]
    for k in range(1, 400):
        on.append(f.step(on[-1], x[k - 1]))
    np.testing.assert_allclose(np.array(on), y, atol=1e-13)


def test_friction_fit_recovers_viscous_and_coulomb_coefficients():
    rng = np.random.default_rng(1)
    true = JointFriction(viscous=rng.uniform(0.05, 0.3, 7), coulomb=rng.uniform(0.05, 0.2, 7), v_smooth=0.02,
                         rms_before=np.zeros(7), rms_after=np.zeros(7), n_samples=0)
    lp = ObserverFilter(50.0, DT)
    dqs, res = [], []
    for s in range(2):
        _, _, dq, _ = _trajectory(3000, seed=s)
        dqs.append(dq)
        res.append(lp.filter(true.torque(dq)) + rng.normal(0, 0.1, 7))  # per-session sensor offset
    fit = fit_joint_friction(dqs, res, v_smooth=0.02, lowpass=lp)
    np.testing.assert_allclose(fit.viscous, true.viscous, atol=1e-9)
    np.testing.assert_allclose(fit.coulomb, true.coulomb, atol=1e-9)
    assert np.all(fit.rms_after < 1e-9) and np.all(fit.rms_before > 1e-3)


def test_friction_lead_turns_the_coulomb_term_with_the_velocity_ahead():
    fr = _friction(viscous=0.2, coulomb=0.1, lead_s=0.005)
    dq = np.array([[0.01, -0.02, 0.0, 0.001, 0.0, 0.0, 0.3]])
    qdd = np.array([[-4.0, 2.0, 1.0, 0.0, -1.0, 0.0, 5.0]])
    expected = 0.2 * dq + 0.1 * np.tanh((dq + 0.005 * qdd) / 0.02)
    np.testing.assert_allclose(fr.torque(dq, qdd), expected, rtol=1e-15)
    assert fr.torque(dq, qdd)[0, 0] < 0 < dq[0, 0]  # decelerating through zero: turned already
    np.testing.assert_array_equal(fr.torque(dq), 0.2 * dq + 0.1 * np.tanh(dq / 0.02))  # no qdd: none
    np.testing.assert_array_equal(_friction(0.2, 0.1).torque(dq, qdd), fr.torque(dq))  # no lead: qdd unused
    # the backward difference, each sample by its own period
    v = np.array([[0.0] * 7, [0.002] * 7, [0.001] * 7])
    np.testing.assert_allclose(causal_acceleration(v), [[0.0] * 7, [2.0] * 7, [-1.0] * 7], rtol=1e-12)
    np.testing.assert_allclose(causal_acceleration(v, np.array([1e-3, 2e-3, 4e-3])),
                               [[0.0] * 7, [1.0] * 7, [-0.25] * 7], rtol=1e-12)


def test_friction_fit_recovers_the_coefficients_under_a_lead():
    rng = np.random.default_rng(3)
    true = JointFriction(viscous=rng.uniform(0.05, 0.3, 7), coulomb=rng.uniform(0.05, 0.2, 7), v_smooth=0.001,
                         rms_before=np.zeros(7), rms_after=np.zeros(7), n_samples=0, lead_s=0.005)
    lp = ObserverFilter(100.0, DT)
    dqs, qdds, res = [], [], []
    for s in range(2):
        _, _, dq, _ = _trajectory(3000, seed=10 + s)
        qdd = causal_acceleration(dq)
        dqs.append(dq)
        qdds.append(qdd)
        res.append(lp.filter(true.torque(dq, qdd)) + rng.normal(0, 0.1, 7))
    fit = fit_joint_friction(dqs, res, v_smooth=0.001, lowpass=lp, lead_s=0.005, qdd=qdds)
    np.testing.assert_allclose(fit.viscous, true.viscous, atol=1e-9)
    np.testing.assert_allclose(fit.coulomb, true.coulomb, atol=1e-9)
    assert fit.lead_s == 0.005 and fit.to_dict()["lead_s"] == 0.005
    no_lead = fit_joint_friction(dqs, res, v_smooth=0.001, lowpass=lp)
    assert np.all(no_lead.rms_after > 1e3 * fit.rms_after)  # the lead is what the residual holds
    with pytest.raises(ValueError, match="qdd: a lead needs one acceleration array per session"):
        fit_joint_friction(dqs, res, v_smooth=0.001, lead_s=0.005)


def test_friction_fit_rejects_mismatched_sessions():
    with pytest.raises(ValueError, match="session 0"):
        fit_joint_friction([np.zeros((10, 7))], [np.zeros((10, 6))])
    with pytest.raises(ValueError, match="non-empty"):
        fit_joint_friction([], [])


@pytest.mark.parametrize("method", ["observer", "rnea"])
def test_dynamics_stage_recovers_the_external_wrench_during_fast_motion(model, method):
    """Exact model: the static estimate reads the arm's inertia as contact, the dynamics stage does not."""
    pay = _payload()
    n = 3000
    t, q, dq, qdd = _trajectory(n, seed=3)
    w = np.zeros((n, 6))
    w[:, 2] = 5.0 + 3.0 * np.sin(2 * np.pi * 0.7 * t)  # a slow normal force
    fr = JointFriction(viscous=np.full(7, 0.2), coulomb=np.full(7, 0.15), v_smooth=0.02,
                       rms_before=np.zeros(7), rms_after=np.zeros(7), n_samples=0)
    tau = _link_torque(model, pay, q, dq, qdd, w, fr)
    cfg = DynamicsConfig(method=method)
    st = WrenchEstimator(model, pay, dynamics=cfg, friction=fr).estimate(q, dq, tau)
    ref = ObserverFilter(cfg.observer_gain, DT).filter(w) if method == "observer" else w
    late = slice(500, None)
    err_static = np.sqrt(np.mean((st.session_bias - w)[late, :3] ** 2))
    err = np.sqrt(np.mean((st.friction - ref)[late, :3] ** 2))
    assert err_static > 1.0  # inertia and friction read as newtons of contact
    if method == "observer":
        assert err < 0.05 * err_static  # exact up to its Euler step (the torque of a sample acts until the next)
    else:
        assert err < 0.15 * err_static  # the acceleration filter's lag remains


def test_transient_stage_follows_a_contact_step_and_keeps_the_slow_estimate_at_rest(model):
    """Exact model, sensor noise: a 10 N touch-down and lift-off. The slow observer lags them by its
    10 ms time constant; the transient stage follows within a few samples, and between the steps
    (no transient) it stays within the noise of the slow estimate."""
    pay = _payload()
    n = 1200
    t, q, dq, qdd = _trajectory(n, seed=13, amp=0.1)
    w = np.zeros((n, 6))
    w[400:800, 2] = 10.0
    rng = np.random.default_rng(8)
    tau = _link_torque(model, pay, q, dq, qdd, w) + rng.normal(0, 0.05, (n, 7))
    est0 = WrenchEstimator(model, pay, dynamics=DynamicsConfig())
    gap = est0.estimate(q, dq, tau).transient_gap
    scale = 3.0 * np.sqrt(np.mean(gap[100:390] ** 2, 0))  # a stretch without contact, as on held-out sweeps
    st = WrenchEstimator(model, pay, dynamics=DynamicsConfig(), transient_scale=scale).estimate(q, dq, tau)
    for edge in (400, 800):
        after = slice(edge + 2, edge + 15)
        lag = np.abs(st.friction[after, 2] - w[after, 2]).mean()
        fast = np.abs(st.transient[after, 2] - w[after, 2]).mean()
        assert lag > 4.0 and fast < 0.15 * lag
    steady = np.r_[100:390, 500:790, 900:n]
    assert np.sqrt(np.mean((st.transient - st.friction)[steady, :3] ** 2)) < 0.3 * np.sqrt(
        np.mean(gap[steady, :3] ** 2))
    with pytest.raises(ValueError, match="needs observer dynamics with a fast_gain"):
        WrenchEstimator(model, pay, dynamics=DynamicsConfig(fast_gain=None), transient_scale=scale)
    with pytest.raises(ValueError, match="transient_scale: expected 6 finite values >= 0"):
        WrenchEstimator(model, pay, dynamics=DynamicsConfig(), transient_scale=-scale)
    with pytest.raises(ValueError, match="fast_gain: expected None or above observer_gain"):
        DynamicsConfig(fast_gain=50.0)


def test_transient_stage_follows_a_lift_off_after_a_rough_contact(model):
    """A contact whose force swings by +-6 N at 25 Hz raises the switch-over's running mean; at the
    lift-off the fast observer reads less force than the slow one, and the raised switch-over does
    not hold the estimate on the slow observer's decay (it would without the rule, ``slow=None``).
    No bias here: the slow stage is the one before the bias."""
    from compliance.identification.wrench import transient_correction

    pay = _payload()
    n = 1000
    t, q, dq, qdd = _trajectory(n, seed=14, amp=0.1)
    w = np.zeros((n, 6))
    k = np.arange(400, 700)
    w[k, 2] = 10.0 + 6.0 * np.sign(np.sin(2 * np.pi * 25.0 * (k - 400) * DT))
    rng = np.random.default_rng(9)
    tau = _link_torque(model, pay, q, dq, qdd, w) + rng.normal(0, 0.05, (n, 7))
    cfg = DynamicsConfig()
    scale = np.array([0.7, 0.7, 0.7, 0.07, 0.07, 0.07])  # what the simulated rig's held-out sweeps give
    st = WrenchEstimator(model, pay, dynamics=cfg, transient_scale=scale).estimate(q, dq, tau)
    without_rule = st.friction + transient_correction(st.transient_gap, scale, cfg)
    after = slice(702, 730)
    err = np.abs(st.transient[after, 2]).mean()
    err_without = np.abs(without_rule[after, 2]).mean()
    lag = np.abs(st.friction[after, 2]).mean()
    assert err < 0.3 * err_without and err_without > 0.3 * lag  # measured 0.18, 1.27 and 4.0 N
    # where the rule acts, it never reads more force on an axis than the slow observer does
    differs = np.abs(st.transient - without_rule) > 1e-12
    assert differs[:, 2].sum() > 100
    assert np.all(np.abs(st.transient[differs]) <= np.abs(st.friction[differs]) + 1e-12)


def test_online_estimator_equals_the_offline_one_sample_for_sample(model):
    pay = _payload()
    n = 1500
    q, dq, tau = _measured(model, pay, n, seed=5, noise_seed=0)
    fr = _friction(lead_s=0.005)
    from compliance.identification.wrench import fit_bias_model

    rff = fit_bias_model(q, dq, np.random.default_rng(1).normal(0, 0.2, (n, 6)), n_features=64)
    axes = {"dynamics": [1, 1, 1, 0, 1, 1], "friction": [1, 0, 1, 1, 1, 1], "rff": [0, 1, 0, 1, 0, 0]}
    scale = np.array([0.2, 0.0, 0.1, 0.02, 0.02, 0.0])  # the transient stage on four axes
    est = WrenchEstimator(model, pay, rff, dynamics=DynamicsConfig(), friction=fr, stage_axes=axes,
                          transient_scale=scale)
    bias = np.array([0.3, -0.2, 0.1, 0.01, 0.0, -0.02])
    off = est.estimate(q, dq, tau, bias=bias)
    on = est.online(bias=bias)
    out = np.array([on.update(q[i], dq[i], tau[i]) for i in range(n)])
    np.testing.assert_allclose(out, off.final, atol=1e-9)
    np.testing.assert_allclose(on.payload_stage, off.payload[-1], atol=1e-9)
    assert np.abs(off.transient - off.friction).max() > 1e-3  # the stage does something here
    with pytest.raises(ValueError, match="does not run online"):
        WrenchEstimator(model, pay, dynamics=DynamicsConfig(method="rnea")).online()


@pytest.mark.parametrize("variant", ["paper", "dynamics only", "dynamics on no axis", "transient without friction"])
def test_online_estimator_equals_the_offline_one_for_each_stage_set(model, variant):
    pay = _payload()
    n = 600
    w = np.zeros((n, 6))
    w[:, 2] = 4.0
    q, dq, tau = _measured(model, pay, n, seed=7, noise_seed=2, wrench=w)
    kw = {"paper": {}, "dynamics only": {"dynamics": DynamicsConfig()},
          "dynamics on no axis": {"dynamics": DynamicsConfig(), "stage_axes": {"dynamics": [0] * 6}},
          "transient without friction": {"dynamics": DynamicsConfig(), "transient_scale": np.full(6, 0.05)}}[variant]
    est = WrenchEstimator(model, pay, **kw)
    bias = np.array([0.1, 0.2, -0.3, 0.0, 0.01, 0.0])
    off = est.estimate(q, dq, tau, bias=bias)
    on = est.online(bias=bias)
    out = np.array([on.update(q[i], dq[i], tau[i]) for i in range(n)])
    np.testing.assert_allclose(out, off.final, atol=1e-9)
    np.testing.assert_allclose(on.payload_stage, off.payload[-1], atol=1e-9)


def _reference_online(model, payload, friction, gain, q, dq, tau, steps, mu=1e-3, fast_gain=None, scale=None,
                      sigmas=3.0, window=None):
    """Slow reference of the online observer with friction, a period per sample: the formulas
    written out with pinocchio's mass matrix and a dense solve; with ``fast_gain`` and ``scale``
    the transient stage too (its switch-over's running mean over ``window`` s)."""
    pm, pd = payload_model(model, payload)
    out, r, tf_f, u_prev, p_prev, tf_prev = [], None, None, None, None, None
    for i in range(q.shape[0]):
        g = pin.computeGeneralizedGravity(pm, pd, q[i])
        J = pin.computeFrameJacobian(pm, pd, q[i], model.tcp_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        C = pin.computeCoriolisMatrix(pm, pd, q[i], dq[i])
        M = pin.crba(pm, pd, q[i])
        M = np.triu(M) + np.triu(M, 1).T
        u = C.T @ dq[i] + tau[i] - g
        p = M @ dq[i]
        tf = friction.torque(dq[i], None if i == 0 else (dq[i] - dq[i - 1]) / steps[i])
        if r is None:
            r, tf_f = u.copy(), tf.copy()
            r_fast, tf_fast = u.copy(), tf.copy()
            v = d_prev2 = None
        else:
            h = min(steps[i], 0.5 / gain)
            r = (1 - gain * h) * r + gain * (h * u_prev - (p - p_prev))
            tf_f = (1 - gain * h) * tf_f + gain * h * tf_prev
            if fast_gain is not None:
                b = 1.0 - np.exp(-fast_gain * steps[i])
                r_fast = r_fast + b * (u_prev - (p - p_prev) / steps[i] - r_fast)
                tf_fast = tf_fast + b * (tf_prev - tf_fast)
        u_prev, p_prev, tf_prev = u, p, tf
        A = J @ J.T + mu**2 * np.eye(6)
        w = np.linalg.solve(A, J @ (r - tf_f))
        if fast_gain is not None:
            d = np.linalg.solve(A, J @ (r_fast - tf_fast)) - w
            s2 = np.where(scale > 0, scale, 1.0) ** 2
            if window is not None:
                d2 = np.minimum(d**2, 4.0 * s2)  # TRANSIENT_CLIP
                v = d2 if v is None else v + (1.0 - np.exp(-steps[i] / window)) * (d_prev2 - v)
                d_prev2 = d2
                s2 = np.where(np.abs(w + d) < np.abs(w), s2, s2 + sigmas**2 * v)  # where the fast reads more
            w = w + np.where(scale > 0, (1.0 - np.exp(-0.5 * d**2 / s2)) * d, 0.0)
        out.append(w)
    return np.array(out)


def test_online_estimator_with_irregular_periods_equals_a_slow_reference(model):
    """A real arm's loop misses cycles: each sample's own period, and a long gap clipped to 0.5 / K."""
    pay = _payload()
    n = 400
    q, dq, tau = _measured(model, pay, n, seed=9, noise_seed=3)
    fr = _friction()
    steps = np.random.default_rng(4).choice([1e-3, 2e-3, 3e-3], n)
    steps[200] = 0.05  # a gap longer than the observer's time constant
    cfg = DynamicsConfig()
    fr = _friction(lead_s=0.005)
    on = WrenchEstimator(model, pay, dynamics=cfg, friction=fr).online()
    out = np.array([on.update(q[i], dq[i], tau[i], dt=steps[i]) for i in range(n)])
    ref = _reference_online(model, pay, fr, cfg.observer_gain, q, dq, tau, steps)
    np.testing.assert_allclose(out, ref, atol=1e-8)
    # the transient stage's fast observer steps by the whole period (its factor is stable at any)
    scale = np.array([0.1, 0.1, 0.1, 0.0, 0.01, 0.01])
    on_t = WrenchEstimator(model, pay, dynamics=cfg, friction=fr, transient_scale=scale).online()
    out_t = np.array([on_t.update(q[i], dq[i], tau[i], dt=steps[i]) for i in range(n)])
    ref_t = _reference_online(model, pay, fr, cfg.observer_gain, q, dq, tau, steps, fast_gain=cfg.fast_gain,
                              scale=scale, sigmas=cfg.transient_sigmas, window=cfg.transient_window_s)
    np.testing.assert_allclose(out_t, ref_t, atol=1e-8)
    assert np.abs(out_t - out).max() > 1e-3
    # back on the nominal period, the same as a fresh estimator told the period each sample
    on2 = WrenchEstimator(model, pay, dynamics=cfg, friction=fr).online()
    on.reset()
    a = np.array([on.update(q[i], dq[i], tau[i]) for i in range(50)])
    b = np.array([on2.update(q[i], dq[i], tau[i], dt=DT) for i in range(50)])
    np.testing.assert_allclose(a, b, atol=1e-12)
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        on.update(q[0][:6], dq[0], tau[0])


def test_offline_estimator_on_irregular_sample_times_equals_the_online_one(model):
    """A real arm's recording misses cycles: given the sample times, the offline observer and friction
    filters step by each sample's period, sample for sample what the online estimator does with dt."""
    from compliance.identification.dynamics import observer_steps

    pay = _payload()
    n = 800
    q, dq, tau = _measured(model, pay, n, seed=11, noise_seed=5)
    fr = _friction()
    steps = np.random.default_rng(6).choice([1e-3, 1e-3, 2e-3, 4e-3], n)
    steps[300] = 0.03  # longer than 0.5 / K: clipped, as online
    fr = _friction(lead_s=0.005)
    t = 2.0 + np.cumsum(steps)
    est = WrenchEstimator(model, pay, dynamics=DynamicsConfig(), friction=fr,
                          transient_scale=np.array([0.1, 0.1, 0.1, 0.01, 0.0, 0.01]))
    bias = np.array([0.2, 0.0, -0.1, 0.0, 0.0, 0.01])
    off = est.estimate(q, dq, tau, bias=bias, t=t)
    on = est.online(bias=bias)
    out = np.array([on.update(q[i], dq[i], tau[i], dt=None if i == 0 else t[i] - t[i - 1]) for i in range(n)])
    np.testing.assert_allclose(out, off.final, atol=1e-9)
    # at the configured period the sample times change nothing, bit for bit
    regular = est.estimate(q, dq, tau, bias=bias)
    np.testing.assert_array_equal(est.estimate(q, dq, tau, bias=bias, t=np.arange(n) * DT).final, regular.final)
    assert observer_steps(np.arange(n) * DT, DynamicsConfig()) is None
    assert np.abs(off.final - regular.final).max() > 0.05  # the periods matter where they vary
    with pytest.raises(ValueError, match="t: expected non-decreasing finite sample times"):
        est.estimate(q, dq, tau, t=t[::-1].copy())
    with pytest.raises(ValueError, match=r"t: expected shape \(800,\)"):
        est.estimate(q, dq, tau, t=t[:10])


def test_friction_fit_on_irregular_sessions_recovers_the_coefficients():
    from compliance.identification.dynamics import observer_steps

    rng = np.random.default_rng(7)
    true = JointFriction(viscous=rng.uniform(0.05, 0.3, 7), coulomb=rng.uniform(0.05, 0.2, 7), v_smooth=0.02,
                         rms_before=np.zeros(7), rms_after=np.zeros(7), n_samples=0)
    cfg = DynamicsConfig(observer_gain=50.0)
    lp = ObserverFilter(cfg.observer_gain, cfg.dt)
    dqs, res, steps = [], [], []
    for s in range(2):
        _, _, dq, _ = _trajectory(3000, seed=s)
        h = observer_steps(np.cumsum(rng.choice([1e-3, 3e-3], 3000)), cfg)
        dqs.append(dq)
        res.append(lp.filter(true.torque(dq), h) + rng.normal(0, 0.1, 7))
        steps.append(h)
    fit = fit_joint_friction(dqs, res, v_smooth=0.02, lowpass=lp, steps=steps)
    np.testing.assert_allclose(fit.viscous, true.viscous, atol=1e-9)
    np.testing.assert_allclose(fit.coulomb, true.coulomb, atol=1e-9)
    # the filter with each sample's own period, against its recursion written out
    x = rng.normal(size=(50, 3))
    h = np.r_[1e-3, rng.uniform(5e-4, 4e-3, 49)]
    ref = np.empty_like(x)
    ref[0] = x[0]
    for i in range(1, 50):
        ref[i] = (1 - 50.0 * h[i]) * ref[i - 1] + 50.0 * h[i] * x[i - 1]
    np.testing.assert_allclose(lp.filter(x, h), ref, rtol=1e-12, atol=1e-14)


def test_paper_estimator_repeats_the_session_bias_stage(model):
    _, q, dq, qdd = _trajectory(200)
    tau = _link_torque(model, None, q, dq, qdd, np.zeros((200, 6)))
    st = WrenchEstimator(model).estimate(q, dq, tau)
    assert st.dynamics is st.session_bias and st.friction is st.session_bias
    assert WrenchEstimator(model).variant == "paper"
    with pytest.raises(ValueError, match="needs a dynamics stage"):
        WrenchEstimator(model, friction=JointFriction(np.zeros(7), np.zeros(7), 0.02, np.zeros(7), np.zeros(7), 0))


def _stages(sb, dyn, fric, rff):
    z = np.zeros(6)
    return WrenchStages(raw=sb, payload=sb, session_bias=sb, dynamics=dyn, friction=fric, rff=rff, bias=z, applied={})


def test_stage_selection_keeps_a_correction_only_where_it_lowers_the_rms():
    rng = np.random.default_rng(2)
    base = rng.normal(0, 1.0, (1000, 6))
    noise = rng.normal(0, 0.1, (1000, 6))
    dyn = base * np.array([0.2, 0.2, 0.2, 1.5, 0.2, 0.2])  # helps everywhere but tx
    fric = dyn + noise * np.array([0, 0, 0, 0, 0, 30])  # hurts tz only
    rff = fric * np.array([0.5, 1, 1, 1, 1, 1])  # helps fx
    axes, rms = select_stage_axes([_stages(base, dyn, fric, rff)])
    np.testing.assert_array_equal(axes["dynamics"], [1, 1, 1, 0, 1, 1])
    np.testing.assert_array_equal(axes["rff"][0], True)
    assert not axes["friction"][5]
    assert np.all(rms["rff"] <= rms["session_bias"] + 1e-12)


@pytest.mark.slow
def test_on_the_simulated_rig_each_stage_lowers_the_held_out_error():
    """MuJoCo rig: without mismatch the dynamics stage brings free-space motion to the sensor's noise;
    with the simulator's mismatch and friction, friction identified on one sweep generalises to another."""
    from hardware.fake import MemorySink
    from hardware.mujoco_fr3 import MujocoRig, MujocoRigConfig
    from compliance.session import SessionSpec

    def sweep(rig, seed, held_out=False):
        sink = MemorySink()
        rig.record_session(SessionSpec(f"sweep-{seed}", "free_space_sweep", seed=seed, duration_s=6.0, speed="fast",
                                       cameras=False, held_out=held_out), sink)
        rec = sink.to_recording()
        hold = initial_hold_mask(rec["phase"], rec.t, still_phases=(0, 1))
        return rec["follower.q"], rec["follower.dq"], rec["follower.tau_J"], hold

    exact = MujocoRig(MujocoRigConfig(cameras=[], model_mismatch=False))
    exact.connect()
    er = exact.scene.eraser
    pay = _payload(er.mass, er.com_flange)
    model = Fr3Model(exact.tcp_offset)
    q, dq, tau, hold = sweep(exact, 11)
    st = WrenchEstimator(model, pay, dynamics=DynamicsConfig()).estimate(q, dq, tau, hold=hold)
    moving = ~hold
    noise = np.sqrt(np.mean(st.dynamics[hold, :3] ** 2, 0))  # the sensor alone, arm still
    static = np.sqrt(np.mean(st.session_bias[moving, :3] ** 2, 0))
    dynamic = np.sqrt(np.mean(st.dynamics[moving, :3] ** 2, 0))
    assert np.all(static > 3 * dynamic)
    assert np.all(dynamic < 2.0 * noise + 0.1)  # moving reads like still, up to the drift

    rig = MujocoRig(MujocoRigConfig(cameras=[]))
    rig.connect()
    model = Fr3Model(rig.tcp_offset)
    er = rig.scene.eraser
    dyn = identify_wrench_dynamics(model, _payload(er.mass, er.com_flange), [sweep(rig, 12)], [sweep(rig, 13, True)])
    r = dyn.heldout_rms
    assert np.all(r["dynamics"][:3] < r["session_bias"][:3])
    assert np.all(r["friction"][:3] < r["dynamics"][:3])
    assert np.linalg.norm(r["friction"][:3]) < 0.6 * np.linalg.norm(r["dynamics"][:3])  # friction: the larger term
    alt = dyn.alternatives
    assert np.linalg.norm(alt["observer"][:3]) < np.linalg.norm(alt["rnea"][:3])
    # the friction's tanh width: the held-out best of the grid; the simulator's dry friction switches
    # within far less than the former fixed 0.02 rad/s
    widths = dyn.friction_widths
    assert tuple(widths) == FRICTION_WIDTHS
    force_ms = {w: float(np.sum(r[:3] ** 2)) for w, r in widths.items()}
    assert dyn.friction.v_smooth == min(force_ms, key=force_ms.get) < 0.02
    assert force_ms[dyn.friction.v_smooth] < 0.8 * force_ms[0.02]
    # then the Coulomb term's lead at that width: the held-out best of the candidates (here 5 ms: the
    # simulator's dry friction turns with the load before the velocity does)
    leads = dyn.friction_leads
    assert tuple(leads) == FRICTION_LEADS
    np.testing.assert_allclose(leads[0.0], widths[dyn.friction.v_smooth])
    lead_ms = {t: float(np.sum(r[:3] ** 2)) for t, r in leads.items()}
    assert dyn.friction.lead_s == min(lead_ms, key=lead_ms.get) > 0.0
    np.testing.assert_allclose(alt["observer"], leads[dyn.friction.lead_s])
    # the transient stage: its cost in free space bounded, its gain in contact against the true wrench
    on = dyn.stage_axes["transient"]
    assert np.all(on[:3]) and np.all(r["transient"] <= 1.1 * r["friction"] + 1e-12)
    sink = MemorySink()
    rig.record_session(SessionSpec("demo", "demonstration", seed=14, operator="op0", referent="left", manner="firmly",
                                   duration_s=14.0, cameras=False), sink)
    rec = sink.to_recording()
    hold = initial_hold_mask(rec["phase"], rec.t, still_phases=(0, 1))
    st = dyn.estimator(model, _payload(er.mass, er.com_flange)).estimate(
        rec["follower.q"], rec["follower.dq"], rec["follower.tau_J"], hold=hold)
    truth = rec["truth.contact_wrench"]
    contact = np.linalg.norm(truth[:, :3], axis=1) > 0.5
    assert contact.mean() > 0.3
    err_slow = np.sqrt(np.mean((st.friction - truth)[contact, :3] ** 2, 0))
    err_trn = np.sqrt(np.mean((st.transient - truth)[contact, :3] ** 2, 0))
    assert np.all(err_trn < 0.95 * err_slow)


def test_a_config_pickled_before_the_transient_fields_loads_with_their_defaults(model):
    import pickle

    cfg = DynamicsConfig(observer_gain=80.0)
    state = dict(cfg.__dict__)
    for name in ("fast_gain", "transient_sigmas", "transient_window_s"):
        state.pop(name)
    old = DynamicsConfig.__new__(DynamicsConfig)
    old.__setstate__(state)
    assert old.observer_gain == 80.0 and old.fast_gain == DynamicsConfig().fast_gain and old.transient
    assert pickle.loads(pickle.dumps(DynamicsConfig(fast_gain=None))).fast_gain is None
    # an identified model from before the stage: the estimator runs without it
    from compliance.identification.wrench import WrenchDynamicsModel

    dyn = WrenchDynamicsModel(config=old)
    del dyn.__dict__["transient_scale"]
    assert dyn.estimator(model, None).transient_scale is None and dyn.to_dict()["transient_scale"] is None
