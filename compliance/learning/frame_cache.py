"""Per-frame cache of the training inputs that no trained weight touches.

The VLM is frozen (SmolVLA's ``train_expert_only`` and ``freeze_vision_encoder``). In the prefix
[image tokens, instruction tokens, state token] the image and instruction tokens form one block
that does not attend to the state token, so their embeddings (vision encoder + connector, scaled;
token embeddings, scaled) are a function of the frame's decoded images and its task alone. A
training step of the uncached path decodes two video frames per sample, runs the preprocessor and
the vision tower; here that happens once per frame, and a step gathers tensors.

``FrameFeatureCache`` holds, for the rows of a LeRobot dataset (in the dataset's own order):
  image_embs (N, L_img, D) and image_pad (N, L_img)   the image tokens of all cameras
  lang_embs (T, L_lang, D) and lang_pad (T, L_lang)   one entry per task (zero-padded, masked)
  state (N, 20) normalised, force (N, 20, 6) raw N | N m, action (N, 12) normalised, mask (N, 6)
and builds batches equal to what ``prepare_batch`` makes of the chunked dataset's items:
``action`` (B, H, 12) and ``action.log_k_mask`` (B, H, 6) repeat the episode's last frame past its
end, flagged in ``action_is_pad`` (B, H), as lerobot's ``delta_timestamps`` query does. Under the
policy's ``unlabelled_log_k_fill`` "nearest" it also holds the fill targets of the masked-out log K
entries (:func:`nearest_label_fill`) and gives them as ``action.log_k_fill`` (B, H, 6).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from .dataset import ACTION_KEY, FORCE_KEY, MASK_KEY, STATE_KEY, VIDEO_BACKEND
from .policies.modeling_compliance_smolvla import (
    IMAGE_EMBS_KEY,
    IMAGE_PAD_KEY,
    LANG_EMBS_KEY,
    LANG_PAD_KEY,
    LOG_K_FILL_KEY,
    X_EQ_HISTORY_KEY,
)

# A guard against caching a large backbone's image tokens for a large dataset in host memory.
DEFAULT_MAX_BYTES = 8 * 1024**3


class FeatureCacheUnavailable(ValueError):
    """The features cannot be cached: the VLM is not frozen, or the cache would exceed its memory limit."""


def _frozen_prefix_problem(policy) -> str | None:
    """Why the image/instruction embeddings depend on trained weights, or None when they do not."""
    vlm = policy.model.vlm_with_expert.get_vlm_model()
    parts = {"vision_model": vlm.vision_model, "connector": vlm.connector,
             "text_model.embed_tokens": vlm.text_model.get_input_embeddings()}
    for name, module in parts.items():
        if any(p.requires_grad for p in module.parameters()):
            return f"the VLM's {name} has trainable parameters (train_expert_only / freeze_vision_encoder off)"
        if module.training:
            return f"the VLM's {name} is in training mode (dropout would make its features random)"
    return None


class FrameFeatureCache:
    """Frozen prefix features and preprocessed arrays of every row of ``dataset``.

    dataset: a ``LeRobotDataset`` (any episode selection; whole episodes); policy: a compliance
    policy whose VLM is frozen; preprocessor: its pre-processor (normalisation, tokeniser);
    chunk_size: H; device: where batches are returned. Image tokens are kept in the VLM's dtype
    (bfloat16 for SmolVLM2 weights), as ``embed_prefix`` computes them. Raises
    FeatureCacheUnavailable when the VLM is not frozen or the cache would exceed ``max_bytes``.
    """

    def __init__(self, dataset, policy, preprocessor, chunk_size: int, device: str | torch.device,
                 *, decode_batch: int = 64, max_bytes: int = DEFAULT_MAX_BYTES):
        from .training import prepare_batch

        problem = _frozen_prefix_problem(policy)
        if problem is not None:
            raise FeatureCacheUnavailable(f"feature_cache: {problem}; train with feature_cache=False")
        if chunk_size < 1:
            raise ValueError(f"chunk_size: expected >= 1, found {chunk_size}")
        self.chunk_size = int(chunk_size)
        self.device = torch.device(device)
        hf = dataset.hf_dataset.with_format("torch")
        cols = hf[:]
        n = len(hf)
        if n == 0:
            raise ValueError("dataset: expected at least one frame, found none")
        abs_index = cols["index"].long()
        episode = cols["episode_index"].long()
        meta = dataset.meta
        start = torch.tensor([int(meta.episodes[int(e)]["dataset_from_index"]) for e in episode.tolist()])
        end = torch.tensor([int(meta.episodes[int(e)]["dataset_to_index"]) for e in episode.tolist()])
        # Chunks are gathered by relative row; that needs each episode's rows contiguous and complete.
        first_row = torch.zeros(n, dtype=torch.long)
        for e in torch.unique_consecutive(episode).tolist():
            rows = torch.nonzero(episode == e).flatten()
            if not torch.equal(abs_index[rows], torch.arange(int(start[rows[0]]), int(end[rows[0]]))):
                raise ValueError(f"dataset: episode {e} rows are not its complete, ordered frames")
            first_row[rows] = rows[0]
        self.row_offset = first_row - start  # relative row = absolute index + offset
        self.abs_index, self.ep_start, self.ep_end = abs_index, start, end
        # Raw (physical) x_eq positions (n, 3) m for the policies' x_eq history token.
        self.x_eq_pos = cols[ACTION_KEY][:, :3].to(torch.float32)
        self.history = tuple(int(o) for o in policy.config.x_eq_history)

        task_names = list(meta.tasks.index)
        self.task_index = cols["task_index"].long()
        image_keys = list(policy.config.image_features)
        state, force, action, mask = [], [], [], []
        image_embs, image_pad = [], []
        lang: dict[int, tuple[Tensor, Tensor]] = {}
        bytes_per_row = None
        was_training = policy.training
        policy.eval()
        try:
            # The build must not move the global RNG that the training draws noise and time from.
            with torch.random.fork_rng(devices=[]), torch.no_grad():
                for e in torch.unique_consecutive(episode).tolist():
                    rows = torch.nonzero(episode == e).flatten()
                    for lo in range(0, len(rows), decode_batch):
                        sel = rows[lo : lo + decode_batch]
                        raw = {k: cols[k][sel] for k in (STATE_KEY, FORCE_KEY, ACTION_KEY)}
                        raw.update(self._images(dataset, cols, sel, int(e), image_keys))
                        raw[MASK_KEY] = cols[MASK_KEY][sel].to(torch.bool)
                        tasks = self.task_index[sel].tolist()
                        raw["task"] = [task_names[t] for t in tasks]
                        batch = prepare_batch(raw, preprocessor, self.device)
                        emb, pad, lemb, lpad = policy.frozen_prefix_parts(batch)
                        if bytes_per_row is None:
                            bytes_per_row = emb[0].numel() * emb.element_size()
                            total = bytes_per_row * n
                            if total > max_bytes:
                                raise FeatureCacheUnavailable(
                                    f"feature_cache: {n} frames x {tuple(emb.shape[1:])} image tokens need "
                                    f"{total / 1024**3:.1f} GiB, above the {max_bytes / 1024**3:.1f} GiB limit; "
                                    "train with feature_cache=False or fewer/smaller camera images"
                                )
                        image_embs.append(emb.cpu())
                        image_pad.append(pad.cpu())
                        for j, t in enumerate(tasks):
                            if t not in lang:
                                lang[t] = (lemb[j][lpad[j]].cpu(), lpad[j][lpad[j]].cpu())
                        state.append(batch[STATE_KEY].cpu())
                        force.append(batch[FORCE_KEY].cpu())
                        action.append(batch[ACTION_KEY].cpu())
                        mask.append(batch[MASK_KEY].cpu())
        finally:
            policy.train(was_training)
        self.image_embs = torch.cat(image_embs)
        self.image_pad = torch.cat(image_pad)
        self.state, self.force = torch.cat(state), torch.cat(force)
        self.action, self.mask = torch.cat(action), torch.cat(mask)
        self.log_k_fill = None
        if getattr(policy.config, "unlabelled_log_k_fill", "masked_mean") == "nearest":
            fill = nearest_label_fill(self.action[:, 6:12].numpy(), self.mask.numpy().astype(bool), episode.numpy())
            self.log_k_fill = torch.from_numpy(fill).to(self.action.dtype)
        # Instruction tokens per task, right-padded with masked zeros to one length.
        width = max(v[0].shape[0] for v in lang.values())
        dim = next(iter(lang.values()))[0].shape[1]
        n_tasks = max(len(task_names), max(lang) + 1)
        self.lang_embs = torch.zeros(n_tasks, width, dim, dtype=self.image_embs.dtype)
        self.lang_pad = torch.zeros(n_tasks, width, dtype=torch.bool)
        for t, (emb, pad) in lang.items():
            self.lang_embs[t, : emb.shape[0]] = emb
            self.lang_pad[t, : pad.shape[0]] = pad

    @staticmethod
    def _images(dataset, cols, sel: Tensor, ep_idx: int, image_keys: list[str]) -> dict[str, Tensor]:
        """Decoded frames (b, 3, H, W) float in [0, 1] per camera, the frames an item of ``dataset`` decodes."""
        from lerobot.datasets.video_utils import decode_video_frames

        out = {}
        for key in image_keys:
            if key in dataset.meta.video_keys:
                ep = dataset.meta.episodes[ep_idx]
                ts = (cols["timestamp"][sel].double() + float(ep[f"videos/{key}/from_timestamp"])).tolist()
                path = dataset.root / dataset.meta.get_video_file_path(ep_idx, key)
                backend = getattr(dataset, "_video_backend", VIDEO_BACKEND)
                out[key] = decode_video_frames(path, ts, dataset.tolerance_s, backend)
            else:
                out[key] = torch.stack([dataset[int(i)][key] for i in sel.tolist()])
        return out

    def __len__(self) -> int:
        return int(self.state.shape[0])

    @property
    def nbytes(self) -> int:
        """Host memory held by the cache, bytes."""
        tensors = (self.image_embs, self.image_pad, self.lang_embs, self.lang_pad, self.state, self.force,
                   self.action, self.mask, self.abs_index, self.ep_start, self.ep_end, self.row_offset,
                   self.task_index, self.x_eq_pos) + ((self.log_k_fill,) if self.log_k_fill is not None else ())
        return int(sum(t.numel() * t.element_size() for t in tensors))

    def batch(self, rows: Sequence[int] | Tensor) -> dict[str, Tensor]:
        """The preprocessed batch of dataset rows ``rows`` (B,), on the cache's device."""
        rows = torch.as_tensor(rows, dtype=torch.long)
        if rows.ndim != 1 or rows.numel() == 0:
            raise ValueError(f"rows: expected a non-empty 1-D index, found shape {tuple(rows.shape)}")
        if int(rows.min()) < 0 or int(rows.max()) >= len(self):
            raise IndexError(f"rows: expected indices in [0, {len(self)}), found {rows.min()}..{rows.max()}")
        q = self.abs_index[rows, None] + torch.arange(self.chunk_size)[None, :]  # (B, H) absolute
        last = self.ep_end[rows, None] - 1
        is_pad = q > last
        chunk_rows = torch.minimum(q, last) + self.row_offset[rows, None]
        task = self.task_index[rows]
        dev = self.device
        out = {}
        if self.history:
            # Before the episode's first frame, its first x_eq (the operator at rest at the start).
            past = torch.maximum(self.abs_index[rows, None] - torch.tensor(self.history)[None, :],
                                 self.ep_start[rows, None])
            out[X_EQ_HISTORY_KEY] = self.x_eq_pos[past + self.row_offset[rows, None]].to(dev)
        if self.log_k_fill is not None:
            out[LOG_K_FILL_KEY] = self.log_k_fill[chunk_rows].to(dev)
        return out | {
            STATE_KEY: self.state[rows].to(dev),
            FORCE_KEY: self.force[rows].to(dev),
            ACTION_KEY: self.action[chunk_rows].to(dev),
            MASK_KEY: self.mask[chunk_rows].to(dev),
            "action_is_pad": is_pad.to(dev),
            IMAGE_EMBS_KEY: self.image_embs[rows].to(dev),
            IMAGE_PAD_KEY: self.image_pad[rows].to(dev),
            LANG_EMBS_KEY: self.lang_embs[task].to(dev),
            LANG_PAD_KEY: self.lang_pad[task].to(dev),
        }


def nearest_label_fill(log_k: np.ndarray, mask: np.ndarray, episode: np.ndarray) -> np.ndarray:
    """Per row and axis, the masked-in label of the same episode nearest in time (the earlier of
    two equally near); 0, the normalised masked mean, on an axis the episode never identifies.

    log_k (N, 6) normalised labels, mask (N, 6) bool, episode (N,) episode index; each episode's
    rows contiguous and in time order, as the dataset stores them. Returns (N, 6) float32.
    """
    log_k = np.asarray(log_k, np.float32)
    mask = np.asarray(mask, bool)
    episode = np.asarray(episode)
    if log_k.ndim != 2 or mask.shape != log_k.shape or episode.shape != log_k.shape[:1]:
        raise ValueError(f"nearest_label_fill: expected log_k (N, A), mask (N, A), episode (N,), found "
                         f"{log_k.shape}, {mask.shape}, {episode.shape}")
    out = np.zeros_like(log_k)
    bounds = np.flatnonzero(np.diff(episode)) + 1
    for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, len(episode)]):
        for a in range(log_k.shape[1]):
            have = np.flatnonzero(mask[lo:hi, a])
            if have.size == 0:
                continue
            t = np.arange(hi - lo)
            right = np.clip(np.searchsorted(have, t), 0, have.size - 1)
            left = np.clip(right - 1, 0, have.size - 1)
            pick = np.where(np.abs(t - have[left]) <= np.abs(have[right] - t), have[left], have[right])
            out[lo:hi, a] = log_k[lo + pick, a]
    return out


def evenly_spaced_rows(n: int, k: int) -> np.ndarray:
    """min(n, k) row indices spread evenly over [0, n) (all rows when n <= k)."""
    if n <= k:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(np.int64))
