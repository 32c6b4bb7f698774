"""Benchmark of the compliance policies on the tiny backbone (CPU unless a GPU is present).

Reports: dataset MB per minute of demonstration (64x64 synthetic frames, AV1 video), training
steps/s per policy at the demo profile's batch size, before and after the per-frame feature cache
(decoding and embedding the images at every step vs once per frame; the two runs' losses must
agree), the implied demo-profile time, and the inference latency of one chunk (prefix + 10 Euler
steps), against the 100 ms budget that replanning at 10 Hz (every 3 steps at 30 Hz) leaves.

    python benchmarks/bench_policies.py [train_steps=30] [latency_reps=10]
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch

from compliance.learning.dataset import export_lerobot_dataset
from compliance.learning.episode import synthetic_episode
from compliance.learning.training import PROFILES, TrainConfig, train_policy

REPO = "local/bench_policies"
POLICIES = ("ours", "hybrid", "force_in", "fixed_k", "fitted_k")
FITTED = [141.1, 149.5, 158.4, 5.0, 5.0, 5.0]


def main(train_steps: int = 30, latency_reps: int = 10) -> None:
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    rng = np.random.default_rng(0)
    cells = [("normally", "left"), ("firmly", "right"), ("firmly", "left"), ("normally", "right")]
    eps = [synthetic_episode(rng, f"s{i}", f"op{i % 2}", *cells[i], num_frames=150, image_size=64) for i in range(4)]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        summary = export_lerobot_dataset(eps, tmp / "ds", REPO)
        export_s = time.perf_counter() - t0
        print(f"dataset: {summary.num_episodes} episodes, {summary.num_frames} frames "
              f"({summary.minutes * 60:.0f} s), {summary.size_bytes / 1e6:.2f} MB -> "
              f"{summary.mb_per_minute:.2f} MB per minute of demonstration (64x64 px); export {export_s:.1f} s")
        demo = PROFILES["demo"]
        prof = replace(demo, steps=train_steps, save_every=train_steps, log_every=train_steps, val_every=train_steps)
        device = "cuda" if torch.cuda.is_available() else "cpu"
        threads = prof.cpu_threads if device == "cpu" and prof.cpu_threads else torch.get_num_threads()
        print(f"training (device {device}, {threads} thread(s), batch {prof.batch_size}, {train_steps} steps each; "
              f"demo = {demo.steps} steps), steps/s decoding every step -> with the feature cache:")
        from compliance.learning.inference import ChunkPredictor

        for name in POLICIES:
            extra = {"fitted_stiffness": FITTED} if name == "fitted_k" else None
            runs = {}
            for cached in (False, True):
                cfg = TrainConfig(name, tmp / "ds", REPO, tmp / f"{name}-{cached}", prof, seed=0, progress=False,
                                  config_overrides=extra, feature_cache=cached, resume=False)
                runs[cached] = train_policy(cfg)
            before, res = runs[False], runs[True]
            a = np.array([v for _, v in before.losses])
            b = np.array([v for _, v in res.losses])
            diff = float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-12)))
            pred = ChunkPredictor(res.checkpoint_dir)
            ep = eps[0]
            images = {cam: ep.images[cam][10] for cam in ("scene", "wrist")}
            pred.predict(images, ep.state[10], ep.force_history[10], ep.task)  # warm-up
            times = []
            for _ in range(latency_reps):
                t = time.perf_counter()
                pred.predict(images, ep.state[10], ep.force_history[10], ep.task)
                times.append(time.perf_counter() - t)
            lat = 1000 * float(np.median(times))
            print(f"  {name:9s} {before.steps_per_s:6.2f} -> {res.steps_per_s:6.2f} steps/s "
                  f"(x{res.steps_per_s / before.steps_per_s:5.1f}; losses agree to {diff:.1e})  "
                  f"demo profile ~{demo.steps / before.steps_per_s / 60:4.1f} -> {demo.steps / res.steps_per_s / 60:4.2f} min  "
                  f"chunk latency {lat:6.1f} ms (median of {latency_reps}; budget 100 ms at 10 Hz replanning: "
                  f"{'ok' if lat < 100 else 'OVER'})")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:]))
