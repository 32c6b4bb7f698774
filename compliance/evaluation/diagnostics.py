"""Closed-loop pose diagnostics of a rollout: does the policy reach the board, press, and stroke?

A rollout that removes no ink can fail in different ways: the arm never leaves the start pose, it
reaches the board but hovers (its equilibrium not beyond the surface, so no force), or it presses
without stroking: the equilibrium sits on the TCP in the plane (no lead, so the pad's sliding
friction, mu times the normal force, is never overcome) and the TCP stands still. These figures tell them
apart from the TCP and commanded-equilibrium positions and the contact frame fitted on the
demonstrations (:class:`~compliance.identification.ContactFrame`), so they apply to real arms too.
"""

from __future__ import annotations

import numpy as np

__all__ = ["board_plane_path", "closed_loop_pose", "recording_pose", "NEAR_BOARD_M", "STALL_SPEED_M_S",
           "SPEED_WINDOW_S"]

#: TCP within this distance of the board plane (m) counts as "at the board".
NEAR_BOARD_M = 0.01
#: In-plane TCP speed (m/s) below which a sample at the board counts as standing still.
STALL_SPEED_M_S = 0.01
#: Window (s) over which the in-plane speed is taken (a displacement over it, not a derivative of samples).
SPEED_WINDOW_S = 0.05


def closed_loop_pose(t: np.ndarray, policy: np.ndarray, tcp: np.ndarray, x_eq: np.ndarray,
                     contact_R_base: np.ndarray, origin: np.ndarray, *, near_m: float = NEAR_BOARD_M,
                     trace_hz: float = 20.0, k_applied: np.ndarray | None = None) -> dict:
    """Pose figures of one rollout's policy phase.

    Args:
        t: (N,) s; policy: (N,) bool, the policy phase; tcp, x_eq: (N, 3) m, base frame (measured TCP
            position and the commanded equilibrium's position).
        contact_R_base: (3, 3) rows the contact axes (x, y in the plane, z the normal) in base
            coordinates; origin: (3,) m a point of the contact plane (the TCP in firm contact).
        k_applied: optional (N, 6) stiffness applied per sample, contact frame [N/m x3, N m/rad x3].

    Returns a dict: ``near_board_frac`` (fraction of the policy phase with the TCP within ``near_m``
    of the plane), ``min_distance_cm``, ``x_eq_depth_mm`` (median depth of the equilibrium beyond
    the plane while at the board: what makes the force; NaN if never at the board),
    ``stroke_span_cm`` (largest 5-95 % in-plane extent of the TCP while at the board),
    ``end_from_start_cm`` (TCP displacement from the start of the phase to its end),
    ``inplane_lead_cm`` (median in-plane distance of the equilibrium from the TCP while at the
    board: the lead that drags the pad), ``inplane_speed_cm_s`` (median in-plane TCP speed while at
    the board, over :data:`SPEED_WINDOW_S`), ``stalled_frac`` (fraction of the at-board time with
    that speed below :data:`STALL_SPEED_M_S`), ``board_k_x`` (with ``k_applied``: geometric mean of the
    applied K_x while at the board, N/m; the paper's commanded K_x averages every executed step, the
    approach in free space included), and
    ``trace_t`` / ``trace_distance_cm``: the TCP's distance to the plane at ``trace_hz``;
    ``trace_plane_cm`` (M, 2): the TCP's in-plane position (contact x, y from ``origin``, cm) at the
    board, at ``trace_hz`` (:func:`board_plane_path`). The normal is oriented so that the start of
    the phase is on the positive side (off the board).
    """
    t = np.asarray(t, float)
    sel = np.asarray(policy, bool)
    tcp = np.asarray(tcp, float)
    x_eq = np.asarray(x_eq, float)
    if tcp.shape != (t.size, 3) or x_eq.shape != (t.size, 3) or sel.shape != t.shape:
        raise ValueError(f"closed_loop_pose: expected t (N,), policy (N,), tcp and x_eq (N, 3); found {t.shape}, "
                         f"{sel.shape}, {tcp.shape}, {x_eq.shape}")
    nan = float("nan")
    if not sel.any():
        return {"near_board_frac": 0.0, "min_distance_cm": nan, "x_eq_depth_mm": nan, "stroke_span_cm": nan,
                "end_from_start_cm": nan, "inplane_lead_cm": nan, "inplane_speed_cm_s": nan, "stalled_frac": nan,
                **({"board_k_x": nan} if k_applied is not None else {}),
                "trace_t": np.zeros(0), "trace_distance_cm": np.zeros(0), "trace_plane_cm": np.zeros((0, 2))}
    R = np.asarray(contact_R_base, float)
    rel, rel_eq = tcp[sel] - origin, x_eq[sel] - origin
    n = R[2] if rel[0] @ R[2] >= 0 else -R[2]
    dist = rel @ n
    near = dist < near_m
    out = {"near_board_frac": float(near.mean()), "min_distance_cm": float(100 * dist.min()),
           "end_from_start_cm": float(100 * np.linalg.norm(tcp[sel][-1] - tcp[sel][0]))}
    ts = t[sel]
    if near.any():
        out["x_eq_depth_mm"] = float(1000 * np.median(-(rel_eq[near] @ n)))
        plane_all = rel @ R[:2].T
        plane = plane_all[near]
        out["stroke_span_cm"] = float(100 * np.max(np.percentile(plane, 95, axis=0) - np.percentile(plane, 5, axis=0)))
        out["inplane_lead_cm"] = float(100 * np.median(np.linalg.norm((rel_eq[near] - rel[near]) @ R[:2].T, axis=1)))
        # speed over a window centred on each sample (clipped at the phase ends)
        half = 0.5 * SPEED_WINDOW_S
        lo = np.searchsorted(ts, ts - half)
        hi = np.minimum(np.searchsorted(ts, ts + half, side="right") - 1, ts.size - 1)
        dt = ts[hi] - ts[lo]
        with np.errstate(invalid="ignore", divide="ignore"):
            speed = np.linalg.norm(plane_all[hi] - plane_all[lo], axis=1) / dt
        ok = near & (dt > 0)
        out["inplane_speed_cm_s"] = float(100 * np.median(speed[ok])) if ok.any() else nan
        out["stalled_frac"] = float(np.mean(speed[ok] < STALL_SPEED_M_S)) if ok.any() else nan
        if k_applied is not None:
            out["board_k_x"] = float(np.exp(np.mean(np.log(np.asarray(k_applied, float)[sel][near, 0]))))
    else:
        out["x_eq_depth_mm"] = out["stroke_span_cm"] = nan
        out["inplane_lead_cm"] = out["inplane_speed_cm_s"] = out["stalled_frac"] = nan
        if k_applied is not None:
            out["board_k_x"] = nan
    step = _trace_step(ts, trace_hz)
    out["trace_t"] = ts[::step] - ts[0]
    out["trace_distance_cm"] = 100 * dist[::step]
    out["trace_plane_cm"] = board_plane_path(ts, tcp[sel], R, origin, near_m=near_m, trace_hz=trace_hz)
    return out


def board_plane_path(t: np.ndarray, tcp: np.ndarray, contact_R_base: np.ndarray, origin: np.ndarray, *,
                     near_m: float = NEAR_BOARD_M, trace_hz: float = 20.0) -> np.ndarray:
    """The in-plane TCP position (M, 2) cm (contact x, y from ``origin``) at the samples, ``trace_hz``
    apart, where the TCP (N, 3) m is within ``near_m`` of the contact plane: where a demonstration or a
    rollout wiped. ``t`` (N,) s; the off-board side is the one of the first sample, as in
    :func:`closed_loop_pose`."""
    t = np.asarray(t, float)
    tcp = np.asarray(tcp, float)
    if tcp.shape != (t.size, 3) or t.size == 0:
        raise ValueError(f"board_plane_path: expected t (N > 0,) and tcp (N, 3), found {t.shape}, {tcp.shape}")
    R = np.asarray(contact_R_base, float)
    rel = tcp - np.asarray(origin, float)
    n = R[2] if rel[0] @ R[2] >= 0 else -R[2]
    rel = rel[::_trace_step(t, trace_hz)]
    return 100 * (rel @ R[:2].T)[rel @ n < near_m]


def _trace_step(t: np.ndarray, trace_hz: float) -> int:
    """Every how many samples of ``t`` (N,) s a trace at ``trace_hz`` takes one."""
    return max(1, int(round(1.0 / (trace_hz * max(np.median(np.diff(t)) if t.size > 1 else 1.0, 1e-9)))))


def recording_pose(rec, frame) -> dict | None:
    """:func:`closed_loop_pose` of a rollout recording (:class:`~compliance.session.SessionRecording`)
    in ``frame`` (``contact_R_base``, ``origin``); None when the recording has no commanded
    equilibrium (a rollout writes it, and its applied stiffness, on the truth channels)."""
    from compliance.session import Phase

    ch = rec.channels
    if "truth.intent_pose" not in ch:
        return None
    policy_phase = np.rint(ch["phase"][:, 0]) != int(Phase.HOLD)
    return closed_loop_pose(rec.t, policy_phase, ch["follower.pose"][:, :3], ch["truth.intent_pose"][:, :3],
                            frame.contact_R_base, frame.origin, k_applied=ch.get("truth.hand_stiffness"))
