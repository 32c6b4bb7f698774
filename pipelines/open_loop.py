"""Open-loop strokes of a trained policy on held-out demonstrations: does the network, or the
temporal ensembling, shrink the wiping strokes?

The policy is queried every ``replan_every`` frames of a held-out episode on the recorded
observation (images, state, force history, instruction: teacher forcing, so closed-loop drift
plays no part), with fresh flow-matching noise at each query as in a rollout. From the chunks'
x_eq positions three trajectories are built at the dataset's 30 Hz frames:

* ``newest``: every frame takes the most recent chunk that covers it (receding horizon);
* ``ensembled``: the paper's temporal ensembling of every covering chunk
  (:class:`compliance.control.TemporalEnsembler`, weights ``exp(-m age)``);
* ``demonstrated``: the recorded x_eq (the leader pose).

Each is projected on the stroke axis, the first principal axis of the demonstrated x_eq positions
of the episode (metres, origin at their mean). Reported per episode: the standard deviation of the
three along it, and the mean over queries of a chunk's own span (max - min over its horizon) against
the demonstrated span over the same frames. A network that predicts full strokes but disagrees
with itself from one query to the next shows full chunk spans and a small ensembled deviation; a
network that predicts small strokes shows small chunk spans already.

    python -m pipelines.cli open-loop --policy ours [--seed 0] [--episodes N]
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from compliance.control import TemporalEnsembler

__all__ = ["stroke_axis", "open_loop_strokes", "stroke_metrics", "run_open_loop"]


def stroke_axis(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean (3,), unit axis (3,)) of the largest spread of ``positions`` (N, 3) m."""
    p = np.asarray(positions, float)
    mean = p.mean(0)
    _, _, vt = np.linalg.svd(p - mean, full_matrices=False)
    return mean, vt[0]


def stroke_metrics(chunks: Sequence[tuple[int, np.ndarray]], demonstrated: np.ndarray, *, m: float = 0.05) -> dict:
    """Stroke figures of one episode.

    ``chunks``: (query frame, predicted x_eq positions (H, 3) m for frames query .. query + H - 1),
    in query order; ``demonstrated`` (N, 3) m, the recorded x_eq per frame. Frames before the first
    query or past every chunk are left out of the comparison.
    """
    demo = np.asarray(demonstrated, float)
    n = demo.shape[0]
    mean, axis = stroke_axis(demo)
    ens = TemporalEnsembler(m=m, rotation_slice=None)
    newest = np.full(n, np.nan)
    ensembled = np.full(n, np.nan)
    spans = []
    order = list(chunks)
    k = 0
    for t in range(n):
        while k < len(order) and order[k][0] <= t:
            s, pos = order[k]
            pos = np.asarray(pos, float)
            ens.add_chunk(pos, s)
            h = min(pos.shape[0], n - s)
            if h >= 2:
                along = (pos[:h] - mean) @ axis
                shown = (demo[s:s + h] - mean) @ axis
                spans.append((float(np.ptp(along)), float(np.ptp(shown))))
            k += 1
        if not ens.covers(t):
            continue
        ensembled[t] = (ens.query(t) - mean) @ axis
        s, pos = max((c for c in order[:k] if c[0] <= t < c[0] + len(c[1])), key=lambda c: c[0])
        newest[t] = (np.asarray(pos[t - s], float) - mean) @ axis
        ens.prune(t)
    ok = np.isfinite(ensembled)
    shown = (demo - mean) @ axis
    sp = np.asarray(spans).reshape(-1, 2)
    return {
        "frames": int(ok.sum()),
        "std_demonstrated_m": float(np.std(shown[ok])) if ok.any() else float("nan"),
        "std_newest_m": float(np.std(newest[ok])) if ok.any() else float("nan"),
        "std_ensembled_m": float(np.std(ensembled[ok])) if ok.any() else float("nan"),
        "chunk_span_m": float(sp[:, 0].mean()) if len(sp) else float("nan"),
        "demonstrated_span_m": float(sp[:, 1].mean()) if len(sp) else float("nan"),
        "tracking_rms_ensembled_m": float(np.sqrt(np.mean((ensembled[ok] - shown[ok]) ** 2))) if ok.any() else float("nan"),
    }


def open_loop_strokes(checkpoint_dir: str | Path, dataset_root: str | Path, repo_id: str, episodes: Sequence[int],
                      *, replan_every: int = 3, m: float = 0.05, seed: int = 0, progress: bool = True) -> pd.DataFrame:
    """:func:`stroke_metrics` of the checkpoint's policy on each of ``episodes`` of the dataset (one row each)."""
    import torch
    from tqdm import tqdm

    from compliance.learning.dataset import open_dataset
    from compliance.learning.inference import ChunkPredictor

    predictor = ChunkPredictor(checkpoint_dir, device="cpu")
    H = predictor.chunk_size
    gen = torch.Generator().manual_seed(int(seed))
    shape = (1, H, int(predictor.config.max_action_dim))
    rows = []
    for ep in episodes:
        ds = open_dataset(dataset_root, repo_id, chunk_size=H, episodes=[int(ep)])
        n = len(ds)
        demo = np.empty((n, 3))
        chunks = []
        task = None
        for i in tqdm(range(n), desc=f"episode {ep}", disable=not progress, leave=False):
            item = ds[i]
            demo[i] = item["action"][0, :3].numpy()
            if i % replan_every:
                continue
            images = {cam: np.rint(item[f"observation.images.{cam}"].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
                      for cam in ("scene", "wrist")}
            task = item["task"]
            out = predictor.predict(images, item["observation.state"].numpy(), item["observation.force_history"].numpy(),
                                    task, noise=torch.randn(shape, generator=gen))
            chunks.append((i, out["x_eq"][:, :3]))
        rows.append({"episode": int(ep), "task": task, **stroke_metrics(chunks, demo, m=m)})
    df = pd.DataFrame(rows)
    if len(df):
        df["ensembled_over_demonstrated"] = df["std_ensembled_m"] / df["std_demonstrated_m"]
        df["newest_over_demonstrated"] = df["std_newest_m"] / df["std_demonstrated_m"]
        df["chunk_over_demonstrated_span"] = df["chunk_span_m"] / df["demonstrated_span_m"]
    return df


def run_open_loop(policy: str, seed: int = 0, max_episodes: int | None = None, data_dir: str | None = None) -> pd.DataFrame:
    """:func:`open_loop_strokes` of a trained policy of the project's storage on the dataset's
    held-out episodes (the ``lerobot_dataset`` split): the checkpoint training handed on."""
    from assets.learning import REPO_ID
    from compliance.learning.dataset import load_episode_meta, split_episodes
    from resources.storage import default_data_dir

    base = Path(data_dir or default_data_dir())
    root = base / "datasets" / REPO_ID.replace("/", "__")
    ckpts = base / "policies" / f"{policy}-seed{seed}" / "checkpoints"
    pointer = next((ckpts / n for n in ("best", "last") if (ckpts / n).is_file()), None)
    if pointer is None:
        raise FileNotFoundError(f"{ckpts}: no checkpoint of policy {policy!r} seed {seed}; train it first")
    meta = load_episode_meta(root)
    held_out = split_episodes(meta, by="session", val_fraction=0.2, test_fraction=0.0, seed=0)["val"]
    episodes = list(map(int, held_out))[:max_episodes]
    df = open_loop_strokes(ckpts / pointer.read_text().strip() / "pretrained_model", root, REPO_ID, episodes, seed=seed)
    return df.merge(meta[["episode_index", "session_id"]], left_on="episode", right_on="episode_index").drop(
        columns="episode_index")
