"""Training of the compliance policies on an exported LeRobot dataset: profiles, checkpoints, resume.

The loop is lerobot's own training path reduced to its parts: the policy's registered config and
class (resolved through ``lerobot.policies.factory``), its pre/post-processors from
``make_pre_post_processors`` with dataset statistics, the optimizer from the config's AdamW preset,
``policy.forward`` for the loss, gradient-norm clipping, and ``save_pretrained`` checkpoints.

Checkpoint layout under ``out_dir``::

  checkpoints/<step:06d>/pretrained_model/   config.json, model.safetensors, processor jsons + stats
  checkpoints/<step:06d>/training_state.pt   optimizer state, step, RNG states, loss history
  checkpoints/last                            text file naming the latest complete step directory
  loss_curve.png, losses.csv

A checkpoint directory is written under a temporary name and renamed when complete, and ``last`` is
replaced atomically, so an interrupted run resumes from the last complete checkpoint.
"""

from __future__ import annotations

import csv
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

from .dataset import ACTION_KEY, FORCE_KEY, MASK_KEY, VIDEO_BACKEND, chunk_delta_timestamps, load_log_k_stats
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


PROFILES: dict[str, TrainProfile] = {
    # The paper's recipe: 2500 steps, batch 64, AdamW 1e-4 constant, betas (0.9, 0.95), wd 1e-10, clip 10.
    "full": TrainProfile(steps=2500, batch_size=64, backbone="smolvlm2-500m", save_every=500, log_every=25, num_workers=4),
    # A CPU-sized profile: tiny random SmolVLM at 64 px, a few minutes per policy on 2 cores.
    "demo": TrainProfile(
        steps=200, batch_size=8, backbone="tiny", save_every=50, log_every=10, num_workers=0,
    ),
}


@dataclass
class TrainResult:
    """Outcome of ``train_policy``: final checkpoint, loss history (step, loss) and timing."""

    policy_name: str
    policy_type: str
    checkpoint_dir: Path
    steps: int
    losses: list[tuple[int, float]]
    seconds: float
    steps_per_s: float
    loss_curve_png: Path
    resumed_from: int | None = None

    @property
    def final_loss(self) -> float:
        return self.losses[-1][1] if self.losses else float("nan")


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


def training_stats(ds_meta, dataset_root: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """lerobot's dataset stats with the log K dims of ``action`` replaced by masked-label statistics."""
    stats = {k: {s: np.asarray(v) for s, v in d.items()} for k, d in ds_meta.stats.items()}
    log_k = load_log_k_stats(dataset_root)
    action = stats[ACTION_KEY]
    for name in ("mean", "std", "min", "max"):
        arr = np.array(action[name], dtype=np.float64).reshape(-1)
        arr[6:12] = log_k[name]
        action[name] = arr
    action["std"] = np.maximum(action["std"], 1e-3)  # a constant label axis must not divide by 0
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


def _save_loss_curve(losses: list[tuple[int, float]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    if losses:
        steps, values = zip(*losses, strict=True)
        ax.plot(steps, values, lw=1.0, color="0.6", label="per step")
        k = max(1, len(values) // 20)
        if len(values) >= k:
            smooth = np.convolve(values, np.ones(k) / k, mode="valid")
            ax.plot(steps[k - 1 :], smooth, lw=2.0, color="C0", label=f"mean of {k}")
    ax.set_xlabel("step")
    ax.set_ylabel("training loss")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _last_checkpoint(out_dir: Path) -> Path | None:
    pointer = out_dir / "checkpoints" / "last"
    if not pointer.is_file():
        return None
    ckpt = out_dir / "checkpoints" / pointer.read_text().strip()
    return ckpt if (ckpt / "training_state.pt").is_file() else None


def _save_checkpoint(out_dir, step, policy, pre, post, optimizer, losses) -> Path:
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
    pointer_tmp = ckpt_root / ".last.tmp"
    pointer_tmp.write_text(name)
    os.replace(pointer_tmp, ckpt_root / "last")
    return final


def _format_eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 3600:d}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def train_policy(
    policy_name: str,
    dataset_root: str | Path,
    repo_id: str,
    out_dir: str | Path,
    profile: str | TrainProfile = "demo",
    seed: int = 0,
    log_fn: Callable[[str], None] | None = None,
    resume: bool = True,
    *,
    episodes: list[int] | None = None,
    backbone: str | None = None,
    config_overrides: dict | None = None,
    steps: int | None = None,
    batch_size: int | None = None,
    device: str | None = None,
    progress: bool = True,
    accelerate: bool | None = None,
) -> TrainResult:
    """Train ``policy_name`` on the dataset at ``dataset_root`` and checkpoint into ``out_dir``.

    policy_name: "ours" | "hybrid" | "force_in" | "fixed_k" | "fitted_k" or a registered type;
    "fitted_k" needs ``config_overrides={"fitted_stiffness": [6 values]}``.
    profile: "full" | "demo" | a TrainProfile; ``steps`` / ``batch_size`` / ``backbone`` override it.
    episodes: training episode indices (e.g. ``split_episodes(...)["train"]``), default all.
    log_fn receives one line per ``log_every`` steps: step, loss, steps/s and ETA.
    resume: continue from ``out_dir``'s last complete checkpoint (weights, optimizer, step, RNG).
    accelerate: run through ``accelerate.Accelerator`` (data parallel over the processes that
    ``accelerate launch`` starts: each takes its share of every batch, the main process logs and
    saves). None: on when launched with several processes or when several GPUs are visible.
    """
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm.auto import tqdm

    if isinstance(profile, str):
        if profile not in PROFILES:
            raise ValueError(f"profile: expected one of {sorted(PROFILES)} or a TrainProfile, found {profile!r}")
        prof = PROFILES[profile]
    elif isinstance(profile, TrainProfile):
        prof = profile
    else:
        raise TypeError(f"profile: expected str or TrainProfile, found {type(profile).__name__}")
    if steps is not None:
        prof = replace(prof, steps=int(steps))
    if batch_size is not None:
        prof = replace(prof, batch_size=int(batch_size))
    if prof.steps < 1 or prof.batch_size < 1:
        raise ValueError(f"profile: expected steps >= 1 and batch_size >= 1, found {prof.steps}, {prof.batch_size}")
    policy_type, overrides = resolve_policy_name(policy_name)
    overrides = {
        **prof.config_overrides,
        **overrides,
        "backbone": backbone or prof.backbone,
        "optimizer_lr": prof.lr,
        "optimizer_betas": tuple(prof.betas),
        "optimizer_weight_decay": prof.weight_decay,
        "optimizer_grad_clip_norm": prof.grad_clip_norm,
        **(config_overrides or {}),
    }
    if policy_name == "fitted_k" and not overrides.get("fitted_stiffness"):
        raise ValueError("config_overrides['fitted_stiffness']: Fitted-K needs the 6 fitted constants (N/m x3, N m/rad x3)")
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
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
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset_root = Path(dataset_root)

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    ds_meta = LeRobotDatasetMetadata(repo_id, root=dataset_root)
    stats = training_stats(ds_meta, dataset_root)
    cfg, policy, pre, post = build_policy(policy_type, ds_meta, stats, dev, overrides)
    dataset = LeRobotDataset(
        repo_id, root=dataset_root, episodes=episodes,
        delta_timestamps=chunk_delta_timestamps(cfg.chunk_size), video_backend=VIDEO_BACKEND,
    )
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())

    start_step, losses, resumed_from = 0, [], None
    last = _last_checkpoint(out_dir) if resume else None
    if last is not None:
        from safetensors.torch import load_model

        load_model(policy, str(last / "pretrained_model" / "model.safetensors"), strict=True, device=str(dev))
        state = torch.load(last / "training_state.pt", map_location="cpu", weights_only=False)
        optimizer.load_state_dict(state["optimizer"])
        start_step, losses = int(state["step"]), list(state["losses"])
        torch.set_rng_state(state["torch_rng"])
        if state["cuda_rng"] is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda_rng"])
        np.random.set_state(state["numpy_rng"])
        random.setstate(state["python_rng"])
        resumed_from = start_step
        log(f"resumed {policy_name} from step {start_step} ({last})")

    model = policy
    if acc is not None:
        model, optimizer = acc.prepare(policy, optimizer)
        policy = acc.unwrap_model(model)
    n = len(dataset)
    bs = min(prof.batch_size, n)
    if bs < world:
        raise ValueError(f"batch_size: expected >= the {world} processes, found {bs}")
    per_epoch = n // bs

    def epoch_loader(epoch: int, skip: int):
        # The permutation depends only on (seed, epoch), so a resumed run sees the same batches.
        gen = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
        perm = torch.randperm(n, generator=gen)[: per_epoch * bs].view(per_epoch, bs)
        return torch.utils.data.DataLoader(
            dataset,
            batch_sampler=[b[rank::world] for b in perm[skip:].tolist()],  # this process's share
            # Own generator: the loader's worker base seed must not consume the global torch RNG.
            generator=torch.Generator().manual_seed(seed * 1_000_003 + epoch),
            num_workers=prof.num_workers,
            pin_memory=dev.startswith("cuda"),
        )

    policy.train()
    ckpt = last
    t0 = time.perf_counter()
    done_here = 0
    bar = tqdm(total=prof.steps, initial=start_step, desc=f"train {policy_name}", disable=not (progress and main),
               leave=False)
    step = start_step
    try:
        while step < prof.steps:
            for raw in epoch_loader(step // per_epoch, step % per_epoch):
                if step >= prof.steps:
                    break
                batch = prepare_batch(raw, pre, dev)
                loss, info = model(batch) if acc is not None else policy.forward(batch)
                optimizer.zero_grad(set_to_none=True)
                if acc is not None:
                    acc.backward(loss)
                    grad_norm = acc.clip_grad_norm_(policy.get_optim_params(), prof.grad_clip_norm)
                else:
                    loss.backward()
                    grad_norm = torch.nn.utils.clip_grad_norm_(policy.get_optim_params(), prof.grad_clip_norm)
                optimizer.step()
                step += 1
                done_here += 1
                losses.append((step, float(loss.detach())))
                bar.update(1)
                rate = done_here / max(time.perf_counter() - t0, 1e-9)
                bar.set_postfix(loss=f"{losses[-1][1]:.4f}")
                if step % prof.log_every == 0 or step == prof.steps:
                    log(
                        f"{policy_name} step {step}/{prof.steps} loss {losses[-1][1]:.4f} "
                        f"(x_eq {info['loss_x_eq']:.4f}, log_k {info['loss_log_k']:.4f}) "
                        f"grad {float(grad_norm):.3f} {rate:.2f} steps/s ETA {_format_eta((prof.steps - step) / rate)}"
                    )
                if step % prof.save_every == 0 or step == prof.steps:
                    if main:
                        ckpt = _save_checkpoint(out_dir, step, policy, pre, post, optimizer, losses)
                    if acc is not None:
                        acc.wait_for_everyone()
    finally:
        bar.close()
    seconds = time.perf_counter() - t0
    if ckpt is None:  # resumed at or past the final step with nothing left to do
        ckpt = _last_checkpoint(out_dir)
    png = out_dir / "loss_curve.png"
    _save_loss_curve(losses, png, f"{policy_name} ({policy_type}), seed {seed}")
    with open(out_dir / "losses.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "loss"])
        w.writerows(losses)
    return TrainResult(
        policy_name=policy_name,
        policy_type=policy_type,
        checkpoint_dir=ckpt / "pretrained_model",
        steps=step,
        losses=losses,
        seconds=seconds,
        steps_per_s=done_here / seconds if seconds > 0 else float("nan"),
        loss_curve_png=png,
        resumed_from=resumed_from,
    )
