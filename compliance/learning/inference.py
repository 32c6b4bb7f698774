"""Load a trained compliance policy checkpoint and predict an action chunk from one observation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .episode import CAMERAS, FORCE_HISTORY_LEN, STATE_DIM, WRENCH_DIM


def resolve_checkpoint_dir(path: str | Path) -> Path:
    """The ``save_pretrained`` folder (with ``config.json``) that ``path`` names: that folder itself;
    a training run's folder (``data/policies/<policy>-seed<k>``: its best checkpoint, else its last);
    or a path through a ``checkpoints/best`` or ``checkpoints/last`` pointer file
    (``.../checkpoints/best/pretrained_model``: the step that pointer names)."""
    p = Path(path)
    if (p / "config.json").is_file():
        return p
    for name in ("best", "last"):  # a training run's folder
        pointer = p / "checkpoints" / name
        if pointer.is_file():
            return resolve_checkpoint_dir(p / "checkpoints" / pointer.read_text().strip() / "pretrained_model")
    parts = p.parts
    for i in range(len(parts) - 1, 0, -1):  # through a pointer file
        head = Path(*parts[: i + 1])
        if head.name in ("best", "last") and head.is_file() and head.parent.name == "checkpoints":
            rest = parts[i + 1:] or ("pretrained_model",)
            return resolve_checkpoint_dir(head.parent / head.read_text().strip() / Path(*rest))
    raise FileNotFoundError(f"{p}: no config.json (expected a save_pretrained directory such as "
                            "data/policies/<policy>-seed<k>/checkpoints/<step>/pretrained_model, or a training run's folder)")


def load_policy(checkpoint_dir: str | Path, device: str | None = None):
    """(policy, preprocessor, postprocessor) from a ``pretrained_model`` directory written by training.

    The backbone is re-resolved from the saved ``backbone`` choice (so a tiny-backbone checkpoint
    loads on any machine); the tokenizer step is pointed at that resolved backbone.
    """
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from . import policies  # noqa: F401  (registers the compliance policy types)

    checkpoint_dir = resolve_checkpoint_dir(checkpoint_dir)
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    cfg = PreTrainedConfig.from_pretrained(checkpoint_dir)
    cfg.device = dev
    policy = get_policy_class(cfg.type).from_pretrained(checkpoint_dir, config=cfg)
    policy.to(dev).eval()
    pre, post = make_pre_post_processors(
        cfg,
        pretrained_path=str(checkpoint_dir),
        preprocessor_overrides={
            "tokenizer_processor": {"tokenizer_name": cfg.vlm_model_name},
            "device_processor": {"device": dev},
        },
    )
    return policy, pre, post


def observation_batch(
    images: dict[str, np.ndarray],
    state: np.ndarray,
    force_history: np.ndarray,
    task: str,
) -> dict:
    """Raw single observation -> the unbatched dict the preprocessor expects.

    images: camera -> (H, W, 3) uint8; state (20,); force_history (20, 6) N | N m; task str.
    The force history is returned already batched (1, 20, 6).
    """
    if set(images) != set(CAMERAS):
        raise ValueError(f"images: expected cameras {list(CAMERAS)}, found {sorted(images)}")
    obs = {}
    for cam in CAMERAS:
        img = np.asarray(images[cam])
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"images[{cam!r}]: expected (H, W, 3) uint8, found {img.shape} {img.dtype}")
        obs[f"observation.images.{cam}"] = torch.from_numpy(img).permute(2, 0, 1).float() / 255.0
    state = np.asarray(state, dtype=np.float32)
    if state.shape != (STATE_DIM,):
        raise ValueError(f"state: expected shape ({STATE_DIM},), found {state.shape}")
    force = np.asarray(force_history, dtype=np.float32)
    if force.shape != (FORCE_HISTORY_LEN, WRENCH_DIM):
        raise ValueError(f"force_history: expected shape ({FORCE_HISTORY_LEN}, {WRENCH_DIM}), found {force.shape}")
    if not (np.all(np.isfinite(state)) and np.all(np.isfinite(force))):
        raise ValueError("state / force_history: expected finite values")
    obs["observation.state"] = torch.from_numpy(state)
    # lerobot's AddBatchDimension step batches state and images only; the force history gets it here.
    obs["observation.force_history"] = torch.from_numpy(force)[None]
    obs["task"] = task
    return obs


class ChunkPredictor:
    """A loaded checkpoint that turns one raw observation into a chunk in physical units."""

    def __init__(self, checkpoint_dir: str | Path, device: str | None = None):
        self.policy, self.preprocessor, self.postprocessor = load_policy(checkpoint_dir, device)
        self.config = self.policy.config

    @property
    def chunk_size(self) -> int:
        return int(self.config.chunk_size)

    @property
    def history_offsets(self) -> tuple[int, ...]:
        """Action-step offsets of the x_eq history the policy reads (empty: none)."""
        return tuple(int(o) for o in self.config.x_eq_history)

    @torch.no_grad()
    def predict(
        self,
        images: dict[str, np.ndarray],
        state: np.ndarray,
        force_history: np.ndarray,
        task: str,
        noise: torch.Tensor | None = None,
        x_eq_history: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """{"x_eq": (H, 6) m | rad base frame, "log_k": (H, 6) ln(N/m) | ln(N m/rad) contact frame}.

        ``noise`` (1, H, max_action_dim) fixes the flow-matching start (deterministic output).
        ``x_eq_history`` (n, 3) m: the commanded x_eq positions at the config's ``x_eq_history``
        offsets, for a policy trained with them (:attr:`history_offsets`).
        """
        batch = self.preprocessor(observation_batch(images, state, force_history, task))
        if self.history_offsets:
            from .policies.modeling_compliance_smolvla import X_EQ_HISTORY_KEY

            if x_eq_history is None:
                raise ValueError(f"x_eq_history: this policy reads the x_eq of {list(self.history_offsets)} "
                                 "steps before the query; none given")
            hist = torch.as_tensor(np.asarray(x_eq_history, dtype=np.float32))[None]
            batch[X_EQ_HISTORY_KEY] = hist.to(self.policy.action_mean.device)
        out = self.policy.predict_chunk(batch, noise=noise)
        return {k: v[0].detach().cpu().numpy().astype(np.float64) for k, v in out.items()}
