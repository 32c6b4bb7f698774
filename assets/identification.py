"""Sensorless wrench estimation and compliance labels as assets (thin wrappers over compliance.identification).

Session-level assets are partitioned by ``demonstrations`` (a subset of ``sessions``, same keys);
calibration, bias model and noise floor pool every session of their kind.
"""


import dagster as dg
import numpy as np

from assets.common import (
    ALL_SESSIONS, SAME_SESSION, json_metadata, md_table, png_metadata, session_errors,
)
from assets.recording import load_recording
from compliance import identification as ident
from compliance.evaluation import figures
from compliance.robot_model import Fr3Model
from compliance.session import Phase, SessionKind, SessionRef
from resources.storage import ProjectStorage

demonstrations_partitions = dg.DynamicPartitionsDefinition(name="demonstrations")
STILL = (int(Phase.HOLD), int(Phase.STILL))

PAYLOAD_MASS_TOL = 0.05  # relative
PAYLOAD_COM_TOL_M = 0.015  # the CoM absorbs the arm's own inertial mismatch (link 7)
MAX_PLANARITY = 0.15


def _of_kind(refs: dict[str, SessionRef], kind: SessionKind, held_out: bool | None = None) -> list[SessionRef]:
    out = [r for _, r in sorted(refs.items()) if r.kind is kind and (held_out is None or r.spec.held_out == held_out)]
    return out


def _tcp_offset(recording) -> float:
    return recording.metadata.rig.tcp_offset_m


def _board_rotation(recording) -> np.ndarray | None:
    """The simulator's true ``base_R_board`` (columns u, v, n), None on real hardware."""
    truth = recording.metadata.rig.simulator_truth
    return None if truth is None else truth.board_rotation


def _payload_truth(recording):
    """The simulator's true payload (:class:`PayloadTruth`), None on real hardware."""
    truth = recording.metadata.rig.simulator_truth
    return None if truth is None else truth.payload


@dg.asset(group_name="identification", ins={"recorded_session": ALL_SESSIONS})
def payload_calibration(context: dg.AssetExecutionContext, recorded_session: dict[str, SessionRef]
                        ) -> ident.PayloadEstimate:
    """Tool mass and centre of mass from the static calibration poses (least squares on the gravity regressor)."""
    calib = _of_kind(recorded_session, SessionKind.STATIC_CALIBRATION)
    if not calib:
        raise dg.Failure("payload_calibration: no static_calibration session recorded")
    q, tau, n = [], [], 0
    model = None
    truth = None
    for ref in calib:
        rec = load_recording(ref)
        with session_errors(ref.session_id, "static calibration poses"):
            poses = ident.static_pose_means_from_recording(rec)
        q.append(poses.q)
        tau.append(poses.tau)
        n += len(poses.pose_id)
        model = model or Fr3Model(tcp_offset=_tcp_offset(rec))
        truth = truth or _payload_truth(rec)
    est = ident.identify_payload(model, np.concatenate(q), np.concatenate(tau))
    meta = {
        "mass_kg": round(est.mass, 4),
        "com_flange_m": json_metadata(est.com),
        "poses": n,
        "rms_residual_Nm": round(est.rms_residual, 5),
        "condition_number": round(est.condition_number, 2),
        "sessions": [r.session_id for r in calib],
    }
    if truth:
        meta["true_mass_kg"] = truth.mass_kg
        meta["mass_error_pct"] = round(100 * abs(est.mass - truth.mass_kg) / truth.mass_kg, 3)
        meta["com_error_mm"] = round(1000 * float(np.linalg.norm(est.com - np.asarray(truth.com_flange_m))), 3)
    context.add_output_metadata(meta)
    return est


@dg.asset_check(asset=payload_calibration, additional_ins={"recorded_session": ALL_SESSIONS},
                description="Identified tool mass and CoM against the simulator's true eraser.")
def payload_error(payload_calibration: ident.PayloadEstimate, recorded_session: dict[str, SessionRef]):
    calib = _of_kind(recorded_session, SessionKind.STATIC_CALIBRATION)
    truth = _payload_truth(load_recording(calib[0])) if calib else None
    if not truth:
        return dg.AssetCheckResult(passed=True, metadata={"note": "rig has no payload ground truth (real arm)"})
    rel = abs(payload_calibration.mass - truth.mass_kg) / truth.mass_kg
    com = float(np.linalg.norm(payload_calibration.com - np.asarray(truth.com_flange_m)))
    return dg.AssetCheckResult(
        passed=bool(rel <= PAYLOAD_MASS_TOL and com <= PAYLOAD_COM_TOL_M),
        metadata={"mass_error_rel": rel, "mass_threshold": PAYLOAD_MASS_TOL,
                  "com_error_m": com, "com_threshold_m": PAYLOAD_COM_TOL_M},
    )


WRENCH_ESTIMATOR_ENV = "FREE_COMPLIANCE_WRENCH"
WRENCH_ESTIMATORS = ("dynamic", "paper")


def _sweep_inputs(ref: SessionRef):
    rec = load_recording(ref)
    try:
        hold = ident.initial_hold_mask(rec["phase"], rec.t, still_phases=STILL)
    except ValueError:
        hold = None
    return rec, (rec["follower.q"], rec["follower.dq"], rec["follower.tau_J"], hold, rec.t)


def _sweep_stages(ref: SessionRef, payload, rff, dynamics: ident.WrenchDynamicsModel, rff_axes=None):
    rec, (q, dq, tau, hold, t) = _sweep_inputs(ref)
    est = dynamics.estimator(Fr3Model(tcp_offset=_tcp_offset(rec)), payload, rff, rff_axes)
    return rec, est.estimate(q, dq, tau, hold=hold, t=t)


def _axes_row(axes) -> str:
    return " ".join(a if on else "-" for a, on in zip(figures.FORCE_AXES, np.asarray(axes, bool)))


@dg.asset(group_name="identification", ins={"recorded_session": ALL_SESSIONS})
def wrench_dynamics(context: dg.AssetExecutionContext, recorded_session: dict[str, SessionRef],
                    payload_calibration: ident.PayloadEstimate) -> ident.WrenchDynamicsModel:
    """Rigid-body dynamics (momentum observer) and joint friction stages of the wrench estimate, fitted on
    free-space sweeps and applied per axis where they lower the held-out RMS."""
    import os

    choice = os.environ.get(WRENCH_ESTIMATOR_ENV, "dynamic")
    if choice not in WRENCH_ESTIMATORS:
        raise dg.Failure(f"{WRENCH_ESTIMATOR_ENV}: expected one of {WRENCH_ESTIMATORS}, found {choice!r}")
    if choice == "paper":
        context.add_output_metadata({"variant": "paper", "note": "the paper's static estimator (no dynamics, no friction)"})
        return ident.WrenchDynamicsModel(config=None)
    train = _of_kind(recorded_session, SessionKind.FREE_SPACE_SWEEP, held_out=False)
    held = _of_kind(recorded_session, SessionKind.FREE_SPACE_SWEEP, held_out=True)
    if not train or not held:
        raise dg.Failure(f"wrench_dynamics: expected training and held-out free_space_sweep sessions, found "
                         f"{len(train)} and {len(held)}")
    rec0, _ = _sweep_inputs(train[0])
    model = Fr3Model(tcp_offset=_tcp_offset(rec0))
    dyn = ident.identify_wrench_dynamics(model, payload_calibration, [_sweep_inputs(r)[1] for r in train],
                                         [_sweep_inputs(r)[1] for r in held])
    rows = [[s, *[f"{v:.3f}" for v in dyn.heldout_rms[s]]] for s in ("session_bias", "dynamics", "friction", "transient")
            if s in dyn.heldout_rms]
    rows += [[f"{k} + friction, every axis", *[f"{v:.3f}" for v in r]] for k, r in dyn.alternatives.items()]
    rows += [[f"friction tanh width {w:g} rad/s" + (" (chosen)" if w == dyn.friction.v_smooth else ""),
              *[f"{v:.3f}" for v in r]] for w, r in dyn.friction_widths.items()]
    rows += [[f"friction lead {1e3 * t:g} ms" + (" (chosen)" if t == dyn.friction.lead_s else ""),
              *[f"{v:.3f}" for v in r]] for t, r in dyn.friction_leads.items()]
    context.add_output_metadata({
        "variant": dyn.variant,
        "config": json_metadata(dyn.config.to_dict()),
        "friction_viscous_Nms": json_metadata(dyn.friction.viscous.round(4)),
        "friction_coulomb_Nm": json_metadata(dyn.friction.coulomb.round(4)),
        "friction_tanh_width_rad_s": dyn.friction.v_smooth,
        "friction_lead_ms": 1e3 * dyn.friction.lead_s,
        "friction_fit_rms_before_after_Nm": json_metadata([dyn.friction.rms_before.round(4), dyn.friction.rms_after.round(4)]),
        "dynamics_axes": _axes_row(dyn.stage_axes["dynamics"]),
        "friction_axes": _axes_row(dyn.stage_axes["friction"]),
        "transient_axes": _axes_row(dyn.stage_axes.get("transient", np.zeros(6, bool))),
        "transient_scale": "off" if dyn.transient_scale is None else json_metadata(dyn.transient_scale.round(4)),
        "heldout_rms": dg.MetadataValue.md(md_table(["stage (held-out sweeps)", *figures.FORCE_AXES], rows)),
        "train_sessions": [r.session_id for r in train], "heldout_sessions": [r.session_id for r in held],
    })
    return dyn


@dg.asset(group_name="identification", ins={"recorded_session": ALL_SESSIONS})
def rff_bias_model(context: dg.AssetExecutionContext, recorded_session: dict[str, SessionRef],
                   payload_calibration: ident.PayloadEstimate, wrench_dynamics: ident.WrenchDynamicsModel
                   ) -> ident.RffRidge:
    """Random-Fourier-feature ridge model of the residual wrench bias on (q, dq), fitted on free-space sweeps
    after the dynamics and friction stages."""
    train = _of_kind(recorded_session, SessionKind.FREE_SPACE_SWEEP, held_out=False)
    if not train:
        raise dg.Failure("rff_bias_model: no free_space_sweep session that is not held out")
    q, dq, w = [], [], []
    for ref in train:
        rec, stages = _sweep_stages(ref, payload_calibration, None, wrench_dynamics)
        q.append(rec["follower.q"])
        dq.append(rec["follower.dq"])
        w.append(stages.before_rff)
    model = ident.fit_bias_model(q, dq, w)
    W = np.concatenate(w)
    resid = W - model.predict(np.hstack([np.concatenate(q), np.concatenate(dq)]))
    context.add_output_metadata({
        "sessions": [r.session_id for r in train],
        "samples": int(W.shape[0]),
        "fitted_on_stage": ("session_bias" if wrench_dynamics.config is None else "transient"
                            if getattr(wrench_dynamics, "transient_scale", None) is not None else "friction"),
        "train_rms_before": json_metadata(np.sqrt(np.mean(W**2, 0)).round(4)),
        "train_rms_after": json_metadata(np.sqrt(np.mean(resid**2, 0)).round(4)),
        "params": json_metadata(model.get_params()),
    })
    return model


@dg.asset(group_name="identification", ins={"recorded_session": ALL_SESSIONS})
def free_space_noise_floor(context: dg.AssetExecutionContext, recorded_session: dict[str, SessionRef],
                           payload_calibration: ident.PayloadEstimate, rff_bias_model: ident.RffRidge,
                           wrench_dynamics: ident.WrenchDynamicsModel, storage: ProjectStorage) -> ident.NoiseFloor:
    """Per-axis noise floor sigma_f = min(RMS before, RMS after the RFF correction) on held-out free-space sweeps."""
    held = _of_kind(recorded_session, SessionKind.FREE_SPACE_SWEEP, held_out=True)
    if not held:
        raise dg.Failure("free_space_noise_floor: no held-out free_space_sweep session")
    raw, corr, paper = [], [], []
    for ref in held:
        _, stages = _sweep_stages(ref, payload_calibration, rff_bias_model, wrench_dynamics,
                                  rff_axes=np.ones(6, bool))
        raw.append(stages.without_rff)
        corr.append(stages.rff)
        paper.append(stages.session_bias if stages.rff_at_hold is None else stages.session_bias - stages.rff_at_hold)
    nf = ident.noise_floor(raw, corr)
    if not np.all(np.isfinite(nf.sigma)):
        raise dg.Failure(f"free_space_noise_floor: non-finite noise floor on axes "
                         f"{[a for a, v in zip(figures.FORCE_AXES, nf.sigma) if not np.isfinite(v)]}")
    rms_static = np.sqrt(np.mean(np.concatenate(paper) ** 2, 0))
    png = figures.noise_floor_bars(nf.rms_raw, nf.rms_corrected, nf.used_corrected)
    ids = [r.session_id for r in held]
    context.add_output_metadata({
        "sigma_f": json_metadata(nf.sigma.round(4)),
        "rms_raw": json_metadata(nf.rms_raw.round(4)),
        "rms_corrected": json_metadata(nf.rms_corrected.round(4)),
        "rms_static_estimator": json_metadata(rms_static.round(4)),
        "estimator": wrench_dynamics.variant,
        "bias_model_helped": json_metadata(nf.used_corrected),
        "sessions": ids,
        # each held-out sweep alone: how far a few sweeps pin the floor down
        "sigma_f_per_session": json_metadata({i: v.round(4) for i, v in zip(ids, nf.sigma_per_session)}),
        "samples_per_session": json_metadata(dict(zip(ids, nf.samples_per_session))),
        "figure": png_metadata(storage, "free_space_noise_floor", "noise_floor.png", png),
        "preview": dg.MetadataValue.md(md_table(["axis", "static (paper, before RFF)", "before RFF", "after RFF",
                                                  "sigma_f", *ids],
                                                 [[a, f"{p:.3f}", f"{r:.3f}", f"{c:.3f}", f"{s:.3f}",
                                                   *(f"{v:.3f}" for v in nf.sigma_per_session[:, i])]
                                                  for i, (a, p, r, c, s) in enumerate(zip(figures.FORCE_AXES, rms_static,
                                                                                          nf.rms_raw, nf.rms_corrected,
                                                                                          nf.sigma))])),
    })
    return nf


@dg.asset(group_name="identification", partitions_def=demonstrations_partitions, ins={"recorded_session": SAME_SESSION})
def session_wrench_bias(context: dg.AssetExecutionContext, recorded_session: SessionRef,
                        payload_calibration: ident.PayloadEstimate, wrench_dynamics: ident.WrenchDynamicsModel,
                        rff_bias_model: ident.RffRidge, free_space_noise_floor: ident.NoiseFloor) -> np.ndarray:
    """Constant wrench offset (6,) of one demonstration: its estimated wrench averaged over the initial 1 s still hold."""
    rec = load_recording(recorded_session)
    with session_errors(recorded_session.session_id, "initial still hold"):
        hold = ident.initial_hold_mask(rec["phase"], rec.t)
    est = wrench_dynamics.estimator(Fr3Model(tcp_offset=_tcp_offset(rec)), payload_calibration, rff_bias_model,
                                    free_space_noise_floor.used_corrected)
    stages = est.estimate(rec["follower.q"][hold], rec["follower.dq"][hold], rec["follower.tau_J"][hold],
                          t=rec.t[hold])
    bias = stages.final.mean(0)
    context.add_output_metadata({"bias": json_metadata(bias.round(4)), "hold_samples": int(hold.sum())})
    return bias


@dg.asset(group_name="identification", partitions_def=demonstrations_partitions, ins={"recorded_session": SAME_SESSION})
def estimated_wrench(context: dg.AssetExecutionContext, recorded_session: SessionRef,
                     payload_calibration: ident.PayloadEstimate, rff_bias_model: ident.RffRidge,
                     session_wrench_bias: np.ndarray, free_space_noise_floor: ident.NoiseFloor,
                     wrench_dynamics: ident.WrenchDynamicsModel, storage: ProjectStorage) -> ident.WrenchStages:
    """Contact wrench (N, 6) of one demonstration from joint torques, with every correction stage kept.

    The RFF correction is applied only on axes where it beat the raw estimate on held-out sweeps."""
    rec = load_recording(recorded_session)
    est = wrench_dynamics.estimator(Fr3Model(tcp_offset=_tcp_offset(rec)), payload_calibration, rff_bias_model,
                                    free_space_noise_floor.used_corrected)
    with session_errors(recorded_session.session_id, "wrench estimate"):
        stages = est.estimate(rec["follower.q"], rec["follower.dq"], rec["follower.tau_J"], bias=session_wrench_bias,
                              t=rec.t)
    meta = {"samples": int(rec.n_samples)}
    truth = rec.channels.get("truth.contact_wrench")
    if truth is not None:
        rmse = ident.stage_rmse(stages, truth)
        meta["rmse_vs_truth"] = dg.MetadataValue.md(md_table(
            ["stage", *figures.FORCE_AXES], [[s, *[f"{v:.3f}" for v in rmse[s]]] for s in ident.STAGES]))
    meta["estimator"] = est.variant
    png = figures.estimated_vs_true_force(rec.t, {"static (paper)": stages.session_bias, "final": stages.final}, truth,
                                          phase=rec["phase"][:, 0], title=recorded_session.session_id)
    meta["figure"] = png_metadata(storage, "estimated_wrench", f"{recorded_session.session_id}.png", png)
    context.add_output_metadata(meta)
    return stages


@dg.asset(group_name="identification",
          ins={"recorded_session": ALL_SESSIONS,
               "estimated_wrench": dg.AssetIn(metadata={"allow_missing_partitions": True})})
def contact_frames(context: dg.AssetExecutionContext, recorded_session: dict[str, SessionRef],
                   estimated_wrench: dict[str, ident.WrenchStages]) -> dict[str, ident.ContactFrame]:
    """Board frame per demonstration by SVD of firm-contact positions; pooled over demonstrations when one alone is rejected."""
    positions, forces, frames, rows = {}, {}, {}, []
    truth = None
    for sid, stages in sorted(estimated_wrench.items()):
        rec = load_recording(recorded_session[sid])
        truth = truth if truth is not None else _board_rotation(rec)
        positions[sid], forces[sid] = rec["follower.pose"][:, :3], stages.final[:, :3]
    if not positions:
        raise dg.Failure("contact_frames: no estimated_wrench partition materialized")
    try:
        pooled = ident.fit_contact_frame(np.concatenate(list(positions.values())),
                                         np.concatenate(list(forces.values())))
    except ident.ContactFrameError as err:
        pooled, pooled_reason = None, str(err)
    for sid in positions:
        try:
            frames[sid], source = ident.fit_contact_frame(positions[sid], forces[sid]), "own"
        except ident.ContactFrameError as err:
            if pooled is None:
                # No plane to express this session's axes in: its labels are all masked (compliance_labels).
                rows.append([sid, f"none: {err}; pooled: {pooled_reason}", "", 0])
                continue
            frames[sid], source = pooled, f"pooled ({err})"
        rows.append([sid, source, f"{frames[sid].planarity:.4f}", frames[sid].n_points])
    meta = {"frames": dg.MetadataValue.md(md_table(["session", "frame", "planarity", "points"], rows)),
            "sessions_without_frame": len(positions) - len(frames)}
    if pooled is not None:
        meta["pooled_planarity"] = round(pooled.planarity, 5)
        meta["pooled_normal"] = json_metadata(pooled.normal.round(4))
        if truth is not None:
            n_true = np.asarray(truth)[:, 2]
            meta["pooled_normal_error_deg"] = round(
                float(np.degrees(np.arccos(np.clip(abs(pooled.normal @ n_true), 0, 1)))), 3)
    context.add_output_metadata(meta)
    return frames


@dg.asset_check(asset=contact_frames, description="Every contact frame in use is planar enough to define a surface.")
def contact_frame_planarity(contact_frames: dict[str, ident.ContactFrame]):
    if not contact_frames:
        return dg.AssetCheckResult(passed=False, severity=dg.AssetCheckSeverity.WARN,
                                   metadata={"note": "no session has a contact frame (no firm contact recorded)"})
    worst = max(f.planarity for f in contact_frames.values())
    return dg.AssetCheckResult(passed=bool(worst <= MAX_PLANARITY),
                               metadata={"worst_planarity": worst, "threshold": MAX_PLANARITY})


MIN_TRANSLATIONAL_COVERAGE = 0.2
#: The fit clips log K to the bounds, so a kept label at a bound is a fit that wanted to leave the
#: realizable range. Above this share on a translational axis the labels are not trusted. Rotational
#: axes are reported only: demonstrations rarely load them and their labels sit at the floor (paper).
MAX_KEPT_AT_BOUND = 0.2


@dg.asset(group_name="identification", partitions_def=demonstrations_partitions, ins={"recorded_session": SAME_SESSION},
          check_specs=[
              dg.AssetCheckSpec("labels_finite_in_bounds", asset="compliance_labels",
                                description="Labels are finite and inside the realizable stiffness bounds."),
              dg.AssetCheckSpec("mask_coverage_in_contact", asset="compliance_labels",
                                description="Share of in-contact labels the identifiability mask keeps, "
                                            "per translational axis."),
          ])
def compliance_labels(context: dg.AssetExecutionContext, recorded_session: SessionRef,
                      estimated_wrench: ident.WrenchStages, contact_frames: dict[str, ident.ContactFrame],
                      free_space_noise_floor: ident.NoiseFloor, storage: ProjectStorage):
    """Masked per-axis log K (M, 6) at 30 Hz in the contact frame, by windowed regression on (e, e_dot, f)."""
    rec = load_recording(recorded_session)
    sid = recorded_session.session_id
    frame, masked_because = contact_frames.get(sid), ""
    if frame is None:
        try:  # the session's own fit, for the reason it has no frame
            frame = ident.fit_contact_frame(rec["follower.pose"][:, :3], estimated_wrench.final[:, :3])
        except ident.ContactFrameError as err:
            masked_because = f"session {sid}: no contact frame ({err.reason}); labels in base axes, all masked"
            frame = ident.ContactFrame(np.eye(3), np.zeros(3), float("nan"), np.zeros(3), 0)
    with session_errors(sid, "labels"):
        labels = ident.labels_from_recording(rec, sigma_f=free_space_noise_floor.sigma, wrench=estimated_wrench.final,
                                             contact_frame=frame)
    if masked_because:
        labels = labels.masked_out("contact_frame")
        context.log.warning(masked_because)
    phase = rec["phase"][:, 0]
    in_contact = np.isin(np.rint(phase[labels.frame_index]), (int(Phase.CONTACT), int(Phase.WIPING)))
    cov = labels.mask[in_contact].mean(0) if in_contact.any() else np.zeros(6)
    k = np.where(labels.mask, np.exp(labels.log_k), np.nan)
    png = figures.stiffness_traces(labels.t, labels.log_k, labels.mask, t_phase=rec.t, phase=phase,
                                   title=f"{recorded_session.session_id}: {recorded_session.spec.instruction}")
    yield dg.Output(labels, metadata={
        "labels": int(labels.t.shape[0]),
        "coverage_in_contact": json_metadata(cov.round(3)),
        "median_k_masked": json_metadata([None if np.all(np.isnan(c)) else round(float(np.nanmedian(c)), 2) for c in k.T]),
        "planarity": round(labels.planarity, 5) if np.isfinite(labels.planarity) else -1.0,
        "masked_because": masked_because or "per the mask terms (cond_ok, e_ok, f_ok, contact)",
        "figure": png_metadata(storage, "compliance_labels", f"{recorded_session.session_id}.png", png),
    })
    at_bound, finite = labels.at_bound(), bool(np.all(np.isfinite(labels.log_k)))
    kept = labels.mask
    frac_kept = np.array([at_bound[kept[:, i], i].mean() if kept[:, i].any() else 0.0 for i in range(6)])
    frac_all = at_bound.mean(0) if at_bound.shape[0] else np.zeros(6)
    passed = finite and bool(np.all(frac_kept[:3] <= MAX_KEPT_AT_BOUND))
    yield dg.AssetCheckResult(check_name="labels_finite_in_bounds", passed=passed, metadata={
        "finite": finite,
        "kept_at_bound_fraction": json_metadata(frac_kept.round(4)),
        "all_at_bound_fraction": json_metadata(frac_all.round(4)),
        "threshold_translational": MAX_KEPT_AT_BOUND,
        "k_min_found": float(np.exp(labels.log_k.min())) if labels.log_k.size and finite else 0.0,
        "k_max_found": float(np.exp(labels.log_k.max())) if labels.log_k.size and finite else 0.0,
        "bounds": json_metadata(labels.k_bounds)})
    yield dg.AssetCheckResult(
        check_name="mask_coverage_in_contact", passed=bool(np.all(cov[:3] >= MIN_TRANSLATIONAL_COVERAGE)),
        severity=dg.AssetCheckSeverity.WARN,
        metadata={"coverage": json_metadata(cov.round(3)), "threshold_translational": MIN_TRANSLATIONAL_COVERAGE,
                  "in_contact_labels": int(in_contact.sum())})
