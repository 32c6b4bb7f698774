"""Training of the compliance policies on an exported LeRobot dataset: profiles, checkpoints, resume.

The loop is lerobot's own training path reduced to its parts: the policy's registered config and
class (resolved through ``lerobot.policies.factory``), its pre/post-processors from
``make_pre_post_processors`` with dataset statistics, the optimizer from the config's AdamW preset,
``policy.forward`` for the loss, gradient-norm clipping, and ``save_pretrained`` checkpoints.

Checkpoint layout under ``out_dir``::

  checkpoints/<step:06d>/pretrained_model/   config.json, model.safetensors, processor jsons + stats
  checkpoints/<step:06d>/training_state.pt   optimizer state, step, RNG states, loss history
  checkpoints/last                            text file naming the latest complete step directory
  losses.csv                                  step, loss, val_loss (blank where not evaluated)
  loss_curve.png                              training loss per step and its running mean, validation loss

The validation loss is the mean per-frame loss on held-out episodes (``TrainConfig.val_episodes``)
with flow noise and time fixed per frame and no force augmentation (no token dropout, no bias), so
its curve moves only with the weights and can lie below the training loss, which has both; the
number of training steps is chosen from it. Training batches come from a
``FrameFeatureCache`` (the frozen VLM's image and instruction features computed once per frame)
when it is available: the same batches and losses as decoding the videos at every step.

A checkpoint directory is written under a temporary name and renamed when complete, and ``last`` is
replaced atomically, so an interrupted run resumes from the last complete checkpoint.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import os
import random
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from .dataset import (
    ACTION_KEY,
    FORCE_KEY,
    MASK_KEY,
    VIDEO_BACKEND,
    chunk_delta_timestamps,
    load_log_k_stats,
)
from .frame_cache import FeatureCacheUnavailable, FrameFeatureCache, evenly_spaced_rows
from .policies import PAPER_POLICIES, POLICY_TYPES


@dataclass(frozen=True)
class TrainProfile:
    """Optimisation recipe. ``backbone`` is the default backbone of the profile."""

    steps: int
    batch_size: int
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 1e-10
    grad_clip_norm: float = 10.0
    backbone: str = "tiny"
    save_every: int = 500
    log_every: int = 25
    num_workers: int = 0
    config_overrides: dict = field(default_factory=dict)
    # Validation loss on held-out episodes every ``val_every`` steps (and at the last step), over at
    # most ``val_frames`` frames spread evenly over them, with noise and flow time fixed per frame.
    val_every: int = 50
    val_frames: int = 256
    # Torch intra-op threads while training on the CPU (None: leave torch's setting). The tiny
    # backbone gains little from more, and on a shared 2-core machine two spinning OpenMP threads
    # ran a step 10x slower than one (570-770 vs 17-90 ms, loaded).
    cpu_threads: int | None = None
    # Which checkpoint the run hands on: "last", or "best_val" (the lowest validation loss, saved
    # when it is reached; needs validation episodes, else the last). ``patience_steps``: stop once
    # the validation loss has not improved by ``min_improvement`` (relative) for that many steps.
    select: str = "last"
    patience_steps: int | None = None
    min_improvement: float = 0.01

    def __post_init__(self) -> None:
        if self.select not in ("last", "best_val"):
            raise ValueError(f"TrainProfile.select: expected 'last' or 'best_val', found {self.select!r}")
        if self.patience_steps is not None and self.patience_steps < self.val_every:
            raise ValueError(f"TrainProfile.patience_steps: expected >= val_every ({self.val_every}), "
                             f"found {self.patience_steps}")


PROFILES: dict[str, TrainProfile] = {
    # The paper's recipe: 2500 steps, batch 64, AdamW 1e-4 constant, betas (0.9, 0.95), wd 1e-10, clip 10.
    "full": TrainProfile(steps=2500, batch_size=64, backbone="smolvlm2-500m", save_every=500, log_every=25, num_workers=4,
                         val_every=100),
    # The reproduction plan on 2 CPU cores: tiny backbone at 64 px, batch 16; the step count is read
    # off the validation loss curve (held-out sessions): training stops once it has not improved by
    # 1 % for 3000 steps (at most 15000, the plan's share of its 3 h on 2 cores) and hands on the
    # checkpoint of its lowest value.
    # Measured on the demo dataset (6 training, 2 held-out episodes; ours, seed 0): validation loss
    # 1.55 at step 0, 0.95 at 3000, 0.70 at 10000, 0.65 at 19400, with the training loss below it
    # from about 15000; on the reproduction plan (48 demonstrations) it still fell at 10000 steps
    # (ours 1.83 -> 0.71). 10000 steps take about 5 min per policy with the feature cache (loaded).
    "repro": TrainProfile(steps=15000, batch_size=16, backbone="tiny", save_every=1000, log_every=250, val_every=250,
                          cpu_threads=1, select="best_val", patience_steps=3000),
    # A CPU-sized profile: tiny random SmolVLM at 64 px, about 30 s per policy on 2 cores with the
    # feature cache (the 200 steps it had before the cache took as long). On the demo dataset the
    # validation loss goes 1.55 -> 1.45 at 200 steps -> 1.15 at 2000, still falling.
    "demo": TrainProfile(
        steps=2000, batch_size=8, backbone="tiny", save_every=500, log_every=100, num_workers=0, val_every=250,
        cpu_threads=1,
    ),
}


#: Named observation sets: config overrides every policy of a run gets. "paper": the paper's
#: observation (images, instruction, state [q, dq, x_f], force history). "x-eq-history" (beyond the
#: paper): the executed x_eq 3, 10 and 30 action steps back in place of the joint velocities. On the
#: hold-back reproduction dataset it was the one observation under which Ours wiped at all (4/16
#: with it, 0/16 with the paper's): from the state alone the policy cannot tell where in a stroke it
#: is once the pad stands still, and dq reads 0 there.
OBSERVATIONS: dict[str, dict] = {
    "paper": {},
    "x-eq-history": {"x_eq_history": [3, 10, 30], "state_velocity": False},
}


def _check_resumed_config(checkpoint: Path, cfg) -> None:
    """ValueError when the checkpoint to resume from was trained with other settings than the policy
    config ``cfg`` (a run folder reused for another observation set, say): resuming would mix two trainings."""
    saved = json.loads((checkpoint / "pretrained_model" / "config.json").read_text())
    for key in ("x_eq_history", "state_velocity", "action_frame", "state_in_suffix", "fitted_stiffness"):
        if key not in saved or not hasattr(cfg, key):
            continue
        want, found = getattr(cfg, key), saved[key]
        if isinstance(want, (list, tuple)) or isinstance(found, (list, tuple)):
            same = [float(v) for v in (want or [])] == [float(v) for v in (found or [])]
        else:
            same = want == found
        if not same:
            raise ValueError(f"{checkpoint}: resuming a run trained with {key}={found!r}, asked for "
                             f"{want!r}; use another output folder or resume=False")


def observation_overrides(name: str) -> dict:
    """The config overrides of the named observation set (a copy), or ValueError naming the choices."""
    if name not in OBSERVATIONS:
        raise ValueError(f"observation: expected one of {sorted(OBSERVATIONS)}, found {name!r}")
    return copy.deepcopy(OBSERVATIONS[name])


@dataclass(frozen=True)
class TrainConfig:
    """What ``train_policy`` trains, on which data, where it writes, and how.

    policy_name: "ours" | "hybrid" | "force_in" | "fixed_k" | "fitted_k" or a registered type;
      "fitted_k" needs ``config_overrides={"fitted_stiffness": [6 values]}``.
    dataset_root / repo_id: the exported LeRobot dataset; out_dir: checkpoints, losses.csv, loss curve.
    profile: "full" | "demo" | a TrainProfile; ``steps`` / ``batch_size`` / ``backbone`` override it.
    episodes: training episode indices (e.g. ``split_episodes(...)["train"]``), default all;
      val_episodes: held-out episodes for the validation loss (none: no validation loss).
    resume: continue from ``out_dir``'s last complete checkpoint (weights, optimizer, step, RNG).
    device: "cpu" | "cuda" | ..., default CUDA when present.
    accelerate: run through ``accelerate.Accelerator`` (data parallel over the processes that
      ``accelerate launch`` starts: each takes its share of every batch, the main process logs and
      saves). None: on when launched with several processes or when several GPUs are visible.
    feature_cache: precompute the frozen VLM's image and instruction features once per frame
      (``FrameFeatureCache``) instead of decoding and embedding at every step; same losses.
      None: cache when possible (VLM frozen, cache within its memory limit), else decode every
      step and say why in the log; True: cache or fail; False: decode every step.
    progress: a tqdm bar on the main process.
    """

    policy_name: str
    dataset_root: str | Path
    repo_id: str
    out_dir: str | Path
    profile: str | TrainProfile = "demo"
    seed: int = 0
    resume: bool = True
    episodes: tuple[int, ...] | None = None
    val_episodes: tuple[int, ...] | None = None
    backbone: str | None = None
    config_overrides: dict | None = None
    steps: int | None = None
    batch_size: int | None = None
    device: str | None = None
    accelerate: bool | None = None
    feature_cache: bool | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("policy_name", "repo_id"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValueError(f"TrainConfig.{name}: expected a non-empty str, found {getattr(self, name)!r}")
        if isinstance(self.profile, str):
            if self.profile not in PROFILES:
                raise ValueError(
                    f"TrainConfig.profile: expected one of {sorted(PROFILES)} or a TrainProfile, found {self.profile!r}"
                )
        elif not isinstance(self.profile, TrainProfile):
            raise TypeError(f"TrainConfig.profile: expected str or TrainProfile, found {type(self.profile).__name__}")
        for name in ("episodes", "val_episodes"):
            value = getattr(self, name)
            if value is not None:
                value = tuple(int(i) for i in value)
                object.__setattr__(self, name, value)
        if self.episodes is not None and not self.episodes:
            raise ValueError("TrainConfig.episodes: expected at least one training episode (or None for all), found none")
        if self.episodes and self.val_episodes and set(self.episodes) & set(self.val_episodes):
            raise ValueError(
                "TrainConfig.val_episodes: expected episodes disjoint from the training ones, found "
                f"{sorted(set(self.episodes) & set(self.val_episodes))} in both"
            )
        for name in ("steps", "batch_size"):
            value = getattr(self, name)
            if value is not None and int(value) < 1:
                raise ValueError(f"TrainConfig.{name}: expected >= 1, found {value}")

    def resolved_profile(self) -> TrainProfile:
        """The profile with ``steps`` / ``batch_size`` overrides applied."""
        prof = PROFILES[self.profile] if isinstance(self.profile, str) else self.profile
        if self.steps is not None:
            prof = replace(prof, steps=int(self.steps))
        if self.batch_size is not None:
            prof = replace(prof, batch_size=int(self.batch_size))
        if prof.cpu_threads is not None and prof.cpu_threads < 1:
            raise ValueError(f"TrainConfig.profile.cpu_threads: expected None or >= 1, found {prof.cpu_threads}")
        if prof.steps < 1 or prof.batch_size < 1 or prof.val_every < 1 or prof.val_frames < 1:
            raise ValueError(
                "TrainConfig.profile: expected steps, batch_size, val_every and val_frames >= 1, found "
                f"{prof.steps}, {prof.batch_size}, {prof.val_every}, {prof.val_frames}"
            )
        return prof


@dataclass
class TrainResult:
    """Outcome of ``train_policy``: final checkpoint, loss histories (step, loss) and timing."""

    policy_name: str
    policy_type: str
    checkpoint_dir: Path
    steps: int
    losses: list[tuple[int, float]]
    seconds: float
    steps_per_s: float
    loss_curve_png: Path
    resumed_from: int | None = None
    val_losses: list[tuple[int, float]] = field(default_factory=list)
    losses_csv: Path | None = None
    selected_step: int | None = None
    """Step of the checkpoint handed on (``checkpoint_dir``): the last, or the best validation loss."""
    stopped_early: bool = False
    """Stopped by ``patience_steps`` before ``steps``."""

    @property
    def final_loss(self) -> float:
        return self.losses[-1][1] if self.losses else float("nan")

    @property
    def final_val_loss(self) -> float:
        return self.val_losses[-1][1] if self.val_losses else float("nan")


def resolve_policy_name(policy_name: str) -> tuple[str, dict]:
    """A paper name ("ours", "hybrid", "force_in", "fixed_k", "fitted_k") or a registered type -> (type, overrides)."""
    if policy_name in PAPER_POLICIES:
        policy_type, overrides = PAPER_POLICIES[policy_name]
        return policy_type, dict(overrides)
    if policy_name in POLICY_TYPES:
        return policy_name, {}
    raise ValueError(
        f"policy_name: expected one of {sorted(PAPER_POLICIES)} or {list(POLICY_TYPES)}, found {policy_name!r}"
    )


# Std floor of the log K dims, in ln units (0.1 = 10 % in K). A constant label axis (rotations
# saturated at a bound) has std 0, and a floor of 1e-3 turned a 3 ln-unit gap into 3000 normalised
# units. With 0.1, a valid label lies within ln(1500 / 50) / 0.1 = 34 units of the mean on any axis,
# while the manner effect in ln K_x (about 0.26 in the demonstrations) still spans 2.6 units.
LOG_K_STD_FLOOR = 0.1
# Std floor of the x_eq dims (m | rad): a constant pose axis must not divide by 0.
X_EQ_STD_FLOOR = 1e-3


def training_stats(ds_meta, dataset_root: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """lerobot's dataset stats with the log K dims of ``action`` replaced by masked-label statistics.

    An axis without any valid label keeps mean 0 and std 1 (its labels are never used). Std floors:
    ``X_EQ_STD_FLOOR`` on the x_eq dims, ``LOG_K_STD_FLOOR`` on the log K dims.
    """
    stats = {k: {s: np.asarray(v) for s, v in d.items()} for k, d in ds_meta.stats.items()}
    log_k = load_log_k_stats(dataset_root)
    action = stats[ACTION_KEY]
    for name in ("mean", "std", "min", "max"):
        arr = np.array(action[name], dtype=np.float64).reshape(-1)
        arr[6:12] = log_k[name]
        action[name] = arr
    floor = np.r_[np.full(6, X_EQ_STD_FLOOR), np.full(6, LOG_K_STD_FLOOR)]
    action["std"] = np.maximum(action["std"], floor)
    return stats


def build_policy(
    policy_type: str,
    ds_meta,
    stats: dict,
    device: str,
    overrides: dict | None = None,
):
    """Config + policy + (pre, post) processors for ``policy_type`` on a dataset's features."""
    from lerobot.configs import FeatureType, PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features

    features = dataset_to_policy_features(ds_meta.features)
    config_cls = PreTrainedConfig.get_choice_class(policy_type)
    overrides = dict(overrides or {})
    use_force = overrides.get("use_force_token", config_cls.__dataclass_fields__["use_force_token"].default)
    inputs = {k: f for k, f in features.items() if f.type is FeatureType.VISUAL}
    inputs["observation.state"] = features["observation.state"]
    if use_force:
        inputs[FORCE_KEY] = features[FORCE_KEY]
    outputs = {ACTION_KEY: features[ACTION_KEY]}
    cfg = config_cls(input_features=inputs, output_features=outputs, device=device, **overrides)
    policy = get_policy_class(policy_type)(cfg, dataset_stats=stats).to(device)
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    return cfg, policy, pre, post


def prepare_batch(batch: dict, preprocessor, device: torch.device | str) -> dict:
    """Run the preprocessor; carry ``action.log_k_mask`` (not an observation) around it."""
    batch = dict(batch)
    mask = batch.pop(MASK_KEY, None)
    out = preprocessor(batch)
    if mask is not None:
        out[MASK_KEY] = mask.to(device)
    return out


def _save_loss_curve(losses: list[tuple[int, float]], val_losses: list[tuple[int, float]], path: Path,
                     title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    if losses:
        steps, values = zip(*losses, strict=True)
        ax.plot(steps, values, lw=1.0, color="0.6", label="training, per step")
        k = max(1, len(values) // 20)
        if len(values) >= k:
            smooth = np.convolve(values, np.ones(k) / k, mode="valid")
            ax.plot(steps[k - 1 :], smooth, lw=2.0, color="C0", label=f"training, mean of {k}")
    if val_losses:
        steps, values = zip(*val_losses, strict=True)
        ax.plot(steps, values, "o-", lw=1.5, ms=3, color="C3", label="validation (held-out episodes, no augmentation)")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _write_losses_csv(losses: list[tuple[int, float]], val_losses: list[tuple[int, float]], path: Path) -> None:
    """step, loss, val_loss (blank where the validation loss was not evaluated)."""
    val = dict(val_losses)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "loss", "val_loss"])
        for step, loss in losses:
            w.writerow([step, loss, val.get(step, "")])


def _pointed_checkpoint(out_dir: Path, pointer_name: str = "last") -> Path | None:
    """The complete checkpoint the ``checkpoints/<pointer_name>`` pointer ("last" or "best") names."""
    pointer = out_dir / "checkpoints" / pointer_name
    if not pointer.is_file():
        return None
    ckpt = out_dir / "checkpoints" / pointer.read_text().strip()
    return ckpt if (ckpt / "training_state.pt").is_file() else None


def _point(ckpt_root: Path, name: str, target: str) -> None:
    tmp = ckpt_root / f".{name}.tmp"
    tmp.write_text(target)
    os.replace(tmp, ckpt_root / name)


def _save_checkpoint(out_dir, step, policy, pre, post, optimizer, losses, val_losses, last: bool = True) -> Path:
    ckpt_root = out_dir / "checkpoints"
    ckpt_root.mkdir(parents=True, exist_ok=True)
    name = f"{step:06d}"
    tmp = ckpt_root / f".{name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    model_dir = tmp / "pretrained_model"
    policy.save_pretrained(model_dir)
    pre.save_pretrained(model_dir)
    post.save_pretrained(model_dir)
    torch.save(
        {
            "step": step,
            "optimizer": optimizer.state_dict(),
            "losses": losses,
            "val_losses": val_losses,
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "numpy_rng": np.random.get_state(),
            "python_rng": random.getstate(),
        },
        tmp / "training_state.pt",
    )
    final = ckpt_root / name
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    if last:
        _point(ckpt_root, "last", name)
    return final


def _format_eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 3600:d}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def _validation_draws(n: int, chunk_size: int, max_action_dim: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Fixed flow-matching noise (n, H, max_action_dim) and time (n,) for the validation frames.

    Time follows SmolVLA's training distribution, Beta(1.5, 1) * 0.999 + 0.001, drawn by inverting
    its CDF t^1.5 with a private generator (the global RNG of the training is left alone).
    """
    gen = torch.Generator().manual_seed(seed * 1_000_003 + 7919)
    noise = torch.randn(n, chunk_size, max_action_dim, generator=gen)
    u = torch.rand(n, generator=gen, dtype=torch.float64)
    time = (u ** (1.0 / 1.5) * 0.999 + 0.001).to(torch.float32)
    return noise, time


class _Batches:
    """Preprocessed batches of dataset rows, from the frame cache or from decoding the dataset."""

    def __init__(self, dataset, cache: FrameFeatureCache | None, preprocessor, device: str, num_workers: int):
        self.dataset, self.cache, self.pre, self.device, self.num_workers = dataset, cache, preprocessor, device, num_workers

    def __len__(self) -> int:
        return len(self.cache) if self.cache is not None else len(self.dataset)

    def iterate(self, batch_rows: list[list[int]], seed: int):
        if self.cache is not None:
            for rows in batch_rows:
                yield self.cache.batch(rows)
            return
        loader = torch.utils.data.DataLoader(
            self.dataset,
            batch_sampler=batch_rows,
            # Own generator: the loader's worker base seed must not consume the global torch RNG.
            generator=torch.Generator().manual_seed(seed),
            num_workers=self.num_workers,
            pin_memory=self.device.startswith("cuda"),
        )
        for raw in loader:
            yield prepare_batch(raw, self.pre, self.device)


@torch.no_grad()
def _validation_loss(policy, batches: _Batches, rows: np.ndarray, noise: torch.Tensor, time: torch.Tensor,
                     batch_size: int) -> float:
    """Mean per-frame loss over ``rows`` with fixed noise and time, in eval mode (no force augmentation)."""
    was_training = policy.training
    policy.eval()
    total, count = 0.0, 0
    try:
        chunks = [rows[i : i + batch_size].tolist() for i in range(0, len(rows), batch_size)]
        start = 0
        for batch in batches.iterate(chunks, seed=0):
            b = batch["observation.state"].shape[0]
            dev = batch["observation.state"].device
            per, _ = policy.forward(batch, noise=noise[start : start + b].to(dev), time=time[start : start + b].to(dev),
                                    reduction="none")
            total += float(per.sum())
            count += b
            start += b
    finally:
        policy.train(was_training)
    return total / max(count, 1)


def train_policy(config: TrainConfig, log_fn: Callable[[str], None] | None = None) -> TrainResult:
    """Train ``config.policy_name`` on ``config.dataset_root`` and checkpoint into ``config.out_dir``.

    log_fn receives one line per ``log_every`` steps (step, loss, steps/s, ETA) and one per
    validation (the validation loss). Writes ``losses.csv`` (step, loss, val_loss) and
    ``loss_curve.png`` into ``out_dir``. On the CPU, torch's intra-op thread count is the
    profile's ``cpu_threads`` for the duration of the call.
    """
    if not isinstance(config, TrainConfig):
        raise TypeError(f"config: expected a TrainConfig, found {type(config).__name__}")
    prof = config.resolved_profile()
    on_cpu = (config.device or ("cuda" if torch.cuda.is_available() else "cpu")) == "cpu"
    threads = torch.get_num_threads()
    if on_cpu and prof.cpu_threads is not None:
        torch.set_num_threads(prof.cpu_threads)
    try:
        return _train(config, prof, log_fn)
    finally:
        torch.set_num_threads(threads)


def _train(config: TrainConfig, prof: TrainProfile, log_fn: Callable[[str], None] | None) -> TrainResult:
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm.auto import tqdm

    policy_name, seed = config.policy_name, int(config.seed)
    policy_type, overrides = resolve_policy_name(policy_name)
    overrides = {
        **prof.config_overrides,
        **overrides,
        "backbone": config.backbone or prof.backbone,
        "optimizer_lr": prof.lr,
        "optimizer_betas": tuple(prof.betas),
        "optimizer_weight_decay": prof.weight_decay,
        "optimizer_grad_clip_norm": prof.grad_clip_norm,
        **(config.config_overrides or {}),
    }
    if policy_name == "fitted_k" and not overrides.get("fitted_stiffness"):
        raise ValueError("config_overrides['fitted_stiffness']: Fitted-K needs the 6 fitted constants (N/m x3, N m/rad x3)")
    dev = config.device or ("cuda" if torch.cuda.is_available() else "cpu")
    accelerate = config.accelerate
    if accelerate is None:
        accelerate = int(os.environ.get("WORLD_SIZE", "1")) > 1 or torch.cuda.device_count() > 1
    acc = None
    if accelerate:
        from accelerate import Accelerator

        acc = Accelerator(cpu=dev == "cpu")
        dev = str(acc.device)
    rank, world = (acc.process_index, acc.num_processes) if acc is not None else (0, 1)
    main = rank == 0
    log = (log_fn or (lambda _line: None)) if main else (lambda _line: None)
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset_root = Path(config.dataset_root)
    repo_id = config.repo_id

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    ds_meta = LeRobotDatasetMetadata(repo_id, root=dataset_root)
    stats = training_stats(ds_meta, dataset_root)
    cfg, policy, pre, post = build_policy(policy_type, ds_meta, stats, dev, overrides)

    def open_split(episodes):
        return LeRobotDataset(
            repo_id, root=dataset_root, episodes=None if episodes is None else list(episodes),
            delta_timestamps=chunk_delta_timestamps(cfg.chunk_size), video_backend=VIDEO_BACKEND,
        )

    dataset = open_split(config.episodes)
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    for group in optimizer.param_groups:
        # One fused pass over all parameters instead of a Python loop per tensor (CUDA's default;
        # on the CPU a few ms of a ~12 ms step); the same arithmetic, bit for bit.
        if "foreach" in group and group["foreach"] is None and not group.get("fused"):
            group["foreach"] = True

    start_step, losses, val_losses, resumed_from = 0, [], [], None
    last = _pointed_checkpoint(out_dir) if config.resume else None
    if last is not None:
        from safetensors.torch import load_model

        _check_resumed_config(last, cfg)
        load_model(policy, str(last / "pretrained_model" / "model.safetensors"), strict=True, device=str(dev))
        state = torch.load(last / "training_state.pt", map_location="cpu", weights_only=False)
        optimizer.load_state_dict(state["optimizer"])
        start_step, losses = int(state["step"]), list(state["losses"])
        val_losses = list(state.get("val_losses", []))
        torch.set_rng_state(state["torch_rng"])
        if state["cuda_rng"] is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda_rng"])
        np.random.set_state(state["numpy_rng"])
        random.setstate(state["python_rng"])
        resumed_from = start_step
        log(f"resumed {policy_name} from step {start_step} ({last})")

    # Built after a resume has loaded the (frozen) weights the features come from.
    def feature_cache(ds) -> FrameFeatureCache | None:
        if config.feature_cache is False:
            return None
        try:
            return FrameFeatureCache(ds, policy, pre, cfg.chunk_size, dev)
        except FeatureCacheUnavailable as exc:
            if config.feature_cache:
                raise
            log(f"{policy_name}: decoding images at every step ({exc})")
            return None

    t_cache = time.perf_counter()
    cache = feature_cache(dataset)
    if cache is None and cfg.x_eq_history:
        raise ValueError(f"x_eq_history {list(cfg.x_eq_history)}: needs the feature cache (it gathers the past "
                         "x_eq from the cached frames); train with feature_cache on")
    if cache is None and getattr(cfg, "unlabelled_log_k_fill", "masked_mean") != "masked_mean":
        raise ValueError(f"unlabelled_log_k_fill {cfg.unlabelled_log_k_fill!r}: needs the feature cache (it builds "
                         "the fill targets per episode); train with feature_cache on")
    train_batches = _Batches(dataset, cache, pre, dev, prof.num_workers)
    val = None
    if config.val_episodes and main:
        val_ds = open_split(config.val_episodes)
        val_cache = feature_cache(val_ds) if cache is not None else None
        val_rows = evenly_spaced_rows(len(val_ds), prof.val_frames)
        noise, vtime = _validation_draws(len(val_rows), cfg.chunk_size, cfg.max_action_dim, seed)
        val = (_Batches(val_ds, val_cache, pre, dev, prof.num_workers), val_rows, noise, vtime)
    cache_seconds = time.perf_counter() - t_cache
    if cache is not None:
        log(f"{policy_name}: feature cache of {len(cache)} frames ({cache.nbytes / 1e6:.1f} MB) in {cache_seconds:.1f} s")

    def validate(at_step: int) -> None:
        if val is None:
            return
        v = _validation_loss(policy, val[0], val[1], val[2], val[3], prof.batch_size)
        val_losses[:] = [(s, x) for s, x in val_losses if s != at_step] + [(at_step, v)]
        log(f"{policy_name} step {at_step}/{prof.steps} validation loss {v:.4f} ({len(val[1])} held-out frames)")

    model = policy
    if acc is not None:
        model, optimizer = acc.prepare(policy, optimizer)
        policy = acc.unwrap_model(model)
    n = len(train_batches)
    bs = min(prof.batch_size, n)
    if bs < world:
        raise ValueError(f"batch_size: expected >= the {world} processes, found {bs}")
    per_epoch = n // bs

    def epoch_batches(epoch: int, skip: int):
        # The permutation depends only on (seed, epoch), so a resumed run sees the same batches.
        gen = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
        perm = torch.randperm(n, generator=gen)[: per_epoch * bs].view(per_epoch, bs)
        rows = [b[rank::world] for b in perm[skip:].tolist()]  # this process's share
        return train_batches.iterate(rows, seed * 1_000_003 + epoch)

    params = policy.get_optim_params()
    policy.train()
    ckpt = last
    t0 = time.perf_counter()
    train_seconds = 0.0
    done_here = 0
    bar = tqdm(total=prof.steps, initial=start_step, desc=f"train {policy_name}",
               disable=not (config.progress and main), leave=False)
    step = start_step
    if step == 0 and step < prof.steps:
        validate(0)
    # Lowest validation loss so far (the "best_val" checkpoint) and the last step that improved it
    # by min_improvement (the patience reference), replayed from the history on a resume.
    best, ref = [math.inf, -1], [math.inf, -1]

    def track(at: int, v: float) -> bool:
        if v < ref[0] * (1.0 - prof.min_improvement):
            ref[:] = [v, at]
        if v < best[0]:
            best[:] = [v, at]
            return True
        return False

    for s_, v_ in val_losses:
        track(s_, v_)
    patience = prof.patience_steps if (val is not None and world == 1) else None
    if prof.patience_steps is not None and patience is None:
        log(f"{policy_name}: patience_steps needs validation episodes and one process; training all {prof.steps} steps")

    def out_of_patience(at: int) -> bool:
        return patience is not None and ref[1] >= 0 and at - ref[1] >= patience

    stopped_early = out_of_patience(step) and step < prof.steps
    if stopped_early:
        log(f"{policy_name}: validation loss last improved at step {ref[1]}; not training past step {step}")
    try:
        while step < prof.steps and not stopped_early:
            t_step = time.perf_counter()
            for batch in epoch_batches(step // per_epoch, step % per_epoch):
                if step >= prof.steps:
                    break
                loss, info = model(batch) if acc is not None else policy.forward(batch)
                optimizer.zero_grad(set_to_none=True)
                if acc is not None:
                    acc.backward(loss)
                    grad_norm = acc.clip_grad_norm_(params, prof.grad_clip_norm)
                else:
                    loss.backward()
                    grad_norm = torch.nn.utils.clip_grad_norm_(params, prof.grad_clip_norm, foreach=True)
                optimizer.step()
                step += 1
                done_here += 1
                losses.append((step, info["loss"]))
                now = time.perf_counter()
                train_seconds += now - t_step
                bar.update(1)
                rate = done_here / max(train_seconds, 1e-9)
                if step % prof.log_every == 0 or step == prof.steps:
                    bar.set_postfix(loss=f"{losses[-1][1]:.4f}")
                    log(
                        f"{policy_name} step {step}/{prof.steps} loss {losses[-1][1]:.4f} "
                        f"(x_eq {info['loss_x_eq']:.4f}, log_k {info['loss_log_k']:.4f}) "
                        f"grad {float(grad_norm):.3f} {rate:.2f} steps/s ETA {_format_eta((prof.steps - step) / rate)}"
                    )
                new_best = False
                if step % prof.val_every == 0 or step == prof.steps:
                    validate(step)
                    if val is not None:
                        new_best = track(step, val_losses[-1][1])
                stopped_early = out_of_patience(step) and step < prof.steps
                regular = step % prof.save_every == 0 or step == prof.steps or stopped_early
                keep_best = new_best and prof.select == "best_val"
                if main and (regular or keep_best):
                    saved = _save_checkpoint(out_dir, step, policy, pre, post, optimizer, losses, val_losses,
                                             last=regular)
                    if regular:
                        ckpt = saved
                    if keep_best:
                        _point(out_dir / "checkpoints", "best", saved.name)
                if regular and acc is not None:
                    acc.wait_for_everyone()
                if stopped_early:
                    log(f"{policy_name}: validation loss {best[0]:.4f} at step {best[1]}, not improved by "
                        f"{prof.min_improvement:.0%} since step {ref[1]}: stopping at step {step}")
                    break
                t_step = time.perf_counter()
    finally:
        bar.close()
    seconds = time.perf_counter() - t0 + cache_seconds
    if ckpt is None:  # resumed at or past the final step with nothing left to do
        ckpt = _pointed_checkpoint(out_dir)
    selected = ckpt
    if prof.select == "best_val":
        chosen = _pointed_checkpoint(out_dir, "best")
        if chosen is not None:
            selected = chosen
            log(f"{policy_name}: handing on the checkpoint of step {int(chosen.name)} "
                f"(validation loss {best[0]:.4f}; last step {step})")
    png = out_dir / "loss_curve.png"
    csv_path = out_dir / "losses.csv"
    if main:
        _save_loss_curve(losses, val_losses, png, f"{policy_name} ({policy_type}), seed {seed}")
        _write_losses_csv(losses, val_losses, csv_path)
    return TrainResult(
        policy_name=policy_name,
        policy_type=policy_type,
        checkpoint_dir=selected / "pretrained_model",
        steps=step,
        losses=losses,
        seconds=seconds,
        steps_per_s=done_here / train_seconds if train_seconds > 0 else float("nan"),
        loss_curve_png=png,
        resumed_from=resumed_from,
        val_losses=val_losses,
        losses_csv=csv_path,
        selected_step=int(selected.name) if selected is not None else None,
        stopped_early=stopped_early,
    )
