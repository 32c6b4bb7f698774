"""Evaluation profiles: how many rollouts, how long, at what camera size.

``"full"``: 2 rollouts per instruction cell per training seed, i.e. 8 per seed and 24 per policy over 3
seeds, as DESIGN.md reads the paper (its "n = 8 per cell" and "24 per policy" cannot both hold), 43.5 s each; ``"demo"``: n = 1 per cell, 10 s, 64 x 64 policy cameras, so 5
policies x 4 cells plus the frozen-force variants run in minutes on 2 CPU cores.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from compliance.learning.episode import MANNERS, REFERENTS

__all__ = ["EvalProfile", "PROFILES", "FORCE_POLICIES", "evaluation_cells"]

#: Policies that consume the force history (the frozen-force ablation applies to them).
FORCE_POLICIES = ("force_in", "hybrid", "ours")


@dataclass(frozen=True)
class EvalProfile:
    name: str
    n_per_cell: int
    duration_s: float
    camera_size: int
    bias_hold_s: float = 1.0


PROFILES = {
    "full": EvalProfile("full", n_per_cell=2, duration_s=43.5, camera_size=224),
    "demo": EvalProfile("demo", n_per_cell=1, duration_s=10.0, camera_size=64, bias_hold_s=0.5),
}


def evaluation_cells(profile: EvalProfile, policies: Sequence[str], seeds: Sequence[int],
                     frozen_policies: Sequence[str] = FORCE_POLICIES) -> Iterator[dict]:
    """Every rollout of a campaign: dicts of policy, train seed, referent, manner, frozen, rollout seed.

    Rollout seeds are distinct per (train seed, cell, repetition) and shared across policies, so
    every policy meets the same start postures and sensor noise.
    """
    for train_seed in seeds:
        for ci, (ref, man) in enumerate((r, m) for r in REFERENTS for m in MANNERS):
            for rep in range(profile.n_per_cell):
                rollout_seed = (int(train_seed) * 1000 + ci * 100 + rep)
                for pol in policies:
                    yield {"policy": pol, "train_seed": int(train_seed), "referent": ref, "manner": man,
                           "frozen": False, "seed": rollout_seed}
                    if pol in frozen_policies:
                        yield {"policy": pol, "train_seed": int(train_seed), "referent": ref, "manner": man,
                               "frozen": True, "seed": rollout_seed}
