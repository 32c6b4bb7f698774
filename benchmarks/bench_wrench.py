"""Wrench estimation against the simulator's truth: the dynamic estimator against the paper's.

Records a small seeded campaign on the MuJoCo rig (one static calibration, two training and two
held-out free-space sweeps, two demonstrations, four long held-out sweeps), identifies the payload,
the dynamics and friction stages and the RFF bias model exactly as the assets do, and prints per stage and axis the
in-contact RMSE against the true eraser wrench (1 kHz; 10 ms means, the rollouts' truth; and
against the truth one sample earlier, the newest force a causal observer's momentum carries) and
the held-out noise floor, the demonstrations' own free motion (the simulator's truth zero, 50 ms
after a lift-off: the floor where and how the demonstrations move), for the chosen estimator and
the paper's, then the cost of the estimator online per 1 kHz sample and its offline throughput.
Four more held-out sweeps as long as the demonstrations (never used to select a stage) give the
free-space error at the contact samples' own times since the session bias (``--long-sweeps``).

    python benchmarks/bench_wrench.py [--seed 0]

``--remove`` takes error sources out of the simulated rig (the sensor's white noise or offset drift,
the arms' inertial or friction mismatch; repeat it, or ``--remove all``): run once per source for
the estimator's error budget. With every source removed the noise floor is zero and what is left in
contact is what the causal observers cannot follow. ``--no-labels`` skips the label metrics.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

from compliance import identification as ident  # noqa: E402
from compliance.robot_model import Fr3Model  # noqa: E402
from compliance.session import SessionSpec  # noqa: E402
from hardware.fake import MemorySink  # noqa: E402
from hardware.mujoco_fr3 import MujocoRig, MujocoRigConfig  # noqa: E402
from hardware.mujoco_fr3.evaluation.rollout import SETTLE_S, settled_free  # noqa: E402
from hardware.mujoco_fr3.scene import MISMATCH_PARTS  # noqa: E402

STILL = (0, 1)
SENSOR_PARTS = ("sensor_noise", "sensor_drift")
ERROR_SOURCES = SENSOR_PARTS + MISMATCH_PARTS
AXES = ("fx", "fy", "fz", "tx", "ty", "tz")


def rig_config(remove: set[str]) -> MujocoRigConfig:
    """The benchmark's rig with the error sources in ``remove`` (names from ``ERROR_SOURCES``) taken out."""
    cfg = MujocoRigConfig(cameras=[])
    sensor = cfg.torque_sensor
    if "sensor_noise" in remove:
        sensor = dataclasses.replace(sensor, noise_std=(0.0,) * 7)
    if "sensor_drift" in remove:
        sensor = dataclasses.replace(sensor, drift_std=(0.0,) * 7)
    parts = tuple(p for p in MISMATCH_PARTS if p not in remove)
    return dataclasses.replace(cfg, torque_sensor=sensor, mismatch_parts=parts)


def record(rig, spec):
    sink = MemorySink()
    rig.record_session(spec, sink)
    return sink.to_recording()


def inputs(rec):
    hold = ident.initial_hold_mask(rec["phase"], rec.t, still_phases=STILL)
    return rec["follower.q"], rec["follower.dq"], rec["follower.tau_J"], hold


def chain(model, payload, dynamics, train, held):
    """The estimator the assets build: dynamics model, RFF on its last stage, RFF axes on held-out."""
    if dynamics is None:
        dyn = ident.WrenchDynamicsModel(config=None)
    else:
        dyn = ident.identify_wrench_dynamics(model, payload, [inputs(r) for r in train], [inputs(r) for r in held],
                                             dynamics)
    est0 = dyn.estimator(model, payload)
    q, dq, w = [], [], []
    for r in train:
        q_r, dq_r, tau_r, hold_r = inputs(r)
        st = est0.estimate(q_r, dq_r, tau_r, hold=hold_r)
        q.append(r["follower.q"])
        dq.append(r["follower.dq"])
        w.append(st.before_rff)
    rff = ident.fit_bias_model(q, dq, w)
    full = dyn.estimator(model, payload, rff, np.ones(6, bool))
    hs = [full.estimate(*inputs(r)[:3], hold=inputs(r)[3]) for r in held]
    nf = ident.noise_floor([h.without_rff for h in hs], [h.rff for h in hs])
    return dyn.estimator(model, payload, rff, nf.used_corrected), nf, dyn


def label_metrics(rig, demos, est, sigma_f, replay: bool):
    """Labels from ``est``'s wrench (None: the simulator's true eraser wrench): coverage in contact,
    fraction of masked-in labels at a bound, and of those the share whose window straddles a stroke
    reversal; label replay RMS error and mean demonstrated and replayed normal force (N)."""
    from compliance.session import Phase
    from hardware.mujoco_fr3.evaluation.replay import replay_labels

    wrenches = []
    for r in demos:
        if est is None:
            wrenches.append(r["truth.contact_wrench"])
            continue
        q, dq, tau, hold = inputs(r)
        wrenches.append(est.estimate(q, dq, tau, hold=hold).final)
    frame = ident.fit_contact_frame(np.concatenate([r["follower.pose"][:, :3] for r in demos]),
                                    np.concatenate([w[:, :3] for w in wrenches]))
    cov, at_bound, at_rev, rms, means = [], [], [], [], []
    for rec, wrench in zip(demos, wrenches):
        lab = ident.labels_from_recording(rec, sigma_f=sigma_f, wrench=wrench, contact_frame=frame)
        phase = np.rint(rec["phase"][lab.frame_index, 0])
        contact = np.isin(phase, (int(Phase.CONTACT), int(Phase.WIPING)))
        cov.append(lab.mask[contact].mean(0))
        lo, hi = np.log(lab.k_bounds[0]), np.log(lab.k_bounds[1])
        bound = (np.abs(lab.log_k - lo) < 1e-3) | (np.abs(lab.log_k - hi) < 1e-3)
        at_bound.append(np.where(lab.mask.sum(0) > 0, (bound & lab.mask).sum(0) / np.maximum(lab.mask.sum(0), 1), 0.0))
        # a stroke reversal inside a label's 300 ms window: the in-plane follower velocity changes sign
        v = np.gradient(rec["follower.pose"][:, :3] @ lab.contact_R_base[0], rec.t)
        sgn = np.sign(v)
        flips = np.concatenate([[0], np.cumsum(np.abs(np.diff(sgn)) > 0)])
        end = lab.frame_index
        straddle = flips[end] - flips[np.maximum(end - 300, 0)] > 0
        b0 = bound[:, 0] & lab.mask[:, 0]
        at_rev.append(float((b0 & straddle).sum() / max(b0.sum(), 1)))
        if replay:
            res = replay_labels(rig, rec, lab)
            rms.append(res.rms_error)
            means.append((res.mean_demo, res.mean_replay))
    return (np.mean(cov, 0), np.mean(at_bound, 0), float(np.mean(at_rev)), (float(np.mean(rms)) if rms else None),
            (np.mean(means, 0) if means else None))


def stiction_split(est, demos, v_stick: float | None = None) -> None:
    """In-contact RMSE of the final stage split by joint stiction: samples where some joint with
    Coulomb friction turns slower than the friction model's tanh width (its friction torque is
    anywhere in [-F_c, F_c], set by the constraint, not by the velocity) against samples where every
    such joint slides. If the error lives in the sticking samples, no velocity model removes it."""
    fr = est.friction
    if fr is None:
        return
    v_stick = fr.v_smooth if v_stick is None else v_stick
    big = np.abs(fr.coulomb) > 0.05  # N m
    parts = {"sliding": [], "sticking": [], "slow stage (friction) vs truth low-passed by the observer": []}
    lowpass = ident.ObserverFilter(est.dynamics.observer_gain, est.dynamics.dt)
    for rec in demos:
        q, dq, tau, hold = inputs(rec)
        truth = rec["truth.contact_wrench"]
        contact = np.linalg.norm(truth[:, :3], axis=1) > 0.5
        stages = est.estimate(q, dq, tau, hold=hold)
        final = stages.final
        err = final - truth
        stick = (np.abs(dq[:, big]) < v_stick).any(1)
        parts["sticking"].append(err[contact & stick])
        parts["sliding"].append(err[contact & ~stick])
        # the observer is a first-order filter of bandwidth K: what it can follow at best
        slow = stages.friction
        parts["slow stage (friction) vs truth low-passed by the observer"].append((slow - lowpass.filter(truth))[contact])
    n = {k: sum(len(e) for e in v) for k, v in parts.items()}
    total = n["sliding"] + n["sticking"]
    print(f"\n== chosen estimator, in contact, by joint stiction (|dq| < {v_stick:g} rad/s on a joint with "
          f"Coulomb friction > 0.05 N m)")
    print("samples       share" + "".join(f"{a:>8s}" for a in AXES))
    for k, v in parts.items():
        e = np.concatenate(v) if n[k] else np.zeros((1, 6))
        print(f"{k:13s} {n[k] / max(total, 1):5.2f}" + "".join(f"{x:8.3f}" for x in np.sqrt(np.mean(e ** 2, 0))))


def since_bias(t: np.ndarray, hold: np.ndarray) -> np.ndarray:
    """Seconds (N,) since the end of the bias hold ``hold`` (bool (N,)) at sample times ``t`` (N,) s."""
    t = np.asarray(t, dtype=float)
    return t - t[hold][-1]


def _binned_floor(c_err, c_t, f_err, f_t, edges):
    """Per time bin (contact n, contact RMS, free n, free RMS), the free-space RMS weighted by the contact
    samples per bin, the share of contact samples in bins the sweeps reach, and the contact RMS."""
    c_bin, f_bin = np.digitize(c_t, edges) - 1, np.digitize(f_t, edges) - 1
    rows, w, floor2 = [], [], []
    for b in range(int(max(c_bin.max(), f_bin.max())) + 1):
        cm, fm = c_bin == b, f_bin == b
        if not (cm.any() or fm.any()):
            continue
        rc = np.sqrt(np.mean(c_err[cm] ** 2, 0)) if cm.any() else np.full(3, np.nan)
        rf = np.sqrt(np.mean(f_err[fm] ** 2, 0)) if fm.any() else np.full(3, np.nan)
        rows.append((edges[b], int(cm.sum()), rc, int(fm.sum()), rf))
        if cm.any() and fm.any():
            w.append(cm.sum())
            floor2.append(rf ** 2)
    matched = np.sqrt(np.average(np.asarray(floor2), axis=0, weights=np.asarray(w, float)))
    return rows, matched, float(np.sum(w)) / c_t.size, np.sqrt(np.mean(c_err ** 2, 0))


def matched_floor(est, demos, sweeps, bin_s: float = 4.0) -> None:
    """In-contact error against held-out free-space error at the same time since the session bias.

    The sensor's offset drifts away from the bias taken at the hold, so a session's error grows with
    the time since it: the noise floor's 12 s sweeps sit closer to their bias than the
    demonstrations' contact does. Long held-out sweeps (never used to select a stage) binned by that
    time, each bin weighted by the contact samples in it, give the free-space error the contact
    samples would have at their own times since the bias. Printed at 1 kHz (binned) and in 10 ms
    means on both sides (the rollouts' contact unit: the truth's millisecond ringing, which no causal
    estimate follows, is averaged out there, the free-space error hardly changes)."""
    edges = np.arange(0.0, 1e3, bin_s)
    err = {"1 kHz": ([], [], [], []), "10 ms means": ([], [], [], [])}
    for rec in demos:
        q, dq, tau, hold = inputs(rec)
        truth, ts = rec["truth.contact_wrench"], since_bias(rec.t, hold)
        final = est.estimate(q, dq, tau, hold=hold).final
        for key, (e, t, x) in (("1 kHz", (final - truth, ts, truth)),
                               ("10 ms means", (mean_10ms(final) - mean_10ms(truth), mean_10ms(ts[:, None])[:, 0],
                                                mean_10ms(truth)))):
            contact = np.linalg.norm(x[:, :3], axis=1) > 0.5
            err[key][0].append(e[contact, :3])
            err[key][1].append(t[contact])
    for rec in sweeps:
        q, dq, tau, hold = inputs(rec)
        ts = since_bias(rec.t, hold)
        final = est.estimate(q, dq, tau, hold=hold).final
        for key, (f, t) in (("1 kHz", (final, ts)), ("10 ms means", (mean_10ms(final), mean_10ms(ts[:, None])[:, 0]))):
            err[key][2].append(f[t > 0, :3])
            err[key][3].append(t[t > 0])
    results = {k: _binned_floor(*(np.concatenate(x) for x in v), edges) for k, v in err.items()}
    rows = results["1 kHz"][0]
    f_max = np.concatenate(err["1 kHz"][3]).max()
    print(f"\n== in contact and on {len(sweeps)} long held-out sweeps ({f_max:.0f} s) by time since the "
          f"session bias (chosen estimator, 1 kHz, N)")
    print("seconds     contact n      fx      fy      fz   held-out n      fx      fy      fz")
    for lo, nc, rc, nf, rf in rows:
        print(f"{lo:4.0f}-{lo + bin_s:<4.0f} {nc:11d}" + "".join(f"{v:8.3f}" for v in rc)
              + f" {nf:12d}" + "".join(f"{v:8.3f}" for v in rf))
    for key, (_, matched, covered, contact) in results.items():
        print(("in contact " if key == "1 kHz" else "in 10 ms means: in contact ")
              + " ".join(f"{v:.3f}" for v in contact) + " N; held-out at the same times since the bias "
              + " ".join(f"{v:.3f}" for v in matched) + f" N ({covered:.0%} of the contact samples in bins the sweeps "
              "reach); ratio " + " ".join(f"{c / m:.2f}x" for c, m in zip(contact, matched)))


def mean_10ms(x):
    n = x.shape[0] // 10 * 10
    return x[:n].reshape(-1, 10, x.shape[1]).mean(1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--observer-gain", type=float, default=None,
                    help="momentum-observer gain K (1/s) of the chosen estimator (default: DynamicsConfig's)")
    ap.add_argument("--fast-gain", type=float, default=None,
                    help="the transient stage's fast-observer gain (1/s; 0: no transient stage; default: DynamicsConfig's)")
    ap.add_argument("--remove", action="append", default=[], choices=ERROR_SOURCES + ("all",),
                    help="take an error source out of the simulated rig (repeatable)")
    ap.add_argument("--no-labels", action="store_true", help="skip the label metrics and their replays")
    ap.add_argument("--long-sweeps", type=int, default=4,
                    help="long held-out sweeps (as long as the demonstrations) for the error by time since the "
                         "session bias (0: skip)")
    args = ap.parse_args()
    remove = set(ERROR_SOURCES) if "all" in args.remove else set(args.remove)
    t0 = time.perf_counter()
    print("simulated rig: every error source" if not remove else
          "simulated rig without: " + ", ".join(s for s in ERROR_SOURCES if s in remove))
    rig = MujocoRig(rig_config(remove))
    rig.connect()
    s = args.seed
    calib = record(rig, SessionSpec("calib", "static_calibration", seed=100 + s, cameras=False))
    train = [record(rig, SessionSpec(f"sweep-{sp}-{i}", "free_space_sweep", seed=200 + 10 * s + i, duration_s=12.0,
                                     speed=sp, cameras=False)) for i, sp in enumerate(("slow", "fast"))]
    held = [record(rig, SessionSpec(f"sweep-{sp}-{i}-heldout", "free_space_sweep", seed=300 + 10 * s + i,
                                    duration_s=12.0, speed=sp, cameras=False, held_out=True))
            for i, sp in enumerate(("slow", "fast"))]
    demos = [record(rig, SessionSpec(f"demo-{m}", "demonstration", seed=400 + 10 * s + i, operator="op0",
                                     referent="left", manner=m, duration_s=30.0, cameras=False))
             for i, m in enumerate(("firmly", "normally"))]
    # never used to select a stage: the free-space error as far from the bias as the contact is
    long_s = float(max(np.ptp(d.t) for d in demos))
    long_sweeps = [record(rig, SessionSpec(f"sweep-{('slow', 'fast')[i % 2]}-{i}-long", "free_space_sweep",
                                           seed=500 + 10 * s + i, duration_s=long_s, speed=("slow", "fast")[i % 2],
                                           cameras=False, held_out=True)) for i in range(args.long_sweeps)]
    t_rec = time.perf_counter() - t0
    model = Fr3Model(tcp_offset=rig.tcp_offset)
    poses = ident.static_pose_means_from_recording(calib)
    payload = ident.identify_payload(model, poses.q, poses.tau)
    results = {}
    kw = {} if args.observer_gain is None else {"observer_gain": args.observer_gain}
    if args.fast_gain is not None:
        kw["fast_gain"] = args.fast_gain or None
    chosen = ident.DynamicsConfig(**kw)
    print(f"chosen estimator: momentum observer, gain {chosen.observer_gain:g} /s, transient stage "
          + (f"fast gain {chosen.fast_gain:g} /s, switch-over {chosen.transient_sigmas:g} sigma" if chosen.transient
             else "off"))
    for name, dyn_cfg in (("dynamic (chosen)", chosen), ("paper (static)", None)):
        est, nf, dyn = chain(model, payload, dyn_cfg, train, held)
        err = {st: [] for st in ident.STAGES}
        err10, err_prev, free, free10 = [], [], [], []
        for rec in demos:
            q, dq, tau, hold = inputs(rec)
            stages = est.estimate(q, dq, tau, hold=hold)
            truth = rec["truth.contact_wrench"]
            contact = np.linalg.norm(truth[:, :3], axis=1) > 0.5
            for st in ident.STAGES:
                err[st].append((stages.stage(st) - truth)[contact])
            c10 = np.linalg.norm(mean_10ms(truth)[:, :3], axis=1) > 0.5
            err10.append((mean_10ms(stages.final) - mean_10ms(truth))[c10])
            # sample k's momentum carries the force up to sample k - 1 (the rig's truth at k acts from k to k + 1)
            prev = np.linalg.norm(truth[:-1, :3], axis=1) > 0.5
            err_prev.append((stages.final[1:] - truth[:-1])[prev])
            # the demonstrations' own free motion (truth zero, the observers' lift-off decay over): the
            # floor of the demonstrations' workspace and motion, which the held-out sweeps do not visit
            settled = settled_free(contact, SETTLE_S / rig.dt)
            free.append(stages.final[settled])
            free10.append(mean_10ms(stages.final)[settled[: c10.size * 10].reshape(-1, 10).all(1)])
        rmse = {st: np.sqrt(np.mean(np.concatenate(e) ** 2, 0)) for st, e in err.items()}
        rmse10 = np.sqrt(np.mean(np.concatenate(err10) ** 2, 0))
        rmse_prev = np.sqrt(np.mean(np.concatenate(err_prev) ** 2, 0))
        rms_free, rms_free10 = (np.sqrt(np.mean(np.concatenate(x) ** 2, 0)) for x in (free, free10))
        results[name] = (rmse, rmse10, nf, dyn, est)
        print(f"\n== {name}: in-contact RMSE against the true eraser wrench (N, N m), {len(demos)} demonstrations")
        print("stage         " + "".join(f"{a:>8s}" for a in AXES))
        for st in ident.STAGES:
            print(f"{st:13s} " + "".join(f"{v:8.3f}" for v in rmse[st]))
        print(f"{'final, 10 ms':13s} " + "".join(f"{v:8.3f}" for v in rmse10))
        print(f"{'final, k - 1':13s} " + "".join(f"{v:8.3f}" for v in rmse_prev)
              + "   (against the truth one sample earlier)")
        print(f"{'noise floor':13s} " + "".join(f"{v:8.3f}" for v in nf.sigma) + "   (held-out sweeps, 1 kHz)")
        print(f"{'demo free':13s} " + "".join(f"{v:8.3f}" for v in rms_free) + "   (the demonstrations out of "
              "contact, 1 kHz; in 10 ms means " + " ".join(f"{v:.3f}" for v in rms_free10[:3]) + " N)")
        if dyn.config is not None:
            print("dynamics axes " + " ".join(a for a, on in zip(AXES, dyn.stage_axes["dynamics"]) if on))
            print("friction axes " + " ".join(a for a, on in zip(AXES, dyn.stage_axes["friction"]) if on))
            if dyn.transient_scale is not None:
                print("transient axes " + " ".join(a for a, on in zip(AXES, dyn.stage_axes["transient"]) if on)
                      + f" (fast observer {dyn_cfg.fast_gain:g} /s, switch-over scale "
                      + " ".join(f"{v:.3f}" for v in dyn.transient_scale[:3]) + " N)")
            if dyn.friction_widths:
                print(f"friction tanh width {dyn.friction.v_smooth:g} rad/s of " + ", ".join(
                    f"{w:g} ({np.sqrt(np.sum(r[:3] ** 2)):.3f} N)" for w, r in dyn.friction_widths.items())
                      + " (held-out force RMS)")
            if dyn.friction_leads:
                print(f"friction lead {1e3 * dyn.friction.lead_s:g} ms of " + ", ".join(
                    f"{1e3 * t:g} ms ({np.sqrt(np.sum(r[:3] ** 2)):.3f} N)" for t, r in dyn.friction_leads.items())
                      + " (held-out force RMS)")
            print("variants (held-out RMS with friction): " + "; ".join(
                f"{k} " + " ".join(f"{v:.3f}" for v in r[:3]) for k, r in dyn.alternatives.items()))
        print("RFF axes      " + " ".join(a for a, on in zip(AXES, nf.used_corrected) if on))
    rmse, rmse10, nf, dyn, est = results["dynamic (chosen)"]
    prmse, _, pnf, _, pest = results["paper (static)"]
    stiction_split(est, demos)
    if long_sweeps:
        matched_floor(est, demos, long_sweeps)
    if not args.no_labels:
        print("\n== labels (contact frame x y z rx ry rz): coverage in contact, masked-in labels at a bound, "
              "at-bound K_x labels whose window straddles a stroke reversal, label replay RMS error")
        # the truth row (chosen noise floor): what labels from an exact estimate give, the reference to
        # approach, not a bound (an estimate's error can pass the force condition and raise coverage)
        for name, e, sig in (("paper (static)", pest, pnf.sigma), ("dynamic (chosen)", est, nf.sigma),
                             ("true wrench", None, nf.sigma)):
            cov, bound, rev, rep, (f_demo, f_rep) = label_metrics(rig, demos, e, sig, replay=True)
            print(f"{name:17s} coverage " + " ".join(f"{v:.2f}" for v in cov) + "  at bound "
                  + " ".join(f"{v:.2f}" for v in bound) + f"  reversal share {rev:.2f}  replay RMS {rep:.2f} N"
                  + f"  (mean normal force demonstrated {f_demo:.2f}, replayed {f_rep:.2f} N)")
    print("\nratios paper / chosen (final stage, in contact): " + " ".join(
        f"{a} {p / max(c, 1e-9):.2f}x" for a, p, c in zip(AXES[:3], prmse["rff"][:3], rmse["rff"][:3])))
    print("noise floor paper / chosen: " + " ".join(f"{a} {p / max(c, 1e-9):.2f}x" for a, p, c in zip(AXES[:3], pnf.sigma[:3],
                                                                                          nf.sigma[:3])))
    # cost online and offline
    rec = demos[0]
    q, dq, tau, hold = inputs(rec)
    n = min(5000, q.shape[0])
    on = est.online()
    on.update(q[0], dq[0], tau[0])  # the compiled kernel loads (or compiles) on first use
    passes = []
    for _ in range(5):  # the median pass: a busy machine slows some passes, not the estimator
        on.reset()
        t1 = time.perf_counter()
        for i in range(n):
            on.update(q[i], dq[i], tau[i])
        passes.append((time.perf_counter() - t1) / n * 1e6)
    online_us = float(np.median(passes))
    t1 = time.perf_counter()
    est.estimate(q, dq, tau, hold=hold)
    offline_s = time.perf_counter() - t1
    per_hour = offline_s / (q.shape[0] / 1000.0) * 3600.0
    print(f"\nonline: {online_us:.1f} us per 1 kHz sample, median of 5 passes of {n} samples (range "
          f"{min(passes):.1f}-{max(passes):.1f}; {online_us / 20.0:.2f}x the 20 us goal)")
    print(f"offline: {q.shape[0] / offline_s / 1000:.0f}x real time, one hour of 1 kHz data in {per_hour:.0f} s "
          f"({per_hour / 60.0:.2f}x the 60 s goal)")
    print(f"recording the campaign: {t_rec:.0f} s; total {time.perf_counter() - t0:.0f} s")
    f = rmse["rff"][:3]
    print(f"in-contact RMSE fx fy fz: {f[0]:.2f} {f[1]:.2f} {f[2]:.2f} N; noise floor: "
          f"{nf.sigma[0]:.2f} {nf.sigma[1]:.2f} {nf.sigma[2]:.2f} N")
    return 0


if __name__ == "__main__":
    sys.exit(main())
