"""Controller validation: the sinusoidal stiffness probe on the simulated follower.

:func:`run_stiffness_probe` checks that the variable-impedance controller realizes the stiffness it
is commanded, on all six axes at once:

1. the follower starts at rest in free space in front of the board (default the rig's sweep
   centre, 20 cm off the board), the leader idles under a joint hold;
2. the commanded stiffness varies sinusoidally in log space between ``k_lo`` and ``k_hi``,
   ``log k(t) = m - a cos(2 pi t / period_s)`` (``m``, ``a`` the log-midpoint and half-range), so
   it starts at ``k_lo``; it goes through :class:`~compliance.control.VariableImpedanceLoop` with
   the identity contact frame (base axes) and ``x_eq`` held at the start TCP pose, so the safety
   gate, the log-space rate limit (3 /s), the clamp and the energy tank all act on it;
3. a known wrench is applied at the follower TCP through MuJoCo's ``xfrc_applied`` (moved to the
   body's CoM point as the rig does for the pad friction; restored afterwards):
   ``w_i(t) = A_i r(t) sin(2 pi t / force_period_s + i pi / 3)``, ``A = [probe_force, probe_torque]``,
   ``r`` a 0.5 s ramp-in; the axes are phase-shifted so they are never all near zero together;
4. the realized stiffness per axis is the windowed least squares through the origin of the applied
   wrench against the deflection it causes, ``k_hat = sum(w d) / sum(d^2)`` over ``window_s``
   centred windows, with ``d = x - x_eq`` (position and ``log(R R_eq^T)``, base frame, from the
   simulator's true TCP pose, zeroed at the resting start). The spring pushes back with
   ``K (x_eq - x) = -w`` at equilibrium, so ``d = w / k``. A window counts only if its RMS wrench
   reaches ``min_excitation`` of the amplitude and the estimate is positive;
5. the reference each estimate is compared with is what the same estimator returns for an ideal
   spring carrying the APPLIED stiffness over the window, ``d = w / k_applied(t)``:
   ``k_ref = sum(w^2 / k) / sum(w^2 / k^2)`` (a weighted harmonic mean of the applied k).

Quasi-static limits (the estimator ignores inertia and damping): with ``D = 2 sqrt(K)`` the
closed-loop spring-damper lags by ``tau = D / K = 2 / sqrt(k)`` s, 0.2 s at 100 N/m but 0.7 s at
8 N m/rad, and the task-space inertia (a few kg at the TCP) lowers the apparent k by
``m omega^2`` at the probe frequency. The defaults (8 s force period, 10 s stiffness period, 1 s
windows) keep both small on the translational axes; the rotational axes at their soft end are not
quasi-static at any probe that fits in 20 s, and on the default rig the joint friction of the
model mismatch (Coulomb losses, no friction compensation in the controller) adds stiffness the
controller does not command. The summary reports these axes as measured.

Recorded at ``record_hz`` (100 Hz): commanded k (6), applied k after shaping (6), realized k
estimate (6, NaN where not identifiable), its reference, applied wrench, deflection, tank energy
and tank vetoes (any in the record period).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from compliance.control import ImpedanceConfig, SafetyConfig, ShapingConfig, VariableImpedanceLoop
from hardware.mujoco_fr3.evaluation.simrig import LeaderHold

__all__ = ["AXES", "ProbeResult", "run_stiffness_probe", "probe_table", "summarize_probe", "windowed_stiffness"]

AXES = ("x", "y", "z", "rx", "ry", "rz")
_UNITS = ("N/m", "N/m", "N/m", "N m/rad", "N m/rad", "N m/rad")


@dataclass
class ProbeResult:
    """One stiffness probe. Traces are (M,) or (M, 6) at ``record_hz``; axes base x, y, z, rx, ry, rz."""

    t: np.ndarray
    """Time (M,) s since the probe started."""
    k_commanded: np.ndarray
    """Stiffness sent to the loop (M, 6) [N/m x3, N m/rad x3]."""
    k_applied: np.ndarray
    """Stiffness after the safety gate, rate limit, clamp and tank (M, 6)."""
    k_realized: np.ndarray
    """Windowed least-squares estimate w / d (M, 6); NaN where the window is not identifiable."""
    k_reference: np.ndarray
    """What the estimator returns for an ideal spring with the applied k over the same window (M, 6)."""
    tank_energy: np.ndarray
    """Energy tank (M,) J."""
    vetoed: np.ndarray
    """(M, 6) bool: the tank refused an increase on that axis within the record period."""
    wrench: np.ndarray
    """Applied external wrench at the TCP (M, 6) N, N m, base frame."""
    deflection: np.ndarray
    """TCP deflection x - x_eq (M, 6) m, rad, base frame."""
    summary: dict[str, dict]
    """Per axis name: median_ratio, log_correlation, rms_log_error, coverage, ... (:func:`summarize_probe`)."""
    figures: dict[str, bytes] = field(default_factory=dict)
    """PNG bytes: "stiffness" (per-axis traces, log scale) and "tank" (energy trace)."""
    info: dict = field(default_factory=dict)
    """Settings and run diagnostics (max log-rate of the applied k at 1 kHz, vetoes, deflection, timing)."""


def _vec(v, n: int, name: str, positive: bool = True) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape == ():
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"{name}: expected a scalar or shape ({n},), found {a.shape}")
    if not np.all(np.isfinite(a)) or (positive and np.any(a <= 0)):
        raise ValueError(f"{name}: expected finite{' positive' if positive else ''} values, found {a}")
    return a


def _positive(v, name: str) -> float:
    x = float(v)
    if not (x > 0 and math.isfinite(x)):
        raise ValueError(f"{name}: expected a finite value > 0, found {v!r}")
    return x


def summarize_probe(k_realized: np.ndarray, k_reference: np.ndarray) -> dict[str, dict]:
    """Per-axis agreement of realized (M, 6) with reference (M, 6) stiffness over the valid samples.

    ``median_ratio`` median of realized / reference; ``log_correlation`` Pearson correlation of
    log realized with log reference (NaN with fewer than 3 samples or a constant trace);
    ``rms_log_error`` RMS of log(realized / reference); ``coverage`` fraction of samples with an
    estimate; ``n_valid``.
    """
    kr = np.asarray(k_realized, dtype=float)
    ka = np.asarray(k_reference, dtype=float)
    if kr.ndim != 2 or kr.shape[1] != 6 or ka.shape != kr.shape:
        raise ValueError(f"k_realized, k_reference: expected equal shapes (M, 6), found {kr.shape}, {ka.shape}")
    out = {}
    for i, name in enumerate(AXES):
        ok = np.isfinite(kr[:, i]) & np.isfinite(ka[:, i]) & (kr[:, i] > 0) & (ka[:, i] > 0)
        lr, la = np.log(kr[ok, i]), np.log(ka[ok, i])
        err = lr - la
        n = int(ok.sum())
        corr = float("nan")
        if n >= 3 and lr.std() > 0 and la.std() > 0:
            corr = float(np.corrcoef(lr, la)[0, 1])
        out[name] = {
            "unit": _UNITS[i],
            "n_valid": n,
            "coverage": n / kr.shape[0] if kr.shape[0] else 0.0,
            "median_ratio": float(np.exp(np.median(err))) if n else float("nan"),
            "log_correlation": corr,
            "rms_log_error": float(np.sqrt(np.mean(err**2))) if n else float("nan"),
            "reference_min": float(np.exp(la.min())) if n else float("nan"),
            "reference_max": float(np.exp(la.max())) if n else float("nan"),
        }
    return out



def windowed_stiffness(wrench: np.ndarray, deflection: np.ndarray, k_applied: np.ndarray, centers: np.ndarray,
                       half_width: int, amplitude: np.ndarray, min_excitation: float = 0.5,
                       first: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis least squares through the origin over centred windows (module docstring, steps 4-5).

    Args:
        wrench, deflection, k_applied: (N, 6) samples of the applied wrench, the deflection
            ``x - x_eq`` and the applied stiffness (> 0).
        centers: (M,) sample indices of the window centres; a window is ``[c - half_width, c + half_width)``.
        amplitude: (6,) wrench amplitude; a window needs RMS wrench >= ``min_excitation * amplitude``.
        first: windows starting before this sample (e.g. the ramp-in) or running past the end are NaN.

    Returns:
        ``(k_realized, k_reference)`` (M, 6): ``sum(w d) / sum(d^2)`` (NaN where not identifiable
        or not positive) and ``sum(w^2 / k) / sum(w^2 / k^2)``, the estimate for ``d = w / k``.
    """
    w = np.asarray(wrench, dtype=float)
    dfl = np.asarray(deflection, dtype=float)
    ka = np.asarray(k_applied, dtype=float)
    n = w.shape[0]
    if w.ndim != 2 or w.shape[1] != 6 or dfl.shape != w.shape or ka.shape != w.shape:
        raise ValueError(f"wrench, deflection, k_applied: expected equal shapes (N, 6), found {w.shape}, "
                         f"{dfl.shape}, {ka.shape}")
    if not np.all(ka > 0):
        raise ValueError("k_applied: expected positive stiffnesses")
    if int(half_width) < 1:
        raise ValueError(f"half_width: expected >= 1 sample, found {half_width}")
    amp = _vec(amplitude, 6, "amplitude")
    c = np.asarray(centers, dtype=np.int64)

    def csum(a: np.ndarray) -> np.ndarray:
        return np.concatenate([np.zeros((1, 6)), np.cumsum(a, axis=0)])

    S_wd, S_dd, S_ww = csum(w * dfl), csum(dfl * dfl), csum(w * w)
    S_k1, S_k2 = csum(w * w / ka), csum(w * w / (ka * ka))
    a0, a1 = c - int(half_width), c + int(half_width)
    inside = (a0 >= int(first)) & (a0 >= 0) & (a1 <= n)
    a0c, a1c = np.clip(a0, 0, n), np.clip(a1, 0, n)
    cnt = np.maximum(a1c - a0c, 1)[:, None]
    sum_wd, sum_dd = S_wd[a1c] - S_wd[a0c], S_dd[a1c] - S_dd[a0c]
    rms_w = np.sqrt(np.maximum(S_ww[a1c] - S_ww[a0c], 0.0) / cnt)
    sk1, sk2 = S_k1[a1c] - S_k1[a0c], S_k2[a1c] - S_k2[a0c]
    with np.errstate(divide="ignore", invalid="ignore"):
        k_hat = sum_wd / sum_dd
        k_ref = sk1 / sk2
    usable = inside[:, None] & (rms_w >= float(min_excitation) * amp[None, :]) & (sk2 > 0)
    valid = usable & np.isfinite(k_hat) & (k_hat > 0) & (sum_dd > 0)
    return np.where(valid, k_hat, np.nan), np.where(usable, k_ref, np.nan)


def run_stiffness_probe(
    rig,
    *,
    duration_s: float = 20.0,
    k_lo=(100.0, 100.0, 100.0, 8.0, 8.0, 8.0),
    k_hi=(1000.0, 1000.0, 1000.0, 60.0, 60.0, 60.0),
    period_s: float = 10.0,
    probe_force=(4.0, 4.0, 4.0),
    probe_torque=(0.3, 0.3, 0.3),
    force_period_s: float = 8.0,
    window_s: float = 1.0,
    min_excitation: float = 0.5,
    record_hz: float = 100.0,
    stiffness_mode: str = "full",
    q_start: np.ndarray | None = None,
    impedance: ImpedanceConfig | None = None,
    shaping: ShapingConfig | None = None,
    seed: int = 0,
    figures: bool = True,
) -> ProbeResult:
    """Run the stiffness probe on a connected :class:`hardware.rig.SimulatedRig` (module docstring).

    Args:
        duration_s: probe length (s).
        k_lo, k_hi: (6,) ends of the commanded log-sinusoid [N/m x3, N m/rad x3], ``k_lo <= k_hi``.
        period_s: period of the commanded stiffness (s).
        probe_force, probe_torque: (3,) amplitudes of the applied force (N) and torque (N m).
        force_period_s: period of the applied wrench sinusoids (s).
        window_s: least-squares window (s), centred on each record sample.
        min_excitation: a window needs an RMS wrench of at least this fraction of the amplitude.
        record_hz: rate of the returned traces (Hz), a divisor of the 1 kHz control rate.
        stiffness_mode: passed to :class:`VariableImpedanceLoop` (identical here: base-frame axes).
        q_start: follower start posture (7,) rad (default ``rig.postures.sweep_center``, off the board).
        impedance: controller settings (default: defaults with the nullspace posture at ``q_start``).
        shaping: stiffness shaping (default: the paper's rate limit 3 /s, bounds, tank E0 1 J, Emax 5 J).
        seed: torque-sensor noise seed of the rig (the probe itself is deterministic).
        figures: render the PNG figures.

    Raises:
        RuntimeError: if the follower touches anything (the probe must run in free space).
    """
    duration = _positive(duration_s, "duration_s")
    lo = _vec(k_lo, 6, "k_lo")
    hi = _vec(k_hi, 6, "k_hi")
    if np.any(lo > hi):
        raise ValueError(f"k_lo: expected <= k_hi elementwise, found k_lo={lo}, k_hi={hi}")
    period = _positive(period_s, "period_s")
    amp = np.concatenate([_vec(probe_force, 3, "probe_force"), _vec(probe_torque, 3, "probe_torque")])
    f_period = _positive(force_period_s, "force_period_s")
    window = _positive(window_s, "window_s")
    if not 0.0 <= float(min_excitation) < 1.0:
        raise ValueError(f"min_excitation: expected in [0, 1), found {min_excitation!r}")
    dt = rig.dt
    every = int(round(1.0 / (_positive(record_hz, "record_hz") * dt)))
    if every < 1 or abs(every * dt * record_hz - 1.0) > 1e-6:
        raise ValueError(f"record_hz: expected a divisor of the {1.0 / dt:.0f} Hz control rate, found {record_hz}")
    n = int(round(duration / dt))
    w_half = int(round(0.5 * window / dt))
    if n < 2 * w_half + every:
        raise ValueError(f"duration_s: expected at least one window ({window} s) of data, found {duration} s")

    q0 = np.array(rig.postures.sweep_center if q_start is None else q_start, dtype=float)
    if q0.shape != (7,) or not np.all(np.isfinite(q0)):
        raise ValueError(f"q_start: expected 7 finite joint positions (rad), found {q_start!r}")
    q_leader = rig.postures.start.copy()
    imp = impedance if impedance is not None else ImpedanceConfig(q_null=q0.copy())
    shp = shaping if shaping is not None else ShapingConfig(record=False)
    loop = VariableImpedanceLoop(rig.fr3, imp, shp, SafetyConfig(), stiffness_mode=stiffness_mode)
    rig.reset_posture(q_leader, q0, seed=int(seed))
    s0 = rig.read_state()
    x_eq = loop.controller.current_pose(s0.follower.q)
    log_mid = 0.5 * (np.log(lo) + np.log(hi))
    log_amp = 0.5 * (np.log(hi) - np.log(lo))
    loop.reset(s0.follower.q, k0=lo, x_eq=x_eq)
    hold = LeaderHold(q_leader)

    R_eq = pin.exp3(x_eq[3:])
    # Rest deflection: the simulator's TCP against the nominal model's at the start (kinematics only).
    p_tcp, R_tcp = rig.follower_tcp_frame()
    p_rest = p_tcp - x_eq[:3]
    r_rest = pin.log3(R_tcp @ R_eq.T)

    t = np.arange(n) * dt
    k_cmd = np.exp(log_mid[None, :] - log_amp[None, :] * np.cos(2.0 * np.pi * t / period)[:, None])
    phase = 2.0 * np.pi * t[:, None] / f_period + (np.pi / 3.0) * np.arange(6)[None, :]
    wrench = amp[None, :] * np.minimum(t / 0.5, 1.0)[:, None] * np.sin(phase)

    k_app = np.empty((n, 6))
    defl = np.empty((n, 6))
    energy = np.empty(n)
    vetoed = np.zeros((n, 6), dtype=bool)
    wall0 = time.perf_counter()
    try:
        for k in range(n):
            s = rig.read_state()
            f = s.follower
            tau = loop.step(f.q, f.dq, x_eq, k_cmd[k])
            last = loop.last
            k_app[k] = last.k_applied
            energy[k] = loop.shaper.energy
            if loop.shaper.last is not None:
                vetoed[k] = loop.shaper.last.vetoed
            # deflection of state k (the pose the controller just read)
            p_tcp, R_tcp = rig.follower_tcp_frame()
            defl[k, :3] = p_tcp - x_eq[:3] - p_rest
            defl[k, 3:] = pin.log3(R_tcp @ R_eq.T) - r_rest
            rig.send_torques(hold.torque(s.leader.q, s.leader.dq), tau)
            rig.apply_tcp_wrench(wrench[k])
            rig.step()
            c = rig.true_contact_wrench()
            cn = float(np.sqrt(c[:3] @ c[:3]))
            if cn > 0.0:
                raise RuntimeError(
                    f"stiffness probe: the follower touched the scene at t={k * dt:.3f} s ({cn:.2f} N); "
                    "start it further from the board or probe with a smaller wrench"
                )
    finally:
        rig.apply_tcp_wrench(np.zeros(6))
    wall = time.perf_counter() - wall0

    idx = np.arange(0, n, every)
    k_realized, k_reference = windowed_stiffness(wrench, defl, k_app, idx, w_half, amp, min_excitation,
                                                 first=int(round(0.5 / dt)))

    veto_rec = np.zeros((idx.size, 6), dtype=bool)
    for j, i0 in enumerate(idx):
        veto_rec[j] = vetoed[i0 : i0 + every].any(axis=0)
    log_rate = np.abs(np.diff(np.log(k_app), axis=0)) / dt
    summary = summarize_probe(k_realized, k_reference)
    info = {
        "duration_s": duration, "period_s": period, "force_period_s": f_period, "window_s": window,
        "min_excitation": float(min_excitation), "record_hz": float(record_hz), "stiffness_mode": stiffness_mode,
        "k_lo": lo.tolist(), "k_hi": hi.tolist(), "amplitude": amp.tolist(),
        "gamma_per_s": shp.gamma if shp.gamma is None or np.ndim(shp.gamma) == 0 else list(np.asarray(shp.gamma)),
        "max_log_rate_per_s": log_rate.max(axis=0).tolist() if n > 1 else [0.0] * 6,
        "k_applied_min": k_app.min(axis=0).tolist(), "k_applied_max": k_app.max(axis=0).tolist(),
        "tank_min_J": float(energy.min()), "tank_max_J": float(energy.max()),
        "n_veto_cycles": int(vetoed.any(axis=1).sum()),
        "max_abs_deflection": np.abs(defl).max(axis=0).tolist(),
        "wall_s": wall, "realtime_factor": n * dt / wall if wall > 0 else float("inf"),
        "model_mismatch": bool(getattr(rig.config, "model_mismatch", True)),
        "seed": int(seed),
    }
    res = ProbeResult(
        t=t[idx].copy(), k_commanded=k_cmd[idx].copy(), k_applied=k_app[idx].copy(), k_realized=k_realized,
        k_reference=k_reference, tank_energy=energy[idx].copy(), vetoed=veto_rec, wrench=wrench[idx].copy(),
        deflection=defl[idx].copy(), summary=summary, info=info,
    )
    if figures:
        from compliance.evaluation.figures import probe_stiffness_traces, tank_energy_trace

        res.figures = {
            "stiffness": probe_stiffness_traces(res.t, res.k_commanded, res.k_applied, res.k_realized,
                                                title=f"stiffness probe ({duration:.0f} s): commanded vs applied vs realized"),
            "tank": tank_energy_trace(res.t, res.tank_energy, res.vetoed,
                                      e_max=float(shp.tank_max) if shp.tank else None),
        }
    return res


def probe_table(result: ProbeResult):
    """Per-axis summary of a probe as a pandas DataFrame (index: axis name)."""
    import pandas as pd

    rows = []
    for i, name in enumerate(AXES):
        s = result.summary[name]
        rows.append({
            "axis": name,
            "unit": s["unit"],
            "applied_min": float(np.min(result.k_applied[:, i])),
            "applied_max": float(np.max(result.k_applied[:, i])),
            "median_ratio": s["median_ratio"],
            "log_correlation": s["log_correlation"],
            "rms_log_error": s["rms_log_error"],
            "coverage": s["coverage"],
            "n_valid": s["n_valid"],
        })
    return pd.DataFrame(rows).set_index("axis")
