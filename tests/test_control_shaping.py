"""Stiffness shaping invariants (seeded random sequences) and contact -> base frame conversion."""

import math

import numpy as np
import pinocchio as pin
import pytest

from compliance.control import (
    K_MAX,
    K_MIN,
    ShapingConfig,
    StiffnessShaper,
    contact_from_base,
    contact_to_base_stiffness,
    diagonal_gains,
)

DT = 1e-3
GAMMA = 3.0


def random_targets(rng, n):
    """Piecewise-constant log-uniform targets (as from 30 Hz chunks), some outside the bounds."""
    out = np.empty((n, 6))
    k = np.exp(rng.uniform(np.log(K_MIN / 3), np.log(K_MAX * 3)))
    for t in range(n):
        if t % 33 == 0:
            k = np.exp(rng.uniform(np.log(K_MIN / 3), np.log(K_MAX * 3)))
        out[t] = k
    return out


@pytest.mark.parametrize("mode", ["atomic", "per_axis"])
def test_rate_bound_bounds_tank_invariants_every_step(mode):
    rng = np.random.default_rng(10)
    shaper = StiffnessShaper(ShapingConfig(tank_mode=mode))
    n = 3000
    targets = random_targets(rng, n)
    k_prev = shaper.k
    for t in range(n):
        # Large errors drain the tank (vetoes), small ones let it refill.
        e = rng.normal(0, 0.1 if (t // 500) % 2 == 0 else 0.005, 6)
        ed = rng.normal(0, 0.05, 6)
        E_before = shaper.energy
        k = shaper.step(targets[t], e, ed)
        last = shaper.last
        # Rate bound on the applied stiffness.
        assert np.abs(np.log(k) - np.log(k_prev)).max() <= GAMMA * DT + 1e-12
        # Bounds.
        assert np.all(k >= K_MIN * (1 - 1e-12)) and np.all(k <= K_MAX * (1 + 1e-12))
        # Tank within [0, E_max] and its balance exact: refill (capped) minus cost.
        assert 0.0 <= shaper.energy <= 5.0
        assert shaper.energy == pytest.approx(min(E_before + last.refill, 5.0) - last.cost, abs=1e-12)
        # Cost is exactly the applied increases priced at the current error.
        inc = k > k_prev
        assert last.cost == pytest.approx(float(np.sum(0.5 * (k - k_prev)[inc] * e[inc] ** 2)), abs=1e-15)
        # Decreases always pass (as far as the rate limit lets them).
        dec = last.k_limited < k_prev
        np.testing.assert_array_equal(k[dec], last.k_limited[dec])
        # Vetoed axes keep the old value and reset the limiter state to it.
        v = last.vetoed
        np.testing.assert_array_equal(k[v], k_prev[v])
        np.testing.assert_allclose(shaper.limiter_state[v], np.log(k_prev[v]), atol=0)
        if mode == "atomic" and v.any():
            # Atomic: a veto refuses every increasing axis at once.
            np.testing.assert_array_equal(v, last.k_limited > k_prev)
            assert last.cost == 0.0
        k_prev = k
    log = shaper.log()
    assert log.k_applied.shape == (n, 6) and log.energy.shape == (n,)
    assert log.n_vetoes > 0  # the test exercises vetoes
    np.testing.assert_array_equal(log.k_applied[-1], k_prev)


def test_clamp_after_rate_limit_matches_reference():
    """Without the tank the output is clip(s + clip(log k* - s, +-g dt), log bounds) with s the last output."""
    rng = np.random.default_rng(11)
    shaper = StiffnessShaper(ShapingConfig(tank=False))
    targets = random_targets(rng, 2000)
    s = np.log(K_MIN)
    for kt in targets:
        s = np.clip(s + np.clip(np.log(kt) - s, -GAMMA * DT, GAMMA * DT), np.log(K_MIN), np.log(K_MAX))
        k = shaper.step(kt)
        np.testing.assert_allclose(k, np.exp(s), rtol=1e-12)
    # A target held far above the bounds leaves the output at k_max, and the return starts at once.
    for _ in range(3000):
        k = shaper.step(K_MAX * 100)
    np.testing.assert_allclose(k, K_MAX, rtol=1e-12)
    k = shaper.step(K_MIN)
    np.testing.assert_allclose(k, K_MAX * math.exp(-GAMMA * DT), rtol=1e-12)


def test_rate_limit_disabled_and_bounds_only():
    shaper = StiffnessShaper(ShapingConfig(gamma=None, tank=False))
    k = shaper.step(np.array([10.0, 700.0, 1e4, 1.0, 50.0, 500.0]))
    np.testing.assert_allclose(k, [50.0, 700.0, 1500.0, 5.0, 50.0, 100.0])


def test_atomic_vs_per_axis_refusal_exact():
    # Two axes want an increase costing 0.6 J each, the tank holds 1 J.
    e = np.array([0.1, 0.1, 0, 0, 0, 0])
    k0 = np.array([100.0, 100.0, 100.0, 10.0, 10.0, 10.0])
    kt = k0.copy()
    kt[:2] = 220.0  # cost 0.5 * 120 * 0.01 = 0.6 J each
    kt[2] = 80.0  # a decrease passes regardless
    for mode, vetoed, energy in [
        ("atomic", [True, True, False, False, False, False], 1.0),
        ("per_axis", [False, True, False, False, False, False], 0.4),
    ]:
        shaper = StiffnessShaper(ShapingConfig(gamma=None, tank_mode=mode))
        shaper.reset(k0)
        k = shaper.step(kt, e, np.zeros(6))
        np.testing.assert_array_equal(shaper.last.vetoed, vetoed)
        assert shaper.energy == pytest.approx(energy, abs=1e-12)
        expected = np.where(vetoed, k0, kt)
        np.testing.assert_allclose(k, expected)
        np.testing.assert_allclose(shaper.limiter_state, np.log(expected))
    # The same increase within budget is applied whole and paid for.
    shaper = StiffnessShaper(ShapingConfig(gamma=None, tank_initial=1.3))
    shaper.reset(k0)
    k = shaper.step(kt, e)
    np.testing.assert_allclose(k, kt)
    assert shaper.energy == pytest.approx(0.1, abs=1e-12)


def test_decreases_pass_with_an_empty_tank_and_do_not_drain_it():
    shaper = StiffnessShaper(ShapingConfig(tank_initial=0.0))
    shaper.reset(K_MAX, energy=0.0)
    e = np.full(6, 0.05)
    for t in range(1, 101):
        k = shaper.step(K_MIN, e)
        np.testing.assert_allclose(k, K_MAX * math.exp(-GAMMA * DT * t), rtol=1e-10)
        assert shaper.energy == 0.0
    # An increase at non-zero error is now refused, at zero error it is free.
    k_before = shaper.k
    k = shaper.step(K_MAX, e)
    np.testing.assert_array_equal(k, k_before)
    assert shaper.last.vetoed.all()
    k = shaper.step(K_MAX, np.zeros(6))
    np.testing.assert_allclose(k, k_before * math.exp(GAMMA * DT), rtol=1e-12)


def test_limiter_restarts_from_applied_value_after_veto():
    shaper = StiffnessShaper(ShapingConfig(tank_initial=0.0))
    k0 = np.array([100.0, 100.0, 100.0, 10.0, 10.0, 10.0])
    shaper.reset(k0, energy=0.0)
    e = np.full(6, 0.01)
    for _ in range(50):  # every increase vetoed: the limiter must not wind up
        k = shaper.step(K_MAX, e)
    np.testing.assert_array_equal(k, k0)
    np.testing.assert_allclose(shaper.limiter_state, np.log(k0))
    # Once it can pay, it ramps from the applied value at the rate bound (not from 50 steps up).
    k = shaper.step(K_MAX, np.zeros(6))
    np.testing.assert_allclose(k, k0 * math.exp(GAMMA * DT), rtol=1e-12)


def test_refill_by_dissipated_power_capped_at_emax():
    shaper = StiffnessShaper(ShapingConfig(tank_initial=1.0))
    k0 = np.array([400.0, 100.0, 900.0, 25.0, 9.0, 16.0])
    shaper.reset(k0)
    ed = np.array([0.1, -0.2, 0.05, 0.3, 0.0, -0.1])
    shaper.step(k0, np.zeros(6), ed)
    expected = 1.0 + float(np.sum(2 * np.sqrt(k0) * ed**2)) * DT
    assert shaper.energy == pytest.approx(expected, rel=1e-12)
    for _ in range(20000):
        shaper.step(k0, np.zeros(6), ed * 10)
    assert shaper.energy == 5.0


def test_validation_messages():
    with pytest.raises(ValueError, match="ShapingConfig.tank_mode"):
        StiffnessShaper(ShapingConfig(tank_mode="greedy"))
    with pytest.raises(ValueError, match="ShapingConfig.k_min"):
        StiffnessShaper(ShapingConfig(k_min=K_MAX * 2))
    with pytest.raises(ValueError, match="ShapingConfig.tank_initial"):
        StiffnessShaper(ShapingConfig(tank_initial=6.0))
    shaper = StiffnessShaper()
    with pytest.raises(ValueError, match="k_target: expected shape"):
        shaper.step(np.ones(3))
    with pytest.raises(ValueError, match="k_target: expected finite positive"):
        shaper.step(np.r_[np.ones(5), np.nan])


# -- frames ---------------------------------------------------------------------------------------
def test_contact_to_base_exact_for_a_quarter_turn():
    Rz = pin.exp3(np.array([0, 0, math.pi / 2]))
    k = np.array([100.0, 200.0, 300.0, 10.0, 20.0, 30.0])
    K = contact_to_base_stiffness(k, Rz)
    np.testing.assert_allclose(K, np.diag([200.0, 100.0, 300.0, 20.0, 10.0, 30.0]), atol=1e-12)
    d, frac = diagonal_gains(K)
    np.testing.assert_allclose(d, [200, 100, 300, 20, 10, 30], atol=1e-12)
    assert frac == pytest.approx(0.0, abs=1e-12)


def test_contact_to_base_eigenstructure_for_random_rotations():
    rng = np.random.default_rng(12)
    for _ in range(10):
        R = pin.exp3(rng.normal(size=3))
        k = rng.uniform(5, 1500, 6)
        K = contact_to_base_stiffness(k, R)
        np.testing.assert_allclose(K, K.T, atol=1e-10)
        for i in range(3):
            np.testing.assert_allclose(K[:3, :3] @ R[:, i], k[i] * R[:, i], rtol=1e-10, atol=1e-9)
            np.testing.assert_allclose(K[3:, 3:] @ R[:, i], k[3 + i] * R[:, i], rtol=1e-10, atol=1e-9)
        assert np.all(K[:3, 3:] == 0) and np.all(K[3:, :3] == 0)
        # The contact-frame error maps back: e_base = R e_c  ->  K_base e_base = R diag(k) e_c.
        e_c = rng.normal(size=6)
        e_b = np.r_[R @ e_c[:3], R @ e_c[3:]]
        np.testing.assert_allclose(contact_from_base(e_b, R), e_c, atol=1e-12)
        np.testing.assert_allclose(contact_from_base(K @ e_b, R), k * e_c, rtol=1e-9, atol=1e-9)


def test_dropped_fraction_axis_aligned_zero_and_45_degrees_exact():
    k = np.array([100.0, 300.0, 500.0, 20.0, 20.0, 20.0])
    # Axis-aligned frames (signed permutations) drop nothing.
    P = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
    assert np.linalg.det(P) == pytest.approx(1.0)
    for R in (np.eye(3), P):
        _, frac = diagonal_gains(contact_to_base_stiffness(k, R))
        assert frac == 0.0
    # 45 deg about z mixes x and y: off-diagonals +-(a - b)/2 in the translational block only.
    R45 = pin.exp3(np.array([0, 0, math.pi / 4]))
    K = contact_to_base_stiffness(k, R45)
    d, frac = diagonal_gains(K)
    np.testing.assert_allclose(d, [200.0, 200.0, 500.0, 20.0, 20.0, 20.0], atol=1e-10)
    off = 2 * ((100.0 - 300.0) / 2) ** 2
    assert frac == pytest.approx(math.sqrt(off / np.sum(k**2)), rel=1e-10)


def test_frame_validation():
    with pytest.raises(ValueError, match="base_R_contact: expected a rotation matrix"):
        contact_to_base_stiffness(np.ones(6), np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="k_contact: expected shape"):
        contact_to_base_stiffness(np.ones(3), np.eye(3))
