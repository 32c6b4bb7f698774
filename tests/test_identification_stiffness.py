"""Windowed stiffness fit: recovery of known k, agreement with the per-window scipy reference."""

import numpy as np
import pytest

from compliance.identification.stiffness import (
    COND_CAP,
    fit_stiffness,
    fit_stiffness_reference,
    label_end_indices,
    window_condition_number,
)

FS = 1000.0


def _signals(n, n_axes, seed, amp=0.004):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    e = np.zeros((n, n_axes))
    e_dot = np.zeros((n, n_axes))
    for i in range(n_axes):
        for _ in range(3):
            a, w, ph = amp * rng.uniform(0.3, 1.0), 2 * np.pi * rng.uniform(0.5, 4.0), rng.uniform(0, 2 * np.pi)
            e[:, i] += a * np.sin(w * t + ph)
            e_dot[:, i] += a * w * np.cos(w * t + ph)
        e[:, i] += amp * rng.uniform(-1, 1)
    return t, e, e_dot


def test_piecewise_constant_k_recovered_critical():
    n = 6000
    t, e, e_dot = _signals(n, 3, seed=1)
    k_true = np.where(t[:, None] < 3.0, [120.0, 400.0, 900.0], [700.0, 150.0, 300.0])
    f = k_true * e + 2 * np.sqrt(k_true) * e_dot
    f += 0.02 * np.random.default_rng(2).standard_normal(f.shape)
    fit = fit_stiffness(e, e_dot, f, fs=FS, k_bounds=(50.0, 1500.0))
    inside = (fit.t - 0.3 >= 0.0) & (fit.t < 3.0) | (fit.t - 0.3 >= 3.0)
    kt = np.where(fit.t[:, None] < 3.0, [120.0, 400.0, 900.0], [700.0, 150.0, 300.0])
    rel = np.abs(fit.k[inside] / kt[inside] - 1)
    assert rel.max() < 0.02
    np.testing.assert_allclose(fit.d, 2 * np.sqrt(fit.k))


def test_label_times_and_trailing_windows():
    n = 2000
    _, e, e_dot = _signals(n, 2, seed=3)
    f = 300 * e + 2 * np.sqrt(300) * e_dot
    fit = fit_stiffness(e, e_dot, f, fs=FS, k_bounds=(50, 1500))
    end = label_end_indices(n, FS, 300, 30.0)
    np.testing.assert_array_equal(fit.end_index, end)
    assert end[0] == 299 and end[-1] <= n - 1 and end[-1] + 1000 / 30 > n - 1
    grid = 0.299 + np.arange(end.size) / 30.0  # uniform 30 Hz; each label is the nearest sample
    assert np.abs(fit.t - grid).max() <= 0.5 / FS + 1e-12
    np.testing.assert_allclose(fit.t, end / FS)
    # Causality: data after a label's window does not change it; data inside does.
    m = 20
    f2 = f.copy()
    f2[end[m] + 1:] += 5.0
    fit2 = fit_stiffness(e, e_dot, f2, fs=FS, k_bounds=(50, 1500))
    np.testing.assert_array_equal(fit2.log_k[: m + 1], fit.log_k[: m + 1])
    f3 = f.copy()
    f3[end[m] - 100] += 5.0
    fit3 = fit_stiffness(e, e_dot, f3, fs=FS, k_bounds=(50, 1500))
    assert np.all(fit3.log_k[m] != fit.log_k[m])


def _regimes(n, seed):
    """Axes: interior k, k below the lower bound, k above the upper bound, zero data."""
    t, e, e_dot = _signals(n, 4, seed)
    k = np.array([250.0, 20.0, 4000.0, 0.0])
    f = k * e + 2 * np.sqrt(k) * e_dot
    f += 0.05 * np.random.default_rng(seed + 1).standard_normal(f.shape)
    e[:, 3] = 0.0
    e_dot[:, 3] = 0.0
    f[:, 3] = 0.0
    return e, e_dot, f


def test_matches_reference_critical_with_active_bounds():
    e, e_dot, f = _regimes(1500, seed=5)
    kw = dict(fs=FS, k_bounds=(50.0, 1500.0), lam=0.1)
    fit = fit_stiffness(e, e_dot, f, **kw)
    ref = fit_stiffness_reference(e, e_dot, f, **kw)
    np.testing.assert_array_equal(fit.end_index, ref.end_index)
    assert np.abs(fit.log_k - ref.log_k).max() < 1e-4
    assert np.all(fit.log_k[:, 1] == np.log(50.0))  # lower bound active
    assert np.all(fit.log_k[:, 2] == np.log(1500.0))  # upper bound active
    np.testing.assert_allclose(fit.log_k[:, 3], 0.5 * (np.log(50) + np.log(1500)), atol=1e-9)  # prior
    finite = ref.cond < COND_CAP
    np.testing.assert_allclose(fit.cond[finite], ref.cond[finite], rtol=1e-6)
    assert np.all(fit.cond[:, 3] == COND_CAP)


def test_matches_reference_per_axis_bounds_and_prior():
    e, e_dot, f = _regimes(1200, seed=8)
    kw = dict(fs=FS, k_bounds=(np.array([50.0, 5.0, 50.0, 5.0]), np.array([1500.0, 100.0, 3000.0, 100.0])),
              lam=5.0, k_prior=np.array([300.0, 10.0, 200.0, 20.0]), out_hz=50.0, window_s=0.2)
    fit = fit_stiffness(e, e_dot, f, **kw)
    ref = fit_stiffness_reference(e, e_dot, f, **kw)
    assert np.abs(fit.log_k - ref.log_k).max() < 1e-4
    np.testing.assert_allclose(fit.log_k[:, 3], np.log(20.0), atol=1e-9)


def test_matches_reference_free_damping():
    n = 1500
    t, e, e_dot = _signals(n, 3, seed=11)
    k = np.array([300.0, 800.0, 200.0])
    d = np.array([25.0, 900.0, -20.0])  # interior, above the 500 cap, below the 0 floor
    f = k * e + d * e_dot + 0.05 * np.random.default_rng(12).standard_normal((n, 3))
    kw = dict(fs=FS, k_bounds=(50.0, 1500.0), damping="free")
    fit = fit_stiffness(e, e_dot, f, **kw)
    ref = fit_stiffness_reference(e, e_dot, f, **kw)
    assert np.abs(fit.log_k - ref.log_k).max() < 1e-4
    assert np.abs(fit.d - ref.d).max() < 1e-2
    # Noise-limited recovery: a few windows are nearly collinear in (e, e_dot).
    assert np.median(np.abs(fit.k[:, 0] / 300.0 - 1)) < 0.01 and np.abs(fit.k[:, 0] / 300.0 - 1).max() < 0.1
    assert abs(np.median(fit.d[:, 0]) / 25.0 - 1) < 0.05
    assert np.all(fit.d[:, 1] == 500.0) and np.all(fit.d[:, 2] == 0.0)


def test_condition_number_closed_form():
    rng = np.random.default_rng(0)
    for _ in range(50):
        A = rng.standard_normal((20, 2)) * rng.uniform(1e-4, 1, 2)
        G = A.T @ A
        c = window_condition_number(G[0, 0], G[0, 1], G[1, 1])
        np.testing.assert_allclose(c, np.linalg.cond(G), rtol=1e-8)
    assert window_condition_number(np.array(1.0), np.array(1.0), np.array(1.0)) == COND_CAP


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(k_bounds=(100.0, 50.0)), "lo < hi"),
        (dict(k_bounds=(0.0, 50.0)), "0 < lo"),
        (dict(k_bounds=(np.ones(3), np.ones(2) * 9)), r"k_bounds\[0\]"),
        (dict(k_bounds=(50, 1500), damping="over"), "damping"),
        (dict(k_bounds=(50, 1500), window_s=5.0), "longer than the data"),
        (dict(k_bounds=(50, 1500), out_hz=0.0), "out_hz"),
        (dict(k_bounds=(50, 1500), lam=-1.0), "lam"),
    ],
)
def test_input_validation(kwargs, match):
    _, e, e_dot = _signals(1000, 2, seed=0)
    with pytest.raises(ValueError, match=match):
        fit_stiffness(e, e_dot, e, fs=FS, **kwargs)


def test_shape_validation():
    _, e, e_dot = _signals(1000, 2, seed=0)
    with pytest.raises(ValueError, match="equal shapes"):
        fit_stiffness(e, e_dot[:, :1], e, fs=FS, k_bounds=(50, 1500))
    bad = e.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match="f: expected finite"):
        fit_stiffness(e, e_dot, bad, fs=FS, k_bounds=(50, 1500))
    one = fit_stiffness(e[:, 0], e_dot[:, 0], 300 * e[:, 0], fs=FS, k_bounds=(50, 1500))
    assert one.log_k.shape[1] == 1


@pytest.mark.parametrize("damping", ["critical", "free"])
def test_newton_polish_reaches_full_bisection_precision(damping):
    e, e_dot, f = _regimes(3000, seed=3)
    fast = fit_stiffness(e, e_dot, f, fs=FS, k_bounds=(50, 1500), damping=damping)
    slow = fit_stiffness(e, e_dot, f, fs=FS, k_bounds=(50, 1500), damping=damping, n_iter=60, n_grid=200)
    assert np.abs(fast.log_k - slow.log_k).max() < 1e-10
