"""Compliance policies on lerobot's SmolVLA: the force-history token and the compliance losses.

``ComplianceFlowMatching`` subclasses lerobot's ``VLAFlowMatching`` (same VLM + action expert, same
prefix embedding, same flow-matching path x_t = t noise + (1 - t) actions, target u = noise - actions)
and adds (i) a force-history token placed first in the action-expert (suffix) sequence, (ii) a
linear log K head on the suffix features (Hybrid), and (iii) per-dimension losses: L1 on the x_eq
dims, Huber on the log K dims at masked timesteps only.

Batches reaching ``forward`` are the output of the policy's preprocessor: images in [0, 1], state
and ``action`` normalised (MEAN_STD, log K dims with masked-label statistics), the task tokenised,
``observation.force_history`` raw in N | N m (the policy standardises it with its own buffers after
the training-time bias injection, which is defined in newtons), plus ``action.log_k_mask`` (B, H, 6)
bool and ``action_is_pad`` (B, H).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.common.vla_utils import make_att_2d_masks, pad_vector
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy, VLAFlowMatching, pad_tensor
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from ..force_encoder import ForceHistoryEncoder, augment_force_history
from .configuration_compliance_smolvla import ComplianceSmolVLAConfig

FORCE_KEY = "observation.force_history"
MASK_KEY = "action.log_k_mask"
# Frozen prefix features precomputed once per frame (see ``compliance.learning.frame_cache``):
# image tokens (B, L_img, D) with pad mask (B, L_img), instruction tokens (B, L_lang, D) with (B, L_lang).
IMAGE_EMBS_KEY = "observation.prefix.image_embs"
IMAGE_PAD_KEY = "observation.prefix.image_pad"
LANG_EMBS_KEY = "observation.prefix.lang_embs"
LANG_PAD_KEY = "observation.prefix.lang_pad"
PREFIX_KEYS = (IMAGE_EMBS_KEY, IMAGE_PAD_KEY, LANG_EMBS_KEY, LANG_PAD_KEY)
X_EQ = slice(0, 6)
LOG_K = slice(6, 12)
POS = slice(0, 3)  # x_eq position dims of an action
STATE_TCP_POS = slice(14, 17)  # x_f position in observation.state [q, dq, x_f]
STATE_JOINT_VEL = slice(7, 14)  # dq in observation.state
#: (B, n, 3) m, base frame: the commanded x_eq positions ``x_eq_history`` action steps before the query.
X_EQ_HISTORY_KEY = "observation.x_eq_history"
#: (B, H, 6) normalised: the target of the masked-out log K entries under ``unlabelled_log_k_fill``
#: "nearest" (the feature cache builds it); absent: the masked mean, 0.
LOG_K_FILL_KEY = "action.log_k_fill"


def masked_huber(pred: Tensor, target: Tensor, mask: Tensor, delta: float) -> Tensor:
    """Mean Huber loss over True entries of ``mask``; exactly 0 (with zero gradient) when none is True."""
    per = F.huber_loss(pred, target, reduction="none", delta=delta)
    m = mask.to(per.dtype)
    return (per * m).sum() / m.sum().clamp_min(1.0)


class ComplianceFlowMatching(VLAFlowMatching):
    """VLAFlowMatching with an optional force token first in the suffix and an optional log K head."""

    def __init__(self, config: ComplianceSmolVLAConfig):
        super().__init__(config)
        width = self.vlm_with_expert.expert_hidden_size
        self.force_encoder = ForceHistoryEncoder(width) if config.use_force_token else None
        self.state_encoder = (nn.Sequential(nn.Linear(config.max_state_dim, width), nn.SiLU(), nn.Linear(width, width))
                              if config.state_in_suffix else None)
        n_hist = len(config.x_eq_history)
        self.history_encoder = (nn.Sequential(nn.Linear(3 * n_hist, width), nn.SiLU(), nn.Linear(width, width))
                                if n_hist else None)
        self.log_k_head = nn.Linear(width, 6) if config.log_k_output == "head" else None

    def embed_suffix(self, noisy_actions: Tensor, timestep: Tensor, force_token: Tensor | None = None):
        """Suffix = [context tokens?, action tokens]: ``force_token`` (B, width) or (B, n, width), the
        force token and/or the state token (:meth:`_CompliancePolicyBase.suffix_context`); each opens its
        own attention block."""
        embs, pad_masks, att_masks = super().embed_suffix(noisy_actions, timestep)
        if force_token is None:
            return embs, pad_masks, att_masks
        b = embs.shape[0]
        tokens = force_token.to(embs.dtype)
        tokens = tokens[:, None, :] if tokens.ndim == 2 else tokens
        n = tokens.shape[1]
        embs = torch.cat([tokens, embs], dim=1)
        pad_masks = torch.cat([torch.ones(b, n, dtype=torch.bool, device=embs.device), pad_masks], dim=1)
        att_masks = torch.cat([torch.ones(b, n, dtype=att_masks.dtype, device=embs.device), att_masks], dim=1)
        return embs, pad_masks, att_masks

    # ----- prefix: a frozen part (images, instruction) and the state token ------------------------
    def embed_images(self, images, img_masks) -> tuple[Tensor, Tensor]:
        """Image tokens of all cameras (B, L_img, D) and their pad mask (B, L_img), as in ``embed_prefix``.

        No trained weight is involved when the VLM is frozen, so the result is a per-frame constant.
        """
        embs, pads = [], []
        for img, img_mask in zip(images, img_masks, strict=True):
            bsize = img.shape[0]
            if self.add_image_special_tokens:
                start = self.vlm_with_expert.embed_language_tokens(
                    self.global_image_start_token.to(device=self.vlm_with_expert.vlm.device)
                ).unsqueeze(0).expand(bsize, -1, -1)
                embs.append(start)
                pads.append(torch.ones_like(start[:, :, 0], dtype=torch.bool, device=start.device))
            img_emb = self.vlm_with_expert.embed_image(img)
            dim = img_emb.shape[-1]
            img_emb = img_emb * torch.tensor(dim**0.5, dtype=img_emb.dtype, device=img_emb.device)
            embs.append(img_emb)
            pads.append(img_mask[:, None].expand(bsize, img_emb.shape[1]))
            if self.add_image_special_tokens:
                end = self.vlm_with_expert.embed_language_tokens(
                    self.image_end_token.to(device=self.vlm_with_expert.vlm.device)
                ).unsqueeze(0).expand(bsize, -1, -1)
                embs.append(end)
                pads.append(torch.ones_like(end[:, :, 0], dtype=torch.bool, device=end.device))
        return torch.cat(embs, dim=1), torch.cat(pads, dim=1)

    def embed_language(self, lang_tokens, lang_masks) -> tuple[Tensor, Tensor]:
        """Instruction tokens (B, L_lang, D) (embedding scaled by sqrt(D)) and their mask (B, L_lang)."""
        lang_emb = self.vlm_with_expert.embed_language_tokens(lang_tokens)
        return lang_emb * math.sqrt(lang_emb.shape[-1]), lang_masks

    def prefix_from_parts(self, image_embs, image_pad, lang_embs, lang_pad, state):
        """[image tokens, instruction tokens, state token] -> (embs, pad_masks, att_masks) of ``embed_prefix``.

        Image and instruction tokens form one bidirectional block that does not attend to the state
        token (att mask 0, then 1 for the state), so their VLM features never see trained weights.
        """
        state_emb = self.state_proj(state)
        state_emb = state_emb[:, None, :] if state_emb.ndim == 2 else state_emb
        bsize, n_state = state_emb.shape[:2]
        device = state_emb.device
        embs = torch.cat([image_embs.to(state_emb.dtype), lang_embs.to(state_emb.dtype), state_emb], dim=1)
        pad_masks = torch.cat(
            [image_pad.to(torch.bool), lang_pad.to(torch.bool), torch.ones(bsize, n_state, dtype=torch.bool, device=device)],
            dim=1,
        )
        att_masks = torch.zeros(1, pad_masks.shape[1], dtype=torch.bool, device=device)
        att_masks[:, -n_state:] = True
        if pad_masks.shape[1] < self.prefix_length:
            embs = pad_tensor(embs, self.prefix_length, pad_value=0)
            pad_masks = pad_tensor(pad_masks, self.prefix_length, pad_value=0)
            att_masks = pad_tensor(att_masks, self.prefix_length, pad_value=0)
        return embs, pad_masks, att_masks.expand(bsize, -1)

    def embed_prefix(self, images, img_masks, lang_tokens, lang_masks, state=None):
        """lerobot's ``embed_prefix``, composed of the frozen parts and the state token."""
        return self.prefix_from_parts(
            *self.embed_images(images, img_masks), *self.embed_language(lang_tokens, lang_masks), state
        )

    def prefix_cache(self, prefix):
        """Run the VLM over the prefix (embs, pad_masks, att_masks) once; returns (prefix_pad_masks, K/V cache)."""
        prefix_embs, prefix_pad_masks, prefix_att_masks = prefix
        att_2d = make_att_2d_masks(prefix_pad_masks, prefix_att_masks)
        position_ids = torch.cumsum(prefix_pad_masks, dim=1) - 1
        _, past_key_values = self.vlm_with_expert.forward(
            attention_mask=att_2d,
            position_ids=position_ids,
            past_key_values=None,
            inputs_embeds=[prefix_embs, None],
            use_cache=True,
        )
        return prefix_pad_masks, past_key_values

    def suffix_features(self, prefix_pad_masks, past_key_values, x_t, timestep, force_token=None) -> Tensor:
        """Action-expert output (B, H, width) float32 for noisy actions x_t at ``timestep`` (B,)."""
        suffix_embs, suffix_pad_masks, suffix_att_masks = self.embed_suffix(x_t, timestep, force_token)
        b, suffix_len = suffix_pad_masks.shape
        prefix_len = prefix_pad_masks.shape[1]
        prefix_2d = prefix_pad_masks[:, None, :].expand(b, suffix_len, prefix_len)
        full_att = torch.cat([prefix_2d, make_att_2d_masks(suffix_pad_masks, suffix_att_masks)], dim=2)
        position_ids = prefix_pad_masks.sum(dim=-1)[:, None] + torch.cumsum(suffix_pad_masks, dim=1) - 1
        outputs, _ = self.vlm_with_expert.forward(
            attention_mask=full_att,
            position_ids=position_ids,
            past_key_values=past_key_values,
            inputs_embeds=[None, suffix_embs],
            use_cache=True,
        )
        # Self-attention layers append the suffix K/V to the cache; restore the prefix.
        past_key_values.crop(prefix_len)
        return outputs[1][:, -self.config.chunk_size :].to(torch.float32)

    def train_outputs(self, prefix, actions, noise, time, force_token):
        """One training pass: returns (v_t, u_t, suffix features).

        prefix: (embs, pad_masks, att_masks) from ``embed_prefix`` / ``prefix_from_parts``;
        actions, noise (B, H, max_action_dim); time (B,) in (0, 1].
        """
        t = time[:, None, None]
        x_t = t * noise + (1 - t) * actions
        u_t = noise - actions
        prefix_embs, prefix_pad, prefix_att = prefix
        suffix_embs, suffix_pad, suffix_att = self.embed_suffix(x_t, time, force_token)
        pad_masks = torch.cat([prefix_pad, suffix_pad], dim=1)
        att_masks = torch.cat([prefix_att, suffix_att], dim=1)
        (_, suffix_out), _ = self.vlm_with_expert.forward(
            attention_mask=make_att_2d_masks(pad_masks, att_masks),
            position_ids=torch.cumsum(pad_masks, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[prefix_embs, suffix_embs],
            use_cache=False,
        )
        feats = suffix_out[:, -self.config.chunk_size :].to(torch.float32)
        return self.action_out_proj(feats), u_t, feats

    def sample(self, prefix, noise, force_token):
        """Euler-integrate the flow from ``noise`` (B, H, max_action_dim); returns (actions, last-step features)."""
        prefix_pad, cache = self.prefix_cache(prefix)

        def velocity(x_t, timestep):
            return self.action_out_proj(self.suffix_features(prefix_pad, cache, x_t, timestep, force_token))

        actions = euler_integrate(velocity, noise, self.config.num_steps)
        feats = None
        if self.log_k_head is not None:
            # The head reads the expert at the end of the path (t -> 0), where x_t is the sampled action.
            t_end = torch.full((noise.shape[0],), 1e-3, dtype=torch.float32, device=noise.device)
            feats = self.suffix_features(prefix_pad, cache, actions, t_end, force_token)
        return actions, feats


class _CompliancePolicyBase(SmolVLAPolicy):
    """Shared implementation of the five compliance policies (subclasses only fix config/name)."""

    config_class = ComplianceSmolVLAConfig
    name = "compliance_smolvla"

    def __init__(self, config: ComplianceSmolVLAConfig, dataset_stats: dict | None = None, **kwargs):
        # SmolVLAPolicy.__init__ would build a plain VLAFlowMatching (a second VLM); build ours instead.
        PreTrainedPolicy.__init__(self, config)
        config.validate_features()
        self.config = config
        if config.action_feature is None or config.action_feature.shape[0] != 12:
            found = None if config.action_feature is None else tuple(config.action_feature.shape)
            raise ValueError(f"output_features['action']: expected shape (12,), found {found}")
        if config.use_force_token and FORCE_KEY not in (config.input_features or {}):
            raise ValueError(f"input_features: {FORCE_KEY!r} is required when use_force_token is set")
        self.init_rtc_processor()
        self.model = ComplianceFlowMatching(config)
        # Physical-unit statistics (saved with the weights): action (12,) and force axes (6,).
        self.register_buffer("action_mean", torch.zeros(12))
        self.register_buffer("action_std", torch.ones(12))
        self.register_buffer("force_mean", torch.zeros(6))
        self.register_buffer("force_std", torch.ones(6))
        # observation.state statistics of the TCP position (3,): the anchor of relative actions.
        self.register_buffer("tcp_mean", torch.zeros(3))
        self.register_buffer("tcp_std", torch.ones(3))
        if dataset_stats is not None:
            self.set_statistics(dataset_stats)
        self.reset()

    # ----- statistics ---------------------------------------------------------------------------
    def set_statistics(self, stats: dict) -> None:
        """Copy action mean/std (12,) and per-axis force mean/std (from (20, 6) stats) into buffers."""
        def t(x):
            return torch.as_tensor(x, dtype=torch.float32).reshape(-1)

        if ACTION in stats:
            self.action_mean.copy_(t(stats[ACTION]["mean"]))
            self.action_std.copy_(t(stats[ACTION]["std"]).clamp_min(1e-8))
        if "observation.state" in stats:
            self.tcp_mean.copy_(t(stats["observation.state"]["mean"])[STATE_TCP_POS])
            # the normaliser divides by std + 1e-8
            self.tcp_std.copy_(t(stats["observation.state"]["std"])[STATE_TCP_POS] + 1e-8)
        if FORCE_KEY in stats:
            mean = torch.as_tensor(stats[FORCE_KEY]["mean"], dtype=torch.float32).reshape(-1, 6)
            std = torch.as_tensor(stats[FORCE_KEY]["std"], dtype=torch.float32).reshape(-1, 6)
            self.force_mean.copy_(mean.mean(0))
            # Pool per-sample variances with the spread of per-sample means (law of total variance).
            var = (std**2).mean(0) + ((mean - mean.mean(0)) ** 2).mean(0)
            self.force_std.copy_(var.sqrt().clamp_min(1e-3))

    # ----- pieces -------------------------------------------------------------------------------
    def force_token(self, batch: dict[str, Tensor], train: bool) -> Tensor | None:
        """(B, width) token from the raw force history, with bias injection and dropout in training."""
        if self.model.force_encoder is None:
            return None
        force = batch[FORCE_KEY]
        force = force[:, -1] if force.ndim == 4 else force
        keep = None
        if train:
            force, keep = augment_force_history(force, self.config.force_dropout_p, self.config.wrench_bias_max)
        z = (force - self.force_mean) / self.force_std
        token = self.model.force_encoder(z.to(torch.float32))
        if keep is not None:
            token = token * keep[:, None].to(token.dtype)
        return token

    def prepare_state(self, batch: dict[str, Tensor]) -> Tensor:
        """The padded normalised state (B, max_state_dim); dq at its mean when ``state_velocity`` is
        off, all of it when ``state_proprio`` is off."""
        state = super().prepare_state(batch)
        if not self.config.state_proprio:
            return torch.zeros_like(state)
        if not self.config.state_velocity:
            state = state.clone()
            state[:, STATE_JOINT_VEL] = 0.0
        return state

    def suffix_context(self, batch: dict[str, Tensor], train: bool) -> Tensor | None:
        """(B, n, width) tokens opening the action-expert sequence: the force token (``use_force_token``)
        then the state token (``state_in_suffix``: a trained MLP of the normalised state, so the
        expert reads the state without the frozen VLM in between); None when neither is on."""
        tokens = []
        force = self.force_token(batch, train)
        if force is not None:
            tokens.append(force)
        if self.model.state_encoder is not None:
            tokens.append(self.model.state_encoder(self.prepare_state(batch).to(torch.float32)))
        if self.model.history_encoder is not None:
            tokens.append(self.model.history_encoder(self.x_eq_history_input(batch)))
        return torch.stack(tokens, dim=1) if tokens else None

    def x_eq_history_input(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, 3 n) the batch's x_eq history normalised with the action statistics of x_eq's position."""
        n = len(self.config.x_eq_history)
        hist = batch.get(X_EQ_HISTORY_KEY)
        if hist is None or hist.ndim != 3 or tuple(hist.shape[1:]) != (n, 3):
            found = None if hist is None else tuple(hist.shape)
            raise ValueError(f"{X_EQ_HISTORY_KEY}: expected shape (B, {n}, 3) for x_eq_history "
                             f"{list(self.config.x_eq_history)}, found {found}")
        z = (hist.to(torch.float32) - self.action_mean[:3]) / self.action_std[:3]
        return z.reshape(z.shape[0], 3 * n)

    def frozen_prefix_parts(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(image_embs, image_pad, lang_embs, lang_pad): from the batch's per-frame cache when present,
        else computed from its images and tokenised instruction."""
        if all(k in batch for k in PREFIX_KEYS):
            return tuple(batch[k] for k in PREFIX_KEYS)
        images, img_masks = self.prepare_images(batch)
        return (*self.model.embed_images(images, img_masks),
                *self.model.embed_language(batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]))

    def embed_prefix(self, batch: dict[str, Tensor]):
        """(embs, pad_masks, att_masks) of the prefix [images, instruction, state] for a preprocessed batch."""
        return self.model.prefix_from_parts(*self.frozen_prefix_parts(batch), self.prepare_state(batch))

    def tcp_position(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, 3) m: the follower's TCP position at the query, from the normalised state."""
        return self.prepare_state(batch)[:, STATE_TCP_POS].to(torch.float32) * self.tcp_std + self.tcp_mean

    def to_relative(self, actions: Tensor, anchor: Tensor) -> Tensor:
        """Normalised absolute chunk (B, H, >= 3) -> the same with positions as scaled displacements from
        ``anchor`` (B, 3) m (``action_frame == "relative"``; unchanged otherwise)."""
        if self.config.action_frame != "relative":
            return actions
        pos = actions[..., POS] * self.action_std[POS] + self.action_mean[POS]
        return torch.cat([(pos - anchor[:, None]) / self.config.relative_scale_m, actions[..., 3:]], dim=-1)

    def to_absolute(self, actions: Tensor, anchor: Tensor) -> Tensor:
        """Inverse of :meth:`to_relative`."""
        if self.config.action_frame != "relative":
            return actions
        pos = actions[..., POS] * self.config.relative_scale_m + anchor[:, None]
        return torch.cat([(pos - self.action_mean[POS]) / self.action_std[POS], actions[..., 3:]], dim=-1)

    def _flow_targets(self, batch: dict[str, Tensor]) -> Tensor:
        """Flow-matching targets (B, H, max_action_dim): normalised [x_eq, log K] (or x_eq only), padded.

        Masked-out log K entries carry no label; they are set to 0, the normalised masked mean (or
        to the batch's ``LOG_K_FILL_KEY``, :meth:`log_k_target`), so that whatever filler the dataset
        holds never enters the noisy input x_t. Positions are relative to the query's TCP position
        where the config says so (:meth:`to_relative`).
        """
        actions = self.to_relative(batch[ACTION][..., : self.config.flow_action_dim], self.tcp_position(batch))
        if self.config.flow_action_dim == 12 and MASK_KEY in batch:
            actions = torch.cat([actions[..., X_EQ], self.log_k_target(batch, actions[..., LOG_K])], dim=-1)
        return pad_vector(actions, self.config.max_action_dim)

    def log_k_target(self, batch: dict[str, Tensor], log_k: Tensor) -> Tensor:
        """``log_k`` (B, H, 6) normalised with its masked-out entries replaced by their fill: the
        masked mean (0), or under ``unlabelled_log_k_fill`` "nearest" the batch's ``LOG_K_FILL_KEY``."""
        mask = batch[MASK_KEY].to(torch.bool)
        if self.config.unlabelled_log_k_fill == "masked_mean":
            return log_k.masked_fill(~mask, 0.0)
        if LOG_K_FILL_KEY not in batch:
            raise KeyError(f"batch[{LOG_K_FILL_KEY!r}]: unlabelled_log_k_fill {self.config.unlabelled_log_k_fill!r} "
                           "needs the fill targets the feature cache builds (train with the feature cache)")
        return torch.where(mask, log_k, batch[LOG_K_FILL_KEY].to(log_k.dtype))

    # ----- training -----------------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor], noise=None, time=None, reduction: str = "mean"):
        """Loss on a preprocessed batch; returns (loss, logging dict) (per-sample (B,) if reduction="none")."""
        prefix = self.embed_prefix(batch)
        actions = self._flow_targets(batch)
        b, h = actions.shape[:2]
        if noise is None:
            noise = self.model.sample_noise(actions.shape, actions.device)
        if time is None:
            time = self.model.sample_time(b, actions.device)
        v_t, u_t, feats = self.model.train_outputs(
            prefix, actions, noise, time, self.suffix_context(batch, train=self.training),
        )
        valid = ~batch["action_is_pad"] if "action_is_pad" in batch else torch.ones(b, h, dtype=torch.bool, device=v_t.device)
        valid_f = valid.to(v_t.dtype)
        l1 = (v_t[..., X_EQ] - u_t[..., X_EQ]).abs().mean(-1)  # (B, H)
        per_sample_x = (l1 * valid_f).sum(1) / valid_f.sum(1).clamp_min(1.0)
        loss_x = (l1 * valid_f).sum() / valid_f.sum().clamp_min(1.0)

        mask = batch[MASK_KEY].to(torch.bool) & valid[..., None] if MASK_KEY in batch else None
        loss_k = v_t.new_zeros(())
        per_sample_k = v_t.new_zeros(b)
        if self.config.log_k_output != "none":
            if mask is None:
                raise KeyError(f"batch[{MASK_KEY!r}]: required to train log K ({self.config.log_k_output})")
            if self.config.log_k_output == "flow":
                pred, target = v_t[..., LOG_K], u_t[..., LOG_K]
            else:
                pred, target = self.model.log_k_head(feats), self.log_k_target(batch, batch[ACTION][..., LOG_K])
            # masked_huber, with the per-element terms kept for the per-sample losses.
            m = mask.to(pred.dtype)
            wu = self.config.unlabelled_log_k_weight
            if wu > 0:  # masked-out entries pulled toward their fill (log_k_target)
                m = m + wu * (~mask & valid[..., None]).to(pred.dtype)
            per = F.huber_loss(pred, target, reduction="none", delta=self.config.huber_delta) * m
            loss_k = per.sum() / m.sum().clamp_min(1.0)
            per_sample_k = per.sum((1, 2)) / m.sum((1, 2)).clamp_min(1.0)
        w = self.config.log_k_loss_weight
        info = {"loss_x_eq": float(loss_x.detach()), "loss_log_k": float(loss_k.detach())}
        if reduction == "none":
            per_sample = per_sample_x + w * per_sample_k
            info["loss"] = float(per_sample.mean().detach())
            return per_sample, info
        loss = loss_x + w * loss_k
        info["loss"] = float(loss.detach())
        return loss, info

    # ----- inference ----------------------------------------------------------------------------
    def _get_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        """Normalised 12-dim chunk (B, H, 12), absolute positions; pose-only policies fill log K from their constant K."""
        prefix = self.embed_prefix(batch)
        state = self.prepare_state(batch)
        b = state.shape[0]
        if noise is None:
            noise = self.model.sample_noise((b, self.config.chunk_size, self.config.max_action_dim), state.device)
        sampled, feats = self.model.sample(prefix, noise, self.suffix_context(batch, train=False))
        sampled = self.to_absolute(sampled, self.tcp_position(batch))
        out = torch.empty(b, self.config.chunk_size, 12, dtype=torch.float32, device=state.device)
        out[..., X_EQ] = sampled[..., X_EQ]
        if self.config.log_k_output == "flow":
            out[..., LOG_K] = sampled[..., LOG_K]
        elif self.config.log_k_output == "head":
            out[..., LOG_K] = self.model.log_k_head(feats)
        else:
            log_k = torch.log(torch.as_tensor(self.config.execution_stiffness(), dtype=torch.float32, device=out.device))
            out[..., LOG_K] = (log_k - self.action_mean[LOG_K]) / self.action_std[LOG_K]
        return out

    @torch.no_grad()
    def predict_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> dict[str, Tensor]:
        """Chunk in physical units from a preprocessed batch: {"x_eq": (B, H, 6) m | rad, base frame;
        "log_k": (B, H, 6) ln(N/m) | ln(N m/rad), contact frame}."""
        self.eval()
        norm = self._get_action_chunk(dict(batch), noise)
        phys = norm * self.action_std + self.action_mean
        if self.config.log_k_output == "none":
            # Exact constants, not a round trip through the statistics.
            phys[..., LOG_K] = torch.log(torch.as_tensor(self.config.execution_stiffness(), dtype=phys.dtype, device=phys.device))
        return {"x_eq": phys[..., X_EQ], "log_k": phys[..., LOG_K]}

    def get_optim_params(self):
        return [p for p in self.parameters() if p.requires_grad]


class ComplianceSmolVLAPolicy(_CompliancePolicyBase):
    """Ours: force token in, [x_eq, log K] through the shared flow-matching target."""

    config_class = ComplianceSmolVLAConfig
    name = "compliance_smolvla"


def stiffness_from_log_k(log_k: Tensor) -> Tensor:
    """K = exp(log K), elementwise (N/m, N m/rad)."""
    return torch.exp(log_k)


__all__ = [
    "ComplianceFlowMatching",
    "ComplianceSmolVLAPolicy",
    "masked_huber",
    "stiffness_from_log_k",
]
