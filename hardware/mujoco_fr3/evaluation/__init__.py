"""Closed-loop evaluation on the simulated follower: label replay, policy rollouts, ink scoring, the
stiffness probe.

Drives a :class:`hardware.rig.SimulatedRig` (implemented by :class:`hardware.mujoco_fr3.MujocoRig`)
through the rig contract and its simulator extension only; the tables and figures built from the
results are simulator-free and live in :mod:`compliance.evaluation`.
"""

from hardware.mujoco_fr3.evaluation.replay import ReplayResult, label_stiffness_schedule, replay_labels
from hardware.mujoco_fr3.evaluation.rollout import (
    FIXED_K,
    RolloutConfig,
    RolloutResult,
    predictor_policy,
    rollout_metrics,
    run_rollout,
    scripted_press_policy,
)
from hardware.mujoco_fr3.evaluation.scoring import SUCCESS_THRESHOLD, InkScore, SceneScorer, grid_removal, pixel_removal

__all__ = [
    "ReplayResult", "label_stiffness_schedule", "replay_labels",
    "FIXED_K", "RolloutConfig", "RolloutResult", "predictor_policy", "rollout_metrics", "run_rollout",
    "scripted_press_policy",
    "SUCCESS_THRESHOLD", "InkScore", "SceneScorer", "grid_removal", "pixel_removal",
]
