"""Policy "compliance_pose_only". Fixed-K / Fitted-K: no force, pose out, K from the config's stiffness_source."""

from __future__ import annotations

from .configuration_compliance_pose_only import CompliancePoseOnlyConfig
from .modeling_compliance_smolvla import _CompliancePolicyBase


class CompliancePoseOnlyPolicy(_CompliancePolicyBase):
    config_class = CompliancePoseOnlyConfig
    name = "compliance_pose_only"
