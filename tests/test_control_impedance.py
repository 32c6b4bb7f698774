"""Cartesian impedance law: exact zero, finite-difference J^T K e, clipping, rate limit, nullspace."""

import numpy as np
import pinocchio as pin
import pytest
from scipy.linalg import sqrtm

from compliance.control import CartesianImpedanceController, ImpedanceConfig, damping_from_stiffness
from compliance.robot_model import Q_HOME, Fr3Model


@pytest.fixture(scope="module")
def fr3():
    return Fr3Model(tcp_offset=0.1)


def random_q(rng, fr3):
    """A posture near home: inside the joint limits and away from singular stretched poses."""
    q = Q_HOME + rng.uniform(-0.3, 0.3, 7)
    assert np.all(q > fr3.q_lower) and np.all(q < fr3.q_upper)
    return q


def fd_jacobian(fr3, q, h=1e-6):
    """Slow reference: central differences of the TCP position and orientation (base frame)."""
    J = np.zeros((6, 7))
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = h
        Tp, Tm = fr3.tcp_transform(q + dq), fr3.tcp_transform(q - dq)
        J[:3, j] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        J[3:, j] = pin.log3(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * h)
    return J


def bare_config(**kw):
    base = dict(torque_rate_limit=None, nullspace_stiffness=0.0, nullspace_damping=0.0, coriolis=False)
    base.update(kw)
    return ImpedanceConfig(**base)


def test_zero_error_zero_velocity_gives_zero_cartesian_term(fr3):
    rng = np.random.default_rng(0)
    ctrl = CartesianImpedanceController(fr3, ImpedanceConfig(torque_rate_limit=None))
    for _ in range(5):
        q = random_q(rng, fr3)
        ctrl.reset(q)
        K = rng.uniform([50] * 3 + [5] * 3, [1500] * 3 + [100] * 3)
        ctrl.compute(q, np.zeros(7), fr3.tcp_transform(q), K)
        assert np.abs(ctrl.last.pose_error).max() < 1e-12
        assert np.abs(ctrl.last.wrench).max() < 1e-9
        assert np.abs(ctrl.last.tau_task).max() < 1e-9
        assert np.abs(ctrl.last.tau_coriolis).max() == 0.0
    # At the nullspace posture, at rest, with zero error, the whole command vanishes.
    ctrl.reset(Q_HOME)
    tau = ctrl.compute(Q_HOME, np.zeros(7), fr3.tcp_pose(Q_HOME), np.full(6, 300.0))
    np.testing.assert_allclose(tau, 0.0, atol=1e-9)


@pytest.mark.parametrize("pose_form", ["T", "rotvec", "quat"])
def test_small_error_matches_fd_jacobian_transpose_K_e(fr3, pose_form):
    rng = np.random.default_rng(1)
    ctrl = CartesianImpedanceController(fr3, bare_config())
    for _ in range(3):
        q = random_q(rng, fr3)
        T = fr3.tcp_transform(q)
        dp = rng.normal(0, 1e-3, 3)
        dr = rng.normal(0, 1e-3, 3)
        T_eq = np.eye(4)
        T_eq[:3, :3] = pin.exp3(dr) @ T[:3, :3]  # log(R_eq R^T) = dr exactly
        T_eq[:3, 3] = T[:3, 3] + dp
        if pose_form == "T":
            x_eq = T_eq
        elif pose_form == "rotvec":
            x_eq = np.concatenate([T_eq[:3, 3], pin.log3(T_eq[:3, :3])])
        else:
            from scipy.spatial.transform import Rotation

            x_eq = np.concatenate([T_eq[:3, 3], Rotation.from_matrix(T_eq[:3, :3]).as_quat()])
        K = rng.uniform([50] * 3 + [5] * 3, [1500] * 3 + [100] * 3)
        ctrl.reset(q)
        tau = ctrl.compute(q, np.zeros(7), x_eq, K)
        e = np.concatenate([dp, dr])
        expected = fd_jacobian(fr3, q).T @ (K * e)
        np.testing.assert_allclose(tau, expected, rtol=1e-5, atol=1e-7 * np.abs(expected).max())
        np.testing.assert_allclose(ctrl.last.pose_error, e, atol=1e-12)


def test_damping_term_is_minus_two_sqrt_K_times_twist(fr3):
    rng = np.random.default_rng(2)
    ctrl = CartesianImpedanceController(fr3, bare_config())
    q = random_q(rng, fr3)
    dq = rng.normal(0, 0.3, 7)
    K = rng.uniform(50, 1500, 6)
    xd_eq = rng.normal(0, 0.1, 6)
    ctrl.reset(q)
    ctrl.compute(q, dq, fr3.tcp_pose(q), K, xd_eq=xd_eq)
    xd = fd_jacobian(fr3, q) @ dq
    np.testing.assert_allclose(ctrl.last.xd, xd, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(ctrl.last.wrench, 2 * np.sqrt(K) * (xd_eq - xd), rtol=1e-5, atol=1e-6)


def test_full_matrix_stiffness_uses_matrix_square_root(fr3):
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    K = A @ A.T * 50 + 10 * np.eye(6)
    np.testing.assert_allclose(damping_from_stiffness(K), 2 * np.real(sqrtm(K)), rtol=1e-9, atol=1e-9)
    ctrl = CartesianImpedanceController(fr3, bare_config())
    q = random_q(rng, fr3)
    dq = rng.normal(0, 0.2, 7)
    x_eq = fr3.tcp_pose(q) + np.r_[rng.normal(0, 1e-3, 3), 0, 0, 0]
    ctrl.reset(q)
    ctrl.compute(q, dq, x_eq, K)
    e, xd = ctrl.last.pose_error, ctrl.last.xd
    np.testing.assert_allclose(ctrl.last.wrench, K @ e - 2 * np.real(sqrtm(K)) @ xd, rtol=1e-9, atol=1e-9)
    # A diagonal matrix and the (6,) diagonal give the same command.
    kd = rng.uniform(50, 1500, 6)
    t1 = ctrl.compute(q, dq, x_eq, np.diag(kd))
    t2 = ctrl.compute(q, dq, x_eq, kd)
    np.testing.assert_allclose(t1, t2, rtol=1e-10, atol=1e-10)


def test_coriolis_term_matches_model(fr3):
    rng = np.random.default_rng(4)
    ctrl = CartesianImpedanceController(fr3, ImpedanceConfig(torque_rate_limit=None, nullspace_stiffness=0.0, nullspace_damping=0.0))
    q, dq = random_q(rng, fr3), rng.normal(0, 1.0, 7)
    ctrl.reset(q)
    ctrl.compute(q, dq, fr3.tcp_pose(q), np.zeros(6))
    np.testing.assert_allclose(ctrl.last.tau_coriolis, fr3.coriolis_torque(q, dq), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(ctrl.last.tau, fr3.coriolis_torque(q, dq), rtol=1e-10, atol=1e-10)


def test_error_clipping_keeps_direction(fr3):
    ctrl = CartesianImpedanceController(fr3, bare_config())
    q = Q_HOME
    T = fr3.tcp_transform(q)
    d = np.array([0.3, -0.4, 0.0])  # 0.5 m
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    T_eq = np.eye(4)
    T_eq[:3, 3] = T[:3, 3] + d
    T_eq[:3, :3] = pin.exp3(1.2 * axis) @ T[:3, :3]
    ctrl.reset(q)
    ctrl.compute(q, np.zeros(7), T_eq, np.full(6, 100.0))
    last = ctrl.last
    assert last.translation_clipped and last.rotation_clipped
    np.testing.assert_allclose(last.pose_error[:3], 0.1 * d / 0.5, atol=1e-12)
    np.testing.assert_allclose(last.pose_error[3:], 0.5 * axis, atol=1e-9)
    np.testing.assert_allclose(last.pose_error_raw[3:], 1.2 * axis, atol=1e-9)
    # Below the limits nothing is clipped.
    T_eq[:3, 3] = T[:3, 3] + 0.09 * d / 0.5
    T_eq[:3, :3] = pin.exp3(0.49 * axis) @ T[:3, :3]
    ctrl.compute(q, np.zeros(7), T_eq, np.full(6, 100.0))
    assert not ctrl.last.translation_clipped and not ctrl.last.rotation_clipped


def test_torque_rate_limit_bounds_every_step(fr3):
    rng = np.random.default_rng(5)
    ctrl = CartesianImpedanceController(fr3, ImpedanceConfig())
    q = Q_HOME.copy()
    ctrl.reset(q)
    prev = np.zeros(7)
    limited = 0
    for k in range(200):
        q = Q_HOME + rng.normal(0, 0.05, 7)
        dq = rng.normal(0, 0.5, 7)
        x_eq = fr3.tcp_pose(Q_HOME) + np.r_[rng.normal(0, 0.05, 3), rng.normal(0, 0.2, 3)]
        K = rng.uniform([50] * 3 + [5] * 3, [1500] * 3 + [100] * 3)
        tau = ctrl.compute(q, dq, x_eq, K)
        assert np.abs(tau - prev).max() <= 0.5 + 1e-12
        if ctrl.last.rate_limited:
            limited += 1
            # Saturated joints sit exactly at prev +- 0.5 in the direction of the demand.
            delta = ctrl.last.tau_desired - prev
            sat = np.abs(delta) > 0.5
            np.testing.assert_allclose(tau[sat], prev[sat] + 0.5 * np.sign(delta[sat]), atol=1e-12)
            np.testing.assert_allclose(tau[~sat], ctrl.last.tau_desired[~sat], atol=1e-12)
        else:
            np.testing.assert_allclose(tau, ctrl.last.tau_desired, atol=1e-12)
        prev = tau
    assert limited > 50


def test_torque_limits_and_rate_limit_both_hold(fr3):
    lim = np.full(7, 2.0)
    ctrl = CartesianImpedanceController(fr3, ImpedanceConfig(torque_limits=lim))
    q = Q_HOME
    x_eq = fr3.tcp_pose(q) + np.r_[0.1, 0.0, 0.0, 0, 0, 0]
    ctrl.reset(q)
    prev = np.zeros(7)
    for _ in range(20):
        tau = ctrl.compute(q, np.zeros(7), x_eq, np.full(6, 1500.0))
        assert np.abs(tau).max() <= 2.0 + 1e-12
        assert np.abs(tau - prev).max() <= 0.5 + 1e-12
        prev = tau
    assert ctrl.last.torque_limited
    expected = np.clip(ctrl.last.tau_desired, -2.0, 2.0)
    np.testing.assert_allclose(tau, expected, atol=1e-12)


@pytest.mark.parametrize("projector", ["kinematic", "dynamic"])
@pytest.mark.parametrize("cap_mode", ["norm", "max_abs"])
def test_nullspace_torque_produces_no_task_force(fr3, projector, cap_mode):
    rng = np.random.default_rng(6)
    cfg = ImpedanceConfig(
        torque_rate_limit=None,
        nullspace_projector=projector,
        nullspace_cap_mode=cap_mode,
        nullspace_stiffness=40.0,
        coriolis=False,
        pinv_damping=0.0,
    )
    ctrl = CartesianImpedanceController(fr3, cfg)
    capped = 0
    for _ in range(6):
        q = random_q(rng, fr3)
        dq = rng.normal(0, 0.5, 7)
        x_eq = fr3.tcp_pose(q) + np.r_[rng.normal(0, 0.01, 6)]
        K = rng.uniform(50, 500, 6)
        ctrl.reset(q)
        ctrl.compute(q, dq, x_eq, K)
        tn = ctrl.last.tau_null
        J = fd_jacobian(fr3, q)
        if projector == "kinematic":
            G = np.linalg.pinv(J)  # J^+ (7, 6)
        else:
            M = fr3.mass_matrix(q)
            Minv = np.linalg.inv(M)
            G = Minv @ J.T @ np.linalg.inv(J @ Minv @ J.T)  # Jbar
        # Task-space force of the nullspace torque vanishes ...
        assert np.abs(G.T @ tn).max() < 1e-6 * max(1.0, np.abs(tn).max())
        # ... so the total command realises the Cartesian wrench unchanged.
        np.testing.assert_allclose(G.T @ ctrl.last.tau, ctrl.last.wrench, rtol=1e-6, atol=1e-6)
        size = np.linalg.norm(tn) if cap_mode == "norm" else np.abs(tn).max()
        assert size <= 5.0 + 1e-9
        capped += ctrl.last.nullspace_capped
        # Uncapped, the projected posture torque is the projector times the PD torque.
        P = ctrl.nullspace_projector(q)
        tau0 = 40.0 * (Q_HOME - q) - 2 * np.sqrt(40.0) * dq
        ref = P @ tau0
        ref_size = np.linalg.norm(ref) if cap_mode == "norm" else np.abs(ref).max()
        np.testing.assert_allclose(tn, ref * min(1.0, 5.0 / ref_size), rtol=1e-8, atol=1e-9)
    assert capped >= 1


def test_kinematic_projector_matches_pinv_reference(fr3):
    rng = np.random.default_rng(7)
    ctrl = CartesianImpedanceController(fr3, ImpedanceConfig(pinv_damping=0.0))
    q = random_q(rng, fr3)
    J = fr3.tcp_jacobian(q)
    np.testing.assert_allclose(ctrl.nullspace_projector(q), np.eye(7) - np.linalg.pinv(J) @ J, atol=1e-9)


def test_input_validation_names_the_field(fr3):
    ctrl = CartesianImpedanceController(fr3)
    ctrl.reset(Q_HOME)
    x = fr3.tcp_pose(Q_HOME)
    with pytest.raises(ValueError, match="q: expected shape"):
        ctrl.compute(np.zeros(6), np.zeros(7), x, np.ones(6))
    with pytest.raises(ValueError, match="dq: expected finite"):
        ctrl.compute(Q_HOME, np.full(7, np.nan), x, np.ones(6))
    with pytest.raises(ValueError, match="x_eq: expected shape"):
        ctrl.compute(Q_HOME, np.zeros(7), np.zeros(5), np.ones(6))
    with pytest.raises(ValueError, match="x_eq: expected a unit quaternion"):
        ctrl.compute(Q_HOME, np.zeros(7), np.r_[0, 0, 0, 0, 0, 0, 2.0], np.ones(6))
    with pytest.raises(ValueError, match="K: expected finite stiffnesses >= 0"):
        ctrl.compute(Q_HOME, np.zeros(7), x, -np.ones(6))
    with pytest.raises(ValueError, match="K: expected shape"):
        ctrl.compute(Q_HOME, np.zeros(7), x, np.ones(3))
    with pytest.raises(ValueError, match="K: expected a finite symmetric"):
        ctrl.compute(Q_HOME, np.zeros(7), x, np.triu(np.ones((6, 6))))
    with pytest.raises(ValueError, match="ImpedanceConfig.nullspace_projector"):
        CartesianImpedanceController(fr3, ImpedanceConfig(nullspace_projector="svd"))
    with pytest.raises(ValueError, match="ImpedanceConfig.torque_rate_limit"):
        CartesianImpedanceController(fr3, ImpedanceConfig(torque_rate_limit=-1.0))
