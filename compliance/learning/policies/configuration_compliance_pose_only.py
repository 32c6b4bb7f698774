"""Config of "compliance_pose_only": no force, pose out; Fixed-K ("fixed") or Fitted-K ("fitted") at execution."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from .configuration_compliance_smolvla import ComplianceSmolVLAConfig


@PreTrainedConfig.register_subclass("compliance_pose_only")
@dataclass
class CompliancePoseOnlyConfig(ComplianceSmolVLAConfig):
    use_force_token: bool = False
    log_k_output: str = "none"
