"""Evaluation assets: closed-loop rollouts of the five policies on the simulated follower, and the paper's tables.

Re-evaluated by the ``nightly_policy_evaluation`` schedule and, per checkpoint, by the
``new_checkpoint_evaluation`` sensor (pipelines/evaluation.py).
"""

import os
import tempfile
from pathlib import Path

import dagster as dg
import numpy as np
import pandas as pd

from assets.identification import ALL_LABELS, ALL_SESSIONS, _png
from assets.learning import policy_seed_partitions
from compliance import identification as ident
from compliance.evaluation import figures
from compliance.session import SessionRef
from resources.rig import RigResource
from resources.storage import ProjectStorage, publish_file

ALL_ROLLOUTS = dg.AssetIn("policy_rollouts", metadata={"allow_missing_partitions": True})
POLICY_ORDER = ("fixed_k", "fitted_k", "force_in", "hybrid", "ours")


class EvaluationConfig(dg.ConfigurableResource):
    """Evaluation profile: "demo" (n = 1 per cell, short) | "full" (the paper's protocol)."""

    profile: str = os.environ.get("FREE_COMPLIANCE_PROFILE", "demo")


def _simulated_rig(rig_resource, camera_px: int | None):
    """A fresh simulated rig like the resource's, with cameras of ``camera_px`` (None: no cameras)."""
    from hardware.mujoco_fr3.rig import MujocoRig, MujocoRigConfig

    device = rig_resource.build_rig()
    if not isinstance(device, MujocoRig):
        raise dg.Failure(f"policy rollouts run on the simulated follower; the rig resource is {type(device).__name__}"
                         " (real-arm rollouts: hardware.franka.FrankaRig.run_policy_rollout)")
    cams = [] if camera_px is None else [type(c)(c.name, camera_px, camera_px) for c in device.config.cameras]
    return MujocoRig(MujocoRigConfig(cameras=cams, mismatch_seed=device.config.mismatch_seed))


def _contact_frame(contact_frames: dict[str, ident.ContactFrame]) -> np.ndarray:
    best = max(contact_frames.values(), key=lambda f: f.n_points)
    return np.asarray(best.contact_R_base, float)


@dg.asset(group_name="evaluation", kinds={"mujoco"})
def controller_validation(context: dg.AssetExecutionContext, rig: RigResource,
                          storage: ProjectStorage) -> pd.DataFrame:
    """20 s sinusoidal stiffness probe on all six axes: commanded vs applied vs realized K, and the energy tank."""
    from hardware.mujoco_fr3.evaluation.probe import probe_table, run_stiffness_probe

    sim = _simulated_rig(rig, None)
    with sim:
        result = run_stiffness_probe(sim)
    table = probe_table(result).reset_index()
    storage.write_artifact("controller_validation", "probe.parquet", table.to_parquet(index=False))
    context.add_output_metadata({
        "table": dg.MetadataValue.md(table.round(3).to_markdown(index=False)),
        "stiffness_figure": _png(context, storage, "controller_validation", "stiffness.png",
                                 result.figures["stiffness"]),
        "tank_figure": _png(context, storage, "controller_validation", "tank.png", result.figures["tank"]),
        "tank_min_J": round(float(np.min(result.tank_energy)), 4),
        "tank_max_J": round(float(np.max(result.tank_energy)), 4),
        "vetoes": int(np.sum(result.vetoed)),
    })
    return table


@dg.asset(group_name="evaluation", partitions_def=policy_seed_partitions, kinds={"mujoco"})
def policy_rollouts(context: dg.AssetExecutionContext, trained_policies: dict, fitted_stiffness: np.ndarray,
                    payload_calibration: ident.PayloadEstimate, contact_frames: dict[str, ident.ContactFrame],
                    rig: RigResource, evaluation: EvaluationConfig, storage: ProjectStorage) -> list[dict]:
    """Closed-loop rollouts of one trained policy over the 2x2 instruction grid (and frozen force where it applies)."""
    from compliance.evaluation.profiles import PROFILES, evaluation_cells
    from hardware.mujoco_fr3.evaluation.rollout import FIXED_K, RolloutConfig, predictor_policy, run_rollout
    from hardware.mujoco_fr3.evaluation.scoring import SceneScorer
    from compliance.learning.inference import ChunkPredictor
    from compliance.robot_model import Fr3Model
    from hardware.recording import mcap_sink_factory

    keys = context.partition_key.keys_by_dimension
    policy, seed = keys["policy"], int(keys["seed"])
    if evaluation.profile not in PROFILES:
        raise dg.Failure(f"evaluation profile: expected one of {sorted(PROFILES)}, found {evaluation.profile!r}")
    profile = PROFILES[evaluation.profile]
    predictor = ChunkPredictor(trained_policies["checkpoint"], device="cpu")
    constant_k = np.asarray(fitted_stiffness, float) if policy == "fitted_k" else FIXED_K
    contact_R_base = _contact_frame(contact_frames)
    cfg = RolloutConfig(duration_s=profile.duration_s, bias_hold_s=profile.bias_hold_s,
                        image_size=(profile.camera_size, profile.camera_size))
    cells = list(evaluation_cells(profile, [policy], [seed]))
    sim = _simulated_rig(rig, profile.camera_size)
    rows, traces, strips = [], [], []
    with sim, tempfile.TemporaryDirectory() as tmp:
        estimator = ident.WrenchEstimator(Fr3Model(tcp_offset=sim.tcp_offset), payload=payload_calibration)
        scorer = SceneScorer(sim, width=cfg.score_size[1], height=cfg.score_size[0])
        for i, cell in enumerate(cells):
            tag = f"{cell['referent']}-{cell['manner']}{'-frozen' if cell['frozen'] else ''}-r{cell['seed']}"
            dest = storage.root / "rollouts" / f"{policy}-seed{seed}" / f"{tag}.mcap"
            tmp_path = Path(tmp) / f"{tag}.mcap"
            result = run_rollout(sim, predictor_policy(predictor, seed=cell["seed"]), referent=cell["referent"],
                                 manner=cell["manner"], seed=cell["seed"], config=cfg, estimator=estimator,
                                 constant_k=constant_k, contact_R_base=contact_R_base, frozen_force=cell["frozen"],
                                 record_sink=mcap_sink_factory(tmp_path), policy_name=policy, scorer=scorer)
            publish_file(tmp_path, dest)
            row = {**result.row(), "train_seed": seed, "rollout_seed": cell["seed"], "mcap": str(dest),
                   "wall_s": result.wall_s}
            rows.append(row)
            t = result.traces
            traces.append({"manner": cell["manner"], "frozen": cell["frozen"],
                           "t": t["t"], "f": t["f_est_normal"]})
            if "strip" in result.frames and not cell["frozen"]:
                strips.append((tag, result.frames["strip"]))
            context.log.info(f"[{i + 1}/{len(cells)}] {policy} seed {seed} {tag}: removal "
                             f"{row.get('removal', float('nan')):.2f}, rms force {row.get('rms_est', float('nan')):.2f} N, "
                             f"{result.wall_s:.1f} s wall")
    meta = {"rollouts": len(rows), "profile": profile.name,
            "success_rate": round(float(np.mean([r["success"] for r in rows if not r["frozen"]])), 3),
            "mean_removal": round(float(np.mean([r["removal"] for r in rows if not r["frozen"]])), 3)}
    if strips:
        n_cols = max(s.shape[0] for _, s in strips)  # a protective stop ends a strip early: pad with black
        padded = [np.concatenate([s, np.zeros((n_cols - s.shape[0], *s.shape[1:]), s.dtype)]) for _, s in strips]
        png = figures.video_strip(np.stack(padded), rows=[n for n, _ in strips],
                                  title=f"{policy} seed {seed}")
        meta["video_strip"] = _png(context, storage, "policy_rollouts", f"{policy}-seed{seed}-strip.png", png)
    context.add_output_metadata(meta)
    return [{**r, "trace_t": tr["t"], "trace_f": tr["f"]} for r, tr in zip(rows, traces)]


@dg.asset(group_name="evaluation", ins={"policy_rollouts": ALL_ROLLOUTS, "compliance_labels": ALL_LABELS,
                                        "recorded_session": ALL_SESSIONS})
def evaluation_tables(context: dg.AssetExecutionContext, policy_rollouts: dict[str, list[dict]],
                      compliance_labels: dict[str, ident.ComplianceLabels],
                      recorded_session: dict[str, SessionRef], storage: ProjectStorage) -> dict[str, pd.DataFrame]:
    """The paper's tables: task performance (e1), the instruction chain, manner vs force, frozen-force ablation."""
    from compliance.evaluation import tables

    rows = [r for runs in policy_rollouts.values() for r in runs]
    if not rows:
        raise dg.Failure("evaluation_tables: no policy_rollouts partition materialized")
    policies = [p for p in POLICY_ORDER if any(r["policy"] == p for r in rows)]
    flat = [{k: v for k, v in r.items() if not k.startswith("trace_")} for r in rows]
    episodes = []
    for sid, lab in compliance_labels.items():
        episodes.append({"manner": recorded_session[sid].spec.manner, "log_k": lab.log_k, "mask": lab.mask})
    demonstrated = tables.demonstrated_kx(episodes)
    out = {
        "e1_task_performance": tables.table_e1(flat, policies),
        "chain": tables.table_chain(flat, demonstrated, policies),
        "manner_vs_force": tables.table_manner_force(flat, policies),
        "frozen_force_ablation": tables.table_frozen(flat, policies),
        "rollouts": tables.results_frame(flat),
    }
    md = []
    for name, df in out.items():
        storage.write_artifact("evaluation_tables", f"{name}.parquet", df.to_parquet(index=False))
        if name != "rollouts":
            md.append(f"## {name}\n\n{tables.to_markdown(df)}\n")
    report = "\n".join(md)
    storage.write_artifact("evaluation_tables", "tables.md", report.encode())
    by_policy = {}
    for p in policies:
        runs = [r for r in rows if r["policy"] == p and not r["frozen"] and r["trace_t"] is not None]
        by_policy[p] = {m: [(r["trace_t"], r["trace_f"]) for r in runs if r["manner"] == m]
                        for m in ("normally", "firmly")}
    meta = {"tables": dg.MetadataValue.md(report), "rollouts": len(rows)}
    for p, traces in by_policy.items():
        if any(traces.values()):
            meta[f"force_traces_{p}"] = _png(context, storage, "evaluation_tables", f"force_traces_{p}.png",
                                             figures.force_traces_by_manner(traces, title=p))
    e1 = out["e1_task_performance"]
    if "removal_mean_pct" in e1:
        meta["ink_removal_figure"] = _png(context, storage, "evaluation_tables", "ink_removal.png",
                                          figures.grouped_bars({"ink removal": e1["removal_mean_pct"].tolist()},
                                                               e1["policy"].tolist(), ylabel="ink removal (%)",
                                                               title="ink removal of the instructed mark"))
    context.add_output_metadata(meta)
    return out
