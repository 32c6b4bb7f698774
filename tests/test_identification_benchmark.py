"""Offline benchmark, Fitted-K constants and manner statistics."""

import numpy as np
import pytest

from compliance.identification.benchmark import (
    N_BENCHMARK_FEATURES,
    BenchmarkSession,
    axes_without_labels,
    benchmark_features,
    default_split,
    fitted_constant_stiffness,
    offline_benchmark,
    split_by_session,
)
from compliance.identification.stats import cohens_d, cohens_d_interval, contrast, geometric_mean, mann_whitney


def test_features_layout():
    q = np.arange(14.0).reshape(2, 7)
    X = benchmark_features(q, -q, "firmly", "left")
    assert X.shape == (2, N_BENCHMARK_FEATURES) == (2, 20)
    np.testing.assert_array_equal(X[:, :7], q)
    np.testing.assert_array_equal(X[:, 7:14], -q)
    np.testing.assert_array_equal(X[0, 14:], [0, 1, 0, 1, 0, 0])
    np.testing.assert_array_equal(benchmark_features(q, q, None, "other")[0, 14:], [0, 0, 1, 0, 0, 1])


def test_split_is_by_session_and_seeded():
    ids = [f"demo-{i}" for i in range(8)]
    s = split_by_session(ids, n_val=2, n_test=1, seed=3)
    assert sorted(s) == sorted(ids)
    assert sorted(s.values()).count("val") == 2 and list(s.values()).count("test") == 1
    assert s == split_by_session(ids, n_val=2, n_test=1, seed=3)
    with pytest.raises(ValueError, match="distinct sessions"):
        split_by_session(ids[:2], n_val=1, n_test=1)


def _sessions(n_sessions=8, m=300, seed=0):
    """log k depends on manner (axes 0, 2) and smoothly on q (axis 0); axis 1 is pure noise."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_sessions):
        manner = ("normally", "firmly")[i % 2]
        referent = ("left", "right")[(i // 2) % 2]
        q = rng.uniform(-0.5, 0.5, (m, 7))
        dq = rng.uniform(-0.2, 0.2, (m, 7))
        firm = manner == "firmly"
        lk = np.empty((m, 6))
        lk[:, 0] = 5.0 + 0.6 * firm + 0.4 * np.sin(3 * q[:, 0]) + 0.05 * rng.standard_normal(m)
        lk[:, 1] = 5.0 + 0.3 * rng.standard_normal(m)
        lk[:, 2] = 5.2 + 0.5 * firm + 0.05 * rng.standard_normal(m)
        lk[:, 3:] = np.log(5.0) + 0.01 * rng.standard_normal((m, 3))
        mask = rng.uniform(size=(m, 6)) < 0.8
        out.append(BenchmarkSession(f"s{i}", benchmark_features(q, dq, manner, referent), lk, mask))
    return out


def test_rff_beats_constant_where_there_is_signal():
    sessions = _sessions()
    split = {s.session_id: "train" for s in sessions} | {"s6": "val", "s3": "val", "s7": "test", "s2": "test"}
    res = offline_benchmark(sessions, split, length_scales=(1.0, 3.0, 10.0), ridges=(1e-2, 1.0), n_features=128)
    assert res.improvement[0] > 2.0 and res.improvement[2] > 2.0
    assert 0.8 < res.improvement[1] < 1.1  # no signal: no real gain
    assert res.aggregate_improvement > 1.5
    # Constant baseline is the training mean, evaluated exactly on the masked test rows.
    train = [s for s in sessions if split[s.session_id] == "train"]
    test = [s for s in sessions if split[s.session_id] == "test"]
    for ax in range(6):
        mean = np.concatenate([s.log_k[s.mask[:, ax], ax] for s in train]).mean()
        yt = np.concatenate([s.log_k[s.mask[:, ax], ax] for s in test])
        np.testing.assert_allclose(res.rmse_constant[ax], np.sqrt(np.mean((yt - mean) ** 2)), rtol=1e-12)
        assert res.n_test[ax] == yt.size
    best = np.nanargmin(res.val_rmse[0])
    assert res.best_length_scale[0] == (1.0, 3.0, 10.0)[best // 2]
    assert set(res.to_dict()) >= {"rmse_constant", "rmse_rff", "improvement", "aggregate_improvement"}


def test_benchmark_split_errors():
    sessions = _sessions(n_sessions=3)
    with pytest.raises(ValueError, match="no session assigned to 'test'"):
        offline_benchmark(sessions, {"s0": "train", "s1": "val", "s2": "val"})
    with pytest.raises(ValueError, match=r"split\['s2'\]"):
        offline_benchmark(sessions, {"s0": "train", "s1": "val"})


def test_fitted_constant_is_validation_log_mean():
    rng = np.random.default_rng(1)
    lk = np.log(rng.uniform(50, 1500, (400, 6)))
    mask = rng.uniform(size=(400, 6)) < 0.6
    k = fitted_constant_stiffness([lk[:200], lk[200:]], [mask[:200], mask[200:]])
    # Brute force over a fine grid of constants: the log-RMSE minimiser.
    grid = np.linspace(np.log(50), np.log(1500), 20001)
    for ax in range(6):
        y = lk[mask[:, ax], ax]
        rmse = np.sqrt(((y[None, :] - grid[:, None]) ** 2).mean(1))
        assert abs(np.log(k[ax]) - grid[np.argmin(rmse)]) < 2e-4
    lo, hi = np.full(6, 300.0), np.full(6, 310.0)
    np.testing.assert_array_equal(fitted_constant_stiffness(lk, mask, (lo, hi)).clip(300, 310),
                                  fitted_constant_stiffness(lk, mask, (lo, hi)))
    mask[:, 4] = False
    with pytest.raises(ValueError, match=r"\['ry'\]"):
        fitted_constant_stiffness(lk, mask)
    assert axes_without_labels([mask[:200], mask[200:]]) == ["ry"]
    # An axis without labels sits at the lower bound; the others keep their clipped log means.
    lo, hi = np.array([50.0] * 3 + [5.0] * 3), np.array([1500.0] * 3 + [100.0] * 3)
    k_empty = fitted_constant_stiffness(lk, mask, (lo, hi), empty="lower_bound")
    assert k_empty[4] == 5.0
    keep = [0, 1, 2, 3, 5]
    expected = np.clip([np.exp(lk[mask[:, i], i].mean()) for i in keep], lo[keep], hi[keep])
    np.testing.assert_allclose(k_empty[keep], expected, rtol=1e-12)
    with pytest.raises(ValueError, match="k_bounds"):
        fitted_constant_stiffness(lk, mask, empty="lower_bound")
    with pytest.raises(ValueError, match="empty"):
        fitted_constant_stiffness(lk, mask, (lo, hi), empty="zero")


def test_default_split_is_60_20_20_by_session():
    ids = [f"s{i}" for i in range(10)]
    split = default_split(ids)
    assert sorted(split) == ids
    assert [sum(p == part for p in split.values()) for part in ("train", "val", "test")] == [6, 2, 2]
    assert default_split(ids) == split  # seeded
    assert sorted(default_split(ids[:3]).values()) == ["test", "train", "val"]


def test_cohens_d_interval_against_a_resample_loop_and_the_true_effect():
    rng = np.random.default_rng(5)
    a, b = rng.normal(1.0, 1.0, 8), rng.normal(0.0, 1.0, 8)
    lo, hi = cohens_d_interval(a, b, resamples=500, seed=3)
    # slow reference: the same index draws, one resample at a time through cohens_d
    draw = np.random.default_rng(3)
    ia, ib = draw.integers(0, 8, (500, 8)), draw.integers(0, 8, (500, 8))
    ref = []
    for i, j in zip(ia, ib, strict=True):
        try:
            ref.append(cohens_d(a[i], b[j]))
        except ValueError:  # a resample of one repeated value: no pooled SD
            pass
    assert (lo, hi) == pytest.approx(tuple(np.percentile(ref, [2.5, 97.5])), rel=1e-12)
    assert lo < cohens_d(a, b) < hi and cohens_d_interval(a, b, resamples=500, seed=3) == (lo, hi)
    # large samples of a known effect (d = 1): a narrow interval around it
    big = cohens_d_interval(rng.normal(1.0, 1.0, 2000), rng.normal(0.0, 1.0, 2000), resamples=400)
    assert big[0] < 1.0 < big[1] and big[1] - big[0] < 0.2
    c = contrast([4, 5, 6, 7], [1, 2, 3, 5], log=False)
    assert c["d_lo"] < c["d"] < c["d_hi"]
    assert np.isnan(contrast([2.0], [1.0, 1.5], log=False)["d_lo"])
    with pytest.raises(ValueError, match="level"):
        cohens_d_interval(a, b, level=1.5)


def test_statistics_exact_small_examples():
    assert geometric_mean([1.0, 4.0, 16.0]) == pytest.approx(4.0, rel=1e-12)
    assert cohens_d([4, 5, 6], [1, 2, 3]) == pytest.approx(3.0, rel=1e-12)
    # Unequal sizes: pooled SD sqrt((2*1 + 3*(5/3)) / 5) = sqrt(7/5).
    assert cohens_d([1, 2, 3], [2, 3, 4, 5]) == pytest.approx((2 - 3.5) / np.sqrt(7 / 5), rel=1e-12)
    u, p = mann_whitney([1, 2, 3], [4, 5, 6])
    assert u == 0 and p == pytest.approx(2 / 20, rel=1e-12)  # exact: 2 of C(6, 3) orderings
    u, p = mann_whitney([1, 3, 5], [2, 4, 6])
    assert u == 3 and p == pytest.approx(2 * 7 / 20, rel=1e-12)
    c = contrast([4, 5, 6], [1, 2, 3], log=False)
    assert c["firmly"] == 5 and c["normally"] == 2 and c["n_firmly"] == c["n_normally"] == 3
    assert c["d"] == pytest.approx(3.0) and c["p"] == pytest.approx(2 / 20, rel=1e-12)
    e = np.e
    c = contrast([e ** 4, e ** 5, e ** 6], [e, e ** 2, e ** 3], log=True)  # geometric means, d on the logs
    assert c["firmly"] == pytest.approx(e ** 5) and c["normally"] == pytest.approx(e ** 2)
    assert c["d"] == pytest.approx(3.0)
    c = contrast([2.0], [1.0, 1.0], log=True)  # under 2 per group: no d; equal values: no pooled SD
    assert np.isnan(c["d"]) and c["firmly"] == pytest.approx(2.0) and np.isfinite(c["p"])
    assert np.isnan(contrast([], [1.0], log=False)["p"])
    # a constant stiffness that went through exp/log round-off: no effect, not a spurious d and p
    k = 300.0 * (1 + np.array([1e-15, -2e-15, 3e-15, 0.0]))
    c = contrast(k[:2], k[2:], log=True)
    assert np.isnan(c["d"]) and c["p"] == 1.0 and c["firmly"] == pytest.approx(300.0, rel=1e-12)
    with pytest.raises(ValueError, match="positive"):
        contrast([1.0, -1.0], [1.0, 2.0], log=True)
    with pytest.raises(ValueError, match="positive"):
        geometric_mean([1.0, 0.0])
    with pytest.raises(ValueError, match="at least 2"):
        cohens_d([1.0], [1.0, 2.0])
