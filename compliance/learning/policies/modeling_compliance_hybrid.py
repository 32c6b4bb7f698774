"""Policy "compliance_hybrid". Hybrid: pose by flow matching, log K by a linear head on the suffix features."""

from __future__ import annotations

from .configuration_compliance_hybrid import ComplianceHybridConfig
from .modeling_compliance_smolvla import _CompliancePolicyBase


class ComplianceHybridPolicy(_CompliancePolicyBase):
    config_class = ComplianceHybridConfig
    name = "compliance_hybrid"
