"""Cost of one 1 kHz variable-impedance cycle in Python: controller, shaper, ensembler/runner.

Runs a seeded rollout-like loop (a chunking "policy" queried every 3 action steps at 30 Hz with a
33-cycle latency, temporal ensembling, interpolation to 1 kHz, safety gate, stiffness shaping,
impedance law) on a fixed-noise joint state and prints median, mean and p99 microseconds per cycle for each
part, for the loop alone (gate + shaper + law on the replayed setpoints) and for the whole cycle, and
the median as a fraction of the 1 ms budget.

    python benchmarks/bench_controller.py [--cycles 20000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from compliance.control import (
    CartesianImpedanceController,
    PolicyRunner,
    SchedulerConfig,
    StiffnessShaper,
    TemporalEnsembler,
    VariableImpedanceLoop,
)
from compliance.robot_model import Q_HOME, Fr3Model


def summarize(name: str, samples_s: np.ndarray) -> None:
    us = samples_s * 1e6
    # The median is the figure to compare on a shared machine: the mean takes every preemption.
    med = float(np.median(us))
    print(
        f"{name:<34s} median {med:7.1f} us   mean {us.mean():7.1f} us   p99 {np.percentile(us, 99):7.1f} us   "
        f"(median {med / 1000:.3f} of the 1 ms budget)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=20000)
    args = parser.parse_args()
    n = args.cycles
    rng = np.random.default_rng(0)
    fr3 = Fr3Model(tcp_offset=0.1)
    x0 = fr3.tcp_pose(Q_HOME)
    k0 = np.array([300.0, 300.0, 300.0, 20.0, 20.0, 20.0])
    qs = Q_HOME + rng.normal(0, 0.02, (n, 7))
    dqs = rng.normal(0, 0.05, (n, 7))

    def policy(_obs):
        H = 32
        chunk = np.empty((H, 12))
        chunk[:, :6] = x0 + rng.normal(0, 0.002, 6)
        chunk[:, 6:] = np.log(k0) + rng.normal(0, 0.3, 6)
        return chunk

    # Parts in isolation.
    ctrl = CartesianImpedanceController(fr3)
    ctrl.reset(Q_HOME)
    shaper = StiffnessShaper()
    shaper.reset(k0)
    runner = PolicyRunner(policy, SchedulerConfig(latency_cycles=33), TemporalEnsembler())
    runner.reset(np.r_[x0, np.log(k0)])
    t_ctrl, t_shape, t_run = np.empty(n), np.empty(n), np.empty(n)
    e = np.full(6, 0.003)
    for i in range(n):
        t0 = time.perf_counter()
        out = runner.tick()
        t1 = time.perf_counter()
        k = shaper.step(np.exp(out.setpoint[6:]), e, dqs[i, :6])
        t2 = time.perf_counter()
        ctrl.compute(qs[i], dqs[i], out.setpoint[:6], k)
        t3 = time.perf_counter()
        t_run[i], t_shape[i], t_ctrl[i] = t1 - t0, t2 - t1, t3 - t2

    # The composed cycle: runner -> gate -> shaper -> controller (VariableImpedanceLoop).
    loop = VariableImpedanceLoop(fr3)
    loop.reset(Q_HOME, k0=k0)
    runner.reset(np.r_[x0, np.log(k0)])
    t_cycle = np.empty(n)
    f_est = np.zeros(6)
    for i in range(n):
        t0 = time.perf_counter()
        out = runner.tick()
        loop.step(qs[i], dqs[i], out.setpoint[:6], np.exp(out.setpoint[6:]), f_est=f_est)
        t_cycle[i] = time.perf_counter() - t0

    # The loop alone (gate -> shaper -> law) on the setpoints the runner produced, replayed.
    runner.reset(np.r_[x0, np.log(k0)])
    setpoints = [runner.tick().setpoint for _ in range(n)]
    x_eqs = [sp[:6] for sp in setpoints]
    k_cmds = [np.exp(sp[6:]) for sp in setpoints]
    loop.reset(Q_HOME, k0=k0)
    t_loop = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        loop.step(qs[i], dqs[i], x_eqs[i], k_cmds[i], f_est=f_est)
        t_loop[i] = time.perf_counter() - t0

    skip = n // 20  # warm-up
    print(f"{n} cycles (first {skip} dropped), 30 Hz actions, replan every 3 steps, latency 33 cycles")
    summarize("CartesianImpedanceController", t_ctrl[skip:])
    summarize("StiffnessShaper", t_shape[skip:])
    summarize("PolicyRunner (ensembler + interp)", t_run[skip:])
    summarize("sum of parts", (t_ctrl + t_shape + t_run)[skip:])
    summarize("VariableImpedanceLoop.step", t_loop[skip:])
    summarize("full cycle (runner + loop + gate)", t_cycle[skip:])


if __name__ == "__main__":
    main()
