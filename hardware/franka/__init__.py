"""The real FR3 bilateral rig on pylibfranka (two arms, 1 kHz torque control).

``FrankaRig(FrankaRigConfig(leader_address=..., follower_address=...))`` implements
:class:`hardware.rig.BilateralRig`. pylibfranka is imported only when a rig connects.
See README.md in this package for the loop design and what a lab must check on real arms.
"""

from hardware.franka.config import FrankaRigConfig
from hardware.franka.errors import (
    ConnectionLostError,
    FciNotEnabledError,
    FrankaConfigError,
    FrankaRigError,
    ProtectiveStopError,
    RealtimeUnavailableError,
    RobotControlError,
    RobotUnreachableError,
    SameAddressError,
    SessionInterrupted,
    WrongRobotModelError,
)
from hardware.franka.rig import FrankaRig

__all__ = [
    "ConnectionLostError",
    "FciNotEnabledError",
    "FrankaConfigError",
    "FrankaRig",
    "FrankaRigConfig",
    "FrankaRigError",
    "ProtectiveStopError",
    "RealtimeUnavailableError",
    "RobotControlError",
    "RobotUnreachableError",
    "SameAddressError",
    "SessionInterrupted",
    "WrongRobotModelError",
]
