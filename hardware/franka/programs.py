"""Joint-space session programs of the real rig: static-calibration poses and free-space sweeps.

A plan is a pure function of session time ``s`` (s since the program started) giving the
follower's reference ``q_ref, dq_ref`` (7,) and the recorded labels ``phase`` and
``calibration_pose``. Plans are built from the follower's start posture and the session seed, and
respect joint limits (with a margin) and a peak joint speed.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

from compliance.session import Phase

#: Shortest planned move between two static poses (s).
MIN_MOVE_S = 0.1


def min_jerk(s: float | np.ndarray):
    """Minimum-jerk blend ``b(s)`` 0 -> 1 on s in [0, 1] and ``db/ds``."""
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4


@dataclass(frozen=True)
class CalibrationPlan:
    """Move to each static pose (min-jerk), then hold it; ``cal`` = pose index while held."""

    q0: np.ndarray  # (7,) start posture
    poses: np.ndarray  # (P, 7)
    move_s: np.ndarray  # (P,) duration of the move into pose i
    hold_s: float

    @property
    def starts(self) -> np.ndarray:
        """Start time (s) of each pose's move segment (P,)."""
        return np.concatenate([[0.0], np.cumsum(self.move_s + self.hold_s)[:-1]])

    @property
    def duration(self) -> float:
        return float(np.sum(self.move_s) + self.hold_s * len(self.move_s))

    def __call__(self, s: float) -> tuple[np.ndarray, np.ndarray, float, float]:
        starts = self._starts
        i = max(0, min(bisect.bisect_right(starts, s) - 1, len(starts) - 1))
        prev = self.q0 if i == 0 else self.poses[i - 1]
        goal = self.poses[i]
        u = (s - starts[i]) / self.move_s[i]
        if u < 1.0:
            b, db = min_jerk(u)
            return prev + b * (goal - prev), (db / self.move_s[i]) * (goal - prev), float(Phase.MOVING), -1.0
        return goal.copy(), np.zeros(7), float(Phase.STILL), float(i)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_starts", self.starts.tolist())


def plan_calibration(q0: np.ndarray, *, n_poses: int, amplitude: float, hold_s: float, v_max: float,
                     q_lower: np.ndarray, q_upper: np.ndarray, margin: float, seed: int,
                     duration_s: float | None = None) -> CalibrationPlan:
    """``n_poses`` static poses ``q0 + U(-amplitude, amplitude)`` per joint, inside the limits.

    With ``duration_s`` the poses share it equally (hold ``min(hold_s, half)`` each); a duration
    too short for ``v_max`` raises ``ValueError`` naming the shortest that works.
    """
    q0 = np.asarray(q0, dtype=float)
    rng = np.random.default_rng([int(seed), 11])
    lo, hi = np.asarray(q_lower) + margin, np.asarray(q_upper) - margin
    poses = np.clip(q0 + rng.uniform(-amplitude, amplitude, (n_poses, 7)), lo, hi)
    deltas = np.abs(np.diff(np.vstack([q0, poses]), axis=0)).max(axis=1)  # (P,)
    needed = np.maximum(MIN_MOVE_S, 1.875 * deltas / v_max)  # min-jerk peak speed = 1.875 delta / T
    if duration_s is None:
        move = needed
    else:
        seg = float(duration_s) / n_poses
        hold_s = min(hold_s, seg / 2)
        move = np.full(n_poses, seg - hold_s)
        if np.any(move < needed):
            shortest = float(n_poses * (hold_s + needed.max()))
            raise ValueError(
                f"duration_s: expected >= {shortest:.2f} s for {n_poses} poses at <= {v_max} rad/s "
                f"(hold {hold_s:.2f} s each), found {duration_s}"
            )
    return CalibrationPlan(q0=q0.copy(), poses=poses, move_s=np.asarray(move, dtype=float), hold_s=float(hold_s))


@dataclass(frozen=True)
class SweepPlan:
    """``q0 + env(s) * sum_k a_k (sin(2 pi f_k s + phi_k) - sin(phi_k))`` per joint; env ramps in/out."""

    q0: np.ndarray  # (7,)
    amp: np.ndarray  # (K, 7) rad
    freq: np.ndarray  # (K, 7) Hz
    phase0: np.ndarray  # (K, 7) rad
    duration: float
    ramp_s: float

    def wave(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Offsets from ``q0`` and their rates at times ``s`` (N,) -> (N, 7), (N, 7)."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        arg = 2 * np.pi * self.freq[None] * s[:, None, None] + self.phase0[None]
        w = (self.amp[None] * (np.sin(arg) - np.sin(self.phase0)[None])).sum(1)
        dw = (self.amp[None] * 2 * np.pi * self.freq[None] * np.cos(arg)).sum(1)
        edge = np.minimum(s, self.duration - s)
        env, denv = min_jerk(edge / self.ramp_s)
        denv = np.where(edge / self.ramp_s < 1.0, denv / self.ramp_s, 0.0) * np.where(s < self.duration / 2, 1.0, -1.0)
        return env[:, None] * w, env[:, None] * dw + denv[:, None] * w

    def __call__(self, s: float) -> tuple[np.ndarray, np.ndarray, float, float]:
        s = min(max(s, 0.0), self.duration)
        w, dw = self.wave(s)
        return self.q0 + w[0], dw[0], float(Phase.MOVING), -1.0


def plan_sweep(q0: np.ndarray, *, duration_s: float, band_hz: tuple[float, float], amplitude: float,
               v_max: float, q_lower: np.ndarray, q_upper: np.ndarray, margin: float, seed: int,
               n_components: int = 3) -> SweepPlan:
    """A seeded multi-sine sweep around ``q0``: ``|q - q0| <= amplitude`` (and the limits), ``|dq| <= v_max``."""
    if not duration_s > 0:
        raise ValueError(f"duration_s: expected > 0, found {duration_s}")
    q0 = np.asarray(q0, dtype=float)
    rng = np.random.default_rng([int(seed), 12])
    raw = rng.uniform(0.3, 1.0, (n_components, 7))
    freq = rng.uniform(band_hz[0], band_hz[1], (n_components, 7))
    phase0 = rng.uniform(0.0, 2 * np.pi, (n_components, 7))
    room = np.minimum(q0 - (np.asarray(q_lower) + margin), (np.asarray(q_upper) - margin) - q0)
    if np.any(room <= 0):
        bad = np.flatnonzero(room <= 0).tolist()
        raise ValueError(f"q0: joints {bad} start within {margin} rad of their limits; move the follower away first")
    bound = np.minimum(amplitude, room)  # |wave| <= 2 sum_k a_k <= bound
    amp = raw / raw.sum(0, keepdims=True) * (bound / 2)[None]
    plan = SweepPlan(q0=q0.copy(), amp=amp, freq=freq, phase0=phase0, duration=float(duration_s),
                     ramp_s=min(0.5, duration_s / 4))
    _, dw = plan.wave(np.arange(0.0, duration_s, 1e-3))
    peak = float(np.abs(dw).max()) if dw.size else 0.0
    if peak > v_max:
        plan = SweepPlan(q0=q0.copy(), amp=amp * (v_max / peak), freq=freq, phase0=phase0,
                         duration=float(duration_s), ramp_s=plan.ramp_s)
    return plan
