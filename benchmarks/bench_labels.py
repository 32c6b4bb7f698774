"""Label extraction throughput: the vectorised windowed fit against the per-window scipy reference.

Synthetic 1 kHz demonstrations (6 axes, f = k e + d e_dot + noise with piecewise-constant k),
labels at 30 Hz on 300 ms windows. The vectorised fit runs on all of the data (``--minutes``,
split into ``--episode-s`` episodes as labels are extracted per demonstration); the scipy
reference runs on a ``--reference-s`` slice and is extrapolated to the same duration. Also times
the whole array pipeline (:func:`extract_labels`: pose error, contact frame, rotation, fit, mask)
and the sensorless wrench estimate (pinocchio per sample). Single-threaded BLAS.

    .venv/bin/python benchmarks/bench_labels.py [--minutes 60] [--damping free]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from compliance.identification import (  # noqa: E402
    K_BOUNDS,
    WrenchEstimator,
    extract_labels,
    fit_stiffness,
    fit_stiffness_reference,
)
from compliance.robot_model import Q_HOME, Fr3Model  # noqa: E402

FS = 1000.0


def episode(n: int, seed: int, damping: str):
    """Contact-frame (e, e_dot, f) (n, 6) of one synthetic demonstration."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    amp = np.array([0.01, 0.01, 0.004, 0.06, 0.06, 0.06])
    e = np.zeros((n, 6))
    ed = np.zeros((n, 6))
    for i in range(6):
        for _ in range(3):
            a, w, ph = amp[i] * rng.uniform(0.3, 1), 2 * np.pi * rng.uniform(0.5, 3), rng.uniform(0, 2 * np.pi)
            e[:, i] += a * np.sin(w * t + ph)
            ed[:, i] += a * w * np.cos(w * t + ph)
    lo, hi = K_BOUNDS
    seg = (t // 2.0).astype(int)
    k = np.exp(rng.uniform(np.log(lo), np.log(hi), (seg.max() + 1, 6)))[seg]
    d = 2 * np.sqrt(k) if damping == "critical" else rng.uniform(0, 60, 6)
    f = k * e + d * ed + 0.05 * rng.standard_normal((n, 6))
    return e, ed, f


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="data for the vectorised fit (default 10)")
    ap.add_argument("--episode-s", type=float, default=60.0)
    ap.add_argument("--reference-s", type=float, default=5.0, help="slice solved by the scipy reference")
    ap.add_argument("--damping", choices=("critical", "free"), default="critical")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    n_ep = max(1, int(round(args.minutes * 60 / args.episode_s)))
    n = int(args.episode_s * FS)
    total_s = n_ep * args.episode_s
    t_vec, n_labels = 0.0, 0
    for i in range(n_ep):  # episodes generated one at a time (an hour would not fit in memory at once)
        e, ed, f = episode(n, args.seed + i, args.damping)
        t0 = time.perf_counter()
        fit = fit_stiffness(e, ed, f, fs=FS, k_bounds=K_BOUNDS, damping=args.damping)
        t_vec += time.perf_counter() - t0
        n_labels += fit.t.size

    first = episode(n, args.seed, args.damping)
    m = int(args.reference_s * FS)
    e, ed, f = (a[:m] for a in first)
    t0 = time.perf_counter()
    ref = fit_stiffness_reference(e, ed, f, fs=FS, k_bounds=K_BOUNDS, damping=args.damping)
    t_ref = (time.perf_counter() - t0) * total_s / args.reference_s  # extrapolated
    vec = fit_stiffness(e, ed, f, fs=FS, k_bounds=K_BOUNDS, damping=args.damping)
    diff = float(np.abs(vec.log_k - ref.log_k).max())

    # Whole array pipeline on one episode: synthetic board-plane poses around the same errors.
    e, ed, f = first
    tt = np.arange(n) / FS
    contact_R_base = Rotation.from_euler("xz", [40, 25], degrees=True).as_matrix().T
    p_f = np.array([0.45, -0.1, 0.35]) + np.stack([0.1 * np.sin(np.pi * tt), 0.03 * np.sin(0.8 * tt),
                                                   np.zeros(n)], 1) @ contact_R_base
    r_f = np.tile([np.pi - 0.1, 0.05, 0.02], (n, 1))
    e_b = np.hstack([e[:, :3] @ contact_R_base, e[:, 3:] @ contact_R_base])
    f_b = np.hstack([(f[:, :3] + [0, 0, 12.0]) @ contact_R_base, f[:, 3:] @ contact_R_base])
    x_l = np.hstack([p_f + e_b[:, :3], (Rotation.from_rotvec(e_b[:, 3:]) * Rotation.from_rotvec(r_f)).as_rotvec()])
    t0 = time.perf_counter()
    lab = extract_labels(tt, x_l, np.hstack([p_f, r_f]), f_b, sigma_f=np.full(6, 0.3), damping=args.damping)
    t_pipe = time.perf_counter() - t0

    # Sensorless wrench estimate (pinocchio per sample) on 20 s.
    model = Fr3Model(0.1)
    nw = 20000
    q = Q_HOME + 0.2 * np.sin(np.linspace(0, 8, nw))[:, None] * np.linspace(0.5, 1, 7)
    tau = np.stack([model.gravity(x) for x in q])
    est = WrenchEstimator(model)
    t0 = time.perf_counter()
    est.estimate(q, np.zeros_like(q), tau)
    t_wr = time.perf_counter() - t0

    hour = 3600.0
    print(f"data: {n_ep} episodes x {args.episode_s:.0f} s = {total_s / 60:.1f} min at 1 kHz, 6 axes, "
          f"{n_labels} labels at 30 Hz, damping={args.damping}")
    print(f"vectorised fit_stiffness: {t_vec:.3f} s = {total_s / t_vec:,.0f}x real time "
          f"-> one hour in {t_vec * hour / total_s:.2f} s")
    print(f"scipy reference (run on {args.reference_s:.0f} s, extrapolated): {t_ref:.1f} s = "
          f"{total_s / t_ref:,.1f}x real time -> one hour in {t_ref * hour / total_s:,.0f} s")
    print(f"speed-up vectorised / reference: {t_ref / t_vec:,.0f}x; max |log k difference| on the slice: {diff:.2e}")
    print(f"extract_labels (frame + rotation + fit + mask), one {args.episode_s:.0f} s episode: {t_pipe:.3f} s = "
          f"{args.episode_s / t_pipe:,.0f}x real time (planarity {lab.planarity:.2e}, "
          f"coverage {np.round(lab.coverage, 2).tolist()})")
    print(f"wrench estimate (pinocchio per sample), 20 s: {t_wr:.3f} s = {20.0 / t_wr:,.0f}x real time, "
          f"{t_wr / nw * 1e6:.1f} us/sample")


if __name__ == "__main__":
    main()
