"""Safety layer of the real rig: command limits, protective stop, watchdog, real-time check,
and naming libfranka's error flags.

Everything here is plain numpy and runs inside the 1 kHz loop, so it allocates little and never
blocks.
"""

from __future__ import annotations

import os
import platform
import re
import resource
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: libfranka error flags (``franka::Errors`` members), as named in exception texts and states.
LIBFRANKA_ERROR_NAMES = (
    "joint_position_limits_violation", "cartesian_position_limits_violation",
    "self_collision_avoidance_violation", "joint_velocity_violation", "cartesian_velocity_violation",
    "force_control_safety_violation", "joint_reflex", "cartesian_reflex",
    "max_goal_pose_deviation_violation", "max_path_pose_deviation_violation",
    "cartesian_velocity_profile_safety_violation", "joint_position_motion_generator_start_pose_invalid",
    "joint_motion_generator_position_limits_violation", "joint_motion_generator_velocity_limits_violation",
    "joint_motion_generator_velocity_discontinuity", "joint_motion_generator_acceleration_discontinuity",
    "cartesian_position_motion_generator_start_pose_invalid", "cartesian_motion_generator_elbow_limit_violation",
    "cartesian_motion_generator_velocity_limits_violation", "cartesian_motion_generator_velocity_discontinuity",
    "cartesian_motion_generator_acceleration_discontinuity", "cartesian_motion_generator_elbow_sign_inconsistent",
    "cartesian_motion_generator_start_elbow_invalid", "cartesian_motion_generator_joint_position_limits_violation",
    "cartesian_motion_generator_joint_velocity_limits_violation",
    "cartesian_motion_generator_joint_velocity_discontinuity",
    "cartesian_motion_generator_joint_acceleration_discontinuity", "cartesian_position_motion_generator_invalid_frame",
    "force_controller_desired_force_tolerance_violation", "controller_torque_discontinuity",
    "start_elbow_sign_inconsistent", "communication_constraints_violation", "power_limit_violation",
    "joint_p2p_insufficient_torque_for_planning", "tau_j_range_violation", "instability_detected",
    "joint_move_in_wrong_direction", "cartesian_spline_motion_generator_violation",
    "joint_via_motion_generator_planning_joint_limit_violation", "base_acceleration_initialization_timeout",
    "base_acceleration_invalid_reading",
)
_ERROR_RE = re.compile(r"\b(" + "|".join(sorted(LIBFRANKA_ERROR_NAMES, key=len, reverse=True)) + r")\b")


def error_names(source: object) -> list[str]:
    """libfranka error flag names found in ``source``, in order of appearance, without repeats.

    ``source`` is a ``pylibfranka.Errors`` (its ``str`` lists the active flags), an exception
    (libfranka puts the flags in the message, e.g. ``"... aborted: cartesian_reflex"``) or a string.
    """
    text = str(source)
    out: list[str] = []
    for m in _ERROR_RE.finditer(text):
        if m.group(1) not in out:
            out.append(m.group(1))
    return out


class TorqueLimiter:
    """Clips every command to ``|tau| <= limits`` and ``|tau - tau_prev| <= max_step`` (per cycle).

    The rate limit applies first (towards the requested value), then the magnitude limit, so a
    command never leaves the box even right after a large jump. Counts clipped cycles.
    """

    def __init__(self, limits: np.ndarray, max_step: float) -> None:
        self.limits = np.asarray(limits, dtype=float).reshape(7)
        if not np.all(self.limits > 0):
            raise ValueError(f"limits: expected 7 values > 0, found {self.limits.tolist()}")
        if not max_step > 0:
            raise ValueError(f"max_step: expected > 0 N m per cycle, found {max_step}")
        self.max_step = float(max_step)
        self.prev = np.zeros(7)
        self.n_magnitude_clips = 0
        self.n_rate_clips = 0
        self.n_nonfinite = 0

    def reset(self, tau: np.ndarray | None = None) -> None:
        """Restart from ``tau`` (default zeros), e.g. when control (re)starts."""
        self.prev = np.zeros(7) if tau is None else np.asarray(tau, dtype=float).copy()

    def __call__(self, tau: np.ndarray) -> np.ndarray:
        """The limited command (7,) N m; ``tau`` is the requested one (7,)."""
        tau = np.asarray(tau, dtype=float)
        if not np.all(np.isfinite(tau)):
            self.n_nonfinite += 1
            tau = np.where(np.isfinite(tau), tau, self.prev)
        lo, hi = self.prev - self.max_step, self.prev + self.max_step
        out = np.minimum(np.maximum(tau, lo), hi)
        if np.any(out != tau):
            self.n_rate_clips += 1
        lim = np.minimum(np.maximum(out, -self.limits), self.limits)
        if np.any(lim != out):
            self.n_magnitude_clips += 1
        self.prev = lim
        return lim

    def report(self) -> dict:
        return {"magnitude_clipped_cycles": self.n_magnitude_clips, "rate_clipped_cycles": self.n_rate_clips,
                "nonfinite_commands": self.n_nonfinite}


class ContactMonitor:
    """Protective stop: trips (and stays tripped) when the contact force norm exceeds the threshold."""

    def __init__(self, threshold_n: float) -> None:
        if not threshold_n > 0:
            raise ValueError(f"threshold_n: expected > 0, found {threshold_n}")
        self.threshold_n = float(threshold_n)
        self.tripped = False
        self.trip_force_n = 0.0
        self.peak_force_n = 0.0

    def check(self, wrench: np.ndarray) -> bool:
        """Feed one wrench ``[f (N), tau (N m)]`` (6,); True once the force norm exceeded the threshold."""
        f = float(np.sqrt(wrench[0] ** 2 + wrench[1] ** 2 + wrench[2] ** 2))
        if f > self.peak_force_n:
            self.peak_force_n = f
        if not self.tripped and f > self.threshold_n:
            self.tripped = True
            self.trip_force_n = f
        return self.tripped


class Watchdog:
    """Staleness of a command stream: ``stale(now)`` when nothing was fed for more than ``timeout_s``.

    Counts trips (fresh -> stale transitions) and the longest gap seen. Times are monotonic seconds.
    """

    def __init__(self, timeout_s: float) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s: expected > 0, found {timeout_s}")
        self.timeout_s = float(timeout_s)
        self.last_feed: float | None = None
        self.trips = 0
        self.max_gap_s = 0.0
        self._stale = True

    def feed(self, now: float) -> None:
        if self.last_feed is not None:
            self.max_gap_s = max(self.max_gap_s, now - self.last_feed)
        self.last_feed = now
        self._stale = False

    def stale(self, now: float) -> bool:
        if self.last_feed is None:
            return True
        stale = now - self.last_feed > self.timeout_s
        if stale and not self._stale:
            self.trips += 1
        self._stale = stale
        return stale


def hold_torque(dq: np.ndarray, damping: np.ndarray) -> np.ndarray:
    """The fallback command: nothing on top of the firmware's gravity compensation but damping (7,)."""
    return -np.asarray(damping) * np.asarray(dq)


@dataclass(frozen=True)
class RealtimeReport:
    """What this machine offers a 1 kHz control loop."""

    preempt_rt: bool  # kernel built with PREEMPT_RT
    rtprio_limit: int  # RLIMIT_RTPRIO soft limit (0: no real-time priority allowed)
    kernel: str  # uname -v

    @property
    def capable(self) -> bool:
        return self.preempt_rt and self.rtprio_limit > 0

    def describe(self) -> str:
        missing = []
        if not self.preempt_rt:
            missing.append("the kernel is not PREEMPT_RT (/sys/kernel/realtime absent, uname -v without PREEMPT_RT)")
        if self.rtprio_limit <= 0:
            missing.append("RLIMIT_RTPRIO is 0 (add the user to a group with an rtprio limit in "
                           "/etc/security/limits.conf)")
        return "real-time capable" if not missing else "; ".join(missing)

    def to_dict(self) -> dict:
        return {"preempt_rt": self.preempt_rt, "rtprio_limit": self.rtprio_limit, "kernel": self.kernel,
                "capable": self.capable}


def realtime_report(sys_realtime: str | os.PathLike = "/sys/kernel/realtime") -> RealtimeReport:
    """Inspect the running kernel and this process's real-time priority limit."""
    kernel = platform.uname().version
    p = Path(sys_realtime)
    flag = False
    try:
        flag = p.read_text().strip() == "1"
    except OSError:
        pass
    preempt_rt = flag or "PREEMPT_RT" in kernel
    soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    limit = int(soft) if soft != resource.RLIM_INFINITY else 99
    return RealtimeReport(preempt_rt=preempt_rt, rtprio_limit=limit, kernel=kernel)


def warn_if_not_realtime(report: RealtimeReport, mode: str) -> None:
    """Warn (``RuntimeWarning``) when the machine lacks real-time capabilities."""
    if report.capable:
        return
    hint = ("libfranka will refuse to start (realtime='enforce')" if mode == "enforce"
            else "expect jitter and communication_constraints_violation on real arms (realtime='ignore')")
    warnings.warn(f"FR3 control host is not real-time capable: {report.describe()}; {hint}",
                  RuntimeWarning, stacklevel=3)
