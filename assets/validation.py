"""Label-quality assets: the offline benchmark, Fitted-K constants, and validation against simulator truth."""

import os

import dagster as dg
import numpy as np
import pandas as pd

from assets.common import ALL_LABELS, ALL_SESSIONS, ALL_WRENCH, json_metadata, md_table, png_metadata
from assets.recording import load_recording
from compliance import identification as ident
from compliance.evaluation import figures
from compliance.robot_model import Fr3Model
from compliance.session import MANNERS, SessionRef
from resources.rig import RigResource
from resources.storage import ProjectStorage

AXES = figures.AXES


def _benchmark_sessions(labels: dict[str, ident.ComplianceLabels], refs: dict[str, SessionRef]):
    out = []
    for sid, lab in sorted(labels.items()):
        rec = load_recording(refs[sid])
        out.append(ident.benchmark_session(sid, lab, rec["follower.q"], rec["follower.dq"], rec.spec.manner,
                                           rec.spec.referent))
    return out


@dg.asset(group_name="validation", ins={"compliance_labels": ALL_LABELS, "recorded_session": ALL_SESSIONS})
def compliance_benchmark(context: dg.AssetExecutionContext, compliance_labels: dict[str, ident.ComplianceLabels],
                         recorded_session: dict[str, SessionRef]) -> ident.BenchmarkResult:
    """Offline benchmark: predict masked log K from [q, dq, manner, referent]; constant vs RFF ridge, split by session."""
    sessions = _benchmark_sessions(compliance_labels, recorded_session)
    split = ident.default_split([s.session_id for s in sessions])
    result = ident.offline_benchmark(sessions, split)
    rows = [[AXES[i], f"{result.rmse_constant[i]:.4f}", f"{result.rmse_rff[i]:.4f}", f"{result.improvement[i]:.3f}",
             int(result.n_test[i])] for i in range(6)]
    context.add_output_metadata({
        "aggregate_improvement_translational": round(result.aggregate_improvement, 4),
        "paper_aggregate_improvement": 1.25,
        "table": dg.MetadataValue.md(md_table(["axis", "RMSE constant", "RMSE RFF", "ratio", "n test"], rows)),
        "split": json_metadata(split),
    })
    return result


@dg.asset(group_name="validation", ins={"compliance_labels": ALL_LABELS, "recorded_session": ALL_SESSIONS})
def fitted_stiffness(context: dg.AssetExecutionContext, compliance_labels: dict[str, ident.ComplianceLabels],
                     recorded_session: dict[str, SessionRef]) -> np.ndarray:
    """Per-axis constant stiffness (6,) minimising validation RMSE of log K: the Fitted-K policy's gains."""
    split = ident.default_split(sorted(compliance_labels))
    val = [compliance_labels[s] for s, part in split.items() if part == "val"]
    bounds = next(iter(compliance_labels.values())).k_bounds
    mask = [lab.mask for lab in val]
    k = ident.fitted_constant_stiffness([lab.log_k for lab in val], mask, k_bounds=bounds, empty="lower_bound")
    context.add_output_metadata({
        "k": json_metadata(k.round(2)), "paper_k_translational": [141.1, 149.5, 158.4],
        "validation_sessions": [s for s, p in split.items() if p == "val"],
        "axes_without_labels": ident.axes_without_labels(mask),
    })
    return k


REPLAY_SESSIONS = int(os.environ.get("FREE_COMPLIANCE_REPLAY_SESSIONS", "2"))


def _label_replay(context, labels: dict[str, ident.ComplianceLabels], refs: dict[str, SessionRef], rig: RigResource,
                  storage: ProjectStorage, tables: dict) -> dict:
    """Replay x_eq = leader pose and K = labels through the impedance controller on the simulated follower
    (one demonstration per manner, up to ``REPLAY_SESSIONS``) and compare the contact force it produces with
    the demonstrated one. Skipped (and said so) on real hardware, which has no ground-truth force."""
    from hardware.mujoco_fr3.evaluation.replay import replay_labels
    from hardware.mujoco_fr3.rig import MujocoRig, MujocoRigConfig

    device = rig.build_rig()
    if not isinstance(device, MujocoRig):
        return {"label_replay": f"skipped: needs the simulated rig, not {type(device).__name__}"}
    first_of_manner: dict[str, str] = {}
    for sid in sorted(labels):
        first_of_manner.setdefault(refs[sid].spec.manner, sid)
    picked = list(first_of_manner.values())[:REPLAY_SESSIONS]
    sim = MujocoRig(MujocoRigConfig(cameras=[], mismatch_seed=device.config.mismatch_seed))
    rows, meta = [], {}
    with sim:
        for sid in picked:
            result = replay_labels(sim, load_recording(refs[sid]), labels[sid])
            rows.append(result.summary())
            if "replay_figure" not in meta:
                sel = result.contact
                meta["replay_figure"] = png_metadata(storage, "label_validation", f"replay_{sid}.png",
                                             figures.replay_force(result.t[sel], result.f_demo[sel],
                                                                  result.f_replay[sel], title=f"label replay: {sid}"))
    df = pd.DataFrame(rows)
    tables["label_replay"] = df
    meta["label_replay"] = dg.MetadataValue.md(df[["session_id", "rms_error_N", "correlation", "mean_demo_N",
                                                   "mean_replay_N"]].round(3).to_markdown(index=False))
    return meta


def _operator_sources(rec, lab: ident.ComplianceLabels) -> ident.EpisodeSources | str:
    """The labels against the simulated operator's hand, the coupling and both in series; a reason
    string where the recording lacks the simulator's truth."""
    truth = rec.metadata.rig.simulator_truth
    if truth is None or "truth.hand_stiffness" not in rec.channels:
        return "no simulator truth (hand stiffness, board pose) in the recording"
    rig = rec.metadata.rig
    idx = lab.frame_index
    jac = ident.tcp_jacobians(Fr3Model(tcp_offset=rig.tcp_offset_m), rec["follower.q"][idx])
    return ident.episode_sources(lab.log_k, lab.mask, lab.contact_R_base,
                                 hand_k_board=rec["truth.hand_stiffness"][idx], base_R_board=truth.board_rotation,
                                 jacobian=jac, k_q=rig.coupling.K_q)


@dg.asset(group_name="validation",
          ins={"compliance_labels": ALL_LABELS, "recorded_session": ALL_SESSIONS, "estimated_wrench": ALL_WRENCH})
def label_validation(context: dg.AssetExecutionContext, compliance_labels: dict[str, ident.ComplianceLabels],
                     recorded_session: dict[str, SessionRef], estimated_wrench: dict[str, ident.WrenchStages],
                     payload_calibration: ident.PayloadEstimate, free_space_noise_floor: ident.NoiseFloor,
                     rig: RigResource, storage: ProjectStorage) -> dict[str, pd.DataFrame]:
    """What the labels mean, checked against what the simulator knows: wrench error per stage, label replay,
    manner signal, and the labels against the operator's hand and the coupling."""
    tables: dict[str, pd.DataFrame] = {}
    replay_meta = _label_replay(context, compliance_labels, recorded_session, rig, storage, tables)
    wrench_items, coverage_rows, episode_rows, sources, src_manners, skipped = [], [], [], [], [], {}
    for sid, lab in sorted(compliance_labels.items()):
        rec = load_recording(recorded_session[sid])
        phase = rec["phase"]
        truth = rec.channels.get("truth.contact_wrench")
        if truth is not None and sid in estimated_wrench:
            wrench_items.append((estimated_wrench[sid], truth, ident.in_phases(phase)))
        cov = ident.contact_coverage(lab.mask, ident.in_phases(phase, lab.frame_index))
        coverage_rows.append({"session": sid, "manner": rec.spec.manner, **{f"cov_{a}": c for a, c in zip(AXES, cov)}})
        src = _operator_sources(rec, lab)
        row = {"session": sid, "operator": rec.spec.operator, "manner": rec.spec.manner, "referent": rec.spec.referent,
               **{f"K_{a}": v for a, v in zip(AXES, ident.episode_stiffness(lab.log_k, lab.mask))}}
        if isinstance(src, str):
            skipped[sid] = src
        else:
            sources.append(src)
            src_manners.append(rec.spec.manner)
            row.update({f"K_{s}_{a}": v for s in ident.SOURCES for a, v in zip(AXES, getattr(src, s))})
        episode_rows.append(row)
    rmse = ident.pooled_stage_rmse(wrench_items)
    if rmse is not None:
        tables["wrench_rmse_in_contact"] = pd.DataFrame(rmse, index=list(figures.FORCE_AXES)).T \
            .rename_axis("stage").reset_index()
    cov_df = tables["mask_coverage"] = pd.DataFrame(coverage_rows)
    episodes = tables["episode_stiffness"] = pd.DataFrame(episode_rows)
    tables["manner_signal"] = pd.DataFrame(ident.manner_signal(episodes[[f"K_{a}" for a in AXES]].to_numpy(),
                                                               episodes["manner"].tolist()))
    by_manner = {m: cov_df.loc[cov_df.manner == m, [f"cov_{a}" for a in AXES]].mean().to_numpy()
                 for m in MANNERS if (cov_df.manner == m).any()}
    meta = {
        "coverage_figure": png_metadata(storage, "label_validation", "mask_coverage.png",
                                figures.mask_coverage_by_manner(by_manner)),
        "manner_signal": dg.MetadataValue.md(tables["manner_signal"].round(4).to_markdown(index=False)),
        "paper_manner_signal": "K_x 146.2 (firmly) vs 127.2 N/m (normally), d = 0.76, p = 0.002; K_z d = 0.05",
        "payload_mass_kg": round(payload_calibration.mass, 4),
        "sigma_f": json_metadata(free_space_noise_floor.sigma.round(4)),
    }
    if sources:
        vs = tables["labels_vs_operator"] = pd.DataFrame(ident.compare_sources(sources, groups=src_manners))
        meta["labels_vs_operator"] = dg.MetadataValue.md(vs.round(3).to_markdown(index=False))
        stack = lambda name: np.stack([getattr(s, name) for s in sources])  # noqa: E731
        meta["labels_vs_operator_figure"] = png_metadata(storage, "label_validation", "labels_vs_operator.png",
            figures.labels_vs_sources(stack("label"), {s: stack(s) for s in ident.SOURCES},
                                      src_manners))
    if skipped:
        meta["labels_vs_operator_skipped"] = json_metadata(skipped)
    meta.update(replay_meta)
    if "wrench_rmse_in_contact" in tables:
        meta["wrench_rmse_in_contact"] = dg.MetadataValue.md(
            tables["wrench_rmse_in_contact"].round(4).to_markdown(index=False))
    for name, df in tables.items():
        storage.write_artifact("label_validation", f"{name}.parquet", df.to_parquet(index=False))
    context.add_output_metadata(meta)
    return tables


NOISE_TO_WORKING_RATIO = 0.25


@dg.asset_check(asset=label_validation,
                additional_ins={"compliance_labels": ALL_LABELS, "estimated_wrench": ALL_WRENCH,
                                "free_space_noise_floor": dg.AssetIn()},
                description="The noise floor sits well below the forces the labels are fitted on (per axis).")
def noise_floor_below_working_range(compliance_labels: dict[str, ident.ComplianceLabels],
                                    estimated_wrench: dict[str, ident.WrenchStages],
                                    free_space_noise_floor: ident.NoiseFloor, label_validation):
    """sigma_f,i < 0.25 x median |f_i| over the masked labels of axis i (contact frame)."""
    del label_validation
    working = ident.label_force_median((lab.mask, lab.contact_R_base, estimated_wrench[sid].final[lab.frame_index])
                                       for sid, lab in compliance_labels.items() if sid in estimated_wrench)
    floor = ident.contact_noise_floor(free_space_noise_floor.sigma)
    # An axis without a kept label (NaN median), or a NaN floor, fails: nothing shows the floor is low enough.
    nan_axes = [AXES[i] for i in range(6) if not (np.isfinite(working[i]) and np.isfinite(floor[i]))]
    with np.errstate(invalid="ignore"):
        below = floor < NOISE_TO_WORKING_RATIO * working
    return dg.AssetCheckResult(passed=bool(np.all(below) and not nan_axes), metadata={
        "noise_floor": json_metadata(floor.round(4)), "median_label_force": json_metadata(np.round(working, 4)),
        "ratio_threshold": NOISE_TO_WORKING_RATIO, "axes_without_labels_or_floor": json_metadata(nan_axes)})
