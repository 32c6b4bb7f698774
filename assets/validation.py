"""Label-quality assets: the offline benchmark, Fitted-K constants, and validation against simulator truth."""

import os

import dagster as dg
import numpy as np
import pandas as pd

from assets.identification import ALL_LABELS, ALL_SESSIONS, _json, _md_table, _png
from assets.recording import load_recording
from compliance import identification as ident
from compliance.evaluation import figures
from compliance.session import MANNERS, Phase, SessionRef
from resources.rig import RigResource
from resources.storage import ProjectStorage

ALL_WRENCH = dg.AssetIn("estimated_wrench", metadata={"allow_missing_partitions": True})
AXES = figures.AXES
CONTACT = (int(Phase.CONTACT), int(Phase.WIPING))


def _benchmark_sessions(labels: dict[str, ident.ComplianceLabels], refs: dict[str, SessionRef]):
    out = []
    for sid, lab in sorted(labels.items()):
        rec = load_recording(refs[sid])
        out.append(ident.benchmark_session(sid, lab, rec["follower.q"], rec["follower.dq"], rec.spec.manner,
                                           rec.spec.referent))
    return out


def _split(session_ids: list[str]) -> dict[str, str]:
    n = len(session_ids)
    n_eval = max(1, n // 5)  # ~60/20/20 by session; at least one of each
    return ident.split_by_session(session_ids, n_val=n_eval, n_test=n_eval, seed=0)


@dg.asset(group_name="validation", ins={"compliance_labels": ALL_LABELS, "recorded_session": ALL_SESSIONS})
def compliance_benchmark(context: dg.AssetExecutionContext, compliance_labels: dict[str, ident.ComplianceLabels],
                         recorded_session: dict[str, SessionRef]) -> ident.BenchmarkResult:
    """Offline benchmark: predict masked log K from [q, dq, manner, referent]; constant vs RFF ridge, split by session."""
    sessions = _benchmark_sessions(compliance_labels, recorded_session)
    split = _split([s.session_id for s in sessions])
    result = ident.offline_benchmark(sessions, split)
    rows = [[AXES[i], f"{result.rmse_constant[i]:.4f}", f"{result.rmse_rff[i]:.4f}", f"{result.improvement[i]:.3f}",
             int(result.n_test[i])] for i in range(6)]
    context.add_output_metadata({
        "aggregate_improvement_translational": round(result.aggregate_improvement, 4),
        "paper_aggregate_improvement": 1.25,
        "table": dg.MetadataValue.md(_md_table(["axis", "RMSE constant", "RMSE RFF", "ratio", "n test"], rows)),
        "split": _json(split),
    })
    return result


@dg.asset(group_name="validation", ins={"compliance_labels": ALL_LABELS, "recorded_session": ALL_SESSIONS})
def fitted_stiffness(context: dg.AssetExecutionContext, compliance_labels: dict[str, ident.ComplianceLabels],
                     recorded_session: dict[str, SessionRef]) -> np.ndarray:
    """Per-axis constant stiffness (6,) minimising validation RMSE of log K: the Fitted-K policy's gains."""
    split = _split(sorted(compliance_labels))
    val = [compliance_labels[s] for s, part in split.items() if part == "val"]
    bounds = next(iter(compliance_labels.values())).k_bounds
    log_k = [lab.log_k for lab in val]
    mask = [lab.mask for lab in val]
    empty = np.flatnonzero(np.concatenate(mask).sum(0) == 0)
    if empty.size:  # an axis never identifiable on validation sits at the lower bound, as in the paper
        k = np.exp(np.array([np.log(bounds[0][i]) if i in empty else 0.0 for i in range(6)]))
        keep = [i for i in range(6) if i not in empty]
        L = np.concatenate(log_k)[:, keep]
        M = np.concatenate(mask)[:, keep]
        k[keep] = np.clip(np.exp((L * M).sum(0) / M.sum(0)), bounds[0][keep], bounds[1][keep])
    else:
        k = ident.fitted_constant_stiffness(log_k, mask, k_bounds=bounds)
    context.add_output_metadata({
        "k": _json(k.round(2)), "paper_k_translational": [141.1, 149.5, 158.4],
        "validation_sessions": [s for s, p in split.items() if p == "val"],
        "axes_without_labels": [AXES[i] for i in empty],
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
                meta["replay_figure"] = _png(context, storage, "label_validation", f"replay_{sid}.png",
                                             figures.replay_force(result.t[sel], result.f_demo[sel],
                                                                  result.f_replay[sel], title=f"label replay: {sid}"))
    df = pd.DataFrame(rows)
    tables["label_replay"] = df
    meta["label_replay"] = dg.MetadataValue.md(df[["session_id", "rms_error_N", "correlation", "mean_demo_N",
                                                   "mean_replay_N"]].round(3).to_markdown(index=False))
    return meta


def _episode_k(labels: ident.ComplianceLabels, phase: np.ndarray) -> np.ndarray:
    """Geometric-mean K (6,) of one episode over its masked in-contact labels (NaN where none)."""
    in_contact = np.isin(np.rint(phase[labels.frame_index]), CONTACT)
    out = np.full(6, np.nan)
    for i in range(6):
        sel = labels.mask[:, i] & in_contact
        if sel.any():
            out[i] = float(np.exp(labels.log_k[sel, i].mean()))
    return out


@dg.asset(group_name="validation",
          ins={"compliance_labels": ALL_LABELS, "recorded_session": ALL_SESSIONS, "estimated_wrench": ALL_WRENCH})
def label_validation(context: dg.AssetExecutionContext, compliance_labels: dict[str, ident.ComplianceLabels],
                     recorded_session: dict[str, SessionRef], estimated_wrench: dict[str, ident.WrenchStages],
                     payload_calibration: ident.PayloadEstimate, free_space_noise_floor: ident.NoiseFloor,
                     rig: RigResource, storage: ProjectStorage) -> dict[str, pd.DataFrame]:
    """What the labels mean, checked against what the simulator knows: wrench error per stage, label replay, manner signal."""
    tables: dict[str, pd.DataFrame] = {}
    replay_meta = _label_replay(context, compliance_labels, recorded_session, rig, storage, tables)
    # Wrench: estimate vs truth per stage, in contact, pooled over demonstrations.
    err = {s: [] for s in ident.STAGES}
    coverage_rows, episode_rows = [], []
    for sid, lab in sorted(compliance_labels.items()):
        rec = load_recording(recorded_session[sid])
        phase = rec["phase"][:, 0]
        truth = rec.channels.get("truth.contact_wrench")
        stages = estimated_wrench.get(sid)
        if truth is not None and stages is not None:
            sel = np.isin(np.rint(phase), CONTACT)
            for s in ident.STAGES:
                err[s].append((stages.stage(s) - truth)[sel])
        in_contact = np.isin(np.rint(phase[lab.frame_index]), CONTACT)
        cov = lab.mask[in_contact].mean(0) if in_contact.any() else np.full(6, np.nan)
        coverage_rows.append({"session": sid, "manner": rec.spec.manner, **{f"cov_{a}": c for a, c in zip(AXES, cov)}})
        k = _episode_k(lab, phase)
        episode_rows.append({"session": sid, "operator": rec.spec.operator, "manner": rec.spec.manner,
                             "referent": rec.spec.referent, **{f"K_{a}": v for a, v in zip(AXES, k)}})
    if any(err.values()) and err["raw"]:
        tables["wrench_rmse_in_contact"] = pd.DataFrame(
            {s: np.sqrt(np.mean(np.concatenate(err[s]) ** 2, axis=0)) for s in ident.STAGES},
            index=list(figures.FORCE_AXES)).T.rename_axis("stage").reset_index()
    cov_df = pd.DataFrame(coverage_rows)
    tables["mask_coverage"] = cov_df
    episodes = pd.DataFrame(episode_rows)
    tables["episode_stiffness"] = episodes
    manner_rows = []
    for a in AXES:
        firm = episodes.loc[episodes.manner == "firmly", f"K_{a}"].dropna().to_numpy()
        normal = episodes.loc[episodes.manner == "normally", f"K_{a}"].dropna().to_numpy()
        row = {"axis": a, "n_firmly": firm.size, "n_normally": normal.size,
               "gmean_firmly": ident.geometric_mean(firm) if firm.size else np.nan,
               "gmean_normally": ident.geometric_mean(normal) if normal.size else np.nan,
               "cohens_d": np.nan, "mann_whitney_p": np.nan}
        if firm.size >= 2 and normal.size >= 2:
            try:
                cmp = ident.compare_groups(np.log(firm), np.log(normal))
                row["cohens_d"], row["mann_whitney_p"] = cmp.cohens_d, cmp.p
            except ValueError:
                pass
        manner_rows.append(row)
    tables["manner_signal"] = pd.DataFrame(manner_rows)
    by_manner = {m: cov_df.loc[cov_df.manner == m, [f"cov_{a}" for a in AXES]].mean().to_numpy()
                 for m in MANNERS if (cov_df.manner == m).any()}
    meta = {
        "coverage_figure": _png(context, storage, "label_validation", "mask_coverage.png",
                                figures.mask_coverage_by_manner(by_manner)),
        "manner_signal": dg.MetadataValue.md(tables["manner_signal"].round(4).to_markdown(index=False)),
        "paper_manner_signal": "K_x 146.2 (firmly) vs 127.2 N/m (normally), d = 0.76, p = 0.002; K_z d = 0.05",
        "payload_mass_kg": round(payload_calibration.mass, 4),
        "sigma_f": _json(free_space_noise_floor.sigma.round(4)),
    }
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
    mags = [[] for _ in range(6)]
    for sid, lab in compliance_labels.items():
        if sid not in estimated_wrench:
            continue
        f = ident.rotate_wrench(lab.R_contact_from_base, estimated_wrench[sid].final[lab.frame_index])
        for i in range(6):
            mags[i].append(np.abs(f[lab.mask[:, i], i]))
    working = np.array([np.median(np.concatenate(m)) if m and np.concatenate(m).size else np.nan for m in mags])
    sigma = free_space_noise_floor.sigma  # per-axis floor; the contact-frame axes mix base axes, so use the max
    floor = np.full(6, max(sigma[:3]))
    floor[3:] = max(sigma[3:])
    ok = np.isnan(working) | (floor < NOISE_TO_WORKING_RATIO * working)
    return dg.AssetCheckResult(passed=bool(np.all(ok) and np.any(~np.isnan(working[:3]))), metadata={
        "noise_floor": _json(floor.round(4)), "median_label_force": _json(np.round(working, 4)),
        "ratio_threshold": NOISE_TO_WORKING_RATIO})
