"""Label replay: do the extracted (x_eq, K) labels reproduce the demonstrated contact force?

A demonstration recorded on the simulated bilateral rig is replayed on the follower alone (the
leader idles under a joint hold) through :class:`compliance.control.VariableImpedanceLoop`:

* ``x_eq(t)`` is the recorded leader TCP pose at every 1 kHz sample (the paper's x_eq := x_l);
* ``K(t) = exp(labels.log_k)`` in the labels' contact frame, held from each 30 Hz label to the
  next (``interpolate=False``, causal: a label is the fit of the window ending at its sample) or
  linearly interpolated in log K (``interpolate=True``). Masked-out labels are not identifiable,
  so each masked axis takes ``fill="nearest"``: the nearest valid label of that axis in time, or
  ``fill="median"``: the median valid log K of that axis over the episode. An axis with no valid
  label at all uses the log-midpoint of the labels' bounds (the fit's prior);
* the run starts from the recorded follower (and leader) posture and lasts as long as the
  recording.

The simulator's true contact wrench is recorded each cycle and its normal component (contact-frame
z) compared with the demonstrated one (``truth.contact_wrench``) over the contact phases
(``phase`` in {CONTACT, WIPING}). The rigid pad on the rigid board makes the 1 kHz contact force
impulsive (chattering between zero and tens of newtons) in both runs, so both traces are
low-passed (zero-phase Butterworth, ``lowpass_hz``, default 5 Hz: the bandwidth a 300 ms label
window can represent) before the RMS error (N) and Pearson correlation; ``lowpass_hz=None``
compares the raw traces.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from compliance.control import ImpedanceConfig, SafetyConfig, ShapingConfig, VariableImpedanceLoop
from compliance.control.rotations import pose6_from_pose7
from compliance.identification.labels import ComplianceLabels
from compliance.session import Phase
from hardware.mujoco_fr3.evaluation.simrig import LeaderHold, normal_force

__all__ = ["ReplayResult", "label_stiffness_schedule", "lowpass", "replay_labels", "compare_traces"]

CONTACT_PHASES = (int(Phase.CONTACT), int(Phase.WIPING))


@dataclass
class ReplayResult:
    """One label replay. Traces are (N,) at the recording's 1 kHz samples."""

    session_id: str
    t: np.ndarray
    """Recording time (N,) s."""
    f_demo: np.ndarray
    """Demonstrated normal force (N,) N (contact-frame z, low-passed as compared)."""
    f_replay: np.ndarray
    """Replayed normal force (N,) N (same processing)."""
    contact: np.ndarray
    """(N,) bool, the samples compared (phase CONTACT or WIPING)."""
    rms_error: float
    """RMS of f_replay - f_demo over the contact samples (N)."""
    correlation: float
    """Pearson correlation of the two traces over the contact samples."""
    mean_demo: float
    mean_replay: float
    k_schedule: np.ndarray
    """Stiffness (N, 6) commanded, contact frame (N/m x3, N m/rad x3)."""
    lowpass_hz: float | None
    fill: str
    interpolate: bool
    wall_s: float
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {"session_id": self.session_id, "rms_error_N": self.rms_error, "correlation": self.correlation,
                "mean_demo_N": self.mean_demo, "mean_replay_N": self.mean_replay, "n_contact": int(self.contact.sum()),
                "lowpass_hz": self.lowpass_hz, "fill": self.fill, "interpolate": self.interpolate, **self.extra}


def label_stiffness_schedule(labels: ComplianceLabels, n_samples: int, *, fill: str = "nearest",
                             interpolate: bool = False) -> np.ndarray:
    """Per-sample stiffness (n_samples, 6) in the contact frame from 30 Hz labels (module docstring).

    ``labels.frame_index`` (M,) are the label samples; masked-out labels are filled per axis first.
    """
    if fill not in ("nearest", "median"):
        raise ValueError(f"fill: expected 'nearest' or 'median', found {fill!r}")
    n = int(n_samples)
    idx = np.asarray(labels.frame_index, dtype=np.int64)
    log_k = np.asarray(labels.log_k, dtype=float)
    mask = np.asarray(labels.mask, dtype=bool)
    m = idx.shape[0]
    if m == 0:
        raise ValueError("labels: expected at least one label, found none")
    if log_k.shape != (m, 6) or mask.shape != (m, 6):
        raise ValueError(f"labels.log_k, labels.mask: expected ({m}, 6), found {log_k.shape}, {mask.shape}")
    if np.any(np.diff(idx) <= 0) or idx[0] < 0 or idx[-1] >= n:
        raise ValueError(f"labels.frame_index: expected strictly increasing indices in [0, {n}), found "
                         f"[{idx.min()}, {idx.max()}]")
    lo, hi = np.asarray(labels.k_bounds, dtype=float)
    prior = 0.5 * (np.log(lo) + np.log(hi))
    filled = log_k.copy()
    for a in range(6):
        valid = np.flatnonzero(mask[:, a])
        if valid.size == 0:
            filled[:, a] = prior[a]
        elif fill == "median":
            filled[~mask[:, a], a] = np.median(log_k[valid, a])
        else:
            # nearest valid label in time (ties to the earlier one)
            pos = np.searchsorted(valid, np.arange(m))
            left = valid[np.clip(pos - 1, 0, valid.size - 1)]
            right = valid[np.clip(pos, 0, valid.size - 1)]
            pick = np.where(np.abs(idx[right] - idx) < np.abs(idx - idx[left]), right, left)
            filled[:, a] = log_k[pick, a]
    s = np.arange(n)
    if interpolate:
        out = np.column_stack([np.interp(s, idx, filled[:, a]) for a in range(6)])
    else:
        j = np.clip(np.searchsorted(idx, s, side="right") - 1, 0, m - 1)
        out = filled[j]
    return np.exp(out)


def lowpass(x: np.ndarray, cutoff_hz: float | None, fs: float) -> np.ndarray:
    """Zero-phase 2nd-order Butterworth low-pass of ``x`` (N,) at ``cutoff_hz`` (None: unchanged)."""
    x = np.asarray(x, dtype=float)
    if cutoff_hz is None:
        return x.copy()
    if not 0 < cutoff_hz < fs / 2:
        raise ValueError(f"lowpass_hz: expected in (0, {fs / 2}) Hz, found {cutoff_hz}")
    from scipy.signal import butter, sosfiltfilt

    return sosfiltfilt(butter(2, cutoff_hz, fs=fs, output="sos"), x)


def compare_traces(a: np.ndarray, b: np.ndarray, sel: np.ndarray) -> tuple[float, float]:
    """(RMS of b - a, Pearson correlation) over the samples ``sel`` (bool (N,))."""
    sel = np.asarray(sel, dtype=bool)
    if sel.sum() < 3:
        raise ValueError(f"sel: expected at least 3 samples to compare, found {int(sel.sum())}")
    x, y = np.asarray(a, float)[sel], np.asarray(b, float)[sel]
    rms = float(np.sqrt(np.mean((y - x) ** 2)))
    sx, sy = x.std(), y.std()
    corr = float(np.mean((x - x.mean()) * (y - y.mean())) / (sx * sy)) if sx > 0 and sy > 0 else float("nan")
    return rms, corr


def replay_labels(rig, recording, labels: ComplianceLabels, *, fill: str = "nearest", interpolate: bool = False,
                  lowpass_hz: float | None = 5.0, impedance: ImpedanceConfig | None = None,
                  shaping: ShapingConfig | None = None, safety: SafetyConfig | None = None,
                  stiffness_mode: str = "full", seed: int = 0, equilibrium_velocity: bool = True) -> ReplayResult:
    """Replay ``labels`` of demonstration ``recording`` on the connected simulated ``rig`` (module docstring).

    ``recording`` a demonstration :class:`compliance.session.SessionRecording` with the channels
    ``leader.pose``, ``leader.q``, ``leader.dq``, ``follower.q``, ``phase`` and ``truth.contact_wrench``.
    ``impedance`` defaults to the controller defaults with the nullspace posture pinned at the
    recorded start posture; ``shaping`` defaults to the paper's rate limit and tank (unlogged).
    ``seed`` seeds the rig's torque-sensor noise (it does not affect the follower's physics).
    ``equilibrium_velocity``: the controller damps the velocity error against the leader's recorded
    TCP twist ``J(q_l) dq_l`` (the paper's law); False damps the follower's velocity alone.
    ``stiffness_mode="full"`` (default) sends ``R diag(k) R^T``: the board is 45 degrees from the
    base axes and the labels are strongly anisotropic, so the diagonal-only approximation
    (``"diagonal"``, reported as ``dropped_fraction``) loses much of the normal stiffness.
    """
    for name in ("leader.pose", "leader.q", "leader.dq", "follower.q", "phase", "truth.contact_wrench"):
        recording[name]  # raises a KeyError naming the missing channel
    n = recording.n_samples
    fs = 1.0 / float(np.median(np.diff(recording.t)))
    if abs(fs * rig.dt - 1.0) > 1e-3:
        raise ValueError(f"recording: sampled at {fs:.1f} Hz, the rig steps at {1.0 / rig.dt:.1f} Hz")
    K = label_stiffness_schedule(labels, n, fill=fill, interpolate=interpolate)
    x_eq = pose6_from_pose7(recording["leader.pose"])
    xd_eq = None
    if equilibrium_velocity:
        q_l, dq_l = recording["leader.q"], recording["leader.dq"]
        xd_eq = np.stack([rig.fr3.tcp_jacobian(q_l[k]) @ dq_l[k] for k in range(n)])
    contact_R_base = np.asarray(labels.contact_R_base, dtype=float)
    q_l0 = recording["leader.q"][0]
    q_f0 = recording["follower.q"][0]
    imp = impedance if impedance is not None else ImpedanceConfig(q_null=q_f0.copy())
    shp = shaping if shaping is not None else ShapingConfig(record=False)
    loop = VariableImpedanceLoop(rig.fr3, imp, shp, safety, stiffness_mode=stiffness_mode)
    rig.reset_posture(q_l0, q_f0, seed=seed)
    loop.reset(q_f0, k0=K[0], base_R_contact=contact_R_base.T, x_eq=x_eq[0])
    hold = LeaderHold(q_l0)
    f_true = np.empty((n, 6))
    wall0 = time.perf_counter()
    n_refused = 0
    dropped = 0.0
    for k in range(n):
        s = rig.read_state()
        f = s.follower
        tau = loop.step(f.q, f.dq, x_eq[k], K[k], xd_eq=None if xd_eq is None else xd_eq[k])
        n_refused += not loop.last.gate.accepted
        dropped += loop.last.dropped_fraction
        rig.send_torques(hold.torque(s.leader.q, s.leader.dq), tau)
        rig.step()
        f_true[k] = rig.true_contact_wrench()  # the acceleration-stage sensor of the cycle just run
    wall = time.perf_counter() - wall0
    phase = np.rint(recording["phase"][:, 0]).astype(int)
    contact = np.isin(phase, CONTACT_PHASES)
    fd = lowpass(normal_force(recording["truth.contact_wrench"], contact_R_base), lowpass_hz, fs)
    fr = lowpass(normal_force(f_true, contact_R_base), lowpass_hz, fs)
    rms, corr = compare_traces(fd, fr, contact)
    return ReplayResult(
        session_id=recording.spec.session_id, t=np.asarray(recording.t, float).copy(), f_demo=fd, f_replay=fr,
        contact=contact, rms_error=rms, correlation=corr, mean_demo=float(fd[contact].mean()),
        mean_replay=float(fr[contact].mean()), k_schedule=K, lowpass_hz=lowpass_hz, fill=fill,
        interpolate=interpolate, wall_s=wall,
        extra={"realtime_factor": n * rig.dt / wall if wall > 0 else float("inf"), "targets_refused": int(n_refused),
               "dropped_fraction_mean": dropped / n, "stiffness_mode": stiffness_mode,
               "peak_replay_N": float(fr[contact].max()), "peak_demo_N": float(fd[contact].max())},
    )
