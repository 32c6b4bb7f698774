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

from assets.common import ALL_LABELS, ALL_SESSIONS, json_metadata, png_metadata
from assets.learning import policy_seed_partitions
from assets.recording import load_recording
from compliance import identification as ident
from compliance.evaluation import figures
from compliance.evaluation.profiles import REPLAN_EVERY_PAPER, check_replan_every
from compliance.session import SessionRef
from resources.compute import GPU_STEP_TAGS, limit_render_threads, limit_torch_threads
from resources.rig import RigResource
from resources.storage import ProjectStorage, publish_file

ALL_ROLLOUTS = dg.AssetIn("policy_rollouts", metadata={"allow_missing_partitions": True})
ALL_TRAINED = dg.AssetIn("trained_policies", metadata={"allow_missing_partitions": True})
POLICY_ORDER = ("replay", "replay_fixed_k", "fixed_k", "fitted_k", "force_in", "hybrid", "ours")


def _env_replan_every() -> int:
    text = os.environ.get("FREE_COMPLIANCE_REPLAN_EVERY", str(REPLAN_EVERY_PAPER))
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"FREE_COMPLIANCE_REPLAN_EVERY: expected an integer (action steps between chunk queries), "
                         f"found {text!r}") from None


class EvaluationConfig(dg.ConfigurableResource):
    """Evaluation profile: "demo" (n = 1 per cell, short) | "full" (the paper's protocol), and how often
    every rollout (learned and reference alike) queries a new chunk: every ``replan_every`` executed
    action steps at 30 Hz (the paper's 3, about 10 Hz; the chunk size, 32, executes each chunk whole
    as LeRobot runs SmolVLA by default)."""

    profile: str = os.environ.get("FREE_COMPLIANCE_PROFILE", "demo")
    replan_every: int = _env_replan_every()


def _simulated_rig(rig_resource, camera_px: int | None):
    """A fresh simulated rig like the resource's, with cameras of ``camera_px`` (None: no cameras)."""
    from hardware.mujoco_fr3.rig import MujocoRig, MujocoRigConfig

    limit_render_threads()
    device = rig_resource.build_rig()
    if not isinstance(device, MujocoRig):
        raise dg.Failure(f"policy rollouts run on the simulated follower; the rig resource is {type(device).__name__}"
                         " (real-arm rollouts: hardware.franka.FrankaRig.run_policy_rollout)")
    cams = [] if camera_px is None else [type(c)(c.name, camera_px, camera_px) for c in device.config.cameras]
    return MujocoRig(MujocoRigConfig(cameras=cams, mismatch_seed=device.config.mismatch_seed))


def _best_contact_frame(contact_frames: dict[str, ident.ContactFrame]) -> ident.ContactFrame:
    return max(contact_frames.values(), key=lambda f: f.n_points)


def _contact_frame(contact_frames: dict[str, ident.ContactFrame]) -> np.ndarray:
    return np.asarray(_best_contact_frame(contact_frames).contact_R_base, float)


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
        "stiffness_figure": png_metadata(storage, "controller_validation", "stiffness.png",
                                 result.figures["stiffness"]),
        "tank_figure": png_metadata(storage, "controller_validation", "tank.png", result.figures["tank"]),
        "tank_min_J": round(float(np.min(result.tank_energy)), 4),
        "tank_max_J": round(float(np.max(result.tank_energy)), 4),
        "vetoes": int(np.sum(result.vetoed)),
    })
    return table


def _profile(evaluation: "EvaluationConfig"):
    from compliance.evaluation.profiles import PROFILES

    if evaluation.profile not in PROFILES:
        raise dg.Failure(f"evaluation profile: expected one of {sorted(PROFILES)}, found {evaluation.profile!r}")
    try:
        check_replan_every(evaluation.replan_every)
    except ValueError as err:
        raise dg.Failure(f"evaluation replan_every (FREE_COMPLIANCE_REPLAN_EVERY): {err}") from None
    return PROFILES[evaluation.profile]


def _rollout_config(profile, evaluation: "EvaluationConfig"):
    """The rollouts' settings: the profile's bias hold and camera size, the evaluation's replanning."""
    from hardware.mujoco_fr3.evaluation.rollout import RolloutConfig

    return RolloutConfig(bias_hold_s=profile.bias_hold_s, image_size=(profile.camera_size, profile.camera_size),
                         replan_every=evaluation.replan_every)


@dg.asset(group_name="evaluation", ins={"recorded_session": ALL_SESSIONS})
def evaluation_protocol(context: dg.AssetExecutionContext, recorded_session: dict[str, SessionRef],
                        lerobot_dataset: dict, evaluation: "EvaluationConfig") -> dict:
    """What the rollouts need from the demonstrations: per-cell policy-phase length (the demonstrated approach and
    wiping plus a margin), the held-out demonstration each Replay row replays, and the demonstrations' own ink removal."""
    from compliance.evaluation.profiles import CELLS, cell_durations
    from hardware.mujoco_fr3.evaluation.reference import demonstration_start_index
    from hardware.recording import demonstration_result

    profile = _profile(evaluation)
    sids = list(lerobot_dataset["episodes"])
    held = {sids[i] for i in lerobot_dataset["split"].get("val", [])}
    demos = []
    for sid in sids:
        rec = load_recording(recorded_session[sid])
        res = demonstration_result(rec) or {}
        t0 = float(rec.t[demonstration_start_index(rec)] - rec.t[0])
        start, wiping = res.get("wiping_start_s"), res.get("wiping_s")
        demos.append({"session_id": sid, "referent": rec.spec.referent, "manner": rec.spec.manner,
                      "operator": rec.spec.operator, "held_out": sid in held, "ended_by": res.get("ended_by"),
                      "wiping_end_s": None if start is None or wiping is None else float(start + wiping - t0),
                      "instructed_removal": res.get("instructed_removal"), "other_removal": res.get("other_removal")})
    try:
        durations = cell_durations(demos, profile)
    except ValueError as err:
        raise dg.Failure(f"evaluation_protocol: {err}") from err
    replay = {}
    for ref, man in CELLS:
        cell = [d for d in demos if (d["referent"], d["manner"]) == (ref, man)]
        pick = next((d for d in cell if d["held_out"]), cell[0])
        replay[f"{ref}-{man}"] = {"session_id": pick["session_id"], "held_out": pick["held_out"]}
    table = pd.DataFrame(demos)
    storage_rows = table.round(4)
    context.add_output_metadata({
        "profile": profile.name,
        "durations_s": json_metadata({f"{r}-{m}": round(v, 2) for (r, m), v in durations.items()}),
        "replay": json_metadata(replay),
        "demonstrations": dg.MetadataValue.md(storage_rows.to_markdown(index=False)),
        "demonstrated_removal_mean": round(float(table["instructed_removal"].astype(float).mean()), 4)
        if table["instructed_removal"].notna().any() else -1.0,
    })
    return {"durations": {f"{r}-{m}": v for (r, m), v in durations.items()}, "replay": replay,
            "demonstrations": demos, "profile": profile.name}


def _rollout_estimator(sim, payload, wrench_dynamics, rff, noise_floor):
    from compliance.robot_model import Fr3Model

    return wrench_dynamics.estimator(Fr3Model(tcp_offset=sim.tcp_offset), payload, rff, noise_floor.used_corrected)


def _run_cells(context, sim, cells, make_policy, *, name: str, seed: int, base_cfg, protocol: dict, estimator,
               constant_k, contact_R_base, storage: ProjectStorage, folder: str) -> tuple[list[dict], dict]:
    """Run every cell's rollout through the same protocol (``base_cfg``, :func:`_rollout_config`); MCAP per
    rollout; rows and metadata."""
    from hardware.mujoco_fr3.evaluation.rollout import run_rollout
    from hardware.mujoco_fr3.evaluation.scoring import SceneScorer
    from hardware.recording import mcap_sink_factory

    rows, strips = [], []
    with tempfile.TemporaryDirectory() as tmp:
        scorer = SceneScorer(sim, width=base_cfg.score_size[1], height=base_cfg.score_size[0])
        for i, cell in enumerate(cells):
            tag = f"{cell['referent']}-{cell['manner']}{'-frozen' if cell['frozen'] else ''}-r{cell['seed']}"
            dest = storage.root / "rollouts" / folder / f"{tag}.mcap"
            tmp_path = Path(tmp) / f"{tag}.mcap"
            duration = float(protocol["durations"][f"{cell['referent']}-{cell['manner']}"])
            result = run_rollout(sim, make_policy(cell), referent=cell["referent"], manner=cell["manner"],
                                 seed=cell["seed"], config=base_cfg, duration_s=duration, estimator=estimator,
                                 constant_k=constant_k, contact_R_base=contact_R_base, frozen_force=cell["frozen"],
                                 record_sink=mcap_sink_factory(tmp_path), policy_name=name, scorer=scorer)
            publish_file(tmp_path, dest)
            t = result.traces
            rows.append({**result.row(), "train_seed": seed, "rollout_seed": cell["seed"], "mcap": str(dest),
                         "replan_every": base_cfg.replan_every,
                         "wall_s": result.wall_s, "trace_t": t["t"], "trace_f": t["f_est_normal"],
                         "trace_f_true": t["f_true_normal"], "trace_k_t": t["cmd_t"], "trace_k_x": t["cmd_log_k"][:, 0]})
            if "strip" in result.frames and not cell["frozen"]:
                strips.append((tag, result.frames["strip"]))
            m = result.metrics
            context.log.info(f"[{i + 1}/{len(cells)}] {name} seed {seed} {tag}: removal {m['removal']:.2f} "
                             f"(grid {m['grid_mean_removal']:.2f}), rms force {m['rms_est']:.2f} N est / "
                             f"{m['rms_true']:.2f} N true, contact {m['contact_frac_est']:.2f} est / "
                             f"{m['contact_frac_true']:.2f} true, {result.wall_s:.1f} s wall")
        scorer.close()
    live = [r for r in rows if not r["frozen"]]
    meta = {"rollouts": len(rows), "replan_every": base_cfg.replan_every,
            "success_rate": round(float(np.mean([r["success"] for r in live])), 3) if live else -1.0,
            "mean_removal": round(float(np.mean([r["removal"] for r in live])), 3) if live else -1.0,
            "contact_frac_est_vs_true": json_metadata([[round(r["contact_frac_est"], 3), round(r["contact_frac_true"], 3)]
                                               for r in rows])}
    if strips:
        n_cols = max(s.shape[0] for _, s in strips)  # a protective stop ends a strip early: pad with black
        padded = [np.concatenate([s, np.zeros((n_cols - s.shape[0], *s.shape[1:]), s.dtype)]) for _, s in strips]
        png = figures.video_strip(np.stack(padded), rows=[n for n, _ in strips], title=f"{name} seed {seed}")
        meta["video_strip"] = png_metadata(storage, "policy_rollouts", f"{folder}-strip.png", png)
    return rows, meta


@dg.asset(group_name="evaluation", partitions_def=policy_seed_partitions, kinds={"mujoco"}, op_tags=GPU_STEP_TAGS)
def policy_rollouts(context: dg.AssetExecutionContext, trained_policies: dict, fitted_stiffness: np.ndarray,
                    payload_calibration: ident.PayloadEstimate, wrench_dynamics: ident.WrenchDynamicsModel,
                    rff_bias_model: ident.RffRidge, free_space_noise_floor: ident.NoiseFloor,
                    contact_frames: dict[str, ident.ContactFrame], evaluation_protocol: dict,
                    rig: RigResource, evaluation: EvaluationConfig, storage: ProjectStorage) -> list[dict]:
    """Closed-loop rollouts of one trained policy over the 2x2 instruction grid (and frozen force where it applies)."""
    from compliance.evaluation.profiles import evaluation_cells
    from compliance.learning.inference import ChunkPredictor
    from hardware.mujoco_fr3.evaluation.rollout import FIXED_K, predictor_policy

    keys = context.partition_key.keys_by_dimension
    policy, seed = keys["policy"], int(keys["seed"])
    profile = _profile(evaluation)
    threads = limit_torch_threads()  # partitions roll out side by side: share the cores
    predictor = ChunkPredictor(trained_policies["checkpoint"], device="cpu")
    constant_k = np.asarray(fitted_stiffness, float) if policy == "fitted_k" else FIXED_K
    cells = list(evaluation_cells(profile, [policy], [seed]))
    sim = _simulated_rig(rig, profile.camera_size)
    with sim:
        rows, meta = _run_cells(context, sim, cells, lambda c: predictor_policy(predictor, seed=c["seed"]),
                                name=policy, seed=seed, base_cfg=_rollout_config(profile, evaluation),
                                protocol=evaluation_protocol,
                                estimator=_rollout_estimator(sim, payload_calibration, wrench_dynamics,
                                                             rff_bias_model, free_space_noise_floor),
                                constant_k=constant_k, contact_R_base=_contact_frame(contact_frames),
                                storage=storage, folder=f"{policy}-seed{seed}")
    context.add_output_metadata({**meta, "profile": profile.name, "torch_threads": threads,
                                 "render_threads": limit_render_threads()})
    return rows


@dg.asset(group_name="evaluation", ins={"recorded_session": ALL_SESSIONS, "compliance_labels": ALL_LABELS},
          kinds={"mujoco"})
def reference_rollouts(context: dg.AssetExecutionContext, recorded_session: dict[str, SessionRef],
                       compliance_labels: dict[str, ident.ComplianceLabels], fitted_stiffness: np.ndarray,
                       payload_calibration: ident.PayloadEstimate, wrench_dynamics: ident.WrenchDynamicsModel,
                       rff_bias_model: ident.RffRidge, free_space_noise_floor: ident.NoiseFloor,
                       contact_frames: dict[str, ident.ContactFrame], evaluation_protocol: dict, rig: RigResource,
                       evaluation: EvaluationConfig, storage: ProjectStorage) -> list[dict]:
    """Upper references scored by the same protocol: Replay (a held-out demonstration's x_eq and K labels) and
    Replay-Fixed-K (its x_eq at 300 N/m, 20 N m/rad)."""
    from compliance.evaluation.profiles import evaluation_cells
    from hardware.mujoco_fr3.evaluation.reference import REFERENCE_POLICIES, replay_policy
    from hardware.mujoco_fr3.evaluation.rollout import FIXED_K

    profile = _profile(evaluation)
    log_fitted = np.log(np.asarray(fitted_stiffness, float))
    sim = _simulated_rig(rig, profile.camera_size)
    rows_all, meta_all = [], {}
    recs = {}
    for cell, pick in evaluation_protocol["replay"].items():
        sid = pick["session_id"]
        if sid not in compliance_labels:
            raise dg.Failure(f"reference_rollouts: demonstration {sid} (cell {cell}) has no compliance_labels")
        recs[cell] = (load_recording(recorded_session[sid]), compliance_labels[sid])
    with sim:
        estimator = _rollout_estimator(sim, payload_calibration, wrench_dynamics, rff_bias_model,
                                       free_space_noise_floor)
        for name, with_labels in REFERENCE_POLICIES.items():
            cells = list(evaluation_cells(profile, [name], [0], frozen_policies=()))

            def make(c, with_labels=with_labels):
                rec, lab = recs[f"{c['referent']}-{c['manner']}"]
                return replay_policy(rec, lab if with_labels else None, fallback_log_k=log_fitted)

            rows, meta = _run_cells(context, sim, cells, make, name=name, seed=0,
                                    base_cfg=_rollout_config(profile, evaluation),
                                    protocol=evaluation_protocol, estimator=estimator, constant_k=FIXED_K,
                                    contact_R_base=_contact_frame(contact_frames), storage=storage, folder=name)
            for r in rows:
                pick = evaluation_protocol["replay"][f"{r['referent']}-{r['manner']}"]
                r["replayed_session"], r["replayed_held_out"] = pick["session_id"], pick["held_out"]
            rows_all += rows
            meta_all[f"{name}_success_rate"] = meta["success_rate"]
            meta_all[f"{name}_mean_removal"] = meta["mean_removal"]
    context.add_output_metadata({**meta_all, "rollouts": len(rows_all), "profile": profile.name,
                                 "replan_every": int(evaluation.replan_every),
                                 "replayed": json_metadata(evaluation_protocol["replay"])})
    return rows_all


def _pose_diagnostics(rows: list[dict], frame: ident.ContactFrame) -> tuple[dict[str, list], dict[str, dict]]:
    """Adds the closed-loop pose figures to each row (read from its rollout MCAP); returns, for the
    figures, the TCP-to-board distance traces of the live rollouts by policy and their in-plane
    paths at the board by policy and cell."""
    from compliance.evaluation.diagnostics import recording_pose
    from hardware.recording.reader import read_session

    traces: dict[str, list] = {}
    paths: dict[str, dict] = {}
    for r in rows:
        path = r.get("mcap")
        if not path or not Path(path).exists():
            continue
        d = recording_pose(read_session(path), frame)
        if d is None:
            continue
        r.update({k: v for k, v in d.items() if not k.startswith("trace_")})
        if not r["frozen"]:
            traces.setdefault(r["policy"], []).append((d["trace_t"], d["trace_distance_cm"], r["manner"]))
            paths.setdefault(r["policy"], {}).setdefault(f"{r['referent']}-{r['manner']}", []).append(
                d["trace_plane_cm"])
    return traces, paths


#: Demonstrations per instruction cell drawn under the rollouts' board paths.
DEMO_PATHS_PER_CELL = 6


def _demonstration_paths(recorded_session: dict[str, SessionRef], session_ids, frame: ident.ContactFrame
                         ) -> dict[str, list[np.ndarray]]:
    """In-plane follower TCP positions at the board (cm, :func:`board_plane_path`) of up to
    :data:`DEMO_PATHS_PER_CELL` demonstrations per instruction cell."""
    from compliance.evaluation.diagnostics import board_plane_path

    out: dict[str, list[np.ndarray]] = {}
    for sid in sorted(session_ids):
        spec = recorded_session[sid].spec
        cell = out.setdefault(f"{spec.referent}-{spec.manner}", [])
        if len(cell) < DEMO_PATHS_PER_CELL:
            rec = load_recording(recorded_session[sid])
            cell.append(board_plane_path(rec.t, rec["follower.pose"][:, :3], frame.contact_R_base, frame.origin))
    return out


@dg.asset(group_name="evaluation", ins={"policy_rollouts": ALL_ROLLOUTS, "compliance_labels": ALL_LABELS,
                                        "recorded_session": ALL_SESSIONS, "trained_policies": ALL_TRAINED})
def evaluation_tables(context: dg.AssetExecutionContext, policy_rollouts: dict[str, list[dict]],
                      reference_rollouts: list[dict], evaluation_protocol: dict,
                      compliance_labels: dict[str, ident.ComplianceLabels],
                      recorded_session: dict[str, SessionRef], trained_policies: dict[str, dict],
                      contact_frames: dict[str, ident.ContactFrame], storage: ProjectStorage) -> dict[str, pd.DataFrame]:
    """The paper's tables (task performance, the instruction chain, manner vs force, frozen-force ablation) with the
    Replay reference rows, a simulator-truth table, figures and summary.json."""
    from compliance.evaluation import report, tables

    rows = [r for runs in policy_rollouts.values() for r in runs] + list(reference_rollouts)
    if not rows:
        raise dg.Failure("evaluation_tables: no policy_rollouts partition materialized")
    policies = [p for p in POLICY_ORDER if any(r["policy"] == p for r in rows)]
    frame = _best_contact_frame(contact_frames)
    distance_traces, board_paths = _pose_diagnostics(rows, frame)
    flat = [{k: v for k, v in r.items() if not k.startswith("trace_")} for r in rows]
    episodes = [{"manner": recorded_session[sid].spec.manner, "log_k": lab.log_k, "mask": lab.mask}
                for sid, lab in compliance_labels.items()]
    demonstrated = tables.demonstrated_kx(episodes)
    by_cell = tables.demonstrated_kx_by_cell(
        [{**e, "referent": recorded_session[sid].spec.referent} for sid, e in zip(compliance_labels, episodes)])
    trained = sorted(trained_policies.values(), key=lambda t: (POLICY_ORDER.index(t["policy"])
                                                                if t["policy"] in POLICY_ORDER else 99, t["seed"]))
    out = {
        "e1_task_performance": tables.table_e1(flat, policies),
        "chain": tables.table_chain(flat, demonstrated, policies),
        "manner_vs_force": tables.table_manner_force(flat, policies),
        "frozen_force_ablation": tables.table_frozen(flat, policies),
        "simulator_truth": tables.table_truth(flat, policies),
        "per_instruction": tables.table_cells(flat, by_cell, policies),
        "closed_loop_pose": tables.table_pose(flat, policies),
        "training": tables.table_training(trained),
        "demonstrations": pd.DataFrame(evaluation_protocol["demonstrations"]),
        "rollouts": tables.results_frame(flat),
    }
    notes = {"e1_task_performance": f"Protective stops (`stops`) counted post hoc: peak estimated force > "
                                    f"{tables.STOP_FORCE_N:.0f} N; `live_stops`: rollouts a live stop ended. "
                                    f"Chunks queried every {report.replan_every_of(rows)} action steps (30 Hz; the "
                                    f"paper's 3).",
             "simulator_truth": "From the simulator: ink-grid removal (`grid_removal_pct`: cells wiped below half "
                                "their ink, what the camera scores; `grid_mean_removal_pct`: mean ink removed), "
                                "true contact force and in-contact fraction "
                                "(|f| > 2 N, 10 ms means) against the estimate's; `false_contact_free`: share of the "
                                "free-motion time (no eraser contact) the estimate reads as contact; `false_contact_settled`: the "
                                "same share 50 ms or more after the last contact (without the causal estimate's "
                                "decay after a lift-off).",
             "per_instruction": "Live rollouts per instruction cell; `demo_k_x`: the cell's demonstrations (geometric "
                                "mean of per-episode K_x), `grid_other_pct`: ink removed from the other mark.",
             "closed_loop_pose": "From each rollout's recording, in the demonstrations' contact frame: fraction of the "
                                 "policy phase with the TCP within 1 cm of the board, the equilibrium's depth beyond the "
                                 "board while there (mm; the force), the in-plane stroke span (cm), the TCP's "
                                 "displacement from the start of the phase to its end (cm), and at the board: the "
                                 "equilibrium's in-plane lead over the TCP (cm; what drags the pad), the TCP's median "
                                 "in-plane speed (cm/s, over 50 ms) and the share of time it stands still (< 1 cm/s).",
             "training": "Validation loss on held-out demonstrations; `still_falling`: its minimum is in the last "
                         "tenth of training (more steps would help)."}
    md = []
    for name, df in out.items():
        storage.write_artifact("evaluation_tables", f"{name}.parquet", df.to_parquet(index=False))
        if name != "rollouts":
            md.append(f"## {name}\n\n{notes.get(name, '')}\n\n{tables.to_markdown(df)}\n".replace("\n\n\n", "\n\n"))
    report_md = "\n".join(md)
    storage.write_artifact("evaluation_tables", "tables.md", report_md.encode())
    pngs = report.figures_for(rows, policies)
    if distance_traces:
        pngs["board_distance.png"] = figures.board_distance_traces(distance_traces)
    if board_paths:
        pngs["board_paths.png"] = figures.board_paths(
            {p: board_paths[p] for p in policies if p in board_paths},
            _demonstration_paths(recorded_session, compliance_labels, frame))
    curves = {f"{t['policy']} s{t['seed']}": t.get("val_losses") or [] for t in trained}
    if any(curves.values()):
        pngs["validation_loss.png"] = figures.validation_loss_curves(curves)
    meta = {"tables": dg.MetadataValue.md(report_md), "rollouts": len(rows)}
    for fname, png in pngs.items():
        meta[fname.removesuffix(".png")] = png_metadata(storage, "evaluation_tables", fname, png)
    summary = report.summary(flat, demonstrated, policies, plan=evaluation_protocol.get("profile", ""))
    summary["training"] = out["training"].to_dict(orient="records")
    summary["closed_loop_pose"] = out["closed_loop_pose"].to_dict(orient="records")
    storage.write_artifact("evaluation_tables", "summary.json", report.dumps(summary).encode())
    context.add_output_metadata(meta)
    return out
