"""Closed-loop evaluation on the simulated follower: label replay, policy rollouts, ink scoring, tables, figures.

Dagster-free; drives :class:`hardware.mujoco_fr3.MujocoRig` through its public step API.
"""

from compliance.evaluation.profiles import FORCE_POLICIES, PROFILES, EvalProfile, evaluation_cells
from compliance.evaluation.replay import ReplayResult, label_stiffness_schedule, replay_labels
from compliance.evaluation.rollout import (
    FIXED_K,
    RolloutConfig,
    RolloutResult,
    predictor_policy,
    rollout_metrics,
    run_rollout,
    scripted_press_policy,
)
from compliance.evaluation.scoring import SUCCESS_THRESHOLD, InkScore, SceneScorer, grid_removal, pixel_removal
from compliance.evaluation.tables import (
    demonstrated_kx,
    results_frame,
    table_chain,
    table_e1,
    table_frozen,
    table_manner_force,
    to_markdown,
)

__all__ = [
    "FORCE_POLICIES", "PROFILES", "EvalProfile", "evaluation_cells",
    "ReplayResult", "label_stiffness_schedule", "replay_labels",
    "FIXED_K", "RolloutConfig", "RolloutResult", "predictor_policy", "rollout_metrics", "run_rollout",
    "scripted_press_policy",
    "SUCCESS_THRESHOLD", "InkScore", "SceneScorer", "grid_removal", "pixel_removal",
    "demonstrated_kx", "results_frame", "table_chain", "table_e1", "table_frozen", "table_manner_force", "to_markdown",
]
