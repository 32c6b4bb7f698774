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

Velocity probe (``--probe-velocity``): on the frames where the follower moves, the same query is
repeated with the state's joint velocities zeroed and reversed (same images, force, noise); the
first chunk step's lead x_eq - x_f along the stroke, signed by the demonstrated lead, tells whether
the policy reads the direction of the stroke from dq (a follower at rest then gets no lead).

Stiffness (policies that output log K): the first chunk step's K_x of every query against the
recorded label: geometric means over the queries where the label is masked in (``k_x_label``,
``k_x_pred_masked``) and over every query (``k_x_pred_all``, the statistic of the paper's commanded
K_x over executed steps). The CLI contrasts them by manner over the episodes (Cohen's d on log K_x):
whether the network learned the manner's stiffness, apart from what closed-loop drift does to it.

    python -m pipelines.cli open-loop --policy ours [--seed 0] [--episodes N] [--probe-velocity]
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from compliance.control import TemporalEnsembler
from compliance.learning.policies.modeling_compliance_smolvla import (
    STATE_JOINT_VEL,
    STATE_TCP_POS,
)

__all__ = ["stroke_axis", "open_loop_strokes", "stroke_metrics", "stiffness_metrics", "velocity_probe",
           "run_open_loop", "K_AXES"]

K_AXES = ("x", "y", "z")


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


def stiffness_metrics(predicted: np.ndarray, labelled: np.ndarray, mask: np.ndarray) -> dict:
    """Geometric-mean K per translational axis of one episode's queries.

    ``predicted``, ``labelled``: (n, 6) log K (N/m, N m/rad) at the query frames; ``mask`` (n, 6) bool,
    the label's identifiability mask. Returns ``k_<axis>_label`` and ``k_<axis>_pred_masked`` over the
    masked-in queries (NaN where none) and ``k_<axis>_pred_all`` over every query.
    """
    pred = np.asarray(predicted, float).reshape(-1, 6)
    lab = np.asarray(labelled, float).reshape(-1, 6)
    m = np.asarray(mask, bool).reshape(-1, 6)
    nan = float("nan")
    out = {}
    for i, a in enumerate(K_AXES):
        sel = m[:, i]
        out[f"k_{a}_label"] = float(np.exp(lab[sel, i].mean())) if sel.any() else nan
        out[f"k_{a}_pred_masked"] = float(np.exp(pred[sel, i].mean())) if sel.any() else nan
        out[f"k_{a}_pred_all"] = float(np.exp(pred[:, i].mean())) if len(pred) else nan
    return out


def open_loop_strokes(checkpoint_dir: str | Path, dataset_root: str | Path, repo_id: str, episodes: Sequence[int],
                      *, replan_every: int = 3, m: float = 0.05, seed: int = 0, progress: bool = True,
                      probe_velocity: bool = False) -> pd.DataFrame:
    """:func:`stroke_metrics` of the checkpoint's policy on each of ``episodes`` of the dataset (one row each).

    ``probe_velocity``: also the velocity probe (module docstring), three predictions per query.
    A policy trained with an x_eq history gets the demonstrated x_eq at its offsets (teacher forcing).
    """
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
        chunks, probes = [], []
        k_pred, k_label, k_mask = [], [], []
        task = None
        for i in tqdm(range(n), desc=f"episode {ep}", disable=not progress, leave=False):
            item = ds[i]
            demo[i] = item["action"][0, :3].numpy()
            if i % replan_every:
                continue
            images = {cam: np.rint(item[f"observation.images.{cam}"].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
                      for cam in ("scene", "wrist")}
            task = item["task"]
            state, force = item["observation.state"].numpy(), item["observation.force_history"].numpy()
            hist = (np.stack([demo[max(i - o, 0)] for o in predictor.history_offsets])
                    if predictor.history_offsets else None)
            noise = torch.randn(shape, generator=gen)
            out = predictor.predict(images, state, force, task, noise=noise, x_eq_history=hist)
            chunks.append((i, out["x_eq"][:, :3]))
            if out.get("log_k") is not None:
                k_pred.append(out["log_k"][0])
                k_label.append(item["action"][0, 6:12].numpy())
                k_mask.append(item["action.log_k_mask"][0].numpy())
            if probe_velocity and np.linalg.norm(state[STATE_JOINT_VEL]) > PROBE_MIN_DQ:
                leads = [out["x_eq"][0, :3] - state[STATE_TCP_POS]]
                for dq in (np.zeros(7), -state[STATE_JOINT_VEL]):
                    probed = state.copy()
                    probed[STATE_JOINT_VEL] = dq
                    leads.append(predictor.predict(images, probed, force, task, noise=noise,
                                                   x_eq_history=hist)["x_eq"][0, :3] - state[STATE_TCP_POS])
                probes.append((demo[i] - state[STATE_TCP_POS], *leads))
        row = {"episode": int(ep), "task": task, **stroke_metrics(chunks, demo, m=m)}
        if k_pred:
            row.update(stiffness_metrics(np.array(k_pred), np.array(k_label), np.array(k_mask)))
        if probe_velocity:
            row.update(velocity_probe(probes, stroke_axis(demo)[1]))
        rows.append(row)
    df = pd.DataFrame(rows)
    if len(df):
        df["ensembled_over_demonstrated"] = df["std_ensembled_m"] / df["std_demonstrated_m"]
        df["newest_over_demonstrated"] = df["std_newest_m"] / df["std_demonstrated_m"]
        df["chunk_over_demonstrated_span"] = df["chunk_span_m"] / df["demonstrated_span_m"]
    return df


PROBE_MIN_DQ = 0.05  # rad/s: the probe's moving frames


def velocity_probe(probes: Sequence[tuple[np.ndarray, ...]], axis: np.ndarray) -> dict:
    """Mean leads along the stroke (m), signed so that the demonstrated lead of each frame counts positive.

    probes: per moving frame, (demonstrated, predicted, predicted with dq = 0, predicted with -dq)
    x_eq - x_f (3,) m at the query; axis (3,) the stroke axis.
    """
    if not probes:
        return {"probe_frames": 0, "lead_demonstrated_m": np.nan, "lead_predicted_m": np.nan,
                "lead_dq_zero_m": np.nan, "lead_dq_reversed_m": np.nan}
    a = np.asarray(probes) @ np.asarray(axis)  # (n, 4)
    sign = np.where(a[:, 0] >= 0, 1.0, -1.0)
    mean = (a * sign[:, None]).mean(axis=0)
    return {"probe_frames": len(a), "lead_demonstrated_m": float(mean[0]), "lead_predicted_m": float(mean[1]),
            "lead_dq_zero_m": float(mean[2]), "lead_dq_reversed_m": float(mean[3])}


def run_open_loop(policy: str, seed: int = 0, max_episodes: int | None = None, data_dir: str | None = None,
                  probe_velocity: bool = False) -> pd.DataFrame:
    """:func:`open_loop_strokes` of a trained policy of the project's storage on the dataset's
    held-out episodes (the ``lerobot_dataset`` split): the checkpoint training handed on."""
    from assets.learning import REPO_ID, TrainingConfig, policy_folder
    from compliance.learning.dataset import load_episode_meta, split_episodes
    from resources.storage import default_data_dir

    base = Path(data_dir or default_data_dir())
    root = base / "datasets" / REPO_ID.replace("/", "__")
    ckpts = base / "policies" / policy_folder(policy, seed, TrainingConfig().observation) / "checkpoints"
    pointer = next((ckpts / n for n in ("best", "last") if (ckpts / n).is_file()), None)
    if pointer is None:
        raise FileNotFoundError(f"{ckpts}: no checkpoint of policy {policy!r} seed {seed}; train it first")
    meta = load_episode_meta(root)
    held_out = split_episodes(meta, by="session", val_fraction=0.2, test_fraction=0.0, seed=0)["val"]
    episodes = list(map(int, held_out))[:max_episodes]
    df = open_loop_strokes(ckpts / pointer.read_text().strip() / "pretrained_model", root, REPO_ID, episodes, seed=seed,
                           probe_velocity=probe_velocity)
    return df.merge(meta[["episode_index", "session_id", "manner"]], left_on="episode",
                    right_on="episode_index").drop(columns="episode_index")


def stiffness_by_manner(df: pd.DataFrame) -> pd.DataFrame:
    """Firmly vs normally over episodes (rows of :func:`run_open_loop` with ``manner``) of the label,
    the prediction at the masked-in queries and at every query, per translational axis: geometric
    means, Cohen's d on log K and the Mann-Whitney p (:func:`compliance.identification.stats.contrast`)."""
    from compliance.identification.stats import contrast

    rows = []
    for a in K_AXES:
        for kind in ("label", "pred_masked", "pred_all"):
            c = f"k_{a}_{kind}"
            if c not in df:
                continue
            f = df.loc[df["manner"] == "firmly", c].dropna()
            n = df.loc[df["manner"] == "normally", c].dropna()
            rows.append({"axis": a, "figure": kind, **contrast(f, n, log=True)})
    return pd.DataFrame(rows)
