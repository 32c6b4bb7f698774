"""The evaluation report: ``summary.json`` and the figures people look at first.

:func:`summary` condenses rollout rows (flat mappings, see :mod:`compliance.evaluation.tables`)
into the fields the reproduction report commits::

  {"plan", "commit", "wall_s", "machine", "replan_every",
   "demonstrated_kx": {"firmly", "normally", "d", "p", "d_ci95"},
   "policies": {"<name>": {"n", "success", "ink_removal", "grid_removal", "grid_cells_clean", "peak_force_n",
                           "rms_force_n", "stops", "contact_frac_est", "contact_frac_true",
                           "commanded_kx": {"firmly", "normally", "d", "p", "d_ci95"},
                           "realized_force": {"firmly", "normally", "d", "p", "d_ci95"},
                           "frozen_force": {"n", "success", "realized_force": {...}} | null}}}

``grid_removal`` is the ink grid's mean ink removed from the instructed mark, ``grid_cells_clean``
the share of its cells wiped below half their ink (what the camera's ``ink_removal`` measures).
``replan_every``: the action steps between chunk queries of the rollouts (a list if they differ).
``d_ci95`` is the 95 % bootstrap interval of Cohen's d ``[lo, hi]``. Forces are the estimated ones
(the paper's columns); ``stops`` post hoc (peak > 40 N). Fields that
do not apply (a pose-only policy's commanded K, a policy without frozen rollouts) are null.
:func:`figures_for` draws force traces by manner, commanded K_x by manner, and success and ink
removal per policy.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from compliance.evaluation import figures
from compliance.evaluation.tables import STOP_FORCE_N
from compliance.identification.stats import contrast

__all__ = ["summary", "figures_for", "dumps", "replan_every_of"]


def _clean(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else round(float(x), 6)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def dumps(obj: Mapping) -> str:
    """JSON with NaN and infinities as null, floats rounded to 6 digits."""
    return json.dumps(_clean(obj), indent=2, sort_keys=False) + "\n"


def _pick(c: Mapping) -> dict:
    return {**{k: c[k] for k in ("firmly", "normally", "d", "p")}, "d_ci95": [c["d_lo"], c["d_hi"]]}


def replan_every_of(rows: Sequence[Mapping]) -> int | list[int] | None:
    """The rollouts' replanning interval: one value, the sorted values if they differ, None if no row says."""
    vals = sorted({int(r["replan_every"]) for r in rows if r.get("replan_every") is not None})
    return vals[0] if len(vals) == 1 else (vals or None)


def summary(rows: Sequence[Mapping], demonstrated: Mapping[str, Sequence[float]] | None, policies: Sequence[str],
            *, plan: str, commit: str | None = None, wall_s: float | None = None,
            machine: str | None = None) -> dict:
    """The report's summary (module docstring) from rollout rows and the demonstrated K_x by manner."""
    out: dict[str, Any] = {"plan": plan, "commit": commit, "wall_s": wall_s, "machine": machine,
                           "stop_rule": f"post hoc: peak estimated force > {STOP_FORCE_N:.0f} N",
                           "replan_every": replan_every_of(rows), "demonstrated_kx": None, "policies": {}}
    if demonstrated is not None:
        out["demonstrated_kx"] = _pick(contrast(demonstrated.get("firmly", []), demonstrated.get("normally", []),
                                                log=True))
    for p in policies:
        live = [r for r in rows if r["policy"] == p and not r["frozen"]]
        frozen = [r for r in rows if r["policy"] == p and r["frozen"]]
        if not live:
            continue

        def col(rs, key):
            return np.array([float(r.get(key, np.nan)) for r in rs], float)

        def by_manner(rs, key, log):
            f = [float(r[key]) for r in rs if r["manner"] == "firmly"]
            n = [float(r[key]) for r in rs if r["manner"] == "normally"]
            return _pick(contrast(f, n, log=log))

        commanded = None
        if all(r.get("policy_log_k") for r in live) and np.all(np.isfinite(col(live, "cmd_k_x"))):
            commanded = by_manner(live, "cmd_k_x", True)
        at_board = None
        if all(r.get("policy_log_k") for r in live) and np.all(np.isfinite(col(live, "board_k_x"))):
            at_board = by_manner(live, "board_k_x", True)
        entry = {
            "n": len(live), "success": float(np.mean([bool(r["success"]) for r in live])),
            "ink_removal": float(np.nanmean(col(live, "removal"))),
            "grid_removal": float(np.nanmean(col(live, "grid_mean_removal"))),
            "grid_cells_clean": float(np.nanmean(col(live, "grid_removal"))),
            "peak_force_n": float(np.nanmean(col(live, "peak_est"))),
            "rms_force_n": float(np.nanmean(col(live, "rms_est"))),
            "stops": int(np.sum(col(live, "peak_est") > STOP_FORCE_N)),
            "contact_frac_est": float(np.nanmean(col(live, "contact_frac_est"))),
            "contact_frac_true": float(np.nanmean(col(live, "contact_frac_true"))),
            "rms_true_force_n": float(np.nanmean(col(live, "rms_true"))),
            "commanded_kx": commanded,
            "applied_kx_at_board": at_board,
            "realized_force": by_manner(live, "rms_est", False),
            "realized_true_force": by_manner(live, "rms_true", False),
            "frozen_force": None,
        }
        if frozen:
            entry["frozen_force"] = {"n": len(frozen), "success": float(np.mean([bool(r["success"]) for r in frozen])),
                                     "realized_force": by_manner(frozen, "rms_est", False)}
        out["policies"][p] = entry
    return out


def figures_for(rows: Sequence[Mapping], policies: Sequence[str]) -> dict[str, bytes]:
    """PNG figures by file name: ``force_traces_<policy>.png`` (estimated normal force by manner),
    ``commanded_kx.png`` (per-rollout commanded K_x by manner and policy), ``success_and_removal.png``."""
    out: dict[str, bytes] = {}
    for p in policies:
        runs = [r for r in rows if r["policy"] == p and not r["frozen"] and r.get("trace_t") is not None]
        traces = {m: [(r["trace_t"], r["trace_f"]) for r in runs if r["manner"] == m] for m in ("normally", "firmly")}
        if any(traces.values()):
            out[f"force_traces_{p}.png"] = figures.force_traces_by_manner(traces, title=p)
    kx = {}
    for p in policies:
        live = [r for r in rows if r["policy"] == p and not r["frozen"] and r.get("policy_log_k")]
        if live:
            kx[p] = {m: [float(r["cmd_k_x"]) for r in live if r["manner"] == m] for m in ("normally", "firmly")}
    if kx:
        out["commanded_kx.png"] = figures.values_by_manner(kx, ylabel="commanded K_x (N/m)",
                                                           title="commanded in-plane stiffness by manner", log=True)
    live = {p: [r for r in rows if r["policy"] == p and not r["frozen"]] for p in policies}
    live = {p: rs for p, rs in live.items() if rs}
    if live:
        labels = list(live)
        out["success_and_removal.png"] = figures.grouped_bars(
            {"success (%)": [100 * float(np.mean([bool(r["success"]) for r in rs])) for rs in live.values()],
             "ink removal, camera (%)": [100 * float(np.mean([float(r["removal"]) for r in rs])) for rs in live.values()],
             "cells below half ink, grid truth (%)": [100 * float(np.mean([float(r["grid_removal"]) for r in rs]))
                                                      for rs in live.values()],
             "mean ink removed, grid truth (%)": [100 * float(np.mean([float(r["grid_mean_removal"]) for r in rs]))
                                                  for rs in live.values()]},
            labels, ylabel="%", title="success and ink removal of the instructed mark")
    return out
