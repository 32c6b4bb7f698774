"""Closed-loop rollout speed on the simulated follower (controller + sim, cameras only when needed).

Runs a scripted chunking policy (no images, so no rendering) and the same policy forced to look at
its camera frames at every query (as a learned policy does), and prints the real-time factor and
the mean cost per 1 kHz cycle; plus the controller alone (VariableImpedanceLoop.step) in us/cycle.

    python benchmarks/bench_rollout.py [--duration 6] [--size 64]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from hardware.mujoco_fr3.evaluation.rollout import RolloutConfig, run_rollout, scripted_press_policy  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=6.0)
    ap.add_argument("--size", type=int, default=64)
    args = ap.parse_args()
    from hardware.mujoco_fr3 import MujocoRig, MujocoRigConfig
    from hardware.rig import CameraConfig

    rig = MujocoRig(MujocoRigConfig(cameras=[CameraConfig("scene", args.size, args.size),
                                             CameraConfig("wrist", args.size, args.size)]))
    rig.connect()
    cfg = RolloutConfig(bias_hold_s=0.5, strip_fractions=())
    base = scripted_press_policy(rig, "left", depth=0.01, k=[300, 300, 600, 20, 20, 20])
    r = run_rollout(rig, base, referent="left", manner="firmly", duration_s=args.duration, seed=0, config=cfg)
    n = int(round((cfg.bias_hold_s + args.duration) / rig.dt))
    print(f"scripted policy, no frames: {r.metrics['realtime_factor']:.2f}x real time, "
          f"{r.wall_s / n * 1e6:.0f} us/cycle, removal {r.metrics['removal']:.2f}")

    looking = scripted_press_policy(rig, "left", depth=0.01, k=[300, 300, 600, 20, 20, 20])

    def with_frames(obs):
        _ = obs["images"]["scene"]  # render both cameras, as an image policy does
        return looking(obs)

    r = run_rollout(rig, with_frames, referent="left", manner="firmly", duration_s=args.duration, seed=0, config=cfg)
    print(f"policy reading {args.size}x{args.size} frames at 10 Hz: {r.metrics['realtime_factor']:.2f}x real time, "
          f"{r.wall_s / n * 1e6:.0f} us/cycle ({r.metrics['n_renders']} renders)")

    from compliance.control import ImpedanceConfig, ShapingConfig, VariableImpedanceLoop

    loop = VariableImpedanceLoop(rig.fr3, ImpedanceConfig(q_null=rig.postures.null), ShapingConfig(record=False),
                                 stiffness_mode="full")
    q = rig.postures.start.copy()
    loop.reset(q)
    x = loop.controller.current_pose(q)
    rng = np.random.default_rng(0)
    k = np.array([300.0, 300.0, 600.0, 20.0, 20.0, 20.0])
    n_c = 5000
    t0 = time.perf_counter()
    for i in range(n_c):
        loop.step(q + 1e-3 * rng.standard_normal(7), 1e-2 * rng.standard_normal(7), x, k, f_est=np.zeros(6))
    print(f"controller (gate + shaper + impedance, full K): {(time.perf_counter() - t0) / n_c * 1e6:.0f} us/cycle")
    rig.disconnect()


if __name__ == "__main__":
    main()
