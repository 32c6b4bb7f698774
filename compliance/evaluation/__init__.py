"""Simulator-free evaluation: the evaluation profiles and cells, the paper's tables and the figures.

The closed-loop harness that produces the rollout results (rollouts, ink scoring, the stiffness
probe, label replay) drives the simulated rig and lives beside it, in
:mod:`hardware.mujoco_fr3.evaluation`.
"""

from compliance.evaluation.profiles import FORCE_POLICIES, PROFILES, EvalProfile, evaluation_cells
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
    "demonstrated_kx", "results_frame", "table_chain", "table_e1", "table_frozen", "table_manner_force", "to_markdown",
]
