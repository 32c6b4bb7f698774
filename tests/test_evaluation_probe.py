"""Stiffness probe on the simulated follower: shaping limits, tank, realized vs applied stiffness.

Tolerances (measured on 6 s probes with a 6 s stiffness period and a 4 s force period, 1 s windows;
the simulation is deterministic):
* frictionless rig (``model_mismatch=False``): translational median ratio realized/reference
  0.94, 0.94, 1.05, log correlation 0.94..0.96; rotational medians 1.05..1.10. The residual is the
  quasi-static approximation (task-space inertia and the D = 2 sqrt(K) lag), so the bands are
  0.85..1.15 with correlation >= 0.9 (translation) and 0.7..1.4 (rotation);
* default rig (joint friction and mass mismatch): translational medians 0.93, 0.99, 1.30 with
  correlation 0.90..0.95 (1.00, 1.07, 1.30 on a 20 s probe; z is stiffened by the Coulomb
  friction the controller does not compensate), so 0.7..1.35 with correlation >= 0.85.
  Rotational axes are not asserted there (rz reads about 3x the applied stiffness).
"""

import numpy as np
import pytest

from compliance.control import K_MAX, K_MIN
from hardware.mujoco_fr3.evaluation.probe import (
    AXES,
    probe_table,
    run_stiffness_probe,
    summarize_probe,
    windowed_stiffness,
)

PNG = b"\x89PNG\r\n\x1a\n"
K_LO = np.array([100.0, 100.0, 100.0, 8.0, 8.0, 8.0])
K_HI = np.array([1000.0, 1000.0, 1000.0, 60.0, 60.0, 60.0])
SHORT = dict(duration_s=6.0, period_s=6.0, force_period_s=4.0)


@pytest.fixture(scope="module")
def rig():
    from hardware.mujoco_fr3.rig import MujocoRig, MujocoRigConfig

    r = MujocoRig(MujocoRigConfig(cameras=[]))
    r.connect()
    yield r
    r.disconnect()


@pytest.fixture(scope="module")
def ideal_rig():
    from hardware.mujoco_fr3.rig import MujocoRig, MujocoRigConfig

    r = MujocoRig(MujocoRigConfig(cameras=[], model_mismatch=False))
    r.connect()
    yield r
    r.disconnect()


@pytest.fixture(scope="module")
def probe(rig):
    return run_stiffness_probe(rig, **SHORT)


@pytest.fixture(scope="module")
def ideal_probe(ideal_rig):
    return run_stiffness_probe(ideal_rig, figures=False, **SHORT)


# -- estimator, exact answers ----------------------------------------------------------------------
def test_windowed_stiffness_recovers_an_ideal_spring():
    n = 4000
    t = np.arange(n) * 1e-3
    rng = np.random.default_rng(0)
    amp = np.array([4, 4, 4, 0.3, 0.3, 0.3])
    w = amp * np.sin(2 * np.pi * t[:, None] / 2.0 + rng.uniform(0, np.pi, 6))
    k_const = np.array([120.0, 300.0, 900.0, 9.0, 20.0, 50.0])
    k = np.tile(k_const, (n, 1))
    centers = np.arange(0, n, 10)
    kr, kref = windowed_stiffness(w, w / k, k, centers, 250, amp, 0.0)
    ok = np.isfinite(kr)
    assert ok.sum() > 0.8 * ok.size  # only the edges are cut
    np.testing.assert_allclose(kr[ok], np.broadcast_to(k_const, kr.shape)[ok], rtol=1e-9)
    np.testing.assert_allclose(kref[ok], kr[ok], rtol=1e-9)
    # time-varying k: the reference is exactly what the estimator gives for d = w / k(t)
    k_var = k_const * np.exp(0.8 * np.sin(2 * np.pi * t[:, None] / 3.0))
    kr, kref = windowed_stiffness(w, w / k_var, k_var, centers, 250, amp, 0.3)
    ok = np.isfinite(kr)
    np.testing.assert_allclose(kr[ok], kref[ok], rtol=1e-9)
    # a spring twice as stiff reads twice as stiff; windows below the excitation floor are NaN
    kr2, _ = windowed_stiffness(w, 0.5 * w / k_var, k_var, centers, 250, amp, 0.3)
    np.testing.assert_allclose(kr2[ok], 2 * kr[ok], rtol=1e-9)
    weak = np.sqrt(np.mean(w[:500, 0] ** 2))
    kr3, _ = windowed_stiffness(w, w / k, k, np.array([250]), 250, amp, 1.01 * weak / amp[0])
    assert np.isnan(kr3[0, 0])


def test_summarize_probe_exact():
    ref = np.exp(np.linspace(0, 2, 50))[:, None] * np.ones(6)
    real = ref * 1.2
    real[:5, 3] = np.nan
    s = summarize_probe(real, ref)
    for a in AXES:
        assert s[a]["median_ratio"] == pytest.approx(1.2)
        assert s[a]["rms_log_error"] == pytest.approx(np.log(1.2))
        assert s[a]["log_correlation"] == pytest.approx(1.0)
    assert s["rx"]["n_valid"] == 45 and s["rx"]["coverage"] == pytest.approx(0.9)


def test_input_validation(rig):
    with pytest.raises(ValueError, match="k_lo"):
        run_stiffness_probe(rig, duration_s=1.0, k_lo=K_HI, k_hi=K_LO)
    with pytest.raises(ValueError, match="probe_force"):
        run_stiffness_probe(rig, duration_s=1.0, probe_force=(1.0, 2.0))
    with pytest.raises(ValueError, match="record_hz"):
        run_stiffness_probe(rig, duration_s=1.0, record_hz=300.0)
    with pytest.raises(ValueError, match="duration_s"):
        run_stiffness_probe(rig, duration_s=0.5, window_s=1.0)


# -- on the simulated follower ---------------------------------------------------------------------
def test_applied_stiffness_respects_rate_limit_and_bounds(probe):
    ka = probe.k_applied
    assert ka.shape == (600, 6) and probe.t.shape == (600,)
    assert np.all(ka >= K_LO * (1 - 1e-9)) and np.all(ka <= K_HI * (1 + 1e-9))
    assert np.all(ka >= K_MIN) and np.all(ka <= K_MAX)
    rate = np.abs(np.diff(np.log(ka), axis=0)) / np.diff(probe.t)[:, None]
    assert rate.max() <= 3.0 + 1e-6
    assert max(probe.info["max_log_rate_per_s"]) <= 3.0 + 1e-6
    # the sweep reaches both ends (one full low -> high -> low period)
    np.testing.assert_allclose(ka.max(axis=0), K_HI, rtol=0.02)
    np.testing.assert_allclose(ka[0], K_LO, rtol=1e-9)


def test_rate_limit_binds_on_a_fast_sweep(rig):
    # commanded |d log k / dt| peaks at 1.15 * 2 pi / 1.5 = 4.8 /s on the translational axes
    res = run_stiffness_probe(rig, duration_s=3.0, period_s=1.5, force_period_s=2.0, figures=False)
    peak = np.array(res.info["max_log_rate_per_s"])
    assert np.all(peak <= 3.0 + 1e-6)
    assert np.all(peak[:3] >= 3.0 - 1e-6)  # the limiter is what stops it
    lag = np.abs(np.log(res.k_applied) - np.log(res.k_commanded)).max(axis=0)
    assert np.all(lag[:3] > 0.1)


def test_tank_energy_stays_in_bounds(probe):
    e = probe.tank_energy
    assert np.all(e >= 0.0) and np.all(e <= 5.0 + 1e-12)
    assert e[0] == pytest.approx(1.0, abs=0.05)  # E0 = 1 J
    assert probe.info["tank_min_J"] >= 0.0 and probe.info["tank_max_J"] <= 5.0


def test_realized_matches_applied_on_the_ideal_rig(ideal_probe):
    s = ideal_probe.summary
    for a in ("x", "y", "z"):
        assert 0.85 <= s[a]["median_ratio"] <= 1.15, (a, s[a])
        assert s[a]["log_correlation"] >= 0.9, (a, s[a])
        assert s[a]["coverage"] >= 0.4, (a, s[a])
    for a in ("rx", "ry", "rz"):
        assert 0.7 <= s[a]["median_ratio"] <= 1.4, (a, s[a])


def test_realized_matches_applied_on_the_default_rig(probe, rig):
    s = probe.summary
    for a in ("x", "y", "z"):
        assert 0.7 <= s[a]["median_ratio"] <= 1.35, (a, s[a])
        assert s[a]["log_correlation"] >= 0.85, (a, s[a])
    # the probe wrench was removed again
    assert not np.any(rig.data.xfrc_applied[rig.index.tcp_body["follower"]])


def test_table_and_figures(probe):
    df = probe_table(probe)
    assert list(df.index) == list(AXES)
    for col in ("median_ratio", "log_correlation", "rms_log_error", "coverage", "applied_min", "applied_max"):
        assert col in df.columns
    assert df.loc["x", "median_ratio"] == pytest.approx(probe.summary["x"]["median_ratio"])
    assert set(probe.figures) == {"stiffness", "tank"}
    for png in probe.figures.values():
        assert png.startswith(PNG) and len(png) > 10_000
