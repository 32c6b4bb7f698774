"""Closed loop on a pinocchio forward-dynamics arm (pin.aba, gravity compensated, MJCF armature).

The TCP settles to x_eq, and the realized stiffness (applied external wrench / displacement) matches
the commanded K: per axis in the diagonal mode, and the full R diag(k) R^T in the full mode.
"""

import math

import numpy as np
import pinocchio as pin
import pytest

from compliance.control import CartesianImpedanceController, VariableImpedanceLoop
from compliance.robot_model import Q_HOME, Fr3Model

#: Rotor inertia of the Menagerie FR3 joints (kg m^2); without it the bare wrist (1e-4 kg m^2)
#: cannot take 1 kHz Cartesian damping, exactly as on the real arm.
ARMATURE = np.array([0.195] * 4 + [0.074] * 3)


class AbaArm:
    """Gravity-free (firmware-compensated) nominal FR3, semi-implicit Euler at dt / substeps."""

    def __init__(self, fr3, q0, substeps=4, dt=1e-3):
        self.fr3 = fr3
        self.model = pin.Model(fr3.model)
        self.model.gravity.linear = np.zeros(3)
        self.model.armature = ARMATURE.copy()
        self.data = self.model.createData()
        self.q, self.dq = q0.copy(), np.zeros(7)
        self.h = dt / substeps
        self.substeps = substeps

    def step(self, tau, wrench_on_robot=np.zeros(6)):
        for _ in range(self.substeps):
            J = self.fr3.tcp_jacobian(self.q)
            ddq = pin.aba(self.model, self.data, self.q, self.dq, tau + J.T @ wrench_on_robot)
            self.dq = self.dq + self.h * ddq
            self.q = pin.integrate(self.model, self.q, self.h * self.dq)


@pytest.fixture(scope="module")
def fr3():
    return Fr3Model(tcp_offset=0.1)


def displacement(fr3, q, x_eq_T):
    T = fr3.tcp_transform(q)
    return np.r_[T[:3, 3] - x_eq_T[:3, 3], pin.log3(T[:3, :3] @ x_eq_T[:3, :3].T)]


def target(fr3):
    T0 = fr3.tcp_transform(Q_HOME)
    T_eq = T0.copy()
    T_eq[:3, 3] += [0.02, -0.01, 0.015]
    T_eq[:3, :3] = pin.exp3(np.array([0.05, -0.08, 0.1])) @ T0[:3, :3]
    return T_eq


def test_controller_settles_and_realizes_commanded_stiffness(fr3):
    T_eq = target(fr3)
    K = np.array([800.0, 600.0, 1000.0, 40.0, 30.0, 20.0])
    ctrl = CartesianImpedanceController(fr3)
    arm = AbaArm(fr3, Q_HOME)
    ctrl.reset(arm.q)
    for _ in range(2500):
        arm.step(ctrl.compute(arm.q, arm.dq, T_eq, K))
    d = displacement(fr3, arm.q, T_eq)
    assert np.abs(d[:3]).max() < 1e-4 and np.abs(d[3:]).max() < 1e-3
    W = np.array([10.0, -6.0, 8.0, 0.4, -0.3, 0.2])  # applied by the environment on the tool
    for _ in range(3000):
        arm.step(ctrl.compute(arm.q, arm.dq, T_eq, K), W)
    assert np.linalg.norm(arm.dq) < 1e-3
    d = displacement(fr3, arm.q, T_eq)
    k_realized = W / d
    np.testing.assert_allclose(k_realized, K, rtol=0.03)


@pytest.mark.parametrize("mode", ["diagonal", "full"])
def test_loop_realizes_contact_frame_stiffness(fr3, mode):
    R = pin.exp3(np.array([math.radians(30), 0.0, 0.0]))  # contact frame tilted about base x
    k = np.array([400.0, 900.0, 600.0, 30.0, 30.0, 30.0])
    T_eq = fr3.tcp_transform(Q_HOME)
    loop = VariableImpedanceLoop(fr3, stiffness_mode=mode)
    arm = AbaArm(fr3, Q_HOME)
    loop.reset(arm.q, k0=k, base_R_contact=R)
    F = np.array([6.0, -4.0, 5.0, 0.0, 0.0, 0.0])
    for _ in range(5000):
        arm.step(loop.step(arm.q, arm.dq, T_eq, k, f_est=-F), F)
    assert np.linalg.norm(arm.dq) < 2e-3
    assert not loop.last.stopped
    np.testing.assert_allclose(loop.last.k_applied, k)
    d = displacement(fr3, arm.q, T_eq)[:3]
    K_full = R @ np.diag(k[:3]) @ R.T
    if mode == "full":
        np.testing.assert_allclose(d, np.linalg.solve(K_full, F[:3]), rtol=0.03, atol=2e-5)
        assert loop.last.K_base.shape == (6, 6)
    else:
        np.testing.assert_allclose(d, F[:3] / np.diag(K_full), rtol=0.03, atol=2e-5)
        assert loop.last.dropped_fraction > 0.1


def test_loop_ramps_stiffness_and_flags_protective_stop(fr3):
    T_eq = fr3.tcp_transform(Q_HOME)
    loop = VariableImpedanceLoop(fr3)
    arm = AbaArm(fr3, Q_HOME, substeps=2)
    loop.reset(arm.q)  # starts at k_min
    k_target = np.array([1500.0, 1500.0, 1500.0, 100.0, 100.0, 100.0])
    for t in range(300):
        arm.step(loop.step(arm.q, arm.dq, T_eq, k_target, f_est=np.zeros(6)))
    np.testing.assert_allclose(loop.last.k_applied[:3], 50.0 * math.exp(3.0 * 0.3), rtol=1e-6)
    assert not loop.last.stopped
    loop.step(arm.q, arm.dq, T_eq, k_target, f_est=np.array([0.0, 0.0, 45.0]))
    assert loop.last.stopped and loop.gate.stopped


def test_loop_diagonal_gains_and_dropped_fraction_match_reference(fr3):
    from compliance.control import contact_to_base_stiffness, diagonal_gains

    rng = np.random.default_rng(30)
    loop = VariableImpedanceLoop(fr3)
    for _ in range(5):
        R = pin.exp3(rng.normal(size=3))
        k = rng.uniform([50] * 3 + [5] * 3, [1500] * 3 + [100] * 3)
        loop.reset(Q_HOME, k0=k, base_R_contact=R)
        loop.step(Q_HOME, np.zeros(7), fr3.tcp_pose(Q_HOME), k)
        d, frac = diagonal_gains(contact_to_base_stiffness(k, R))
        np.testing.assert_allclose(loop.last.K_base, d, rtol=1e-12)
        assert loop.last.dropped_fraction == pytest.approx(frac, rel=1e-9)


def test_loop_full_mode_matches_the_generic_controller_path(fr3):
    """The full mode's rotated-diagonal K and D (no eigensolve) give the torque of the generic
    compute(): K = R diag(k) R^T per block, D = 2 zeta sqrtm(K), on moving, off-target states."""
    from compliance.control import CartesianImpedanceController, contact_to_base_stiffness, diagonal_gains

    rng = np.random.default_rng(31)
    loop = VariableImpedanceLoop(fr3, stiffness_mode="full")
    ref = CartesianImpedanceController(fr3)
    R = pin.exp3(rng.normal(size=3))
    k = rng.uniform([50] * 3 + [5] * 3, [1500] * 3 + [100] * 3)
    x0 = fr3.tcp_pose(Q_HOME)
    loop.reset(Q_HOME, k0=k, base_R_contact=R, x_eq=x0)
    ref.reset(Q_HOME)
    for i in range(20):
        q = Q_HOME + rng.normal(0, 0.02, 7)
        dq = rng.normal(0, 0.1, 7)
        x_eq = x0 + np.r_[rng.normal(0, 0.003, 3), rng.normal(0, 0.01, 3)]
        tau = loop.step(q, dq, x_eq, k)
        K = contact_to_base_stiffness(loop.last.k_applied, R)
        np.testing.assert_allclose(loop.last.K_base, K, atol=1e-9)
        tau_ref = ref.compute(q, dq, loop.last.gate.x_eq, K)
        np.testing.assert_allclose(tau, tau_ref, rtol=1e-9, atol=1e-9)
        assert loop.last.dropped_fraction == pytest.approx(diagonal_gains(K)[1], rel=1e-9)
