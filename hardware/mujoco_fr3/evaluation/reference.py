"""Reference "policies" that replay a demonstration through the rollout protocol.

They show that the task and the metric work: scored by exactly the same protocol as the learned
policies (:func:`~hardware.mujoco_fr3.evaluation.rollout.run_rollout`: controller, shaper, energy
tank, ensembling, safety gate, scene-camera scoring), on the same instruction cells.

* ``Replay``: a held-out demonstration's leader pose ``x_eq`` (the paper's x_eq := x_l) and its
  extracted stiffness labels, replayed in time; masked-out label steps take the Fitted-K constant;
* ``Replay-Fixed-K``: the same ``x_eq`` with K fixed at 300 N/m and 20 N m/rad (no ``log_k``
  output: the rollout's constant K applies).

Time alignment: the rollout's policy phase starts when its bias hold ends; the demonstration's
time runs from the end of its own initial hold, so t = 0 of both is the first moving sample.
A chunk queried at policy time t holds the demonstration at ``t + j / action_rate_hz``; past the
demonstration's end the last pose (and stiffness) is held.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

from compliance.control.rotations import pose6_from_pose7
from compliance.identification.labels import ComplianceLabels
from compliance.session import Phase

__all__ = ["REFERENCE_POLICIES", "demonstration_start_index", "replay_policy"]

#: Reference rows of the evaluation tables (policy name -> whether it replays the K labels).
REFERENCE_POLICIES = {"replay": True, "replay_fixed_k": False}


def demonstration_start_index(recording) -> int:
    """Index of the first sample after the demonstration's initial hold (phase HOLD)."""
    phase = np.rint(np.asarray(recording["phase"])[:, 0]).astype(int)
    moving = np.flatnonzero(phase != int(Phase.HOLD))
    if moving.size == 0:
        raise ValueError(f"session {recording.spec.session_id}: no sample after the initial hold")
    return int(moving[0])


def replay_policy(recording, labels: ComplianceLabels | None, *, fallback_log_k: np.ndarray, horizon: int = 32,
                  action_rate_hz: float = 30.0) -> Callable[[Mapping], dict]:
    """A chunking policy replaying demonstration ``recording`` (module docstring).

    ``labels`` the demonstration's :class:`ComplianceLabels` (None: pose only, ``Replay-Fixed-K``);
    ``fallback_log_k`` (6,) contact-frame log K where a label is masked out (log Fitted-K).
    Uses only the observation's time ``t`` (s of policy phase).
    """
    x_eq = pose6_from_pose7(recording["leader.pose"])
    t_rec = np.asarray(recording.t, float)
    i0 = demonstration_start_index(recording)
    t_demo = t_rec[i0:] - t_rec[i0]
    x_demo = x_eq[i0:]
    # rotation vectors are continuous along a demonstration (no wrap between neighbouring samples)
    fallback = np.asarray(fallback_log_k, float).reshape(6)
    log_k_rows = t_lab = None
    if labels is not None:
        idx = np.asarray(labels.frame_index, int)
        log_k_rows = np.where(np.asarray(labels.mask, bool), np.asarray(labels.log_k, float), fallback)
        t_lab = t_rec[idx] - t_rec[i0]
    offsets = np.arange(int(horizon)) / float(action_rate_hz)

    def policy_fn(obs: Mapping) -> dict:
        ts = float(obs["t"]) + offsets
        j = np.clip(np.searchsorted(t_demo, ts), 0, t_demo.size - 1)
        out = {"x_eq": x_demo[j].copy()}
        if log_k_rows is not None:
            # the label of the window ending at or before each time (causal, as label replay)
            m = np.clip(np.searchsorted(t_lab, ts, side="right") - 1, 0, t_lab.size - 1)
            out["log_k"] = log_k_rows[m].copy()
        return out

    return policy_fn
