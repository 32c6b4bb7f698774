"""Safety gate: stiffness clipping, refused targets held, protective stop latch."""

import math

import numpy as np
import pinocchio as pin
import pytest

from compliance.control import K_MAX, K_MIN, SafetyConfig, SafetyGate

X0 = np.array([0.5, 0.0, 0.4, math.pi, 0.0, 0.0])
K0 = np.array([300.0, 300.0, 300.0, 20.0, 20.0, 20.0])


def test_stiffness_clipped_to_realizable_range():
    gate = SafetyGate()
    gate.reset(X0, K0)
    d = gate.filter_target(X0, np.array([10.0, 800.0, 5000.0, 1.0, 50.0, 400.0]))
    assert d.accepted and d.k_clipped and d.reason is None
    np.testing.assert_allclose(d.k, [50.0, 800.0, 1500.0, 5.0, 50.0, 100.0])
    d = gate.filter_target(X0, K0)
    assert d.accepted and not d.k_clipped


def test_position_and_orientation_jumps_refused_and_held():
    gate = SafetyGate()
    gate.reset(X0, K0)
    x1 = X0 + np.r_[0.29, 0, 0, 0, 0, 0]
    assert gate.filter_target(x1, K0 * 2).accepted
    d = gate.filter_target(x1 + np.r_[0.0, 0.31, 0.0, 0, 0, 0], K0)
    assert not d.accepted and "position jump 0.310 m > 0.3 m" in d.reason
    np.testing.assert_allclose(d.x_eq[:3], x1[:3])
    np.testing.assert_allclose(d.k, K0 * 2)
    R1 = pin.exp3(x1[3:])
    for angle, ok in [(math.radians(80), True), (math.radians(100), False)]:
        gate.reset(x1, K0)
        x2 = np.r_[x1[:3], pin.log3(pin.exp3(np.array([0.0, angle, 0.0])) @ R1)]
        d = gate.filter_target(x2, K0)
        assert d.accepted is ok
        if not ok:
            assert "orientation jump 100.0 deg > 90.0 deg" in d.reason
            np.testing.assert_allclose(pin.exp3(d.x_eq[3:]), R1, atol=1e-12)
    assert gate.n_refused == 1


def test_non_finite_targets_refused():
    gate = SafetyGate()
    gate.reset(X0, K0)
    d = gate.filter_target(np.r_[np.nan, X0[1:]], K0)
    assert not d.accepted and "x_eq: expected finite" in d.reason
    d = gate.filter_target(X0, np.r_[K0[:5], np.inf])
    assert not d.accepted and "non-finite" in d.reason
    np.testing.assert_allclose(d.k, K0)
    d = gate.filter_target(np.eye(4), K0)  # a 4x4 target far from the held one
    assert not d.accepted
    fresh = SafetyGate()
    with pytest.raises(ValueError, match="first target refused"):
        fresh.filter_target(np.full(6, np.nan), K0)
    # Without a seed the first finite target is accepted (nothing to jump from).
    assert fresh.filter_target(X0, K0).accepted


def test_protective_stop_latches_above_40N():
    gate = SafetyGate()
    assert not gate.check_force(np.array([30.0, 20.0, 0.0, 5.0, 5.0, 5.0]))  # 36.1 N; torques ignored
    assert not gate.check_force(np.array([0.0, 0.0, 40.0]))
    assert gate.check_force(np.array([24.0, 32.0, 0.1]))  # 40.0001 N
    assert gate.stop_reason.startswith("contact force 40.0 N > 40.0 N")
    assert gate.check_force(np.zeros(6))  # latched
    assert gate.peak_force == pytest.approx(math.sqrt(24**2 + 32**2 + 0.01))
    gate.reset()
    assert not gate.stopped
    assert gate.check_force(np.array([np.nan, 0.0, 0.0]))


def test_config_validation():
    with pytest.raises(ValueError, match="SafetyConfig.force_limit"):
        SafetyGate(SafetyConfig(force_limit=0.0))
    with pytest.raises(ValueError, match="SafetyConfig.k_min/k_max"):
        SafetyGate(SafetyConfig(k_min=K_MAX, k_max=K_MIN))
