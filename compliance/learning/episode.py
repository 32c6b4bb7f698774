"""The input contract of the learning stage: one demonstration episode resampled to 30 Hz frames."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from compliance.session import MANNERS, REFERENTS
from compliance.session import instruction_for as task_string

CAMERAS = ("scene", "wrist")
STATE_DIM = 20  # q (7), dq (7), x_f (6: position m, rotation vector rad; base frame)
FORCE_HISTORY_LEN = 20  # trailing 500 ms of estimated wrench, resampled to 20 samples
WRENCH_DIM = 6
POSE_DIM = 6
FPS = 30.0


__all__ = ["CAMERAS", "MANNERS", "REFERENTS", "STATE_DIM", "FORCE_HISTORY_LEN", "WRENCH_DIM", "POSE_DIM", "FPS",
           "task_string", "EpisodeFrames", "synthetic_episode"]


@dataclass
class EpisodeFrames:
    """One demonstration as M frames at ``fps`` (30 Hz).

    Arrays (M = number of frames):
      timestamp (M,) float64 s, strictly increasing, spaced 1/fps (from 0 or any start);
      images: {"scene": (M, H, W, 3) uint8, "wrist": (M, H, W, 3) uint8} (H, W per camera);
      state (M, 20) float32 = [q (7) rad, dq (7) rad/s, x_f (6) m | rad, TCP pose, base frame];
      force_history (M, 20, 6) float32 N | N m, the trailing 500 ms of estimated wrench
        (tool on environment, base frame), oldest first;
      x_eq (M, 6) float32, leader TCP pose [m, rotation vector rad], base frame;
      log_k (M, 6) float32, natural log of stiffness (N/m, N m/rad) in the contact frame;
        finite everywhere, any value where masked out;
      log_k_mask (M, 6) bool, True where the log K label is valid.
    """

    session_id: str
    operator: str
    manner: str
    referent: str
    timestamp: np.ndarray
    images: dict[str, np.ndarray]
    state: np.ndarray
    force_history: np.ndarray
    x_eq: np.ndarray
    log_k: np.ndarray
    log_k_mask: np.ndarray
    task: str = ""
    fps: float = FPS
    extras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("session_id", "operator"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise ValueError(f"EpisodeFrames.{name}: expected a non-empty str, found {value!r}")
        expected_task = task_string(self.referent, self.manner)
        if self.task == "":
            self.task = expected_task
        elif self.task != expected_task:
            raise ValueError(f"EpisodeFrames.task: expected {expected_task!r}, found {self.task!r}")
        if not np.isfinite(self.fps) or self.fps <= 0:
            raise ValueError(f"EpisodeFrames.fps: expected a positive finite number, found {self.fps!r}")

        ts = np.asarray(self.timestamp)
        if ts.ndim != 1 or ts.shape[0] < 1:
            raise ValueError(f"EpisodeFrames.timestamp: expected shape (M,) with M >= 1, found {ts.shape}")
        if not np.issubdtype(ts.dtype, np.floating) or not np.all(np.isfinite(ts)):
            raise ValueError(f"EpisodeFrames.timestamp: expected finite floats, found dtype {ts.dtype}")
        m = ts.shape[0]
        if m > 1:
            dt = np.diff(ts)
            bad = np.flatnonzero(np.abs(dt - 1.0 / self.fps) > 1e-3 / self.fps)
            if bad.size:
                raise ValueError(
                    f"EpisodeFrames.timestamp: expected spacing 1/fps = {1.0 / self.fps:.6f} s, found "
                    f"{dt[bad[0]]:.6f} s between frames {bad[0]} and {bad[0] + 1}"
                )
        self.timestamp = ts.astype(np.float64)

        if not isinstance(self.images, dict) or set(self.images) != set(CAMERAS):
            found = sorted(self.images) if isinstance(self.images, dict) else type(self.images).__name__
            raise ValueError(f"EpisodeFrames.images: expected cameras {list(CAMERAS)}, found {found}")
        for cam in CAMERAS:
            img = self.images[cam]
            if not isinstance(img, np.ndarray) or img.dtype != np.uint8:
                raise ValueError(
                    f"EpisodeFrames.images[{cam!r}]: expected uint8 ndarray, found "
                    f"{getattr(img, 'dtype', type(img).__name__)}"
                )
            if img.ndim != 4 or img.shape[0] != m or img.shape[3] != 3 or min(img.shape[1:3]) < 1:
                raise ValueError(
                    f"EpisodeFrames.images[{cam!r}]: expected shape ({m}, H, W, 3), found {img.shape}"
                )

        self.state = self._float_array("state", self.state, (m, STATE_DIM))
        self.force_history = self._float_array(
            "force_history", self.force_history, (m, FORCE_HISTORY_LEN, WRENCH_DIM)
        )
        self.x_eq = self._float_array("x_eq", self.x_eq, (m, POSE_DIM))
        self.log_k = self._float_array("log_k", self.log_k, (m, 6))
        mask = self.log_k_mask
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_:
            raise ValueError(
                "EpisodeFrames.log_k_mask: expected bool ndarray, found "
                f"{getattr(mask, 'dtype', type(mask).__name__)}"
            )
        if mask.shape != (m, 6):
            raise ValueError(f"EpisodeFrames.log_k_mask: expected shape {(m, 6)}, found {mask.shape}")

    @staticmethod
    def _float_array(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
        if not isinstance(value, np.ndarray) or value.dtype != np.float32:
            raise ValueError(
                f"EpisodeFrames.{name}: expected float32 ndarray, found "
                f"{getattr(value, 'dtype', type(value).__name__)}"
            )
        if value.shape != shape:
            raise ValueError(f"EpisodeFrames.{name}: expected shape {shape}, found {value.shape}")
        if not np.all(np.isfinite(value)):
            idx = tuple(int(i) for i in np.argwhere(~np.isfinite(value))[0])
            raise ValueError(f"EpisodeFrames.{name}: expected finite values, found {value[idx]} at {idx}")
        return value

    @property
    def num_frames(self) -> int:
        return int(self.timestamp.shape[0])

    @property
    def duration_s(self) -> float:
        return self.num_frames / self.fps

    @property
    def action(self) -> np.ndarray:
        """(M, 12) float32 = [x_eq (6), log K (6)], the dataset's ``action`` column."""
        return np.concatenate([self.x_eq, self.log_k], axis=1).astype(np.float32)


def synthetic_episode(
    rng: np.random.Generator,
    session_id: str,
    operator: str,
    manner: str,
    referent: str,
    num_frames: int = 40,
    image_size: int = 32,
) -> EpisodeFrames:
    """A small physically plausible episode for tests and demos (seeded by ``rng``).

    The stiffness label depends on the manner (firm wiping is stiffer along the board normal) and
    the contact force along z follows k_z times a small penetration, so a policy can learn both.
    """
    t = np.arange(num_frames) / FPS
    q = (0.3 * np.sin(0.5 * t[:, None] + np.arange(7)[None, :])).astype(np.float32)
    dq = np.gradient(q, 1.0 / FPS, axis=0).astype(np.float32)
    side = -1.0 if referent == "left" else 1.0
    x_f = np.zeros((num_frames, 6), np.float32)
    x_f[:, 0] = 0.45 + 0.05 * np.sin(2 * np.pi * 0.5 * t)
    x_f[:, 1] = side * 0.1 + 0.03 * np.cos(2 * np.pi * 0.5 * t)
    x_f[:, 2] = 0.3
    x_f[:, 3] = np.pi
    state = np.concatenate([q, dq, x_f], axis=1).astype(np.float32)
    firm = manner == "firmly"
    log_kz = np.log(900.0 if firm else 250.0)
    log_k = np.empty((num_frames, 6), np.float32)
    log_k[:, :3] = np.log([150.0, 150.0, 1.0])
    log_k[:, 2] = log_kz + 0.05 * rng.standard_normal(num_frames)
    log_k[:, 3:] = np.log(5.0)
    penetration = 0.01 if firm else 0.02
    x_eq = x_f.copy()
    x_eq[:, 2] -= penetration
    fz = np.exp(log_k[:, 2]) * penetration
    force_history = np.zeros((num_frames, FORCE_HISTORY_LEN, 6), np.float32)
    force_history[:, :, 2] = fz[:, None] + 0.3 * rng.standard_normal((num_frames, FORCE_HISTORY_LEN))
    force_history[:, :, :2] = 0.3 * rng.standard_normal((num_frames, FORCE_HISTORY_LEN, 2))
    mask = np.zeros((num_frames, 6), bool)
    mask[:, :3] = rng.random((num_frames, 3)) < 0.8
    log_k[~mask] = 0.0
    images = {}
    for cam in CAMERAS:
        img = rng.integers(0, 40, (num_frames, image_size, image_size, 3), dtype=np.uint8)
        col = image_size // 4 if referent == "left" else 3 * image_size // 4
        img[:, image_size // 3 : 2 * image_size // 3, col - 2 : col + 2, 0] = 220 if firm else 140
        images[cam] = img
    return EpisodeFrames(
        session_id=session_id,
        operator=operator,
        manner=manner,
        referent=referent,
        timestamp=t,
        images=images,
        state=state,
        force_history=force_history,
        x_eq=x_eq.astype(np.float32),
        log_k=log_k,
        log_k_mask=mask,
    )
