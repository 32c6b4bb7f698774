"""The embedded default hardware: a MuJoCo simulation of the bilateral leader/follower FR3 rig.

``MujocoRig(MujocoRigConfig(...))`` implements :class:`hardware.rig.SimulatedRig` (the rig contract
and its simulator extension); the closed-loop evaluation harness that drives it is
:mod:`hardware.mujoco_fr3.evaluation`. Offscreen rendering uses EGL unless ``MUJOCO_GL`` is already set.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from hardware.mujoco_fr3.rig import MujocoRig, MujocoRigConfig  # noqa: E402

__all__ = ["MujocoRig", "MujocoRigConfig"]
