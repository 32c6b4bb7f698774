"""Wrench estimation stages, session bias, RFF ridge bias model and noise floor."""

import numpy as np
import pytest

from compliance.identification.payload import PayloadEstimate, gravity_regressor
from compliance.identification.wrench import (
    RffRidge,
    WrenchEstimator,
    estimate_wrench_from_recording,
    fit_bias_model,
    initial_hold_mask,
    noise_floor,
    session_bias,
    stage_rmse,
)
from compliance.robot_model import Q_HOME, Fr3Model
from compliance.session import Phase, SessionKind, SessionMetadata, SessionRecording, SessionSpec
from hardware.fake import FakeRig

THETA = np.array([0.5, 0.5 * 0.01, 0.5 * -0.015, 0.5 * 0.06])


@pytest.fixture(scope="module")
def model():
    return Fr3Model(tcp_offset=0.12)


def _payload():
    return PayloadEstimate(mass=THETA[0], com=THETA[1:] / THETA[0], theta=THETA, residuals=np.zeros((1, 7)),
                           rms_residual=0.0, condition_number=1.0, scaled_condition_number=1.0,
                           singular_values=np.ones(4), n_poses=15)


def _trajectory(n, seed, amp=0.25):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 1000.0
    w = rng.uniform(0.2, 0.8, 7)
    ph = rng.uniform(0, 2 * np.pi, 7)
    q = Q_HOME + amp * np.sin(2 * np.pi * w * t[:, None] + ph)
    dq = amp * 2 * np.pi * w * np.cos(2 * np.pi * w * t[:, None] + ph)
    return t, q, dq


def _torques(model, q, wrench, extra=None):
    tau = np.empty_like(q)
    for i, qi in enumerate(q):
        tau[i] = model.gravity(qi) + gravity_regressor(model, qi) @ THETA + model.tcp_jacobian(qi).T @ wrench[i]
    return tau if extra is None else tau + extra


# -- RFF ridge ---------------------------------------------------------------------------------
def _smooth(X):
    return np.stack([np.sin(X[:, 0]) + 0.5 * X[:, 1] ** 2, np.cos(X[:, 0] + X[:, 1])], axis=1)


def test_rff_reproduces_smooth_function():
    rng = np.random.default_rng(0)
    X = rng.uniform(-2, 2, (4000, 2))
    Xt = rng.uniform(-1.8, 1.8, (1000, 2))
    m = RffRidge(n_features=512, length_scale=1.0, ridge=1e-3, seed=0).fit(X, _smooth(X))
    err = m.predict(Xt) - _smooth(Xt)
    assert np.sqrt(np.mean(err**2)) < 0.01
    # The paper's defaults give a very smooth (nearly linear) model: a much worse fit here.
    wide = RffRidge().fit(X, _smooth(X))
    assert np.sqrt(np.mean((wide.predict(Xt) - _smooth(Xt)) ** 2)) > 5 * np.sqrt(np.mean(err**2))


def test_rff_closed_form_matches_explicit_ridge_and_is_per_output():
    rng = np.random.default_rng(1)
    X = rng.standard_normal((300, 3)) * [1.0, 5.0, 0.1] + [0.0, 2.0, -1.0]
    Y = np.stack([X[:, 0] * X[:, 1], np.tanh(X[:, 2] * 10)], axis=1)
    m = RffRidge(n_features=64, length_scale=2.0, ridge=0.3, seed=4).fit(X, Y)
    P = m.features(X)
    Pc, Yc = P - P.mean(0), Y - Y.mean(0)
    W = np.linalg.solve(Pc.T @ Pc + 0.3 * np.eye(64), Pc.T @ Yc)
    np.testing.assert_allclose(m.coef_, W, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(m.intercept_, Y.mean(0) - P.mean(0) @ W, atol=1e-10)
    one = RffRidge(n_features=64, length_scale=2.0, ridge=0.3, seed=4).fit(X, Y[:, 1])
    np.testing.assert_allclose(one.predict(X), m.predict(X)[:, 1], atol=1e-10)
    assert one.predict(X).shape == (300,)
    np.testing.assert_allclose(m.mean_, X.mean(0))
    np.testing.assert_allclose(m.scale_, X.std(0))
    # the blocked in-place prediction is the model's formula, whatever the block size
    for chunk in (7, 64, 4096):
        np.testing.assert_allclose(m.predict(X, chunk=chunk), P @ m.coef_ + m.intercept_, rtol=1e-12, atol=1e-12)


def test_rff_save_load_roundtrip(tmp_path):
    rng = np.random.default_rng(2)
    X = rng.standard_normal((200, 14))
    Y = rng.standard_normal((200, 6))
    m = RffRidge(seed=3).fit(X, Y)
    m.save(tmp_path / "rff.npz")
    m2 = RffRidge.load(tmp_path / "rff.npz")
    for name in ("mean_", "scale_", "omega_", "phase_", "coef_", "intercept_"):
        np.testing.assert_array_equal(getattr(m2, name), getattr(m, name))
    np.testing.assert_allclose(m2.predict(X), m.predict(X), rtol=0, atol=1e-12)
    assert m2.get_params() == m.get_params()


def test_rff_validation():
    with pytest.raises(RuntimeError, match="fit"):
        RffRidge().predict(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="length_scale"):
        RffRidge(length_scale=0.0)
    m = RffRidge(n_features=8).fit(np.random.default_rng(0).standard_normal((10, 3)), np.zeros(10))
    with pytest.raises(ValueError, match="expected 3 columns"):
        m.predict(np.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"Y: expected shape \(10,\)"):
        RffRidge().fit(np.zeros((10, 3)), np.zeros(9))


def test_rff_constant_input_column_is_harmless():
    rng = np.random.default_rng(5)
    X = np.hstack([rng.uniform(-1, 1, (500, 1)), np.ones((500, 1))])
    m = RffRidge(n_features=128, length_scale=1.0, ridge=1e-3).fit(X, np.sin(2 * X[:, 0]))
    assert np.all(np.isfinite(m.predict(X)))
    assert np.sqrt(np.mean((m.predict(X) - np.sin(2 * X[:, 0])) ** 2)) < 0.01


# -- wrench estimation -----------------------------------------------------------------------
def test_stages_recover_wrench_payload_and_bias(model):
    n = 3000
    t, q, dq = _trajectory(n, seed=0)
    rng = np.random.default_rng(1)
    w = np.zeros((n, 6))
    w[1000:] = rng.standard_normal((n - 1000, 6)) * [5, 5, 10, 0.5, 0.5, 0.5]
    bias_w = np.array([0.8, -0.4, 1.2, 0.05, -0.03, 0.02])
    # A constant wrench-space sensor bias (as the session bias models it).
    tau = _torques(model, q, w + bias_w)
    est = WrenchEstimator(model, payload=_payload())
    hold = np.zeros(n, bool)
    hold[:1000] = True
    st = est.estimate(q, dq, tau, hold=hold)
    np.testing.assert_allclose(st.session_bias, w, atol=2e-3)
    np.testing.assert_allclose(st.bias, bias_w, atol=1e-4)
    # raw differs from +payload by exactly the payload's wrench-space image.
    _, Jt, Jf, R = est.kinematics(q[:50])
    dpay = est.wrench_from_torque(Jt, np.einsum("nij,j->ni", gravity_regressor(model, q[:50]), THETA))
    np.testing.assert_allclose(st.raw[:50] - st.payload[:50], dpay, atol=1e-10)
    assert np.abs(st.raw - w).max() > 1.0
    assert st.applied == {"variant": "paper", "payload": True, "session_bias": True, "dynamics": False,
                          "friction": False, "transient": False, "rff": False}
    np.testing.assert_array_equal(st.rff, st.session_bias)
    r = stage_rmse(st, w)
    assert r["raw"].mean() > r["payload"].mean() > r["session_bias"].mean()
    assert r["session_bias"].max() < 1e-3


def test_undamped_pseudo_inverse_exact(model):
    n = 200
    _, q, dq = _trajectory(n, seed=3)
    w = np.random.default_rng(4).standard_normal((n, 6)) * 10
    tau = np.stack([model.gravity(x) for x in q]) + np.einsum("nij,ni->nj", np.stack([model.tcp_jacobian(x) for x in q]), w)
    st = WrenchEstimator(model, damping=0.0).estimate(q, dq, tau)
    np.testing.assert_allclose(st.raw, w, atol=1e-8)
    assert st.applied["session_bias"] is False and np.all(st.bias == 0)


def test_rff_bias_model_removes_configuration_dependent_bias(model):
    def bias_of(q, dq):  # smooth configuration/velocity dependent wrench error
        return np.stack([0.8 * np.sin(q[:, 0] * 3), 0.5 * q[:, 1], 0.6 * dq[:, 2], 0.05 * q[:, 3],
                         0.04 * np.cos(q[:, 4] * 2), 0.03 * dq[:, 5]], axis=1)

    _, q_s, dq_s = _trajectory(8000, seed=10, amp=0.3)
    _, q_h, dq_h = _trajectory(4000, seed=11, amp=0.3)
    est0 = WrenchEstimator(model, payload=_payload())
    sweep = est0.estimate(q_s, dq_s, _torques(model, q_s, bias_of(q_s, dq_s)), bias=np.zeros(6))
    rff = fit_bias_model([q_s], [dq_s], [sweep.session_bias])  # the paper's 512 / 30 / 0.1
    est = WrenchEstimator(model, payload=_payload(), rff=rff)
    held = est.estimate(q_h, dq_h, _torques(model, q_h, bias_of(q_h, dq_h)), bias=np.zeros(6))
    nf = noise_floor(held.session_bias, held.rff)
    assert np.all(nf.used_corrected)
    assert np.all(nf.rms_corrected < 0.5 * nf.rms_raw)
    with pytest.raises(ValueError, match="rff: expected a fitted RffRidge"):
        WrenchEstimator(model, rff=RffRidge(n_features=8).fit(np.zeros((4, 3)) + np.arange(4)[:, None], np.zeros(4)))


def test_noise_floor_raw_is_the_estimate_without_rff(model):
    """An RFF model that reads a force where the held-out session holds still, and helps nowhere:
    the raw side of the noise floor must be the estimator without it (its own session bias), not
    the stage before it inside the full estimate (whose bias carries the RFF's reading at the hold)."""
    _, q_s, dq_s = _trajectory(6000, seed=12, amp=0.3)
    # a fitted "bias" the held-out session does not have: 1.5 N on fx plus a posture term
    fake = np.zeros((q_s.shape[0], 6))
    fake[:, 0] = 1.5 + 2.0 * (q_s[:, 0] - Q_HOME[0])
    rff = fit_bias_model([q_s], [dq_s], [fake])
    _, q_h, dq_h = _trajectory(4000, seed=13, amp=0.3)
    q_h[:1000], dq_h[:1000] = q_h[1000], 0.0  # a 1 s still hold first
    rng = np.random.default_rng(3)
    tau_h = _torques(model, q_h, np.zeros((4000, 6)), extra=0.02 * rng.standard_normal((4000, 7)))
    hold = np.arange(1000)
    full = WrenchEstimator(model, payload=_payload(), rff=rff).estimate(q_h, dq_h, tau_h, hold=hold)
    bare = WrenchEstimator(model, payload=_payload()).estimate(q_h, dq_h, tau_h, hold=hold)
    np.testing.assert_allclose(full.without_rff, bare.final, atol=1e-9)
    np.testing.assert_allclose(full.rff_at_hold, rff.predict(np.hstack([q_h, dq_h]))[hold].mean(0), atol=1e-9)
    assert full.rff_at_hold[0] > 0.5
    nf = noise_floor(full.without_rff, full.rff)
    assert not nf.used_corrected[0]  # the RFF only adds its posture term on fx
    assert nf.rms_corrected[0] > 2 * nf.rms_raw[0]
    # the stage before the RFF inside the full estimate carries the 1.5 N offset the RFF "removes"
    assert np.sqrt(np.mean(full.before_rff[:, 0] ** 2)) > 1.0
    assert bare.rff_at_hold is None and WrenchEstimator(model, payload=_payload(), rff=rff).estimate(
        q_h, dq_h, tau_h, bias=np.zeros(6)).rff_at_hold is None


def test_noise_floor_takes_per_axis_minimum():
    rng = np.random.default_rng(0)
    raw = rng.standard_normal((5000, 6)) * [1, 1, 1, 0.1, 0.1, 0.1] + [2, 0, 0, 0.3, 0, 0]
    corrected = raw.copy()
    corrected[:, 0] -= 2.0  # bias removed: better
    corrected[:, 3] -= 0.3
    corrected[:, 1] *= 1.5  # made worse: raw is kept
    nf = noise_floor([raw[:2500], raw[2500:]], [corrected[:2500], corrected[2500:]])
    np.testing.assert_allclose(nf.rms_raw, np.sqrt(np.mean(raw**2, 0)))
    np.testing.assert_allclose(nf.rms_corrected, np.sqrt(np.mean(corrected**2, 0)))
    np.testing.assert_array_equal(nf.used_corrected, [True, False, False, True, False, False])
    np.testing.assert_allclose(nf.sigma, np.minimum(nf.rms_raw, nf.rms_corrected))
    assert nf.n_samples == 5000
    with pytest.raises(ValueError, match="equal shapes"):
        noise_floor(raw, corrected[:10])


def test_noise_floor_per_session_pools_to_the_floor():
    rng = np.random.default_rng(1)
    quiet, loud = rng.standard_normal((1000, 6)) * 0.1, rng.standard_normal((3000, 6)) * 0.3
    raw = [quiet + 0.5, loud + 0.5]  # a bias the correction removes on every axis but the last
    corrected = [r - [0.5, 0.5, 0.5, 0.5, 0.5, -1.0] for r in raw]
    nf = noise_floor(raw, corrected)
    chosen = [np.where(nf.used_corrected, c, r) for r, c in zip(raw, corrected)]
    np.testing.assert_allclose(nf.sigma_per_session, [np.sqrt(np.mean(x**2, 0)) for x in chosen])
    assert nf.samples_per_session == (1000, 3000)
    pooled = np.sqrt(np.average(nf.sigma_per_session**2, axis=0, weights=nf.samples_per_session))
    np.testing.assert_allclose(pooled, nf.sigma)
    assert nf.sigma_per_session[0, 0] < 0.15 < 0.25 < nf.sigma_per_session[1, 0]  # the spread shows
    assert noise_floor(np.vstack(raw), np.vstack(corrected)).sigma_per_session is None
    empty = noise_floor([raw[0], raw[0][:0], raw[1]], [corrected[0], corrected[0][:0], corrected[1]])
    assert empty.samples_per_session == (1000, 0, 3000) and np.isnan(empty.sigma_per_session[1]).all()
    np.testing.assert_allclose(empty.sigma_per_session[[0, 2]], nf.sigma_per_session)


def test_initial_hold_mask_and_bias():
    t = np.arange(4000) / 1000.0
    phase = np.full(4000, float(Phase.WIPING))
    phase[:1500] = Phase.HOLD
    m = initial_hold_mask(phase, t)
    np.testing.assert_array_equal(np.flatnonzero(m), np.arange(500, 1500))
    w = np.zeros((4000, 6))
    w[500:1500] = 2.0
    np.testing.assert_allclose(session_bias(w, m), 2.0)
    with pytest.raises(ValueError, match="start with a still hold"):
        initial_hold_mask(phase[1500:], t[1500:])
    short = phase.copy()
    short[300:] = Phase.WIPING
    with pytest.raises(ValueError, match="initial hold lasts"):
        initial_hold_mask(short, t)


def test_estimate_from_recording(model):
    n = 2500
    t, q, dq = _trajectory(n, seed=6)
    w = np.zeros((n, 6))
    w[1200:, 2] = 8.0
    bias_w = np.array([0.5, 0.2, -0.7, 0.0, 0.01, 0.0])
    phase = np.full((n, 1), float(Phase.WIPING))
    phase[:1000] = Phase.HOLD
    spec = SessionSpec("demo-op0-left-firmly-e00", SessionKind.DEMONSTRATION, 0, operator="op0", referent="left",
                       manner="firmly")
    rec = SessionRecording(SessionMetadata(spec, FakeRig().settings, "0"), t,
                           {"follower.q": q, "follower.dq": dq, "follower.tau_J": _torques(model, q, w + bias_w),
                            "phase": phase}, {}, True)
    st = estimate_wrench_from_recording(rec, WrenchEstimator(model, payload=_payload()))
    np.testing.assert_allclose(st.final, w, atol=2e-3)
