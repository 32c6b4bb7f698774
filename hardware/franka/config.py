"""Settings of the real FR3 bilateral rig (:class:`hardware.franka.rig.FrankaRig`).

Plain values only (strings, floats, tuples), so a Dagster resource or a YAML file can build one:
``FrankaRigConfig(leader_address="172.16.0.2", follower_address="172.16.1.2")``. Every field is
validated in ``__post_init__``, before any connection is attempted.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hardware.franka.errors import FrankaConfigError, SameAddressError
from hardware.rig import CameraConfig, RigConfig

#: Bilateral coupling gains (joint space, authors' release).
K_Q = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)  # N m/rad
D_Q = (30.0, 30.0, 30.0, 30.0, 10.0, 10.0, 5.0)  # N m s/rad
#: FR3 joint torque limits (N m) and torque-rate limit (N m/s) from the datasheet.
FR3_TORQUE_LIMITS = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
FR3_TORQUE_RATE_LIMIT = 1000.0

REALTIME_MODES = ("enforce", "ignore")
TAU_EXT_SOURCES = ("state", "residual")
_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")


def _vec(name: str, value: Any, n: int, *, positive: bool = False, nonneg: bool = False) -> tuple[float, ...]:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,):
        raise FrankaConfigError(f"{name}: expected {n} values, found shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise FrankaConfigError(f"{name}: expected finite values, found {arr.tolist()}")
    if positive and not np.all(arr > 0):
        raise FrankaConfigError(f"{name}: expected every value > 0, found {arr.tolist()}")
    if nonneg and not np.all(arr >= 0):
        raise FrankaConfigError(f"{name}: expected every value >= 0, found {arr.tolist()}")
    return tuple(float(x) for x in arr)


def _positive(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise FrankaConfigError(f"{name}: expected a number > 0, found {value!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise FrankaConfigError(f"{name}: expected a number > 0, found {value!r}")
    return v


def check_address(name: str, address: Any) -> str:
    """``address`` as a canonical IPv4/IPv6 string or a host name; raises on anything else."""
    if not isinstance(address, str) or not address.strip():
        raise FrankaConfigError(f"{name}: expected the robot's IP address or host name, found {address!r}")
    address = address.strip()
    try:
        return str(ipaddress.ip_address(address))
    except ValueError:
        pass
    if re.fullmatch(r"[0-9.]+", address) or not _HOSTNAME.match(address):
        raise FrankaConfigError(f"{name}: expected an IP address or host name, found {address!r}")
    return address.lower()


@dataclass
class FrankaRigConfig(RigConfig):
    """Two FR3 arms under pylibfranka torque control at 1 kHz.

    Addresses: the robots' FCI addresses (the controller's "shop floor" network). Vectors are per
    joint (7,) or per Cartesian axis (6,) ``[fx, fy, fz, tx, ty, tz]``.
    """

    leader_address: str = ""
    follower_address: str = ""
    #: "enforce": libfranka requires real-time scheduling (real arms); "ignore": simulators.
    realtime: str = "enforce"
    #: Seconds to wait for the FCI port before declaring a robot unreachable.
    connect_timeout_s: float = 2.0
    #: TCP = flange + ``tcp_offset`` (m) along flange z (as :class:`compliance.robot_model.Fr3Model`).
    tcp_offset: float = 0.0
    # Firmware collision reflexes (setCollisionBehavior): contact above "lower" is flagged, above
    # "upper" the controller stops with a reflex. Set above the software protective stop (40 N) so
    # that the software stop acts first and the firmware reflex is the backstop.
    lower_torque_thresholds: tuple[float, ...] = (40.0, 40.0, 36.0, 36.0, 32.0, 28.0, 24.0)
    upper_torque_thresholds: tuple[float, ...] = (80.0, 80.0, 72.0, 72.0, 64.0, 56.0, 48.0)
    lower_force_thresholds: tuple[float, ...] = (50.0, 50.0, 50.0, 25.0, 25.0, 25.0)
    upper_force_thresholds: tuple[float, ...] = (80.0, 80.0, 80.0, 40.0, 40.0, 40.0)
    #: Software limits on every command: |tau| (N m) and |d tau / dt| (N m/s).
    torque_limits: tuple[float, ...] = FR3_TORQUE_LIMITS
    torque_rate_limit: float = FR3_TORQUE_RATE_LIMIT
    # Four-channel joint-space coupling.
    k_q: tuple[float, ...] = K_Q
    d_q: tuple[float, ...] = D_Q
    g_ff: float = 1.0  # follower feed-forward of the leader's external torque
    g_fr: float = 1.0  # leader force reflection of the follower's external torque
    leader_slew_rad_s: float = 2.0  # follower goal q_l_goal slews towards q_l at most this fast
    #: Where tau_ext comes from: "state" = the robot's tau_ext_hat_filtered / O_F_ext_hat_K (real
    #: arms); "residual" = tau_J - tau_J_d - g(q) from the reported joint torques (for simulators
    #: whose state carries no external-torque estimate).
    tau_ext_source: str = "state"
    #: Protective stop when the follower's estimated contact force exceeds this (N).
    protective_stop_force_n: float = 40.0
    #: Commands older than this (ms) are stale: the arm falls back to holding (zero torque on top
    #: of the firmware's gravity compensation, minus ``hold_damping * dq``).
    watchdog_timeout_ms: float = 20.0
    hold_damping: tuple[float, ...] = (10.0, 10.0, 10.0, 10.0, 3.0, 3.0, 1.0)
    # Session programs.
    demo_hold_s: float = 1.0  # still hold (phase HOLD) before teleoperation
    default_demo_duration_s: float = 60.0
    calibration_poses: int = 15
    calibration_hold_s: float = 2.0
    calibration_amplitude_rad: float = 0.4  # static poses: start posture +- this per joint
    sweep_amplitude_rad: float = 0.3  # per-joint peak excursion of the sweep
    sweep_frequencies_hz: dict[str, tuple[float, float]] = field(
        default_factory=lambda: {"slow": (0.05, 0.25), "fast": (0.15, 0.75)}
    )
    default_sweep_duration_s: float = 20.0
    max_joint_velocity_rad_s: float = 0.6  # planned trajectories stay below this
    joint_limit_margin_rad: float = 0.15
    #: Accept a robot whose reported flange pose differs from FR3 kinematics by at most this (m).
    model_check_tolerance_m: float = 0.005
    cameras: list[CameraConfig] = field(default_factory=list)  # frames come from a frame source

    def __post_init__(self) -> None:
        self.leader_address = check_address("leader_address", self.leader_address)
        self.follower_address = check_address("follower_address", self.follower_address)
        if self.leader_address == self.follower_address:
            raise SameAddressError(
                f"leader_address and follower_address: expected two different robots, found both at "
                f"{self.leader_address}",
                self.leader_address,
            )
        if self.realtime not in REALTIME_MODES:
            raise FrankaConfigError(f"realtime: expected one of {REALTIME_MODES}, found {self.realtime!r}")
        if self.tau_ext_source not in TAU_EXT_SOURCES:
            raise FrankaConfigError(
                f"tau_ext_source: expected one of {TAU_EXT_SOURCES}, found {self.tau_ext_source!r}"
            )
        for name in ("connect_timeout_s", "torque_rate_limit", "leader_slew_rad_s", "protective_stop_force_n",
                     "watchdog_timeout_ms", "calibration_hold_s", "calibration_amplitude_rad",
                     "sweep_amplitude_rad", "default_sweep_duration_s", "default_demo_duration_s",
                     "max_joint_velocity_rad_s", "model_check_tolerance_m", "control_hz"):
            setattr(self, name, _positive(name, getattr(self, name)))
        for name in ("demo_hold_s", "joint_limit_margin_rad", "g_ff", "g_fr"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v >= 0):
                raise FrankaConfigError(f"{name}: expected a number >= 0, found {getattr(self, name)!r}")
            setattr(self, name, v)
        if not np.isfinite(float(self.tcp_offset)):
            raise FrankaConfigError(f"tcp_offset: expected a finite distance (m), found {self.tcp_offset!r}")
        self.tcp_offset = float(self.tcp_offset)
        if self.control_hz != 1000.0:
            raise FrankaConfigError(f"control_hz: the FR3 runs its control loop at 1000 Hz, found {self.control_hz}")
        if not isinstance(self.calibration_poses, int) or self.calibration_poses < 1:
            raise FrankaConfigError(f"calibration_poses: expected an integer >= 1, found {self.calibration_poses!r}")
        for name in ("lower_torque_thresholds", "upper_torque_thresholds", "torque_limits", "k_q"):
            setattr(self, name, _vec(name, getattr(self, name), 7, positive=True))
        for name in ("d_q", "hold_damping"):
            setattr(self, name, _vec(name, getattr(self, name), 7, nonneg=True))
        for name in ("lower_force_thresholds", "upper_force_thresholds"):
            setattr(self, name, _vec(name, getattr(self, name), 6, positive=True))
        for lo, hi in (("lower_torque_thresholds", "upper_torque_thresholds"),
                       ("lower_force_thresholds", "upper_force_thresholds")):
            a, b = np.asarray(getattr(self, lo)), np.asarray(getattr(self, hi))
            if np.any(a > b):
                raise FrankaConfigError(f"{lo}: expected each value <= {hi}, found {list(a)} > {list(b)}")
        if np.any(np.asarray(self.torque_limits) > np.asarray(FR3_TORQUE_LIMITS)):
            raise FrankaConfigError(
                f"torque_limits: expected each value <= the FR3 limits {list(FR3_TORQUE_LIMITS)}, "
                f"found {list(self.torque_limits)}"
            )
        if self.torque_rate_limit > FR3_TORQUE_RATE_LIMIT:
            raise FrankaConfigError(
                f"torque_rate_limit: expected <= {FR3_TORQUE_RATE_LIMIT} N m/s (FR3), found {self.torque_rate_limit}"
            )
        freqs = {}
        for speed, band in dict(self.sweep_frequencies_hz).items():
            lo, hi = (float(x) for x in band)
            if not (0 < lo <= hi):
                raise FrankaConfigError(f"sweep_frequencies_hz[{speed!r}]: expected 0 < low <= high, found {band!r}")
            freqs[str(speed)] = (lo, hi)
        if not {"slow", "fast"} <= set(freqs):
            raise FrankaConfigError(f"sweep_frequencies_hz: expected 'slow' and 'fast' bands, found {sorted(freqs)}")
        self.sweep_frequencies_hz = freqs
        self.cameras = [c if isinstance(c, CameraConfig) else CameraConfig(**c) for c in self.cameras]

    # -- derived -----------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Nominal control period (s)."""
        return 1.0 / self.control_hz

    @property
    def max_torque_step(self) -> float:
        """Largest allowed change of a joint torque command between two cycles (N m)."""
        return self.torque_rate_limit * self.dt

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values (stored in every session's rig settings)."""
        d = dataclasses.asdict(self)
        d["sweep_frequencies_hz"] = {k: list(v) for k, v in self.sweep_frequencies_hz.items()}
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> FrankaRigConfig:
        """Build from plain values; unknown keys are an error naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise FrankaConfigError(f"FrankaRigConfig: unknown settings {unknown}; known: {sorted(names)}")
        return cls(**values)
