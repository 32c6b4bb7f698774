"""Errors of the real FR3 rig. Every message names the robot address it concerns."""

from __future__ import annotations


class FrankaRigError(RuntimeError):
    """Base of every error raised by :mod:`hardware.franka`. ``address`` is the robot concerned."""

    def __init__(self, message: str, address: str | None = None) -> None:
        super().__init__(message)
        self.address = address


class FrankaConfigError(FrankaRigError, ValueError):
    """An invalid :class:`hardware.franka.config.FrankaRigConfig` value (raised before connecting)."""


class SameAddressError(FrankaConfigError):
    """Leader and follower configured at the same address."""


class RobotUnreachableError(FrankaRigError):
    """Nothing answers at the address (no route, timeout, or no Franka controller there)."""


class FciNotEnabledError(FrankaRigError):
    """The controller answers (Desk is up) but refuses the FCI port: FCI is not activated in Desk."""


class WrongRobotModelError(FrankaRigError):
    """The robot at the address is not an FR3 (incompatible protocol or kinematics)."""


class RealtimeUnavailableError(FrankaRigError):
    """``realtime="enforce"`` was requested but the process cannot get real-time scheduling."""


class RobotControlError(FrankaRigError):
    """libfranka aborted control (reflex, limit violation, communication constraints, ...).

    ``error_names`` lists the libfranka error flags involved, e.g. ``["cartesian_reflex"]``.
    """

    def __init__(self, message: str, address: str | None = None, error_names: list[str] | None = None) -> None:
        super().__init__(message, address)
        self.error_names = list(error_names or [])


class ConnectionLostError(FrankaRigError):
    """The robot stopped answering during control (network down, controller or simulator gone)."""


class ProtectiveStopError(FrankaRigError):
    """The estimated contact force exceeded the protective-stop threshold; the arm was held."""

    def __init__(self, message: str, address: str | None = None, force_n: float = float("nan")) -> None:
        super().__init__(message, address)
        self.force_n = float(force_n)


class SessionInterrupted(FrankaRigError):
    """The session was stopped by the operator (Ctrl+C / SIGINT or SIGTERM)."""
