"""Policy "compliance_force_in". Force-In: force token in, pose out (K fixed at execution)."""

from __future__ import annotations

from .configuration_compliance_force_in import ComplianceForceInConfig
from .modeling_compliance_smolvla import _CompliancePolicyBase


class ComplianceForceInPolicy(_CompliancePolicyBase):
    config_class = ComplianceForceInConfig
    name = "compliance_force_in"
