"""Config of "compliance_smolvla" (Ours): SmolVLA + force-history token, [x_eq, log K] by flow matching.

The other compliance policies subclass this config and change which outputs are learned and how.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from lerobot.configs import PreTrainedConfig
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

from ..backbone import TinySmolVLMSpec, resolve_backbone

FIXED_STIFFNESS = [300.0, 300.0, 300.0, 20.0, 20.0, 20.0]  # N/m, N m/rad (Fixed-K baseline)
LOG_K_OUTPUTS = ("flow", "head", "none")
ACTION_FRAMES = ("absolute", "relative")
LOG_K_FILLS = ("masked_mean", "nearest")


@PreTrainedConfig.register_subclass("compliance_smolvla")
@dataclass
class ComplianceSmolVLAConfig(SmolVLAConfig):
    """SmolVLA settings plus the compliance extensions.

    backbone: "tiny" | "smolvlm2-500m" | a directory (SmolVLMConfig + SmolVLMProcessor); resolved into
      ``vlm_model_name``, ``load_vlm_weights`` and the image side (``resize_imgs_with_padding``).
    use_force_token: prepend the force-history token to the action-expert sequence.
    state_in_suffix: also prepend a state token (a trained MLP of the normalised state) to the
      action-expert sequence, beside SmolVLA's state token in the (frozen) VLM prefix.
    x_eq_history: past action steps (e.g. ``[1, 4]``: 1 and 4 frames before the query) whose
      commanded x_eq positions (the leader's, in the demonstrations; the executed setpoint's, in a
      rollout) enter the action expert as one more suffix token; empty: none (the paper's).
    state_velocity: read the joint velocities dq of the state [q, dq, x_f]; False replaces them
      by their training mean (zero after normalisation) in training and at inference.
    state_proprio: read the state at all; False puts the whole state [q, dq, x_f] at its training
      mean, so the policy sees only the images, the force history and the instruction (an ablation
      of the copycat stall: a policy anchored to its own pose commands about where it is).
    unlabelled_log_k_weight: weight in the log K loss of the masked-out entries, whose target is the
      masked mean (the normalised 0 they are filled with); 0, the paper's: they carry no loss, and the
      network's K there is whatever it extrapolates (measured: about 57 N/m for K_x, near the floor).
    unlabelled_log_k_fill: the target of those masked-out entries: "masked_mean" (the dataset's
      masked mean) or "nearest" (the nearest masked-in label of the same episode and axis in time;
      the masked mean on an axis the episode never identifies). A deliberate departure from the
      paper, which never imputes a label: an unidentified frame in contact (the still press, a
      stroke reversal) keeps the stiffness the operator showed just before or after it. Needs the
      feature cache and a weight above 0.
    log_k_output: "flow" (log K decoded through the shared flow target), "head" (linear head on the
      suffix features), "none" (pose only; K from ``stiffness_source``).
    force_dropout_p: probability of zeroing the force token in training; wrench_bias_max: the
      U(-b, b) N | N m bias added to the raw force history in training.
    stiffness_source / fitted_stiffness: for log_k_output == "none": "fixed" uses FIXED_STIFFNESS,
      "fitted" the given 6 constants (N/m x3, N m/rad x3).
    action_frame: "absolute" (default, the paper's) learns the x_eq positions of a chunk in the base
      frame as normalised positions; "relative" learns them as displacements from the follower's TCP
      position at the query, scaled by ``relative_scale_m``. Rotations and log K stay absolute either
      way. Measured on the reproduction plan (Ours, 15000 steps): absolute policies barely read the
      state (moving x_f by 2 cm moves the predicted x_eq by under 3 mm) and stall pressing mid-stroke;
      relative ones follow the state and drift off the mark instead (0 of 2 cells clean, both).
    """

    chunk_size: int = 32
    n_action_steps: int = 32
    backbone: str = "tiny"
    tiny_image_size: int = 64
    use_force_token: bool = True
    state_in_suffix: bool = False
    state_velocity: bool = True
    state_proprio: bool = True
    unlabelled_log_k_weight: float = 0.0
    unlabelled_log_k_fill: str = "masked_mean"
    x_eq_history: list[int] = field(default_factory=list)
    log_k_output: str = "flow"
    force_history_len: int = 20
    force_dropout_p: float = 0.15
    wrench_bias_max: float = 1.0
    huber_delta: float = 1.0
    log_k_loss_weight: float = 1.0
    stiffness_source: str = "fixed"
    fixed_stiffness: list[float] = field(default_factory=lambda: list(FIXED_STIFFNESS))
    fitted_stiffness: list[float] | None = None
    action_frame: str = "absolute"
    relative_scale_m: float = 0.05
    # Paper recipe: constant learning rate (the SmolVLA preset is cosine with warm-up).
    constant_lr: bool = True

    def __post_init__(self):
        if self.log_k_output not in LOG_K_OUTPUTS:
            raise ValueError(f"log_k_output: expected one of {LOG_K_OUTPUTS}, found {self.log_k_output!r}")
        if not 0.0 <= self.force_dropout_p <= 1.0:
            raise ValueError(f"force_dropout_p: expected a probability in [0, 1], found {self.force_dropout_p}")
        if self.wrench_bias_max < 0:
            raise ValueError(f"wrench_bias_max: expected >= 0, found {self.wrench_bias_max}")
        if self.huber_delta <= 0:
            raise ValueError(f"huber_delta: expected > 0, found {self.huber_delta}")
        if any(int(o) != o or o < 1 for o in self.x_eq_history) or len(set(self.x_eq_history)) != len(self.x_eq_history):
            raise ValueError(f"x_eq_history: expected distinct integer offsets >= 1, found {self.x_eq_history}")
        if self.action_frame not in ACTION_FRAMES:
            raise ValueError(f"action_frame: expected one of {ACTION_FRAMES}, found {self.action_frame!r}")
        if not (0.0 <= self.unlabelled_log_k_weight <= 1.0):
            raise ValueError(f"unlabelled_log_k_weight: expected a weight in [0, 1], found {self.unlabelled_log_k_weight}")
        if self.unlabelled_log_k_fill not in LOG_K_FILLS:
            raise ValueError(f"unlabelled_log_k_fill: expected one of {LOG_K_FILLS}, found {self.unlabelled_log_k_fill!r}")
        if self.unlabelled_log_k_fill != "masked_mean" and self.unlabelled_log_k_weight == 0.0:
            raise ValueError(f"unlabelled_log_k_fill {self.unlabelled_log_k_fill!r}: needs unlabelled_log_k_weight > 0 "
                             "(at 0 the masked-out entries carry no loss, whatever their target)")
        if not self.state_proprio and self.action_frame == "relative":
            raise ValueError("state_proprio: False needs action_frame 'absolute' (relative positions are anchored "
                             "to the TCP position the state carries)")
        if not (self.relative_scale_m > 0 and math.isfinite(self.relative_scale_m)):
            raise ValueError(f"relative_scale_m: expected a finite length > 0 m, found {self.relative_scale_m}")
        if self.stiffness_source not in ("fixed", "fitted"):
            raise ValueError(f"stiffness_source: expected 'fixed' or 'fitted', found {self.stiffness_source!r}")
        for name in ("fixed_stiffness", "fitted_stiffness"):
            value = getattr(self, name)
            if value is None:
                continue
            if len(value) != 6 or not all(math.isfinite(v) and v > 0 for v in value):
                raise ValueError(f"{name}: expected 6 positive finite stiffnesses, found {value}")
        if self.log_k_output == "none" and self.stiffness_source == "fitted" and self.fitted_stiffness is None:
            raise ValueError("fitted_stiffness: required (6 values) when stiffness_source == 'fitted'")
        resolved = resolve_backbone(self.backbone, TinySmolVLMSpec(image_size=self.tiny_image_size))
        self.vlm_model_name = resolved.vlm_model_name
        self.load_vlm_weights = resolved.load_vlm_weights
        self.resize_imgs_with_padding = (resolved.image_size, resolved.image_size)
        self.num_vlm_layers = min(self.num_vlm_layers, resolved.num_text_layers)
        super().__post_init__()

    @property
    def flow_action_dim(self) -> int:
        """Dims decoded by flow matching: 12 ([x_eq, log K]) for "flow", else 6 (x_eq)."""
        return 12 if self.log_k_output == "flow" else 6

    def execution_stiffness(self) -> list[float] | None:
        """Constant K (6,) used at execution for pose-only outputs, else None (K is predicted)."""
        if self.log_k_output != "none":
            return None
        return list(self.fitted_stiffness if self.stiffness_source == "fitted" else self.fixed_stiffness)

    def get_scheduler_preset(self):
        return None if self.constant_lr else super().get_scheduler_preset()
