"""Config of "compliance_hybrid": flow matching on x_eq only, log K from a linear head on the suffix."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from .configuration_compliance_smolvla import ComplianceSmolVLAConfig


@PreTrainedConfig.register_subclass("compliance_hybrid")
@dataclass
class ComplianceHybridConfig(ComplianceSmolVLAConfig):
    log_k_output: str = "head"
