"""The hardware resource: which bilateral rig records sessions (MuJoCo FR3 by default)."""


import os

from dagster import ConfigurableResource

from compliance.session import SessionSpec
from hardware.rig import BilateralRig, CameraConfig


class RigResource(ConfigurableResource):
    """Base of the rig resources; ``build_rig(spec)`` returns a disconnected :class:`BilateralRig`.

    What a session records (cameras on/off, frame size and rate) comes from its registered
    :class:`SessionSpec`, never from the resource or the environment of the process that runs it.
    """

    def cameras(self, spec: SessionSpec | None = None) -> list[CameraConfig]:
        """The scene and wrist cameras at the spec's frame size (the default size without a spec)."""
        if spec is None:
            return [CameraConfig("scene"), CameraConfig("wrist")]
        return [CameraConfig(name, spec.camera_width, spec.camera_height) for name in ("scene", "wrist")]

    def build_rig(self, spec: SessionSpec | None = None) -> BilateralRig:  # pragma: no cover - abstract
        raise NotImplementedError


class MujocoRigResource(RigResource):
    """The embedded simulated rig: two MuJoCo FR3 arms, a whiteboard and a simulated operator."""

    mismatch_seed: int = 7  # seeds the simulator's deviation from the nominal model (inertials, friction)

    def build_rig(self, spec: SessionSpec | None = None) -> BilateralRig:
        os.environ.setdefault("MUJOCO_GL", "egl")
        from hardware.mujoco_fr3.rig import MujocoRig, MujocoRigConfig

        return MujocoRig(MujocoRigConfig(cameras=self.cameras(spec), mismatch_seed=self.mismatch_seed))


class FakeRigResource(RigResource):
    """Physics-free rig implementing the whole contract; for tests of the pipeline."""

    def build_rig(self, spec: SessionSpec | None = None) -> BilateralRig:
        from hardware.fake import FakeRig
        from hardware.rig import RigConfig

        return FakeRig(RigConfig(cameras=self.cameras(spec)))


class FrankaRigResource(RigResource):
    """Two real FR3 arms through pylibfranka (see hardware/franka/README.md before first use)."""

    leader_address: str
    follower_address: str
    realtime: str = "enforce"  # "ignore" for a libfranka-protocol simulator
    tcp_offset: float = 0.0  # m, flange to tool centre point
    tau_ext_source: str = "state"  # "residual" for simulators without external-torque estimation
    settings: dict = {}  # any other FrankaRigConfig field (hardware/franka/config.py), by name

    def build_rig(self, spec: SessionSpec | None = None) -> BilateralRig:
        # No frame source is configured here: real-arm sessions record no camera streams from this resource.
        from hardware.franka import FrankaRig, FrankaRigConfig

        return FrankaRig(FrankaRigConfig.from_dict({
            **self.settings,
            "leader_address": self.leader_address, "follower_address": self.follower_address,
            "realtime": self.realtime, "tcp_offset": self.tcp_offset, "tau_ext_source": self.tau_ext_source,
        }))


def rig_resource_from_env() -> RigResource:
    """``FREE_COMPLIANCE_RIG`` = ``mujoco`` (default) | ``fake`` | ``franka`` (addresses from
    ``FRANKA_LEADER`` and ``FRANKA_FOLLOWER``). Camera settings come from each session's spec."""
    kind = os.environ.get("FREE_COMPLIANCE_RIG", "mujoco")
    if kind == "mujoco":
        return MujocoRigResource()
    if kind == "fake":
        return FakeRigResource()
    if kind == "franka":
        missing = [v for v in ("FRANKA_LEADER", "FRANKA_FOLLOWER") if not os.environ.get(v)]
        if missing:
            raise ValueError(f"FREE_COMPLIANCE_RIG=franka: set {' and '.join(missing)} to the arms' FCI addresses")
        return FrankaRigResource(leader_address=os.environ["FRANKA_LEADER"],
                                 follower_address=os.environ["FRANKA_FOLLOWER"],
                                 realtime=os.environ.get("FRANKA_REALTIME", "enforce"))
    raise ValueError(f"FREE_COMPLIANCE_RIG: expected 'mujoco', 'fake' or 'franka', found {kind!r}")
