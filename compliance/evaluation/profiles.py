"""Evaluation profiles: how many rollouts, how long, at what camera size.

``"full"``: 2 rollouts per instruction cell per training seed, i.e. 8 per seed and 24 per policy over 3
seeds, as DESIGN.md reads the paper (its "n = 8 per cell" and "24 per policy" cannot both hold), 43.5 s
each (or longer, see below); ``"repro"``: 4 per cell, the reproduction plan on 2 CPU cores; ``"demo"``:
n = 1 per cell, 64 x 64 policy cameras, so 5 policies x 4 cells plus Ours' frozen-force variant run
on 2 CPU cores in well under an hour.

Rollout length is never shorter than what the demonstrations of a cell needed: per cell, the latest
end of wiping over its demonstrations, counted from the end of their initial hold, plus
``margin_s`` (:func:`cell_durations`); a profile's ``duration_s`` is a floor (the paper's fixed
43.5 s) or None (the demonstrations alone set it).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from compliance.learning.episode import MANNERS, REFERENTS

__all__ = ["EvalProfile", "PROFILES", "FORCE_POLICIES", "evaluation_cells", "cell_durations", "CELLS"]

#: The 2x2 instruction grid, (referent, manner).
CELLS = tuple((r, m) for r in REFERENTS for m in MANNERS)

#: Policies that consume the force history (the frozen-force ablation applies to them).
FORCE_POLICIES = ("force_in", "hybrid", "ours")

#: Replanning interval bounds (action steps between chunk queries): the paper's 3 (about 10 Hz at
#: 30 Hz) by default, at most the policies' chunk length H = 32 (each chunk executed whole).
REPLAN_EVERY_PAPER = 3
MAX_REPLAN_EVERY = 32


def check_replan_every(value) -> int:
    """``value`` as a replanning interval (an integer in [1, :data:`MAX_REPLAN_EVERY`]); ValueError naming
    what was found otherwise."""
    try:
        steps = int(str(value).strip())  # through str: 3.5 is refused, not truncated
    except ValueError:
        steps = None
    if steps is None or not 1 <= steps <= MAX_REPLAN_EVERY:
        raise ValueError(f"expected an integer in [1, {MAX_REPLAN_EVERY}] (action steps between chunk queries), "
                         f"found {value!r}")
    return steps


@dataclass(frozen=True)
class EvalProfile:
    name: str
    n_per_cell: int
    duration_s: float | None
    """Floor of the policy phase (s); None: the demonstrations of the cell set it."""
    camera_size: int
    bias_hold_s: float = 1.0
    margin_s: float = 3.0
    """Added to the demonstrations' latest end of wiping (s)."""
    frozen_policies: tuple[str, ...] = FORCE_POLICIES
    """Policies also rolled out with a frozen force history (the ablation)."""


PROFILES = {
    "full": EvalProfile("full", n_per_cell=2, duration_s=43.5, camera_size=224),
    # On 2 CPU cores the ablation is run for Ours only (what the paper's claim needs); "full" keeps
    # every force-reading policy.
    "repro": EvalProfile("repro", n_per_cell=4, duration_s=None, camera_size=64, frozen_policies=("ours",)),
    "demo": EvalProfile("demo", n_per_cell=1, duration_s=None, camera_size=64, frozen_policies=("ours",)),
}


def cell_durations(demonstrations: Sequence[dict], profile: EvalProfile) -> dict[tuple[str, str], float]:
    """Policy-phase length (s) per (referent, manner) cell.

    ``demonstrations``: mappings with ``referent``, ``manner`` and ``wiping_end_s`` (end of wiping,
    s after the demonstration's initial hold). Raises naming a cell without a demonstration.
    """
    out = {}
    for cell in CELLS:
        ends = [float(d["wiping_end_s"]) for d in demonstrations
                if (d["referent"], d["manner"]) == cell and d.get("wiping_end_s") is not None]
        if not ends:
            raise ValueError(f"cell {cell[0]}/{cell[1]}: no demonstration with a wiping phase to size the rollouts by")
        need = max(ends) + profile.margin_s
        out[cell] = max(need, profile.duration_s or 0.0)
    return out


def evaluation_cells(profile: EvalProfile, policies: Sequence[str], seeds: Sequence[int],
                     frozen_policies: Sequence[str] | None = None) -> Iterator[dict]:
    """Every rollout of a campaign: dicts of policy, train seed, referent, manner, frozen, rollout seed.

    Rollout seeds are distinct per (train seed, cell, repetition) and shared across policies, so
    every policy meets the same start postures and sensor noise. ``frozen_policies`` (default the
    profile's) also run with a frozen force history.
    """
    if frozen_policies is None:
        frozen_policies = profile.frozen_policies
    for train_seed in seeds:
        for ci, (ref, man) in enumerate(CELLS):
            for rep in range(profile.n_per_cell):
                rollout_seed = (int(train_seed) * 1000 + ci * 100 + rep)
                for pol in policies:
                    yield {"policy": pol, "train_seed": int(train_seed), "referent": ref, "manner": man,
                           "frozen": False, "seed": rollout_seed}
                    if pol in frozen_policies:
                        yield {"policy": pol, "train_seed": int(train_seed), "referent": ref, "manner": man,
                               "frozen": True, "seed": rollout_seed}
