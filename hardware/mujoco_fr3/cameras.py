"""The simulated rig's cameras: MuJoCo renderers of the session cameras and of views at any size.

Renderers are made once per size and kept until :meth:`RigCameras.close`; shadows and
reflections are off (they quadruple the CPU (Mesa) render time and the task needs neither).
"""

from __future__ import annotations

import mujoco
import numpy as np

from hardware.rig import CameraConfig

#: MuJoCo geom groups drawn without the arms: 0 (board, floor) and 1 (ink cells); arms are 2 and 3.
BOARD_GEOM_GROUPS = (1, 1, 0, 0, 0, 0)


class RigCameras:
    """Renders the cameras of a built scene (``index.cameras``: name -> MuJoCo camera id)."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, camera_ids: dict[str, int],
                 cameras: list[CameraConfig]) -> None:
        self.model, self.data = model, data
        self.ids = dict(camera_ids)
        self.configs = list(cameras)
        self._session: dict[str, mujoco.Renderer] = {}
        self._views: dict[tuple[int, int], mujoco.Renderer] = {}

    def _check(self, camera: str) -> int:
        if camera not in self.ids:
            raise ValueError(f"camera: the rig has no {camera!r} camera (configured: {sorted(self.ids)})")
        return self.ids[camera]

    def renderer(self, cam: CameraConfig) -> mujoco.Renderer:
        """The renderer of a session camera at its configured size."""
        r = self._session.get(cam.name)
        if r is None:
            r = mujoco.Renderer(self.model, height=cam.height, width=cam.width)
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            self._session[cam.name] = r
        return r

    def frame(self, cam: CameraConfig) -> np.ndarray:
        """RGB uint8 (H, W, 3) of a session camera now (a fresh array)."""
        r = self.renderer(cam)
        r.update_scene(self.data, camera=self.ids[cam.name])
        return r.render()

    def capture(self) -> dict[str, np.ndarray]:
        """Camera name -> RGB uint8 (H, W, 3) of every configured camera."""
        return {cam.name: self.frame(cam).copy() for cam in self.configs}

    def view(self, camera: str, height: int, width: int, show_arms: bool = True) -> np.ndarray:
        """RGB uint8 (height, width, 3) of ``camera``; ``show_arms=False`` draws the board and ink only."""
        cam_id = self._check(camera)
        key = (int(height), int(width))
        r = self._views.get(key)
        if r is None:
            r = self._views[key] = mujoco.Renderer(self.model, height=key[0], width=key[1])
        opt = mujoco.MjvOption()
        if not show_arms:
            opt.geomgroup[:] = BOARD_GEOM_GROUPS
        r.update_scene(self.data, camera=cam_id, scene_option=opt)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return r.render().copy()

    def pose(self, camera: str) -> tuple[np.ndarray, np.ndarray, float]:
        """Position (3,) m, ``base_R_camera`` (3, 3) (looking along its -z, y up), vertical field of view (deg)."""
        i = self._check(camera)
        return self.data.cam_xpos[i].copy(), self.data.cam_xmat[i].reshape(3, 3).copy(), float(self.model.cam_fovy[i])

    def close(self) -> None:
        for r in (*self._session.values(), *self._views.values()):
            r.close()
        self._session = {}
        self._views = {}
