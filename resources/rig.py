"""The hardware resource: which bilateral rig records sessions (MuJoCo FR3 by default)."""


import os

from dagster import ConfigurableResource

from hardware.rig import BilateralRig, CameraConfig


class RigResource(ConfigurableResource):
    """Base of the rig resources; ``build_rig()`` returns a disconnected :class:`BilateralRig`."""

    camera_width: int = 224
    camera_height: int = 224

    def cameras(self) -> list[CameraConfig]:
        return [CameraConfig("scene", self.camera_width, self.camera_height),
                CameraConfig("wrist", self.camera_width, self.camera_height)]

    def build_rig(self) -> BilateralRig:  # pragma: no cover - abstract
        raise NotImplementedError


class MujocoRigResource(RigResource):
    """The embedded simulated rig: two MuJoCo FR3 arms, a whiteboard and a simulated operator."""

    mismatch_seed: int = 7  # seeds the simulator's deviation from the nominal model (inertials, friction)

    def build_rig(self) -> BilateralRig:
        os.environ.setdefault("MUJOCO_GL", "egl")
        from hardware.mujoco_fr3.rig import MujocoRig, MujocoRigConfig

        return MujocoRig(MujocoRigConfig(cameras=self.cameras(), mismatch_seed=self.mismatch_seed))


class FakeRigResource(RigResource):
    """Physics-free rig implementing the whole contract; for tests of the pipeline."""

    def build_rig(self) -> BilateralRig:
        from hardware.fake import FakeRig
        from hardware.rig import RigConfig

        return FakeRig(RigConfig(cameras=self.cameras()))


class FrankaRigResource(RigResource):
    """Two real FR3 arms through pylibfranka (see hardware/franka/README.md before first use)."""

    leader_address: str
    follower_address: str
    realtime: str = "enforce"  # "ignore" for a libfranka-protocol simulator
    tcp_offset: float = 0.0  # m, flange to tool centre point
    tau_ext_source: str = "state"  # "residual" for simulators without external-torque estimation
    settings: dict = {}  # any other FrankaRigConfig field (hardware/franka/config.py), by name

    def build_rig(self) -> BilateralRig:
        from hardware.franka import FrankaRig, FrankaRigConfig

        return FrankaRig(FrankaRigConfig.from_dict({
            **self.settings,
            "leader_address": self.leader_address, "follower_address": self.follower_address,
            "realtime": self.realtime, "tcp_offset": self.tcp_offset, "tau_ext_source": self.tau_ext_source,
        }))


def rig_resource_from_env() -> RigResource:
    """``FREE_COMPLIANCE_RIG`` = ``mujoco`` (default) | ``fake`` | ``franka`` (addresses from
    ``FRANKA_LEADER`` and ``FRANKA_FOLLOWER``); camera size ``FREE_COMPLIANCE_CAMERA_PX`` (224)."""
    kind = os.environ.get("FREE_COMPLIANCE_RIG", "mujoco")
    px = int(os.environ.get("FREE_COMPLIANCE_CAMERA_PX", "224"))
    if kind == "mujoco":
        return MujocoRigResource(camera_width=px, camera_height=px)
    if kind == "fake":
        return FakeRigResource(camera_width=px, camera_height=px)
    if kind == "franka":
        missing = [v for v in ("FRANKA_LEADER", "FRANKA_FOLLOWER") if not os.environ.get(v)]
        if missing:
            raise ValueError(f"FREE_COMPLIANCE_RIG=franka: set {' and '.join(missing)} to the arms' FCI addresses")
        return FrankaRigResource(leader_address=os.environ["FRANKA_LEADER"],
                                 follower_address=os.environ["FRANKA_FOLLOWER"],
                                 realtime=os.environ.get("FRANKA_REALTIME", "enforce"))
    raise ValueError(f"FREE_COMPLIANCE_RIG: expected 'mujoco', 'fake' or 'franka', found {kind!r}")
