"""Config of "compliance_force_in": force token in, pose (x_eq) out; K fixed at execution."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from .configuration_compliance_smolvla import ComplianceSmolVLAConfig


@PreTrainedConfig.register_subclass("compliance_force_in")
@dataclass
class ComplianceForceInConfig(ComplianceSmolVLAConfig):
    log_k_output: str = "none"
