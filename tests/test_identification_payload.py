"""Payload identification: regressor sign convention against pinocchio, exact recovery, errors."""

import numpy as np
import pinocchio as pin
import pytest

from compliance.identification.payload import (
    PayloadIdentificationError,
    gravity_regressor,
    identify_payload,
    payload_torque,
    static_pose_means,
    static_pose_means_from_recording,
)
from compliance.robot_model import Q_HOME, Fr3Model

MASS = 0.42
COM = np.array([0.012, -0.018, 0.061])


@pytest.fixture(scope="module")
def model():
    return Fr3Model(tcp_offset=0.1)


def _with_point_mass(model, mass, com):
    """A copy of the pinocchio model with a point mass at ``com`` (flange frame) on joint 7."""
    m2 = model.model.copy()
    fl = m2.frames[model.flange_frame_id]
    m2.inertias[fl.parentJoint] = m2.inertias[fl.parentJoint] + pin.Inertia(mass, fl.placement.act(com), np.zeros((3, 3)))
    return m2, m2.createData()


def _poses(model, n, seed):
    rng = np.random.default_rng(seed)
    lo, hi = model.q_lower, model.q_upper
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return mid + 0.8 * half * rng.uniform(-1, 1, (n, 7))


def test_regressor_matches_added_point_mass(model):
    m2, d2 = _with_point_mass(model, MASS, COM)
    theta = np.r_[MASS, MASS * COM]
    qs = _poses(model, 10, seed=0)
    A = gravity_regressor(model, qs)
    assert A.shape == (10, 7, 4)
    for q, Aq in zip(qs, A):
        dg = pin.computeGeneralizedGravity(m2, d2, q) - model.gravity(q)
        np.testing.assert_allclose(dg, Aq @ theta, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(gravity_regressor(model, qs[0]), A[0])


def test_positive_mass_pulls_down(model):
    # With the arm stretched horizontally along base x, an added mass loads joint 2 (about base y)
    # the same way as the arm's own weight.
    q = np.array([0.0, np.pi / 2 - 0.2, 0.0, -0.2, 0.0, 1.5, 0.0])
    A = gravity_regressor(model, q)
    assert np.sign(A[1, 0]) == np.sign(model.gravity(q)[1]) != 0


def test_identify_exact_on_noise_free_torques(model):
    m2, d2 = _with_point_mass(model, MASS, COM)
    qs = _poses(model, 15, seed=1)
    taus = np.stack([pin.computeGeneralizedGravity(m2, d2, q) for q in qs])
    est = identify_payload(model, qs, taus)
    assert abs(est.mass - MASS) < 1e-9
    np.testing.assert_allclose(est.com, COM, atol=1e-9)
    assert est.rms_residual < 1e-9 and est.residuals.shape == (15, 7)
    assert est.n_poses == 15 and 1.0 <= est.scaled_condition_number < 100
    np.testing.assert_allclose(payload_torque(model, qs, est), taus - np.stack([model.gravity(q) for q in qs]),
                               atol=1e-9)
    again = type(est).from_dict(est.to_dict())
    np.testing.assert_array_equal(again.theta, est.theta)


def test_identify_with_noise_reports_residuals(model):
    m2, d2 = _with_point_mass(model, MASS, COM)
    rng = np.random.default_rng(3)
    qs = _poses(model, 15, seed=2)
    taus = np.stack([pin.computeGeneralizedGravity(m2, d2, q) for q in qs]) + 0.02 * rng.standard_normal((15, 7))
    est = identify_payload(model, qs, taus)
    assert abs(est.mass - MASS) < 0.03
    np.testing.assert_allclose(est.com, COM, atol=0.01)
    assert 0.01 < est.rms_residual < 0.03


def test_rank_deficient_names_unexcited_unknown(model):
    # Every pose the same, flange z along gravity: m*c_z produces no torque at all.
    q = Q_HOME.copy()
    R = model.tcp_transform(q)[:3, :3]
    assert abs(abs(R[2, 2]) - 1) < 0.05
    qs = np.tile(q, (15, 1))
    taus = np.stack([model.gravity(x) for x in qs])
    with pytest.raises(PayloadIdentificationError, match=r"ill-conditioned|rank-deficient") as exc:
        identify_payload(model, qs, taus)
    assert "m*c_z" in str(exc.value)


def test_rank_deficient_when_only_joint7_turns(model):
    # Poses differing only by joint 7 about a vertical flange axis never excite m*c_z.
    q = np.array([0.0, 0.0, 0.0, -np.pi / 2, 0.0, np.pi / 2, 0.0])
    R = model.tcp_transform(q)[:3, :3]
    assert abs(abs(R[2, 2]) - 1) < 1e-9
    qs = np.tile(q, (8, 1))
    qs[:, 6] = np.linspace(-2.5, 2.5, 8)
    taus = np.stack([model.gravity(x) for x in qs])
    with pytest.raises(PayloadIdentificationError, match="rank-deficient") as exc:
        identify_payload(model, qs, taus)
    assert "['m*c_z']" in str(exc.value)


def test_input_validation(model):
    qs = _poses(model, 5, seed=0)
    with pytest.raises(ValueError, match=r"tau: expected shape \(5, 7\)"):
        identify_payload(model, qs, np.zeros((4, 7)))
    with pytest.raises(ValueError, match=r"q: expected shape \(N, 7\)"):
        identify_payload(model, np.zeros((5, 6)), np.zeros((5, 6)))


def _calibration_arrays(model, n_poses=4, hold_s=1.5, move_s=0.5, fs=1000.0):
    m2, d2 = _with_point_mass(model, MASS, COM)
    qs = _poses(model, n_poses, seed=7)
    t, q, tau, idx = [], [], [], []
    time = 0.0
    rng = np.random.default_rng(0)
    for p, qp in enumerate(qs):
        for _ in range(int(move_s * fs)):
            t.append(time); q.append(qp + 0.1); tau.append(np.full(7, 99.0)); idx.append(-1); time += 1 / fs
        tau_p = pin.computeGeneralizedGravity(m2, d2, qp)
        for j in range(int(hold_s * fs)):
            transient = 3.0 if j < 0.25 * fs else 0.0  # settling, inside the skipped 0.3 s
            t.append(time); q.append(qp); tau.append(tau_p + transient + 1e-3 * rng.standard_normal(7))
            idx.append(p); time += 1 / fs
    t = np.arange(len(t)) / fs
    return t, np.array(q), np.array(tau), np.array(idx, float), qs, m2, d2


def test_static_pose_means_skip_settling(model):
    t, q, tau, idx, qs, m2, d2 = _calibration_arrays(model)
    sp = static_pose_means(t, q, tau, idx[:, None])
    np.testing.assert_array_equal(sp.pose_id, [0, 1, 2, 3])
    np.testing.assert_allclose(sp.q, qs, atol=1e-12)
    exact = np.stack([pin.computeGeneralizedGravity(m2, d2, x) for x in qs])
    np.testing.assert_allclose(sp.tau, exact, atol=2e-4)
    assert np.all(sp.n_samples == 1200)
    with pytest.raises(ValueError, match="calibration pose 0"):
        static_pose_means(t, q, tau, idx, settle_s=1.46)
    with pytest.raises(ValueError, match="no still hold"):
        static_pose_means(t, q, tau, np.full_like(idx, -1))


def test_static_pose_means_from_recording(model):
    from compliance.session import SessionKind, SessionMetadata, SessionRecording, SessionSpec
    from hardware.fake import FakeRig

    t, q, tau, idx, qs, *_ = _calibration_arrays(model, n_poses=2)
    spec = SessionSpec("calib-s000", SessionKind.STATIC_CALIBRATION, seed=0, cameras=False)
    rec = SessionRecording(SessionMetadata(spec, FakeRig().settings, "0"), t,
                           {"follower.q": q, "follower.tau_J": tau, "calibration_pose": idx[:, None]}, {}, True)
    sp = static_pose_means_from_recording(rec)
    np.testing.assert_allclose(sp.q, qs, atol=1e-12)
