"""The bilateral rig contract: two FR3 arms (leader, follower) and cameras, at 1 kHz.

Implemented by the MuJoCo FR3 rig (``hardware.mujoco_fr3``), the real FR3 adapter
(``hardware.franka``) and :class:`hardware.fake.FakeRig` for tests. Shaped like a lerobot robot:
a config dataclass separate from the device, feature descriptions readable while disconnected,
connect/disconnect, read state, send commands.

Torque commands are *gravity-free*: the arm's firmware (or the simulator's equivalent) adds its
own gravity compensation, as the FR3 does.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from compliance.session import CameraSettings, ChannelLayout, RigSettings, SessionMetadata, SessionSpec

N_JOINTS = 7
CONTROL_HZ = 1000.0


def software_versions(*packages: str) -> dict[str, str | None]:
    """Installed version of this project and of ``packages`` (None where not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {}
    for name in ("free-compliance", *packages):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


@dataclass
class ArmState:
    """One arm at one control cycle. Joint vectors (7,), pose ``[p (m), quat xyzw]`` (7,)."""

    q: np.ndarray
    dq: np.ndarray
    tau_J: np.ndarray  # measured link-side joint torque, N m (includes gravity)
    tau_cmd: np.ndarray  # last commanded gravity-free torque, N m
    pose: np.ndarray  # TCP pose in this arm's base frame
    wrench_ext: np.ndarray | None = None  # the arm's own external wrench estimate (6,), where it has one


@dataclass
class BilateralState:
    t: float  # s since connect / session start
    leader: ArmState
    follower: ArmState


@dataclass
class CameraConfig:
    name: str
    width: int = 224
    height: int = 224


@dataclass
class RigConfig:
    """Settings shared by every rig."""

    control_hz: float = CONTROL_HZ
    cameras: list[CameraConfig] = field(
        default_factory=lambda: [CameraConfig("scene"), CameraConfig("wrist")]
    )


class SessionSink(Protocol):
    """Where a rig writes a session while it runs (the MCAP writer implements this)."""

    def write_state(self, t: float, sample: np.ndarray) -> None:
        """One control cycle: ``sample`` is the flat vector laid out as the sink's layout."""

    def write_frame(self, camera: str, t: float, rgb: np.ndarray) -> None:
        """One camera frame, RGB uint8 (H, W, 3)."""

    def write_event(self, t: float, name: str, payload: dict) -> None:
        """A discrete event (phase change, protective stop, ...)."""

    def close(self, complete: bool = True, reason: str = "") -> object:
        """End the session; ``complete=False`` marks an aborted one (the prefix stays readable)."""


class SinkFactory(Protocol):
    def __call__(self, metadata: SessionMetadata, layout: ChannelLayout) -> SessionSink: ...


class BilateralRig(abc.ABC):
    """A leader/follower pair of 7-dof arms with cameras."""

    name: str = "rig"

    def __init__(self, config: RigConfig | None = None) -> None:
        self.config = config or RigConfig()

    # -- descriptions (valid while disconnected) --------------------------------------------
    @property
    def state_features(self) -> dict[str, int]:
        """Recorded channel name -> width, see :data:`compliance.session.STATE_CHANNELS`."""
        from compliance.session import STATE_CHANNELS

        return dict(STATE_CHANNELS)

    @property
    def camera_features(self) -> dict[str, tuple[int, int, int]]:
        """Camera name -> (height, width, 3)."""
        return {c.name: (c.height, c.width, 3) for c in self.config.cameras}

    @property
    @abc.abstractmethod
    def settings(self) -> RigSettings:
        """The typed settings record every session's metadata carries (see :class:`RigSettings`)."""

    def camera_settings(self) -> tuple[CameraSettings, ...]:
        return tuple(CameraSettings(c.name, int(c.width), int(c.height)) for c in self.config.cameras)

    # -- lifecycle ----------------------------------------------------------------------------
    @property
    @abc.abstractmethod
    def is_connected(self) -> bool: ...

    @abc.abstractmethod
    def connect(self) -> None: ...

    @abc.abstractmethod
    def disconnect(self) -> None: ...

    def __enter__(self) -> BilateralRig:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    # -- 1 kHz I/O ------------------------------------------------------------------------------
    @abc.abstractmethod
    def read_state(self) -> BilateralState: ...

    @abc.abstractmethod
    def send_torques(self, leader: np.ndarray, follower: np.ndarray) -> None:
        """Gravity-free joint torque commands (7,) N m for both arms, applied next cycle."""

    @abc.abstractmethod
    def step(self) -> None:
        """Advance one control cycle (simulation: one physics step; hardware: wait for it)."""

    @abc.abstractmethod
    def capture_frames(self) -> dict[str, np.ndarray]:
        """Camera name -> RGB uint8 (H, W, 3)."""

    # -- sessions -------------------------------------------------------------------------------
    @abc.abstractmethod
    def record_session(self, spec: SessionSpec, open_sink: SinkFactory) -> dict:
        """Run the session program for ``spec.kind`` and stream it to a sink; returns a summary.

        The rig calls ``open_sink(metadata, layout)`` once, writes every control cycle, and closes
        the sink: ``close(complete=True)`` at the end, ``close(complete=False, reason=...)`` when the
        session raises (then re-raises).
        """

    def _check_connected(self) -> None:
        if not self.is_connected:
            raise RuntimeError(f"{self.name}: not connected; call connect() first")


class SimulatedRig(BilateralRig):
    """The simulator extension of the rig contract: what only a simulated rig can offer.

    The closed-loop evaluation harness (:mod:`hardware.mujoco_fr3.evaluation`) drives a rig through
    :class:`BilateralRig` plus these members, never through the simulator's internals. Units: SI;
    poses and wrenches in the follower base frame; wrenches about the follower TCP.

    Attributes a subclass provides once connected:
        dt: control period (s).
        fr3: the nominal robot model (:class:`compliance.robot_model.Fr3Model`) with the rig's TCP.
        postures: named joint postures (7,) rad: ``start`` (demonstrations), ``null`` (nullspace
            target), ``sweep_center`` (free space, off the board).
        scene: the board scene geometry: ``base_R_board`` (3, 3), ``board_center`` (3,), ``marks``
            (each with ``name``, ``rgba``, ``center_uv``, ``size_uv``, ``rect_uv()``), ``mark(name)``,
            ``board_to_base(uvw)``, ``eraser`` (the pad, ``yaw_deg``).
    """

    dt: float

    @abc.abstractmethod
    def reset_posture(self, q_leader: np.ndarray, q_follower: np.ndarray, seed: int | None = None) -> None:
        """Both arms at rest at joint positions (7,) rad; ink restored, time zero, sensor noise from ``seed``."""

    @abc.abstractmethod
    def true_contact_wrench(self) -> np.ndarray:
        """Wrench (6,) of the tool on the scene during the last cycle (N, N m), simulator truth."""

    @abc.abstractmethod
    def contact_truth(self) -> tuple[tuple[str, ...], tuple[int, ...]]:
        """Simulator truth now beyond the tool on the work surface: names of follower geoms in any
        other contact, and the follower joints (0-based) at a position limit."""

    @abc.abstractmethod
    def follower_tcp_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """Simulator truth of the follower TCP now: position (3,) m and ``base_R_tcp`` (3, 3)."""

    @abc.abstractmethod
    def apply_tcp_wrench(self, wrench: np.ndarray) -> None:
        """External wrench (6,) on the follower at its TCP for the next steps (N, N m); zeros removes it."""

    # -- ink ------------------------------------------------------------------------------------
    @abc.abstractmethod
    def ink_remaining(self) -> np.ndarray:
        """Fraction (n_marks,) of ink left per mark, in ``scene.marks`` order."""

    @abc.abstractmethod
    def ink_cells(self, mark: str) -> np.ndarray:
        """Ink fraction (n_cells,) left in each cell of ``mark`` (a copy)."""

    @abc.abstractmethod
    def set_ink_cells(self, mark: str, fraction: np.ndarray | float) -> None:
        """Set the ink of ``mark``'s cells (scalar or (n_cells,) in [0, 1]); cameras see it at once."""

    @abc.abstractmethod
    def wipe_ink(self, normal_force: float) -> None:
        """One ink update at the pad's current pose with ``normal_force`` (N, pressing in)."""

    @property
    @abc.abstractmethod
    def ink_update_every(self) -> int:
        """Control cycles per ink update."""

    # -- cameras --------------------------------------------------------------------------------
    @abc.abstractmethod
    def render_camera(self, camera: str, height: int, width: int, *, show_arms: bool = True) -> np.ndarray:
        """RGB uint8 (height, width, 3) of a configured camera now; ``show_arms=False`` draws the
        board and ink only (the frame a real rig takes after the arm has retracted)."""

    @abc.abstractmethod
    def camera_pose(self, camera: str) -> tuple[np.ndarray, np.ndarray, float]:
        """Position (3,) m, ``base_R_camera`` (3, 3) (the camera looks along its -z, y up) and
        vertical field of view (deg) of a configured camera."""
