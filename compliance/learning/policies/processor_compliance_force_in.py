"""Processors of "compliance_force_in" (shared with the other compliance policies)."""

from __future__ import annotations

from .processor_compliance_smolvla import make_compliance_pre_post_processors


def make_compliance_force_in_pre_post_processors(config, dataset_stats=None):
    return make_compliance_pre_post_processors(config, dataset_stats)
