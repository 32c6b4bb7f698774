"""The paper's evaluation tables from rollout results, as pandas DataFrames plus markdown.

Input: rollout results (:class:`~hardware.mujoco_fr3.evaluation.rollout.RolloutResult` or mappings) with
``policy``, ``seed``, ``referent``, ``manner``, ``frozen`` and the metrics ``success``,
``removal``, ``peak_est``, ``rms_est``, ``stopped`` and (chain table) ``cmd_k_x``.

* :func:`table_e1`: per policy (live rollouts): success rate, ink removal mean and SD (%), peak and
  RMS estimated force mean and SD (N), protective stops, n;
* :func:`table_chain`: the manner contrast (firmly vs normally) along the in-plane contact axis:
  demonstrated K_x (per episode exp of the mean masked log K_x; geometric mean over episodes; d on
  the per-episode mean log K_x), commanded K_x per policy (per rollout geometric mean of the
  executed chunk steps' K_x; same statistics), realized force per policy (per-rollout RMS
  estimated contact force; arithmetic means, d in newtons, as the paper's "linear units");
  Cohen's d with pooled SD (ddof 1) and two-sided Mann-Whitney U p;
* :func:`table_manner_force`: per policy, firmly vs normally RMS estimated force;
* :func:`table_frozen`: success live vs frozen force history for the force-taking policies;
* :func:`table_truth` (beyond the paper): what the simulator knows: ink-grid removal of the
  instructed and of the wrong mark, true RMS contact force and in-contact fraction against the
  estimated one, contacts of other follower geoms and joint-limit engagement;
* :func:`table_cells` (diagnosis): per policy and instruction cell, success, removal of the
  instructed and of the other mark, commanded against demonstrated K_x, estimated and true force;
* :func:`table_pose` (diagnosis): per policy, the closed-loop pose figures of
  :func:`~compliance.evaluation.diagnostics.closed_loop_pose` (at the board, equilibrium depth,
  stroke span, end-to-start displacement), means over live rollouts;
* :func:`table_training`: per trained policy, the validation loss at the start, its best (and at
  which step) and at the end.

Protective stops are counted as the paper does, post hoc (``peak_est`` > 40 N, column
``stops``); ``live_stops`` counts the rollouts a live stop ended (``stopped``), when that
option was on.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from compliance.identification.stats import contrast
from compliance.identification.validation import episode_stiffness

__all__ = ["results_frame", "table_e1", "table_chain", "table_manner_force", "table_frozen", "table_truth",
           "table_cells", "table_pose", "table_training", "to_markdown", "contrast", "demonstrated_kx", "demonstrated_kx_by_cell",
           "STOP_FORCE_N"]

#: The paper's protective-stop proxy: a rollout whose peak estimated contact force exceeds this (N).
STOP_FORCE_N = 40.0

REQUIRED = ("policy", "seed", "referent", "manner", "frozen", "success", "removal", "peak_est", "rms_est", "stopped")


def results_frame(results: Iterable[Any]) -> pd.DataFrame:
    """One row per rollout (RolloutResult.row() or a mapping); raises naming a missing field."""
    rows = []
    for i, r in enumerate(results):
        row = dict(r.row()) if hasattr(r, "row") else dict(r)
        missing = [k for k in REQUIRED if k not in row]
        if missing:
            raise ValueError(f"results[{i}]: missing fields {missing}")
        rows.append(row)
    if not rows:
        raise ValueError("results: expected at least one rollout, found none")
    df = pd.DataFrame(rows)
    df["frozen"] = df["frozen"].astype(bool)
    df["success"] = df["success"].astype(bool)
    df["stopped"] = df["stopped"].astype(bool)
    return df


def _order(policies: Sequence[str] | None, df: pd.DataFrame) -> list[str]:
    present = list(dict.fromkeys(df["policy"]))
    return [p for p in policies if p in present] if policies is not None else present


def table_e1(results, policies: Sequence[str] | None = None) -> pd.DataFrame:
    """Per-policy task performance of the live (not frozen) rollouts."""
    df = results_frame(results)
    df = df[~df["frozen"]]
    out = []
    for p in _order(policies, df):
        g = df[df["policy"] == p]
        n = len(g)
        sd = (lambda x: float(np.std(x, ddof=1)) if len(x) > 1 else 0.0)
        out.append({
            "policy": p, "success_rate": float(g["success"].mean()),
            "removal_mean_pct": 100 * float(g["removal"].mean()), "removal_sd_pct": 100 * sd(g["removal"]),
            "peak_mean_N": float(g["peak_est"].mean()), "peak_sd_N": sd(g["peak_est"]),
            "rms_mean_N": float(g["rms_est"].mean()), "rms_sd_N": sd(g["rms_est"]),
            "stops": int((g["peak_est"] > STOP_FORCE_N).sum()), "live_stops": int(g["stopped"].sum()), "n": n,
        })
    return pd.DataFrame(out)


def demonstrated_kx(episodes: Iterable[Mapping[str, Any]], axis: int = 0) -> dict[str, list[float]]:
    """Per-episode demonstrated K of ``axis`` (:func:`~compliance.identification.validation.episode_stiffness`) by manner.

    ``episodes``: mappings with ``manner``, ``log_k`` (M, 6) and ``mask`` (M, 6) (e.g. from
    :class:`~compliance.identification.ComplianceLabels`); episodes without a valid label are skipped.
    """
    out: dict[str, list[float]] = {"firmly": [], "normally": []}
    for e in episodes:
        if e["manner"] not in out:
            raise ValueError(f"episode manner: expected 'firmly' or 'normally', found {e['manner']!r}")
        k = episode_stiffness(e["log_k"], e["mask"])[axis]
        if np.isfinite(k):
            out[e["manner"]].append(float(k))
    return out


def demonstrated_kx_by_cell(episodes: Iterable[Mapping[str, Any]], axis: int = 0) -> dict[tuple[str, str], list[float]]:
    """Per-episode demonstrated K of ``axis`` by (referent, manner); ``episodes`` as in
    :func:`demonstrated_kx` plus ``referent``."""
    out: dict[tuple[str, str], list[float]] = {}
    for e in episodes:
        k = episode_stiffness(e["log_k"], e["mask"])[axis]
        if np.isfinite(k):
            out.setdefault((e["referent"], e["manner"]), []).append(float(k))
    return out


def _geo(v) -> float:
    v = np.asarray(v, float)
    v = v[np.isfinite(v) & (v > 0)]
    return float(np.exp(np.log(v).mean())) if v.size else float("nan")


def table_cells(results, demonstrated: Mapping[tuple[str, str], Sequence[float]] | None = None,
                policies: Sequence[str] | None = None) -> pd.DataFrame:
    """Per policy and (referent, manner) cell, live rollouts: n, success (%), camera and ink-grid
    removal of the instructed mark and grid removal of the other mark (%), commanded K_x (geometric
    mean over rollouts) beside the demonstrations' K_x of the cell, RMS estimated and true force (N)."""
    df = results_frame(results)
    df = df[~df["frozen"]]
    demonstrated = demonstrated or {}
    rows = []
    for p in _order(policies, df):
        g = df[df["policy"] == p]
        for (ref, man), c in g.groupby(["referent", "manner"], sort=True):
            rows.append({
                "policy": p, "referent": ref, "manner": man, "n": len(c),
                "success_pct": 100 * float(c["success"].mean()),
                "removal_pct": 100 * float(c["removal"].mean()),
                "grid_removal_pct": 100 * float(c["grid_mean_removal"].mean()) if "grid_mean_removal" in c else np.nan,
                "grid_other_pct": 100 * float(c["grid_removal_other"].mean()) if "grid_removal_other" in c else np.nan,
                "cmd_k_x": _geo(c["cmd_k_x"]) if "cmd_k_x" in c else np.nan,
                "demo_k_x": _geo(demonstrated.get((ref, man), [])),
                "rms_est_n": float(c["rms_est"].mean()),
                "rms_true_n": float(c["rms_true"].mean()) if "rms_true" in c else np.nan,
            })
    return pd.DataFrame(rows)


POSE_COLUMNS = ("near_board_frac", "min_distance_cm", "x_eq_depth_mm", "stroke_span_cm", "end_from_start_cm",
                "inplane_lead_cm", "inplane_speed_cm_s", "stalled_frac", "board_k_x")


def table_pose(results, policies: Sequence[str] | None = None) -> pd.DataFrame:
    """Per policy (live rollouts with pose figures): n and the mean of each of :data:`POSE_COLUMNS`
    over the rollouts where it is defined (NaN where none)."""
    df = results_frame(results)
    df = df[~df["frozen"]]
    rows = []
    for p in _order(policies, df):
        g = df[df["policy"] == p]
        if not any(c in g for c in POSE_COLUMNS):
            continue
        row = {"policy": p, "n": len(g)}
        for c in POSE_COLUMNS:
            v = g[c].astype(float) if c in g else pd.Series(dtype=float)
            row[c] = float(v.mean()) if v.notna().any() else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def table_training(trained: Iterable[Mapping[str, Any]]) -> pd.DataFrame:
    """Per trained policy (mappings with ``policy``, ``seed``, ``steps``, ``val_losses`` [[step, loss]]):
    the validation loss at its first and last evaluation, its minimum and the step of it, and
    ``still_falling`` (the minimum is in the last tenth of training); ``selected_step`` (the
    checkpoint evaluated) and ``stopped_early`` (by the validation plateau) where recorded."""
    rows = []
    for t in trained:
        v = np.asarray(t.get("val_losses") or [], float).reshape(-1, 2)
        row = {"policy": t["policy"], "seed": int(t["seed"]), "steps": int(t["steps"])}
        if t.get("selected_step") is not None:
            row.update({"selected_step": int(t["selected_step"]), "stopped_early": bool(t.get("stopped_early"))})
        if v.shape[0]:
            best = int(np.argmin(v[:, 1]))
            row.update({"val_first": float(v[0, 1]), "val_best": float(v[best, 1]), "best_step": int(v[best, 0]),
                        "val_last": float(v[-1, 1]), "still_falling": bool(v[best, 0] >= 0.9 * v[-1, 0])})
        rows.append(row)
    return pd.DataFrame(rows)


def table_chain(results, demonstrated: Mapping[str, Sequence[float]] | None = None,
                policies: Sequence[str] | None = None, k_column: str = "cmd_k_x",
                force_column: str = "rms_est", board_k_column: str = "board_k_x") -> pd.DataFrame:
    """The instruction-conditioning chain (module docstring); ``demonstrated`` from :func:`demonstrated_kx`.

    Beyond the paper, where the rows carry ``board_k_column`` (the applied K_x at the board, from the
    pose diagnostics): the same contrast restricted to the time at the board,
    which the executed-steps average dilutes with the approach in free space."""
    df = results_frame(results)
    df = df[~df["frozen"]]
    rows = []
    if demonstrated is not None:
        rows.append({"link": "demonstrated K_x", "policy": "demonstrations",
                     **contrast(demonstrated.get("firmly", []), demonstrated.get("normally", []), log=True)})
    for p in _order(policies, df):
        g = df[df["policy"] == p]
        f, n = g[g["manner"] == "firmly"], g[g["manner"] == "normally"]
        if k_column in g and g[k_column].notna().all():
            rows.append({"link": "commanded K_x", "policy": p, **contrast(f[k_column], n[k_column], log=True)})
        if board_k_column in g and g[board_k_column].notna().all():
            rows.append({"link": "applied K_x at the board", "policy": p,
                         **contrast(f[board_k_column], n[board_k_column], log=True)})
        rows.append({"link": "realized force", "policy": p, **contrast(f[force_column], n[force_column], log=False)})
    return pd.DataFrame(rows)


def table_manner_force(results, policies: Sequence[str] | None = None, force_column: str = "rms_est") -> pd.DataFrame:
    """Per policy: firmly vs normally RMS estimated contact force (N), d and p."""
    df = results_frame(results)
    df = df[~df["frozen"]]
    rows = []
    for p in _order(policies, df):
        g = df[df["policy"] == p]
        rows.append({"policy": p, **contrast(g[g["manner"] == "firmly"][force_column],
                                             g[g["manner"] == "normally"][force_column], log=False)})
    return pd.DataFrame(rows)


def table_frozen(results, policies: Sequence[str] | None = None) -> pd.DataFrame:
    """Success live vs frozen force history, per policy that has frozen rollouts; delta in points."""
    df = results_frame(results)
    rows = []
    for p in _order(policies, df):
        g = df[df["policy"] == p]
        live, froz = g[~g["frozen"]], g[g["frozen"]]
        if froz.empty:
            continue
        lr = float(live["success"].mean()) if len(live) else float("nan")
        fr = float(froz["success"].mean())
        rows.append({"policy": p, "live_success": lr, "live_k": int(live["success"].sum()), "live_n": len(live),
                     "frozen_success": fr, "frozen_k": int(froz["success"].sum()), "frozen_n": len(froz),
                     "delta_pts": 100 * (fr - lr)})
    return pd.DataFrame(rows)


def table_truth(results, policies: Sequence[str] | None = None) -> pd.DataFrame:
    """Per policy (live rollouts), the simulator's truth beside the estimate (module docstring).

    Columns: ink-grid removal of the instructed mark (mean %: the share of its cells wiped below half
    their ink, what the camera's pixel score measures), the mark's mean ink removed (mean %), ink
    removed from the other mark (mean %), true RMS contact force (N), fraction of time in true
    contact, in estimated contact, the largest |estimated - true| contact fraction of a rollout, the
    share of free-motion time read as contact by the estimate (``false_contact_free``) and of settled
    free motion, 50 ms or more after a lift-off (``false_contact_settled``), fraction of
    time another follower geom touches anything, fraction of time a joint is at its limit.
    """
    df = results_frame(results)
    df = df[~df["frozen"]]
    col = (lambda g, c: g[c].astype(float) if c in g else pd.Series([np.nan] * len(g), index=g.index))
    rows = []
    for p in _order(policies, df):
        g = df[df["policy"] == p]
        ct, ce = col(g, "contact_frac_true"), col(g, "contact_frac_est")
        rows.append({
            "policy": p, "grid_removal_pct": 100 * float(col(g, "grid_removal").mean()),
            "grid_mean_removal_pct": 100 * float(col(g, "grid_mean_removal").mean()),
            "wrong_mark_pct": 100 * float(col(g, "grid_removal_other").mean()),
            "rms_true_N": float(col(g, "rms_true").mean()),
            "contact_true": float(ct.mean()), "contact_est": float(ce.mean()),
            "contact_gap_max": float((ce - ct).abs().max()),
            "false_contact_free": float(col(g, "false_contact_free").mean()),
            "false_contact_settled": float(col(g, "false_contact_settled").mean()),
            "other_geom_contact": float(col(g, "other_contact_frac").mean()),
            "joint_limit": float(col(g, "joint_limit_frac").mean()), "n": len(g),
        })
    return pd.DataFrame(rows)


def to_markdown(df: pd.DataFrame, floatfmt: str = ".3g") -> str:
    """GitHub markdown of ``df`` (pandas + tabulate)."""
    return df.to_markdown(index=False, floatfmt=floatfmt)
