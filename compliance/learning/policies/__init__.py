"""The five compliance policies as registered lerobot policy types.

  "compliance_smolvla"   Ours: force token in, [x_eq, log K] through one flow-matching target
  "compliance_hybrid"    Hybrid: x_eq by flow matching, log K by a linear head on the suffix features
  "compliance_force_in"  Force-In: force token in, x_eq out, fixed K at execution
  "compliance_pose_only" Fixed-K (stiffness_source="fixed") / Fitted-K ("fitted"): x_eq out, no force

Importing this package registers the configs with lerobot's PreTrainedConfig registry, so
``lerobot.policies.factory.make_policy`` / ``get_policy_class`` / ``make_pre_post_processors`` and
``PreTrainedConfig.from_pretrained`` resolve them.
"""

from .configuration_compliance_force_in import ComplianceForceInConfig
from .configuration_compliance_hybrid import ComplianceHybridConfig
from .configuration_compliance_pose_only import CompliancePoseOnlyConfig
from .configuration_compliance_smolvla import FIXED_STIFFNESS, ComplianceSmolVLAConfig

POLICY_TYPES = ("compliance_smolvla", "compliance_hybrid", "compliance_force_in", "compliance_pose_only")
# The paper's five policies -> (registered type, config overrides).
PAPER_POLICIES = {
    "ours": ("compliance_smolvla", {}),
    "hybrid": ("compliance_hybrid", {}),
    "force_in": ("compliance_force_in", {}),
    "fixed_k": ("compliance_pose_only", {"stiffness_source": "fixed"}),
    "fitted_k": ("compliance_pose_only", {"stiffness_source": "fitted"}),
}

__all__ = [
    "FIXED_STIFFNESS",
    "PAPER_POLICIES",
    "POLICY_TYPES",
    "ComplianceForceInConfig",
    "ComplianceHybridConfig",
    "CompliancePoseOnlyConfig",
    "ComplianceSmolVLAConfig",
]
