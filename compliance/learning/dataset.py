"""LeRobot v3 export of compliance demonstrations, episode metadata, and session/operator splits.

Layout written with lerobot 0.6.1's own writer (``LeRobotDataset.create`` / ``add_frame`` /
``save_episode`` / ``finalize``) at 30 fps:

  observation.images.scene, observation.images.wrist  video (H, W, 3)
  observation.state          float32 (20,)   [q, dq, x_f]
  observation.force_history  float32 (20, 6) trailing 500 ms of estimated wrench, oldest first
  action                     float32 (12,)   [x_eq (6), log K (6)]
  action.log_k_mask          bool (6,)       True where the log K label is valid (lerobot stores numpy
                                             bool as a parquet bool column and returns torch.bool)
  task                       "wipe the {referent} mark {manner}"

Episode metadata (session, operator, manner, referent) is a side table
``meta/compliance_episodes.parquet`` (one row per episode_index) in the dataset root, and the log K
statistics over valid labels only are ``meta/compliance_stats.json`` (lerobot's own ``action`` stats
include masked-out filler values, so normalisation of the log K dims uses these instead).

Rebuild policy: deterministic full rebuild. The dataset is written into a temporary sibling
directory and swapped in with renames, so a reader never sees a half-written dataset and a rebuild
from the same episodes yields the same decoded frames and identical parquet arrays. Incremental
appends were rejected: a changed label in one session changes dataset-wide statistics and the
episode order, which an append cannot fix.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .episode import CAMERAS, FORCE_HISTORY_LEN, STATE_DIM, WRENCH_DIM, EpisodeFrames

FPS = 30
ROBOT_TYPE = "fr3"
VIDEO_BACKEND = "pyav"
IMAGE_KEYS = tuple(f"observation.images.{cam}" for cam in CAMERAS)
STATE_KEY = "observation.state"
FORCE_KEY = "observation.force_history"
ACTION_KEY = "action"
MASK_KEY = "action.log_k_mask"
EPISODES_TABLE = "meta/compliance_episodes.parquet"
STATS_FILE = "meta/compliance_stats.json"
STATE_NAMES = (
    [f"q{i}" for i in range(7)]
    + [f"dq{i}" for i in range(7)]
    + ["x", "y", "z", "rx", "ry", "rz"]
)
ACTION_NAMES = ["x_eq_" + a for a in ("x", "y", "z", "rx", "ry", "rz")] + [
    "log_k_" + a for a in ("x", "y", "z", "rx", "ry", "rz")
]
AXIS_NAMES = ["x", "y", "z", "rx", "ry", "rz"]


def dataset_features(image_shapes: dict[str, tuple[int, int]], use_videos: bool = True) -> dict:
    """LeRobot feature spec for cameras of the given (H, W)."""
    kind = "video" if use_videos else "image"
    features = {
        f"observation.images.{cam}": {
            "dtype": kind,
            "shape": (int(h), int(w), 3),
            "names": ["height", "width", "channels"],
        }
        for cam, (h, w) in image_shapes.items()
    }
    features[STATE_KEY] = {"dtype": "float32", "shape": (STATE_DIM,), "names": STATE_NAMES}
    features[FORCE_KEY] = {
        "dtype": "float32",
        "shape": (FORCE_HISTORY_LEN, WRENCH_DIM),
        "names": ["sample", "axis"],
    }
    features[ACTION_KEY] = {"dtype": "float32", "shape": (12,), "names": ACTION_NAMES}
    features[MASK_KEY] = {"dtype": "bool", "shape": (6,), "names": AXIS_NAMES}
    return features


@dataclass(frozen=True)
class ExportSummary:
    """What an export wrote: counts, demonstration minutes, and bytes on disk."""

    root: Path
    repo_id: str
    num_episodes: int
    num_frames: int
    minutes: float
    size_bytes: int

    @property
    def mb_per_minute(self) -> float:
        return self.size_bytes / 1e6 / self.minutes if self.minutes > 0 else float("nan")


def _tree_size(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def _masked_log_k_stats(episodes: list[EpisodeFrames]) -> dict:
    log_k = np.concatenate([e.log_k for e in episodes]).astype(np.float64)
    mask = np.concatenate([e.log_k_mask for e in episodes])
    count = mask.sum(axis=0)
    mean = np.where(count > 0, (log_k * mask).sum(0) / np.maximum(count, 1), 0.0)
    var = np.where(count > 0, (((log_k - mean) ** 2) * mask).sum(0) / np.maximum(count, 1), 1.0)
    std = np.sqrt(var)
    big = np.where(mask, log_k, np.inf).min(0)
    small = np.where(mask, log_k, -np.inf).max(0)
    return {
        "log_k_mean": mean.tolist(),
        "log_k_std": std.tolist(),
        "log_k_min": np.where(count > 0, big, 0.0).tolist(),
        "log_k_max": np.where(count > 0, small, 0.0).tolist(),
        "log_k_count": count.astype(int).tolist(),
    }


def export_lerobot_dataset(
    episodes: Iterable[EpisodeFrames],
    root: str | Path,
    repo_id: str,
    *,
    use_videos: bool = True,
    robot_type: str = ROBOT_TYPE,
) -> ExportSummary:
    """Write ``episodes`` (in the given order) as a LeRobot v3 dataset at ``root``, replacing it.

    Episode i of the iterable becomes ``episode_index`` i. All episodes must share fps = 30 and
    per-camera image shapes. Returns an ExportSummary (size includes videos, parquet and meta).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    episodes = list(episodes)
    if not episodes:
        raise ValueError("episodes: expected at least one EpisodeFrames, found none")
    for i, ep in enumerate(episodes):
        if not isinstance(ep, EpisodeFrames):
            raise TypeError(f"episodes[{i}]: expected EpisodeFrames, found {type(ep).__name__}")
        if abs(ep.fps - FPS) > 1e-9:
            raise ValueError(f"episodes[{i}].fps: expected {FPS}, found {ep.fps}")
    shapes = {cam: episodes[0].images[cam].shape[1:3] for cam in CAMERAS}
    for i, ep in enumerate(episodes):
        for cam in CAMERAS:
            if ep.images[cam].shape[1:3] != shapes[cam]:
                raise ValueError(
                    f"episodes[{i}].images[{cam!r}]: expected (H, W) = {tuple(shapes[cam])} like "
                    f"episode 0, found {ep.images[cam].shape[1:3]}"
                )

    root = Path(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    staging_parent = Path(tempfile.mkdtemp(prefix=f".{root.name}.build-", dir=root.parent))
    staging = staging_parent / root.name
    try:
        ds = LeRobotDataset.create(
            repo_id=repo_id,
            fps=FPS,
            features=dataset_features(shapes, use_videos),
            root=staging,
            robot_type=robot_type,
            use_videos=use_videos,
            video_backend=VIDEO_BACKEND,
        )
        rows = []
        for index, ep in enumerate(episodes):
            action = ep.action
            for f in range(ep.num_frames):
                frame = {f"observation.images.{cam}": ep.images[cam][f] for cam in CAMERAS}
                frame[STATE_KEY] = ep.state[f]
                frame[FORCE_KEY] = ep.force_history[f]
                frame[ACTION_KEY] = action[f]
                frame[MASK_KEY] = ep.log_k_mask[f]
                frame["task"] = ep.task
                ds.add_frame(frame)
            ds.save_episode(parallel_encoding=False)
            rows.append(
                {
                    "episode_index": index,
                    "session_id": ep.session_id,
                    "operator": ep.operator,
                    "manner": ep.manner,
                    "referent": ep.referent,
                    "task": ep.task,
                    "num_frames": ep.num_frames,
                    "duration_s": ep.duration_s,
                    "log_k_valid_fraction": float(ep.log_k_mask.mean()),
                }
            )
        ds.finalize()
        pd.DataFrame(rows).to_parquet(staging / EPISODES_TABLE, index=False)
        (staging / STATS_FILE).write_text(json.dumps(_masked_log_k_stats(episodes), indent=2))

        # Swap in: old -> backup, new -> root, drop backup (each step a rename).
        backup = None
        if root.exists():
            backup = staging_parent / (root.name + ".old")
            os.replace(root, backup)
        os.replace(staging, root)
        if backup is not None:
            shutil.rmtree(backup, ignore_errors=True)
    finally:
        shutil.rmtree(staging_parent, ignore_errors=True)

    num_frames = sum(ep.num_frames for ep in episodes)
    return ExportSummary(
        root=root,
        repo_id=repo_id,
        num_episodes=len(episodes),
        num_frames=num_frames,
        minutes=num_frames / FPS / 60.0,
        size_bytes=_tree_size(root),
    )


def load_episode_meta(root: str | Path) -> pd.DataFrame:
    """The side table (episode_index, session_id, operator, manner, referent, task, num_frames, ...)."""
    path = Path(root) / EPISODES_TABLE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no compliance episode table; export the dataset first")
    return pd.read_parquet(path)


def load_log_k_stats(root: str | Path) -> dict[str, np.ndarray]:
    """Masked log K statistics: mean, std, min, max (6,) and count (6,)."""
    path = Path(root) / STATS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no compliance stats; export the dataset first")
    raw = json.loads(path.read_text())
    return {k.removeprefix("log_k_"): np.asarray(v, dtype=np.float64) for k, v in raw.items()}


def split_episodes(
    meta: pd.DataFrame,
    by: str = "session",
    val_fraction: float = 0.15,
    test_fraction: float = 0.15,
    seed: int = 0,
) -> dict[str, list[int]]:
    """Split episodes into train / val / test by whole sessions or whole operators (never by frame).

    Groups (unique session_id or operator values) are shuffled with ``seed``; the val and test
    splits get round(fraction * n_groups) groups each (at least one when the fraction is > 0 and
    enough groups remain for a non-empty train split). Returns {"train", "val", "test"} -> sorted
    episode indices.
    """
    column = {"session": "session_id", "operator": "operator"}.get(by)
    if column is None:
        raise ValueError(f"by: expected 'session' or 'operator', found {by!r}")
    for name, frac in (("val_fraction", val_fraction), ("test_fraction", test_fraction)):
        if not (0.0 <= frac < 1.0):
            raise ValueError(f"{name}: expected a value in [0, 1), found {frac}")
    if val_fraction + test_fraction >= 1.0:
        raise ValueError(
            f"val_fraction + test_fraction: expected < 1, found {val_fraction + test_fraction}"
        )
    missing = {"episode_index", column} - set(meta.columns)
    if missing:
        raise ValueError(f"meta: missing columns {sorted(missing)}; found {sorted(meta.columns)}")
    groups = sorted(meta[column].astype(str).unique())
    n = len(groups)
    rng = np.random.default_rng(seed)
    order = [groups[i] for i in rng.permutation(n)]

    def count(frac: float) -> int:
        return 0 if frac == 0 else max(1, int(round(frac * n)))

    n_test, n_val = count(test_fraction), count(val_fraction)
    if n_test + n_val >= n:
        raise ValueError(
            f"split_episodes: {n} {by} group(s) cannot give non-empty train, {n_val} val and "
            f"{n_test} test group(s); record more {by}s or lower the fractions"
        )
    test_groups, val_groups = set(order[:n_test]), set(order[n_test : n_test + n_val])
    out: dict[str, list[int]] = {"train": [], "val": [], "test": []}
    for idx, key in zip(meta["episode_index"].astype(int), meta[column].astype(str), strict=True):
        split = "test" if key in test_groups else "val" if key in val_groups else "train"
        out[split].append(int(idx))
    return {k: sorted(v) for k, v in out.items()}


def chunk_delta_timestamps(chunk_size: int = 32, fps: float = FPS) -> dict[str, list[float]]:
    """delta_timestamps that make each item carry an action chunk and its mask of ``chunk_size`` steps."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size: expected >= 1, found {chunk_size}")
    deltas = [i / fps for i in range(chunk_size)]
    return {ACTION_KEY: deltas, MASK_KEY: list(deltas)}


def open_dataset(
    root: str | Path,
    repo_id: str,
    chunk_size: int = 32,
    episodes: list[int] | None = None,
):
    """Open the exported dataset with action chunks (``action`` (H, 12), ``action.log_k_mask`` (H, 6))."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(
        repo_id,
        root=root,
        episodes=episodes,
        delta_timestamps=chunk_delta_timestamps(chunk_size),
        video_backend=VIDEO_BACKEND,
    )
