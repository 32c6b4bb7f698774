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

    model_seed: int = 0  # seeds the simulator's deviation from the nominal model (inertials, friction)

    def build_rig(self) -> BilateralRig:
        os.environ.setdefault("MUJOCO_GL", "egl")
        from hardware.mujoco_fr3.rig import MujocoRig, MujocoRigConfig

        return MujocoRig(MujocoRigConfig(cameras=self.cameras(), model_seed=self.model_seed))


class FakeRigResource(RigResource):
    """Physics-free rig implementing the whole contract; for tests of the pipeline."""

    def build_rig(self) -> BilateralRig:
        from hardware.fake import FakeRig
        from hardware.rig import RigConfig

        return FakeRig(RigConfig(cameras=self.cameras()))


def rig_resource_from_env() -> RigResource:
    """``FREE_COMPLIANCE_RIG`` = ``mujoco`` (default) | ``fake``."""
    kind = os.environ.get("FREE_COMPLIANCE_RIG", "mujoco")
    if kind == "mujoco":
        return MujocoRigResource()
    if kind == "fake":
        return FakeRigResource()
    raise ValueError(f"FREE_COMPLIANCE_RIG: expected 'mujoco' or 'fake', found {kind!r}")
