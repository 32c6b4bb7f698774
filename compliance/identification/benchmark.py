"""Offline label-quality benchmark: predict log K at masked timesteps without force.

Inputs are ``[q (7), dq (7), manner one-hot (3), referent one-hot (3)]`` (20,): each one-hot has a
slot per known value (``normally``/``firmly``, ``left``/``right``) and one for "other or unknown".
Two predictors per axis: the training-split mean of log k, and :class:`RffRidge` with length
scale and ridge chosen on the validation split. Splits are by session. RMSE per axis on the test
split, improvement = RMSE(constant) / RMSE(RFF); the aggregate over the translational axes is the
ratio of their mean RMSEs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from compliance.identification.wrench import RffRidge

__all__ = [
    "MANNER_SLOTS",
    "REFERENT_SLOTS",
    "N_BENCHMARK_FEATURES",
    "BenchmarkSession",
    "BenchmarkResult",
    "benchmark_features",
    "benchmark_session",
    "split_by_session",
    "offline_benchmark",
    "fitted_constant_stiffness",
    "axes_without_labels",
    "default_split",
]

MANNER_SLOTS = ("normally", "firmly")
REFERENT_SLOTS = ("left", "right")
N_BENCHMARK_FEATURES = 14 + len(MANNER_SLOTS) + 1 + len(REFERENT_SLOTS) + 1
AXES = ("x", "y", "z", "rx", "ry", "rz")


def _one_hot(value: str | None, slots: tuple[str, ...]) -> np.ndarray:
    v = np.zeros(len(slots) + 1)
    v[slots.index(value) if value in slots else len(slots)] = 1.0
    return v


def benchmark_features(q: np.ndarray, dq: np.ndarray, manner: str | None, referent: str | None) -> np.ndarray:
    """Feature matrix (M, 20) from joint positions/velocities (M, 7) and the session's instruction."""
    q = np.asarray(q, dtype=float)
    dq = np.asarray(dq, dtype=float)
    if q.ndim != 2 or q.shape[1] != 7 or dq.shape != q.shape:
        raise ValueError(f"q, dq: expected equal shapes (M, 7), found {q.shape}, {dq.shape}")
    cat = np.concatenate([_one_hot(manner, MANNER_SLOTS), _one_hot(referent, REFERENT_SLOTS)])
    return np.hstack([q, dq, np.broadcast_to(cat, (q.shape[0], cat.size))])


@dataclass
class BenchmarkSession:
    """One session's benchmark rows: ``features`` (M, 20), ``log_k`` (M, 6), ``mask`` (M, 6) bool."""

    session_id: str
    features: np.ndarray
    log_k: np.ndarray
    mask: np.ndarray

    def __post_init__(self) -> None:
        M = self.features.shape[0]
        if self.features.shape != (M, N_BENCHMARK_FEATURES):
            raise ValueError(f"{self.session_id}: features expected shape (M, {N_BENCHMARK_FEATURES}), "
                             f"found {self.features.shape}")
        if np.shape(self.log_k) != (M, 6) or np.shape(self.mask) != (M, 6):
            raise ValueError(f"{self.session_id}: log_k and mask expected shape ({M}, 6), found "
                             f"{np.shape(self.log_k)}, {np.shape(self.mask)}")


def benchmark_session(session_id: str, labels, q: np.ndarray, dq: np.ndarray, manner: str | None,
                      referent: str | None) -> BenchmarkSession:
    """Rows of one demonstration: ``labels`` (a ComplianceLabels), its recording's ``q``, ``dq``
    (N, 7) at 1 kHz, sampled at ``labels.frame_index``."""
    idx = labels.frame_index
    return BenchmarkSession(session_id, benchmark_features(np.asarray(q)[idx], np.asarray(dq)[idx], manner, referent),
                            np.asarray(labels.log_k, float), np.asarray(labels.mask, bool))


def split_by_session(session_ids: Sequence[str], *, n_val: int = 1, n_test: int = 1, seed: int = 0) -> dict[str, str]:
    """Random session-level split: ``{session_id: "train" | "val" | "test"}``."""
    ids = list(dict.fromkeys(session_ids))
    if len(ids) < n_val + n_test + 1:
        raise ValueError(f"session_ids: expected >= {n_val + n_test + 1} distinct sessions, found {len(ids)}")
    order = np.random.default_rng(seed).permutation(len(ids))
    out = {}
    for rank, i in enumerate(order):
        out[ids[i]] = "test" if rank < n_test else "val" if rank < n_test + n_val else "train"
    return out


@dataclass
class BenchmarkResult:
    """Per-axis (6,) figures on the test split; ``val_rmse`` (6, n_length_scales, n_ridges)."""

    rmse_constant: np.ndarray
    rmse_rff: np.ndarray
    improvement: np.ndarray
    best_length_scale: np.ndarray
    best_ridge: np.ndarray
    n_train: np.ndarray
    n_val: np.ndarray
    n_test: np.ndarray
    aggregate_axes: tuple[int, ...]
    aggregate_improvement: float
    mean_axis_improvement: float
    length_scales: tuple[float, ...]
    ridges: tuple[float, ...]
    val_rmse: np.ndarray = field(repr=False)

    def to_dict(self) -> dict:
        return {"axes": list(AXES), "rmse_constant": self.rmse_constant.tolist(), "rmse_rff": self.rmse_rff.tolist(),
                "improvement": self.improvement.tolist(), "best_length_scale": self.best_length_scale.tolist(),
                "best_ridge": self.best_ridge.tolist(), "n_train": self.n_train.tolist(),
                "n_val": self.n_val.tolist(), "n_test": self.n_test.tolist(),
                "aggregate_axes": list(self.aggregate_axes), "aggregate_improvement": self.aggregate_improvement,
                "mean_axis_improvement": self.mean_axis_improvement, "length_scales": list(self.length_scales),
                "ridges": list(self.ridges), "val_rmse": self.val_rmse.tolist()}


def _stack(sessions: list[BenchmarkSession], axis: int) -> tuple[np.ndarray, np.ndarray]:
    if not sessions:
        return np.zeros((0, N_BENCHMARK_FEATURES)), np.zeros(0)
    X = np.concatenate([s.features[s.mask[:, axis]] for s in sessions])
    y = np.concatenate([s.log_k[s.mask[:, axis], axis] for s in sessions])
    return X, y


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2))) if a.size else float("nan")


def offline_benchmark(
    sessions: Sequence[BenchmarkSession],
    split: Mapping[str, str],
    *,
    length_scales: Sequence[float] = (1.0, 3.0, 10.0, 30.0),
    ridges: Sequence[float] = (1e-3, 1e-2, 1e-1, 1.0),
    n_features: int = 512,
    seed: int = 0,
    aggregate_axes: Sequence[int] = (0, 1, 2),
) -> BenchmarkResult:
    """Constant vs RFF ridge on masked labels; hyper-parameters chosen per axis on ``val`` only.

    Axes with no masked training or test rows get NaN figures; an aggregate axis without them is
    an error.
    """
    by = {"train": [], "val": [], "test": []}
    for s in sessions:
        part = split.get(s.session_id)
        if part not in by:
            raise ValueError(f"split[{s.session_id!r}]: expected 'train', 'val' or 'test', found {part!r}")
        by[part].append(s)
    for part in ("train", "val", "test"):
        if not by[part]:
            raise ValueError(f"split: no session assigned to {part!r}")
    L, R = len(length_scales), len(ridges)
    out = {k: np.full(6, np.nan) for k in ("c", "r", "ls", "rg")}
    counts = {k: np.zeros(6, dtype=int) for k in ("train", "val", "test")}
    val_rmse = np.full((6, L, R), np.nan)
    for ax in range(6):
        (Xtr, ytr), (Xva, yva), (Xte, yte) = (_stack(by[p], ax) for p in ("train", "val", "test"))
        counts["train"][ax], counts["val"][ax], counts["test"][ax] = ytr.size, yva.size, yte.size
        if ytr.size < 2 or yte.size == 0 or yva.size == 0:
            if ax in aggregate_axes:
                raise ValueError(f"axis {AXES[ax]}: expected masked rows in every split, found train={ytr.size}, "
                                 f"val={yva.size}, test={yte.size}")
            continue
        const = ytr.mean()
        models = {}
        for i, ls in enumerate(length_scales):
            for j, rg in enumerate(ridges):
                m = RffRidge(n_features, ls, rg, seed).fit(Xtr, ytr)
                val_rmse[ax, i, j] = _rmse(m.predict(Xva), yva)
                models[i, j] = m
        i, j = np.unravel_index(np.nanargmin(val_rmse[ax]), (L, R))
        out["c"][ax] = _rmse(np.full_like(yte, const), yte)
        out["r"][ax] = _rmse(models[i, j].predict(Xte), yte)
        out["ls"][ax], out["rg"][ax] = length_scales[i], ridges[j]
    with np.errstate(divide="ignore", invalid="ignore"):
        improvement = out["c"] / out["r"]
    agg = list(aggregate_axes)
    return BenchmarkResult(
        rmse_constant=out["c"], rmse_rff=out["r"], improvement=improvement, best_length_scale=out["ls"],
        best_ridge=out["rg"], n_train=counts["train"], n_val=counts["val"], n_test=counts["test"],
        aggregate_axes=tuple(agg), aggregate_improvement=float(np.mean(out["c"][agg]) / np.mean(out["r"][agg])),
        mean_axis_improvement=float(np.mean(improvement[agg])), length_scales=tuple(float(v) for v in length_scales),
        ridges=tuple(float(v) for v in ridges), val_rmse=val_rmse)


def fitted_constant_stiffness(log_k, mask, k_bounds=None, *, empty: str = "error") -> np.ndarray:
    """Per-axis constant stiffness (6,) minimising validation RMSE in log space.

    ``log_k``, ``mask`` (N, 6) or lists of per-session arrays (the validation split). The
    minimiser of ``sum (log k_t - c)^2`` over masked rows is their mean, so ``k = exp(mean)``;
    clipped to ``k_bounds`` ``(lo, hi)`` when given. An axis without masked rows is an error with
    ``empty="error"``; with ``empty="lower_bound"`` it takes the lower bound (as the paper's
    rotational Fitted-K constants sit at the floor), which needs ``k_bounds``.
    """
    if empty not in ("error", "lower_bound"):
        raise ValueError(f"empty: expected 'error' or 'lower_bound', found {empty!r}")
    if empty == "lower_bound" and k_bounds is None:
        raise ValueError("k_bounds: expected (lo, hi) with empty='lower_bound', found None")
    L = np.concatenate(log_k, 0) if isinstance(log_k, (list, tuple)) else np.asarray(log_k, float)
    Mk = np.concatenate(mask, 0) if isinstance(mask, (list, tuple)) else np.asarray(mask, bool)
    if L.ndim != 2 or L.shape[1] != 6 or Mk.shape != L.shape:
        raise ValueError(f"log_k, mask: expected equal shapes (N, 6), found {L.shape}, {Mk.shape}")
    n = Mk.sum(0)
    if empty == "error" and np.any(n == 0):
        raise ValueError(f"mask: axes {[AXES[i] for i in np.flatnonzero(n == 0)]} have no masked rows")
    with np.errstate(invalid="ignore"):
        log_mean = np.where(Mk, L, 0.0).sum(0) / n
    if k_bounds is not None:
        lo, hi = (np.broadcast_to(np.asarray(b, float), (6,)) for b in k_bounds)
        log_mean = np.where(n > 0, log_mean, np.log(lo))
        return np.clip(np.exp(log_mean), lo, hi)
    return np.exp(log_mean)


def axes_without_labels(mask) -> list[str]:
    """Names of the axes with no masked-in row in ``mask`` (N, 6) or a list of per-session masks."""
    Mk = np.concatenate(mask, 0) if isinstance(mask, (list, tuple)) else np.asarray(mask, bool)
    return [AXES[i] for i in np.flatnonzero(Mk.reshape(-1, 6).sum(0) == 0)]


def default_split(session_ids: Sequence[str], seed: int = 0) -> dict[str, str]:
    """:func:`split_by_session` at about 60/20/20 by session (at least one validation and one test session)."""
    n_eval = max(1, len(list(dict.fromkeys(session_ids))) // 5)
    return split_by_session(session_ids, n_val=n_eval, n_test=n_eval, seed=seed)
