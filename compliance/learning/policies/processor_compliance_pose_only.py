"""Processors of "compliance_pose_only" (shared with the other compliance policies)."""

from __future__ import annotations

from .processor_compliance_smolvla import make_compliance_pre_post_processors


def make_compliance_pose_only_pre_post_processors(config, dataset_stats=None):
    return make_compliance_pre_post_processors(config, dataset_stats)
